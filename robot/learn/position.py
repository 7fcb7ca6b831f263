"""``robot train position``: paper 002's MLP from obstacle boxes to floor positions.

The network (paper 002 section 5): 4 inputs (the box's top-left corner, width and height over
the image's width and height) -> 128 -> 64 (ReLU, dropout) -> 2 sigmoid outputs, which the
graph scales to the floor range (``--range-x``, ``--range-y``, metres in the robot frame;
written to the card as ``preprocess.output_range``) so the ONNX file gives metres. SmoothL1
loss, Adam at 0.001 (the paper's), cosine-annealed; the epoch with the lowest validation
error is kept.

Training data, either:

* a dataset written by ``robot dataset`` (robot-dataset/1): every object box of the train
  split, the target its ``floor_m``; validation on the val split, the card's metrics on the
  test split. Frames whose augmentation moved the image geometrically (``augment.geometric``:
  rotation, translation) are left out: their boxes no longer correspond to the camera's pose.
* a CSV of boxes and floor coordinates (real data from the user's robot), with the columns
  ``x0,y0,x1,y1,image_w,image_h,floor_x_m,floor_y_m`` and optionally ``split``
  (train/val/test); without it the rows are shuffled with ``--seed`` and cut 80/10/10.

Either way boxes cut by the left, right or bottom border are left out
(:func:`robot.perception.position.cut_by_border`), and so are targets outside the output range.
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError
from robot.perception.position import box_features, cut_by_border

#: a card's ``dataset.format`` for a CSV of boxes and floor points, and its columns
CSV_FORMAT = "csv"
CSV_COLUMNS = ("x0", "y0", "x1", "y1", "image_w", "image_h", "floor_x_m", "floor_y_m")
SPLITS = ("train", "val", "test")
#: default floor range of the outputs (metres): ahead of the robot, and to either side
RANGE_X_M = (0.0, 6.0)
RANGE_Y_M = (-3.0, 3.0)


# -- samples -----------------------------------------------------------------------------------


@dataclass
class Samples:
    """Boxes (N, 4) in pixels, image sizes (N, 2), floor targets (N, 2) in metres, and the
    camera height (m) and pitch (deg) each frame was rendered with (NaN when unknown)."""

    boxes: np.ndarray
    size: np.ndarray
    floor: np.ndarray
    cam_height_m: np.ndarray
    cam_pitch_deg: np.ndarray
    dropped: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.boxes)

    def features(self) -> np.ndarray:
        return np.concatenate(
            [box_features(b[None], int(s[0]), int(s[1])) for b, s in zip(self.boxes, self.size, strict=True)]
        ) if len(self) else np.zeros((0, 4), np.float32)


def _samples(rows: list[tuple[Any, ...]], dropped: dict[str, int]) -> Samples:
    if not rows:
        z = np.zeros((0,))
        return Samples(np.zeros((0, 4)), np.zeros((0, 2)), np.zeros((0, 2)), z, z, dropped)
    a = np.asarray(rows, dtype=np.float64)
    return Samples(a[:, 0:4], a[:, 4:6], a[:, 6:8], a[:, 8], a[:, 9], dropped)


def _keep(box: list[float], w: int, h: int, floor: list[float], ranges: tuple[tuple[float, float], ...],
          dropped: dict[str, int]) -> bool:
    if cut_by_border(np.asarray(box), w, h)[0]:
        dropped["cut_by_border"] = dropped.get("cut_by_border", 0) + 1
        return False
    (xlo, xhi), (ylo, yhi) = ranges
    if not (xlo <= floor[0] <= xhi and ylo <= floor[1] <= yhi):
        dropped["outside_range"] = dropped.get("outside_range", 0) + 1
        return False
    return True


#: a detection stands for the dataset object it overlaps at least this much (IoU)
DETECTOR_MATCH_IOU = 0.5


def detected_objects(detector: Any, rec: Any) -> tuple[list[tuple[list[float], dict[str, Any]]], int, int]:
    """The detector's boxes on ``rec``'s image, each paired with the dataset object it finds
    (IoU at least :data:`DETECTOR_MATCH_IOU`, greedily, the detector's best box first), the
    count of objects no box found and of boxes that found no object."""
    from robot.eval.detector import box_iou, greedy_assign

    boxes, _classes, _scores = detector.detect_arrays(rec.bgr())
    objects = [o for o in rec.objects if "bbox" in o]
    if not len(boxes) or not objects:
        return [], len(objects), len(boxes)
    assigned = greedy_assign(box_iou(boxes, np.asarray([o["bbox"] for o in objects], np.float64)), DETECTOR_MATCH_IOU)
    pairs = [([float(v) for v in box], objects[j]) for box, j in zip(boxes, assigned, strict=True) if j >= 0]
    return pairs, len(objects) - len(pairs), len(boxes) - len(pairs)


def load_samples(
    data: Path, *, seed: int = 0, ranges: tuple[tuple[float, float], ...] = (RANGE_X_M, RANGE_Y_M),
    detector: Any = None,
) -> tuple[dict[str, Samples], dict[str, Any]]:
    """The samples of each split and a description of the source (for the card). With
    ``detector`` (a :class:`robot.perception.detector.Detector`) a rendered dataset's boxes
    are the detector's on each frame, each paired with the floor point of the object it finds
    (:func:`detected_objects`), as the robot gets them; otherwise the dataset's own."""
    data = Path(data)
    if data.is_file() and data.suffix.lower() == ".csv":
        if detector is not None:
            raise UsageError(f"--data {data}: --boxes detector needs a rendered dataset (a CSV has no images)")
        return _load_csv(data, seed, ranges)
    from robot.learn.dataset import FORMAT, open_dataset

    dataset = open_dataset(data)
    cam = dataset.meta.get("camera", {})
    out = {}
    for split in SPLITS:
        rows: list[tuple[Any, ...]] = []
        dropped: dict[str, int] = {}
        for rec in dataset.frames(split):
            if rec.geometric:
                dropped["geometric_augment"] = dropped.get("geometric_augment", 0) + len(rec.objects)
                continue
            w, h = int(rec.camera.get("width", cam.get("width", 0))), int(rec.camera.get("height", cam.get("height", 0)))
            if detector is not None:
                found, missed, spurious = detected_objects(detector, rec)
                dropped["not_detected"] = dropped.get("not_detected", 0) + missed
                dropped["detections_on_no_object"] = dropped.get("detections_on_no_object", 0) + spurious
            else:
                found = [(obj.get("bbox"), obj) for obj in rec.objects]
            for detected_box, obj in found:
                try:
                    box = [float(v) for v in detected_box]
                    floor = [float(v) for v in obj["floor_m"]]
                except (KeyError, TypeError, ValueError) as exc:
                    raise UsageError(f"{rec.episode / 'index.jsonl'}: frame {rec.frame!r}: object needs `bbox` "
                                     f"[x0, y0, x1, y1] and `floor_m` [x, y]; {type(exc).__name__}: {exc}") from None
                if _keep(box, w, h, floor, ranges, dropped):
                    rows.append((*box, w, h, *floor, float(rec.camera.get("height_m", np.nan)),
                                 float(rec.camera.get("pitch_deg", np.nan))))
        out[split] = _samples(rows, dropped)
    source = {"path": str(data), "format": FORMAT, "hash": dataset.meta.get("hash"),
              "splits": dataset.meta.get("splits", {}), "camera": cam}
    if detector is not None:
        source["boxes"] = {"from": str(detector.model.path), "match_iou": DETECTOR_MATCH_IOU}
    return out, source


def _load_csv(path: Path, seed: int, ranges: tuple[tuple[float, float], ...]) -> tuple[dict[str, Samples], dict[str, Any]]:
    from robot.learn.common import files_hash

    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise UsageError(f"{path}: missing column(s) {', '.join(missing)}; a position CSV has {','.join(CSV_COLUMNS)} "
                                 "(and optionally split)")
            raw = list(reader)
    except OSError as exc:
        raise UsageError(f"{path}: cannot read it: {exc}") from None
    order = np.random.default_rng(seed).permutation(len(raw))
    cut = (int(0.8 * len(raw)), int(0.9 * len(raw)))
    rows: dict[str, list[tuple[Any, ...]]] = {s: [] for s in SPLITS}
    dropped: dict[str, dict[str, int]] = {s: {} for s in SPLITS}
    for rank, i in enumerate(order):
        row, line = raw[i], i + 2
        split = (row.get("split") or "").strip() or ("train" if rank < cut[0] else "val" if rank < cut[1] else "test")
        if split not in SPLITS:
            raise UsageError(f"{path}:{line}: `split` must be one of {', '.join(SPLITS)}; got {split!r}")
        try:
            box = [float(row[c]) for c in ("x0", "y0", "x1", "y1")]
            w, h = int(row["image_w"]), int(row["image_h"])
            floor = [float(row["floor_x_m"]), float(row["floor_y_m"])]
        except ValueError as exc:
            raise UsageError(f"{path}:{line}: {exc} (numbers expected; image_w and image_h integers)") from None
        if _keep(box, w, h, floor, ranges, dropped[split]):
            rows[split].append((*box, w, h, *floor, np.nan, np.nan))
    out = {s: _samples(rows[s], dropped[s]) for s in SPLITS}
    return out, {"path": str(path), "format": CSV_FORMAT, "hash": files_hash([path]), "columns": list(CSV_COLUMNS)}


# -- the network -------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--epochs", type=int, default=600, help="training epochs (default 600)")
    parser.add_argument("--batch", type=int, default=256, help="batch size (default 256)")
    parser.add_argument("--lr", type=float, default=0.001, help="Adam learning rate (default 0.001, paper 002)")
    parser.add_argument("--dropout", type=float, default=0.05, help="dropout after each hidden layer (default 0.05)")
    parser.add_argument("--range-x", type=float, nargs=2, default=list(RANGE_X_M), metavar=("LO", "HI"),
                        help=f"forward floor range of the outputs in m (default {RANGE_X_M[0]} {RANGE_X_M[1]})")
    parser.add_argument("--range-y", type=float, nargs=2, default=list(RANGE_Y_M), metavar=("LO", "HI"),
                        help=f"leftward floor range of the outputs in m (default {RANGE_Y_M[0]} {RANGE_Y_M[1]})")
    add_box_source(parser)


def add_box_source(parser: argparse.ArgumentParser) -> None:
    """``--boxes`` and ``--detector``: where a rendered dataset's boxes come from."""
    parser.add_argument("--boxes", choices=("dataset", "detector"), default="dataset",
                        help="a rendered dataset's boxes: its own (default) or the detector's on its frames, "
                             "paired with the objects they find (IoU >= 0.5)")
    parser.add_argument("--detector", type=Path, default=None,
                        help="with --boxes detector: the detector's ONNX file (default models/detector.onnx)")


def box_detector(args: argparse.Namespace) -> Any:
    """The detector ``--boxes detector`` names, or ``None``."""
    if getattr(args, "boxes", "dataset") != "detector":
        if getattr(args, "detector", None) is not None:
            raise UsageError("--detector needs --boxes detector")
        return None
    from robot.inference import MODELS_DIR
    from robot.perception.detector import Detector

    return Detector.load(args.detector if args.detector is not None else MODELS_DIR / "detector.onnx")


def build_mlp(ranges: tuple[tuple[float, float], ...], dropout: float, features: np.ndarray | None = None) -> Any:
    """Paper 002's MLP, 4 -> 128 -> 64 -> 2, sigmoid scaled to ``ranges`` (metres). The inputs
    are standardised inside the graph by the training ``features``' mean and deviation (a fixed
    affine layer: the file still takes the paper's 4 normalised box values)."""
    import torch
    from torch import nn

    class PositionMLP(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = nn.Sequential(
                nn.Linear(4, 128), nn.ReLU(), nn.Dropout(dropout),
                nn.Linear(128, 64), nn.ReLU(), nn.Dropout(dropout),
                nn.Linear(64, 2), nn.Sigmoid(),
            )
            mean = np.zeros(4) if features is None else features.mean(axis=0)
            std = np.ones(4) if features is None else np.maximum(features.std(axis=0), 1e-3)
            self.register_buffer("in_mean", torch.tensor(mean, dtype=torch.float32))
            self.register_buffer("in_std", torch.tensor(std, dtype=torch.float32))
            self.register_buffer("lo", torch.tensor([r[0] for r in ranges], dtype=torch.float32))
            self.register_buffer("span", torch.tensor([r[1] - r[0] for r in ranges], dtype=torch.float32))

        def forward(self, boxes: torch.Tensor) -> torch.Tensor:
            return self.lo + self.span * self.body((boxes - self.in_mean) / self.in_std)

    return PositionMLP()


def _check_ranges(args: argparse.Namespace) -> tuple[tuple[float, float], ...]:
    ranges = (tuple(args.range_x), tuple(args.range_y))
    for flag, (lo, hi) in zip(("--range-x", "--range-y"), ranges, strict=True):
        if not hi > lo:
            raise UsageError(f"{flag}: HI must be above LO; got {lo} {hi}")
    return ranges  # type: ignore[return-value]


def train(args: argparse.Namespace) -> dict[str, Any]:
    from robot.learn.common import (
        count_parameters,
        export_onnx,
        finish_card,
        require_torch,
        seed_everything,
    )

    torch = require_torch()
    ranges = _check_ranges(args)
    for flag, value in (("--epochs", args.epochs), ("--batch", args.batch)):
        if value < 1:
            raise UsageError(f"{flag} must be at least 1; got {value}")
    if not 0.0 <= args.dropout < 1.0:
        raise UsageError(f"--dropout must be in [0, 1); got {args.dropout}")
    splits, source = load_samples(args.data, seed=args.seed, ranges=ranges, detector=box_detector(args))
    if len(splits["train"]) < 2 or len(splits["val"]) < 1:
        raise UsageError(f"{args.data}: position needs at least 2 training and 1 validation boxes not cut by the border; "
                         f"found {len(splits['train'])} and {len(splits['val'])}")
    seed_everything(args.seed, args.threads)
    x_train = torch.from_numpy(splits["train"].features())
    y_train = torch.from_numpy(splits["train"].floor.astype(np.float32))
    x_val = torch.from_numpy(splits["val"].features())
    y_val = splits["val"].floor
    model = build_mlp(ranges, args.dropout, splits["train"].features())
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=args.epochs)
    # SmoothL1 in metres, quadratic below 2 cm: robust to the odd box whose contact is hidden
    loss_fn = torch.nn.SmoothL1Loss(beta=0.02)
    generator = torch.Generator().manual_seed(args.seed)
    best = (np.inf, None, 0)
    for epoch in range(args.epochs):
        model.train()
        order = torch.randperm(len(x_train), generator=generator)
        for start in range(0, len(order), args.batch):
            idx = order[start : start + args.batch]
            optimiser.zero_grad()
            loss = loss_fn(model(x_train[idx]), y_train[idx])
            loss.backward()
            optimiser.step()
        schedule.step()
        model.eval()
        with torch.no_grad():
            err = np.abs(model(x_val).numpy() - y_val).mean(axis=0)
        if err.mean() < best[0]:
            best = (float(err.mean()), {k: v.clone() for k, v in model.state_dict().items()}, epoch + 1)
    model.load_state_dict(best[1])
    model.eval()
    example = torch.from_numpy(splits["val"].features()[:8])
    worst = export_onnx(model, (example,), args.out, input_names=["boxes"], output_names=["floor_m"])

    from robot.eval.position import geometric_for, score

    metrics: dict[str, Any] = {"val_mean_err_cm": round(best[0] * 100, 3), "best_epoch": best[2]}
    if len(splits["test"]):
        from robot.inference import ModelCard, OnnxModel, TensorSpec

        card = ModelCard("position", "regress", (TensorSpec("boxes", ("batch", 4)),), (TensorSpec("floor_m", ("batch", 2)),))
        mlp = OnnxModel(args.out, threads=1, card=card)
        metrics.update(score(splits["test"], mlp, geometric_for(source, args)))
    finish_card(
        args.out,
        name="position",
        task="regress floor position from a box",
        preprocess={
            "inputs": ["x0 / image_w", "y0 / image_h", "(x1 - x0) / image_w", "(y1 - y0) / image_h"],
            "box": "pixels, exclusive ends, of the image the detector ran on",
            "output": "floor_m: [x forward, y left] in metres, robot frame",
            "output_range": {"x_m": list(ranges[0]), "y_m": list(ranges[1])},
            "refuses": "boxes touching the left, right or bottom image edge (within 1 px)",
        },
        dataset={**source, "samples": {s: len(v) for s, v in splits.items()}, "dropped": {s: v.dropped for s, v in splits.items()}},
        training={"epochs": args.epochs, "best_epoch": best[2], "batch": args.batch, "optimiser": "Adam", "lr": args.lr,
                  "schedule": "cosine", "loss": "SmoothL1 (beta 0.02 m)", "dropout": args.dropout, "seed": args.seed,
                  "architecture": "4 -> 128 -> 64 -> 2, ReLU, dropout, sigmoid scaled to output_range (paper 002)"},
        parameters=count_parameters(model),
        metrics=metrics,
        parity_max_abs=worst,
    )
    return metrics

"""``robot eval segment``: the U-Net's path IoU (paper 000 eq 28) on the test split, against the
colour-threshold baseline on the same frames.

Eq 28 is printed as ``P = (A n B) / (A u B)`` with ``A n B = O_detected * O_predicted`` and
``A u B = O_detected + O_predicted``; for binary masks the ``+`` is the logical or, so the
union is ``A + B - A*B`` (a literal sum would be the Dice denominator and cap the score at
0.5). Intersections and unions are summed over every test pixel before dividing (a frame
without any path then still counts its false positives). Scores are at the label PNGs'
resolution: the network's logits are resized bilinearly to it, as the runtime follower does.

Figures (``--json``): ``iou`` (path class), ``baseline_iou`` (the colour threshold of
``robot.perception.path.ColourPathFollower`` with the default ``[path]`` config, robot
datasets only), ``per_class`` IoU, ``pixel_accuracy``, ``roi`` (both IoUs inside the region the
follower steers on: rows below ``roi_top``, floor up to ``max_range_m``), ``frames``, and the
per-frame milliseconds of the network and of the whole follower on this machine.
"""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from robot.errors import UsageError

if TYPE_CHECKING:
    from robot.geometry import GroundPlane
    from robot.inference import OnnxModel
    from robot.learn.segment import Pair, SegmentData


def iou(predicted: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Eq 28 on two boolean masks: ``|A and B| / |A or B|`` (1.0 when both are empty)."""
    inter, union = _counts(predicted, truth, valid)
    return inter / union if union else 1.0


def _counts(a: np.ndarray, b: np.ndarray, valid: np.ndarray | None) -> tuple[int, int]:
    if a.shape != b.shape:
        raise ValueError(f"masks differ in shape: {a.shape} and {b.shape}")
    if valid is not None:
        a, b = a & valid, b & valid
    return int(np.count_nonzero(a & b)), int(np.count_nonzero(a | b))


class _Tally:
    """Intersection and union counts summed over frames."""

    def __init__(self) -> None:
        self.inter = 0
        self.union = 0

    def add(self, a: np.ndarray, b: np.ndarray, valid: np.ndarray | None = None) -> None:
        i, u = _counts(a, b, valid)
        self.inter += i
        self.union += u

    def value(self) -> float | None:
        return round(self.inter / self.union, 5) if self.union else None


def _ground_from_meta(camera: dict[str, Any], size: tuple[int, int]) -> GroundPlane:
    """The dataset's nominal camera over the floor, else the default config's camera."""
    from robot.app import ground_plane
    from robot.config import Config
    from robot.geometry import GroundPlane, PinholeCamera

    keys = ("fx", "fy", "cx", "cy", "height_m", "pitch_deg")
    if all(isinstance(camera.get(k), int | float) for k in keys) and (camera.get("width"), camera.get("height")) == size:
        cam = PinholeCamera(size[0], size[1], float(camera["fx"]), float(camera["fy"]), float(camera["cx"]),
                            float(camera["cy"]))
        return GroundPlane(cam, float(camera["height_m"]), float(camera["pitch_deg"]), float(camera.get("x_m", 0.0)))
    cfg = Config()
    if (cfg.robot.camera_width_px, cfg.robot.camera_height_px) != size:
        raise UsageError(
            f"dataset.json `camera`: needs width, height, fx, fy, cx, cy, height_m, pitch_deg for {size[0]}x{size[1]} "
            f"frames (the default camera is {cfg.robot.camera_width_px}x{cfg.robot.camera_height_px}); got {camera!r}"
        )
    return ground_plane(cfg)


def score_pairs(model: OnnxModel, data: SegmentData, pairs: list[Pair], *, batch: int = 16) -> dict[str, Any]:
    """Score ``model`` (onnxruntime) on ``pairs``; the colour baseline too for robot datasets."""
    import cv2

    from robot.config import Config
    from robot.learn.dataset import FORMAT
    from robot.learn.segment import IGNORE, read_pair
    from robot.perception.path import ColourPathFollower
    from robot.perception.segment import (
        SegmentPathFollower,
        SegmentSpec,
        path_mask_from_logits,
        prepare,
        upsample_logits,
    )
    from robot.state import Frame

    if not pairs:
        raise UsageError(f"{data.root}: the test split has no frames")
    spec = SegmentSpec.from_model(model)
    if spec.classes != data.classes or spec.path_index != data.path_index:
        raise UsageError(
            f"{model.path}: the model's classes {list(spec.classes)} (path class {spec.classes[spec.path_index]!r}) "
            f"differ from the data's {list(data.classes)} (path class {data.path_class!r}): train it with the same --label-map"
        )
    cfg = Config()
    per_class = [_Tally() for _ in data.classes]
    path, base, roi_path, roi_base = _Tally(), _Tally(), _Tally(), _Tally()
    correct = counted = 0
    model_ms: list[float] = []
    follower_ms: list[float] = []
    baseline = data.format == FORMAT
    follower = colour = None
    for start in range(0, len(pairs), batch):
        chunk = [read_pair(p, data.lut) for p in pairs[start : start + batch]]
        x = np.concatenate([prepare(rgb, spec.size, spec.mean, spec.std) for rgb, _ in chunk])
        t0 = time.perf_counter()
        (logits,) = model.run(x)
        model_ms.append((time.perf_counter() - t0) * 1e3 / len(chunk))
        for (rgb, truth), out in zip(chunk, logits, strict=True):
            h, w = truth.shape
            scores = upsample_logits(out, (w, h))
            pred = scores.argmax(axis=2).astype(np.uint8)
            valid = truth != IGNORE
            correct += int(np.count_nonzero((pred == truth) & valid))
            counted += int(np.count_nonzero(valid))
            for k, tally in enumerate(per_class):
                tally.add(pred == k, truth == k, valid)
            want = truth == data.path_index
            mine = path_mask_from_logits(out, data.path_index, (w, h))
            path.add(mine, want, valid)
            if not baseline:
                continue
            if colour is None:
                ground = _ground_from_meta(data.info.get("camera", {}), (w, h))
                kw = {"lookahead_m": cfg.control.lookahead_m, "black_luma": cfg.safety.black_frame_luma}
                colour = ColourPathFollower(cfg.path, ground, **kw)
                follower = SegmentPathFollower(cfg.path, ground, model, **kw)
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            frame = Frame(t=0.0, seq=0, bgr=bgr, gray=cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
            theirs = colour.full_mask(frame)
            base.add(theirs, want, valid)
            roi = np.zeros_like(valid)
            roi[colour.top :] = colour.usable
            roi &= valid
            roi_path.add(mine, want, roi)
            roi_base.add(theirs, want, roi)
            if len(follower_ms) < 200:
                t0 = time.perf_counter()
                follower.estimate(frame)
                follower_ms.append((time.perf_counter() - t0) * 1e3)
    result: dict[str, Any] = {
        "iou": path.value(),
        "baseline_iou": base.value() if baseline else None,
        "path_class": data.path_class,
        "per_class": {name: t.value() for name, t in zip(data.classes, per_class, strict=True)},
        "pixel_accuracy": round(correct / counted, 5) if counted else None,
        "frames": len(pairs),
        "resolution": "label PNGs' (logits resized bilinearly)",
        "model_ms_per_frame_batched": round(float(np.median(model_ms)), 3),
    }
    if baseline:
        result["roi"] = {"iou": roi_path.value(), "baseline_iou": roi_base.value()}
        ms = np.asarray(follower_ms)
        result["follower_ms"] = {"median": round(float(np.median(ms)), 3), "p99": round(float(np.percentile(ms, 99)), 3),
                                 "threads": model.threads}
    return result


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    """``robot eval segment --data DIR [--model FILE]``: score the test split."""
    from robot.inference import MODELS_DIR, OnnxModel
    from robot.learn.segment import FOLDERS, open_segment_data

    if args.data is None:
        raise UsageError("`robot eval segment` needs --data DIR (a robot dataset, or the image folder the model was trained on)")
    path = args.model or MODELS_DIR / "segment.onnx"
    model = OnnxModel(path, threads=1)
    ds = model.card.dataset
    label_map = {int(k): str(v) for k, v in ds.get("label_map", {}).items()} or None
    data = open_segment_data(
        args.data, label_map=label_map, path_class=model.card.preprocess.get("path_class"),
        image_dir=ds.get("image_dir"), label_dir=ds.get("label_dir"),
        test_names=list(ds["test"]) if "test" in ds and model.card.dataset_format == FOLDERS else None,
    )
    result = score_pairs(model, data, data.splits["test"])
    result["model"] = str(path)
    result["data"] = str(args.data)
    result["dataset_hash_matches"] = ds.get("hash") == data.hash
    return result


def format_result(result: dict[str, Any]) -> str:
    def f(v: Any) -> str:
        return "-" if v is None else f"{v:.4f}"

    lines = [
        f"segment on {result['data']} ({result['frames']} test frames, model {result['model']})",
        f"  path IoU ({result['path_class']}, eq 28): U-Net {f(result['iou'])}   colour baseline {f(result['baseline_iou'])}",
    ]
    if "roi" in result:
        lines.append(f"  inside the follower's region: U-Net {f(result['roi']['iou'])}   "
                     f"colour baseline {f(result['roi']['baseline_iou'])}")
    lines.append("  per class: " + ", ".join(f"{k} {f(v)}" for k, v in result["per_class"].items()))
    lines.append(f"  pixel accuracy {f(result['pixel_accuracy'])}; network {result['model_ms_per_frame_batched']} ms/frame")
    if "follower_ms" in result:
        ms = result["follower_ms"]
        lines.append(f"  whole follower per frame: median {ms['median']} ms, p99 {ms['p99']} ms ({ms['threads']} thread)")
    if not result.get("dataset_hash_matches", True):
        lines.append("  note: the data's hash differs from the one the model was trained on")
    return "\n".join(lines)

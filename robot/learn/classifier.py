"""``robot train classifier``: paper 001's LeNet-5 on obstacle crops.

LeNet-5 (paper 001 Fig. 5, LeCun et al.): 32x32 RGB input (``--size`` takes another side; the
layers stay, only the first dense layer's input grows), 5x5 convolution with 6 filters,
2x2 max pooling (paper 001 uses max pooling), 5x5 convolution with 16 filters, 2x2 max pooling,
fully connected 120 -> 84 -> classes, ReLU activations; Adam (learning rate 0.001),
class-weighted cross-entropy (the classes are unbalanced). The exported graph ends in a softmax.

The crops (:func:`robot.perception.classify.crop_box`): a square centred on the box, the box's
longer side plus ``margin`` (default 0.15) of it on every side, border pixels repeated outside
the image, resampled to ``--size`` x ``--size``.

Data (``--data``):

* a rendered dataset (robot-dataset/1): the classes are ``dataset.json``'s
  ``obstacle_classes`` plus ``background``. Every object box of a frame at least ``--min-box``
  pixels on its shorter side, with at least ``--min-pixels`` object pixels in view (and
  ``--min-visible`` of its silhouette, off by default) gives one crop (in the train
  split also a second one from a box jittered by up to 10 % of its size, as a detector's boxes
  are); every frame gives ``--background`` crops of places with (almost) no obstacle pixel in
  the label image, sized like the object boxes. Trains on ``train``, keeps the epoch with the
  best ``val`` balanced accuracy, reports ``test`` (held-out worlds).
* one folder per class of real crops (each image one crop, margin included: it is squared
  with repeated borders and resized): holds out ``--holdout`` of each class (seeded,
  stratified), trains on the rest, reports the held-out part.
"""

from __future__ import annotations

import argparse
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError
from robot.learn.folders import (
    DATASET_FORMAT,
    MIN_STEPS,
    ClassFolder,
    default_epochs,
    frame_image,
    holdout_split,
    is_rendered_dataset,
    open_class_folder,
    read_labels,
    read_meta,
    read_rgb,
    rendered_frames,
)
from robot.perception.classify import BACKGROUND, classifier_input, crop_box

#: ``robot train classifier``'s defaults: the shipped model's recipe (models/classifier.json,
#: ``training.command``); the crop side is LeNet-5's input (32 in LeCun's), the layers stay LeNet-5's
DEFAULT_SIZE = 48
DEFAULT_EPOCHS = 20
#: background crops whose label image holds more than this fraction of obstacle pixels are redrawn
BACKGROUND_MAX_OBSTACLE = 0.02


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--epochs", type=int, default=None,
                   help=f"passes over the training crops (default {DEFAULT_EPOCHS}, the shipped recipe's over 241 000 "
                        f"crops, or as many as make {MIN_STEPS} optimiser steps on a smaller training set: 160 "
                        "over 400 crops)")
    p.add_argument("--batch-size", type=int, default=128, help="default 128")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 0.001)")
    p.add_argument("--size", type=int, default=DEFAULT_SIZE,
                   help=f"crop side in pixels, LeNet-5's input (default {DEFAULT_SIZE}; at least 16)")
    p.add_argument("--margin", type=float, default=0.15, help="crop margin, fraction of the box's longer side (default 0.15)")
    p.add_argument("--min-box", type=int, default=8, help="rendered data: shortest box side in pixels to use it (default 8)")
    p.add_argument("--min-pixels", type=int, default=60, help="rendered data: least visible pixels of an object (default 60)")
    p.add_argument("--min-visible", type=float, default=0.0, help="rendered data: least visible fraction of an object (default 0)")
    p.add_argument("--background", type=int, default=1, help="rendered data: background crops per frame (default 1)")
    p.add_argument("--mirror-average", action=argparse.BooleanOptionalAction, default=True,
                   help="the runtime averages each crop with its mirror image (card preprocess.mirror_average; default on)")
    p.add_argument("--holdout", type=float, default=0.2, help="class folders: held-out fraction per class (default 0.2)")


# -- data ---------------------------------------------------------------------------------------


@dataclass
class Crops:
    """Crops (N, 32, 32, 3) uint8 and their labels (N,)."""

    images: np.ndarray
    labels: np.ndarray
    sources: list[str]

    def __len__(self) -> int:
        return len(self.labels)


def _stack(images: list[np.ndarray], size: int) -> np.ndarray:
    return np.stack(images) if images else np.zeros((0, size, size, 3), np.uint8)


def _usable(obj: dict[str, Any], min_box: int, min_pixels: int, min_visible: float) -> bool:
    x0, y0, x1, y1 = obj["bbox"]
    return (
        min(x1 - x0, y1 - y0) >= min_box
        and int(obj.get("pixels", min_pixels)) >= min_pixels
        and float(obj.get("visible", 1.0)) >= min_visible
    )


def _background_box(
    rng: np.random.Generator, labels: np.ndarray, obstacle_ids: np.ndarray, sides: list[float]
) -> tuple[float, float, float, float] | None:
    """A square box whose pixels are (almost) free of obstacles, or None after 20 draws."""
    h, w = labels.shape
    for _ in range(20):
        side = float(rng.choice(sides)) if sides else float(rng.uniform(16, min(h, w) / 2))
        side = float(np.clip(side * rng.uniform(0.8, 1.25), 8, min(h, w) - 1))
        x0 = float(rng.uniform(0, w - side))
        y0 = float(rng.uniform(0, h - side))
        patch = labels[int(y0) : int(y0 + side), int(x0) : int(x0 + side)]
        if patch.size and np.isin(patch, obstacle_ids).mean() <= BACKGROUND_MAX_OBSTACLE:
            return (x0, y0, x0 + side, y0 + side)
    return None


def _jitter(rng: np.random.Generator, bbox: list[float], shape: tuple[int, int]) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = (float(v) for v in bbox)
    w, h = x1 - x0, y1 - y0
    dx0, dy0, dx1, dy1 = rng.uniform(-0.1, 0.1, 4) * np.array([w, h, w, h])
    nx0, ny0 = max(0.0, x0 + dx0), max(0.0, y0 + dy0)
    nx1, ny1 = min(float(shape[1]), x1 + dx1), min(float(shape[0]), y1 + dy1)
    return (nx0, ny0, nx1, ny1) if nx1 - nx0 >= 2 and ny1 - ny0 >= 2 else (x0, y0, x1, y1)


def rendered_crops(
    root: Path,
    split: str,
    meta: dict[str, Any],
    classes: tuple[str, ...],
    *,
    size: int,
    margin: float,
    min_box: int,
    min_pixels: int,
    min_visible: float,
    background: int,
    jitter: bool,
    seed: int,
) -> Crops:
    index = {name: i for i, name in enumerate(classes)}
    label_ids = meta.get("labels") or {}
    obstacle_ids = np.asarray([label_ids[c] for c in classes if c != BACKGROUND and c in label_ids], np.uint8)
    if background and len(obstacle_ids) != len(classes) - 1:
        missing = [c for c in classes if c != BACKGROUND and c not in label_ids]
        raise UsageError(f"{root / 'dataset.json'}: `labels` has no id for obstacle class(es) {missing}")
    images, labels, sources = [], [], []
    sides: list[float] = []
    for n, (folder, record) in enumerate(rendered_frames(root, split)):
        objects = [o for o in record.get("objects") or () if _usable(o, min_box, min_pixels, min_visible)]
        if not objects and not background:
            continue
        rng = np.random.default_rng([seed, zlib.crc32(split.encode()), n])
        path = frame_image(folder, record)
        rgb = read_rgb(path)
        for obj in objects:
            if obj["class"] not in index:
                raise UsageError(f"{folder / 'index.jsonl'}: frame {record['frame']}: class {obj['class']!r} is not one of {list(classes)}")
            boxes = [obj["bbox"], _jitter(rng, obj["bbox"], rgb.shape[:2])] if jitter else [obj["bbox"]]
            for box in boxes:
                images.append(crop_box(rgb, box, margin=margin, size=size))
                labels.append(index[obj["class"]])
                sources.append(f"{path}:{obj['class']}")
            x0, y0, x1, y1 = obj["bbox"]
            sides.append(max(x1 - x0, y1 - y0) * (1 + 2 * margin))
            del sides[:-500]
        if background:
            label_image = read_labels(frame_image(folder, record, "labels"))
            for _ in range(background):
                box = _background_box(rng, label_image, obstacle_ids, sides)
                if box is not None:
                    images.append(crop_box(rgb, box, margin=0.0, size=size))
                    labels.append(index[BACKGROUND])
                    sources.append(f"{path}:{BACKGROUND}")
    return Crops(_stack(images, size), np.asarray(labels, np.int64), sources)


def folder_crops(folder: ClassFolder, indices: np.ndarray, size: int) -> Crops:
    images = []
    for i in indices:
        rgb = read_rgb(folder.paths[i])
        images.append(crop_box(rgb, (0, 0, rgb.shape[1], rgb.shape[0]), margin=0.0, size=size))
    return Crops(_stack(images, size), folder.labels[indices].copy(), [str(folder.paths[i]) for i in indices])


@dataclass
class CropData:
    classes: tuple[str, ...]
    splits: dict[str, Crops]
    dataset: dict[str, Any]
    report: str


def load_crop_data(root: Path, args: argparse.Namespace) -> CropData:
    root = Path(root)
    if is_rendered_dataset(root):
        meta = read_meta(root)
        obstacle_classes = tuple(meta.get("obstacle_classes") or ())
        if not obstacle_classes:
            raise UsageError(f"{root / 'dataset.json'}: `obstacle_classes` is empty")
        classes = (*obstacle_classes, BACKGROUND) if args.background else obstacle_classes
        splits = {
            split: rendered_crops(
                root, split, meta, classes, size=args.size, margin=args.margin, min_box=args.min_box, min_pixels=args.min_pixels,
                min_visible=args.min_visible,
                background=args.background, jitter=split == "train", seed=args.seed,
            )
            for split in ("train", "val", "test")
        }  # fmt: skip
        for name, part in splits.items():
            if not len(part):
                raise UsageError(f"--data {root}: the {name} split gives no crops (--min-box {args.min_box}, --min-pixels {args.min_pixels}, --min-visible {args.min_visible})")
        dataset = {
            "format": DATASET_FORMAT,
            "path": str(root),
            "hash": meta.get("hash"),
            "worlds": meta.get("splits", {}),
            "crops": {name: _counts(part, classes) for name, part in splits.items()},
            "selection": {
                "min_box_px": args.min_box, "min_pixels": args.min_pixels, "min_visible": args.min_visible,
                "background_per_frame": args.background,
            },  # fmt: skip
        }
        return CropData(classes, splits, dataset, "test")
    folder = open_class_folder(root)
    kept, held, dataset = holdout_split(folder, args.holdout, args.seed, "crops")
    return CropData(folder.classes, {"train": folder_crops(folder, kept, args.size), "held-out": folder_crops(folder, held, args.size)}, dataset, "held-out")


def _counts(part: Crops, classes: tuple[str, ...]) -> dict[str, int]:
    return {c: int(np.sum(part.labels == i)) for i, c in enumerate(classes)}


# -- the network --------------------------------------------------------------------------------


def build_model(classes: int, size: int) -> Any:
    """LeNet-5 with ReLU and max pooling on ``size`` x ``size`` crops (logits; the export adds the softmax)."""
    from torch import nn

    side = ((size - 4) // 2 - 4) // 2  # after two 5x5 convolutions, each followed by 2x2 pooling
    return nn.Sequential(
        nn.Conv2d(3, 6, 5), nn.ReLU(), nn.MaxPool2d(2),
        nn.Conv2d(6, 16, 5), nn.ReLU(), nn.MaxPool2d(2),
        nn.Flatten(),
        nn.Linear(16 * side * side, 120), nn.ReLU(),
        nn.Linear(120, 84), nn.ReLU(),
        nn.Linear(84, classes),
    )  # fmt: skip


def train(args: argparse.Namespace) -> dict[str, Any]:
    from robot.learn.common import (
        FLIP_AND_GAIN,
        channel_mean_std,
        finish_image_classifier,
        fit_image_classifier,
        flip_and_gain,
        require_torch,
        seed_everything,
    )

    torch = require_torch()
    seed_everything(args.seed, args.threads)
    if (args.epochs is not None and args.epochs < 1) or args.batch_size < 1 or not args.lr > 0 or not 0 <= args.margin <= 1 or args.background < 0 or args.size < 16:
        raise UsageError(
            "--epochs and --batch-size must be >= 1, --lr > 0, --margin in [0, 1], --background >= 0, --size >= 16; got "
            f"{args.epochs}, {args.batch_size}, {args.lr}, {args.margin}, {args.background}, {args.size}"
        )
    data = load_crop_data(args.data, args)
    train_part = data.splits["train"]
    epochs = default_epochs(len(train_part), args.batch_size, DEFAULT_EPOCHS, args.epochs)
    # the crops stay uint8 (a view, NCHW) and each batch is made float in `prepare`: a float copy
    # of every crop is 4 bytes a value (sim-v6's 280 k crops at 64 px: 14 GB)
    raw = torch.from_numpy(train_part.images).permute(0, 3, 1, 2)
    mean, std = (torch.from_numpy(v).float() for v in channel_mean_std(train_part.images))
    preprocess = {
        "size": [args.size, args.size],
        "channels": "rgb",
        "scale": 1.0 / 255.0,
        "mean": [round(float(v), 6) for v in mean],
        "std": [round(float(v), 6) for v in std],
        "layout": "NCHW",
        "margin": args.margin,
        "crop": "square on the box centre, side = longer box side * (1 + 2 margin), border replicated",
        "mirror_average": bool(args.mirror_average),
    }
    val = data.splits.get("val")
    m, s = mean.view(1, 3, 1, 1), std.view(1, 3, 1, 1)
    model = build_model(len(data.classes), args.size)
    fitted = fit_image_classifier(
        torch, model, raw, torch.from_numpy(train_part.labels), classes=data.classes, epochs=epochs,
        batch_size=args.batch_size, lr=args.lr, seed=args.seed,
        prepare=lambda x, generator: (flip_and_gain(torch, x.float() / 255.0, generator) - m) / s,
        val_x=torch.from_numpy(classifier_input(list(val.images), preprocess)) if val is not None else None,
        val_labels=val.labels if val is not None else None, tag="classifier",
    )
    from robot.eval.classifier import score_crops

    report = data.splits[data.report]
    return finish_image_classifier(
        torch, model, torch.from_numpy(classifier_input(list(report.images[:8]), preprocess)), args.out,
        name="classifier", input_name="crop", preprocess=preprocess, classes=data.classes, dataset=data.dataset,
        fitted=fitted, augment=f"{FLIP_AND_GAIN}; train boxes also jittered by up to 10 %",
        seed=args.seed, threads=args.threads, report_split=data.report,
        score=lambda onnx: score_crops(onnx, report, data.classes),
    )

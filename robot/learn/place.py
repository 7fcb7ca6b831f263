"""``robot train place``: paper 000's room classifier (section II.B, Fig. 2).

Three blocks: two 3x3 convolutions with 64 filters (stride 1), two 5x5 with 128 (stride 2),
two 5x5 with 256 (stride 2), ReLU after each, average pooling after each block, then the dense
layer on the flattened features; Adam with learning rate 0.0005, cross-entropy. The input is
the whole camera frame (or the band of rows ``--rows`` names) shrunk to ``--size`` (default
48x36, area averaging), RGB, normalised per channel by each image's own mean and standard
deviation (``--normalise image``, default: the light level and colour taken out) or by the
training set's (``--normalise dataset``). The exported graph ends in a softmax: it returns one
probability per place class. The defaults are the committed model's recipe (docs/models.md).

Data (``--data``):

* a rendered dataset (robot-dataset/1): the classes are ``dataset.json``'s ``places`` (room
  kinds), or with ``--classes room`` the rooms themselves (``world/room``: a building's rooms,
  as in paper 000's Table I, for a dataset rendered with ``--looks fixed --test-seeds``); trains
  on the ``train`` split, keeps the epoch with the best ``val`` accuracy, reports the ``test``
  split (held-out worlds, or held-out visits);
* one folder per class of real images: holds out ``--holdout`` of each class (seeded,
  stratified), trains on the rest for ``--epochs`` (by default enough epochs for
  ``folders.MIN_STEPS`` optimiser steps), reports the held-out part.

The module imports no PyTorch at import time (``robot eval place`` uses its loaders).
"""

from __future__ import annotations

import argparse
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
    read_meta,
    read_rgb,
    rendered_frames,
)
from robot.perception.place import FULL_FRAME, place_input, shrink

#: (W, H) of the committed model's input: 3/20 of the 320x240 camera frame
DEFAULT_SIZE = (48, 36)
#: the committed model's epochs (over sim-v6's 59 500 training frames: 930 steps each); without
#: ``--epochs`` a smaller training set gets more (``folders.default_epochs``: 80 for 480 photos)
DEFAULT_EPOCHS = 8
#: a rendered frame record's keys a class can come from: the room kind, or the room itself
LABEL_KEYS: tuple[str, ...] = ("place", "room")
#: light level (x nominal, ``lighting.level`` of a frame record) bins for the per-lighting figures
LIGHTING_BINS: tuple[tuple[str, float, float], ...] = (
    ("dim", 0.0, 0.7),
    ("nominal", 0.7, 1.3),
    ("bright", 1.3, float("inf")),
)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be WxH (e.g. 32x24); got {text!r}") from None
    if not (16 <= w <= 320 and 16 <= h <= 240):
        raise argparse.ArgumentTypeError(f"--size must be within 16x16..320x240; got {text!r}")
    return w, h


def _rows(text: str) -> tuple[float, float]:
    try:
        top, bottom = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rows must be TOP:BOTTOM, fractions of the frame height (e.g. 0.5:1); got {text!r}") from None
    if not 0.0 <= top < bottom <= 1.0:
        raise argparse.ArgumentTypeError(f"--rows needs 0 <= TOP < BOTTOM <= 1; got {text!r}")
    return top, bottom


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", type=_size, default=DEFAULT_SIZE, help="input WxH (default 48x36)")
    p.add_argument("--rows", type=_rows, default=FULL_FRAME,
                   help="the band of the frame the model sees, TOP:BOTTOM as fractions of the height "
                        "(default 0:1, the whole frame; 0.5:1 the lower half, the floor nearest the robot)")
    p.add_argument("--epochs", type=int, default=None,
                   help=f"passes over the training images (default {DEFAULT_EPOCHS}, the shipped recipe's over 59500 "
                        f"frames, or as many as make {MIN_STEPS} optimiser steps on a smaller training set: 80 over "
                        "480 photos)")
    p.add_argument("--batch-size", type=int, default=64, help="default 64")
    p.add_argument("--lr", type=float, default=5e-4, help="Adam learning rate (default 0.0005, paper 000)")
    p.add_argument("--every", type=int, default=1, help="rendered data: use every Nth training frame (default 1)")
    p.add_argument("--normalise", choices=("dataset", "image"), default="image",
                   help="per-channel normalisation by each image's own statistics (default: takes the light "
                        "level and colour out) or by the training set's")
    p.add_argument("--geometric", action="store_true",
                   help="also augment with a random rotation (5 deg), shift (8 %%) and zoom (up to 1.15) per image")
    p.add_argument("--holdout", type=float, default=0.2, help="class folders: held-out fraction per class (default 0.2)")
    p.add_argument("--classes", choices=LABEL_KEYS, default="place",
                   help="rendered data: what a class is, the room kind (`place`, default) or the room itself "
                        "(`room`, world/room name: one building's rooms, paper 000's Table I)")


# -- data ---------------------------------------------------------------------------------------


@dataclass
class PlaceImages:
    """Images (N, H, W, 3) uint8 already at the model's size, labels (N,), and per image the
    lighting bin (or None) and where it came from."""

    images: np.ndarray
    labels: np.ndarray
    lighting: list[str | None]
    sources: list[str]

    def __len__(self) -> int:
        return len(self.labels)


def lighting_bin(record: dict[str, Any]) -> str | None:
    lighting = record.get("lighting")
    level = lighting.get("level") if isinstance(lighting, dict) else None
    if not isinstance(level, int | float):
        return None
    for name, low, high in LIGHTING_BINS:
        if low <= level < high:
            return name
    return None


def _stack(images: list[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    return np.stack(images) if images else np.zeros((0, size[1], size[0], 3), np.uint8)


def rendered_split(root: Path, split: str, classes: tuple[str, ...], size: tuple[int, int], every: int = 1,
                   key: str = "place", rows: tuple[float, float] = FULL_FRAME) -> PlaceImages:
    """The frames of ``split``, labelled by their record's ``key`` (``place`` or ``room``)."""
    index = {name: i for i, name in enumerate(classes)}
    images, labels, lighting, sources = [], [], [], []
    for n, (folder, record) in enumerate(rendered_frames(root, split)):
        if n % every:
            continue
        place = record.get(key)
        if place not in index:
            raise UsageError(
                f"{folder / 'index.jsonl'}: frame {record['frame']}: {key} {place!r} is not one of {list(classes)}"
            )
        path = frame_image(folder, record)
        images.append(shrink(read_rgb(path), size, rows))
        labels.append(index[place])
        lighting.append(lighting_bin(record))
        sources.append(str(path))
    return PlaceImages(_stack(images, size), np.asarray(labels, np.int64), lighting, sources)


def folder_part(folder: ClassFolder, indices: np.ndarray, size: tuple[int, int],
                rows: tuple[float, float] = FULL_FRAME) -> PlaceImages:
    images = [shrink(read_rgb(folder.paths[i]), size, rows) for i in indices]
    return PlaceImages(
        _stack(images, size), folder.labels[indices].copy(), [None] * len(indices), [str(folder.paths[i]) for i in indices]
    )


@dataclass
class PlaceData:
    classes: tuple[str, ...]
    splits: dict[str, PlaceImages]
    dataset: dict[str, Any]
    #: the split the figures are reported on ("test" or "held-out")
    report: str


def room_classes(root: Path) -> tuple[str, ...]:
    """The rooms (``world/room``) the ``train`` split of a rendered dataset shows, sorted."""
    rooms = sorted({str(record.get("room")) for _folder, record in rendered_frames(root, "train") if record.get("room")})
    if len(rooms) < 2:
        raise UsageError(f"--data {root}: `--classes room` needs frames of at least two rooms in the train split; got {rooms}")
    return tuple(rooms)


def load_place_data(root: Path, size: tuple[int, int], *, holdout: float, seed: int, every: int = 1,
                    key: str = "place", rows: tuple[float, float] = FULL_FRAME) -> PlaceData:
    root = Path(root)
    if is_rendered_dataset(root):
        meta = read_meta(root)
        if key == "room":
            classes = room_classes(root)
        else:
            classes = tuple(meta.get("places") or ())
            if len(classes) < 2:
                raise UsageError(f"{root / 'dataset.json'}: `places` must list at least two room kinds; got {list(classes)}")
        splits = {
            "train": rendered_split(root, "train", classes, size, every, key, rows),
            "val": rendered_split(root, "val", classes, size, key=key, rows=rows),
            "test": rendered_split(root, "test", classes, size, key=key, rows=rows),
        }
        for name, part in splits.items():
            if not len(part):
                raise UsageError(f"--data {root}: the {name} split has no frames")
        dataset = {
            "format": DATASET_FORMAT,
            "path": str(root),
            "hash": meta.get("hash"),
            "worlds": meta.get("splits", {}),
            "frames": {name: len(part) for name, part in splits.items()},
            "train_every": every,
            "classes_from": key,
        }
        return PlaceData(classes, splits, dataset, "test")
    if key != "place":
        raise UsageError(f"--data {root}: `--classes {key}` is for rendered datasets; a class folder's classes are its sub-folders")
    folder = open_class_folder(root)
    kept, held, dataset = holdout_split(folder, holdout, seed, "frames")
    return PlaceData(folder.classes, {"train": folder_part(folder, kept, size, rows), "held-out": folder_part(folder, held, size, rows)}, dataset, "held-out")


# -- the network --------------------------------------------------------------------------------


def build_model(classes: int) -> Any:
    """Paper 000's localisation network (logits; the export adds the softmax)."""
    from torch import nn

    return nn.Sequential(
        nn.Conv2d(3, 64, 3, padding=1), nn.ReLU(),
        nn.Conv2d(64, 64, 3, padding=1), nn.ReLU(),
        nn.AvgPool2d(2),
        nn.Conv2d(64, 128, 5, stride=2, padding=2), nn.ReLU(),
        nn.Conv2d(128, 128, 5, stride=2, padding=2), nn.ReLU(),
        nn.AvgPool2d(2, ceil_mode=True),
        nn.Conv2d(128, 256, 5, stride=2, padding=2), nn.ReLU(),
        nn.Conv2d(256, 256, 5, stride=2, padding=2), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1),
        nn.Flatten(),
        nn.Linear(256, classes),
    )  # fmt: skip


def train(args: argparse.Namespace) -> dict[str, Any]:
    from robot.learn.common import (
        FLIP_AND_GAIN,
        RANDOM_AFFINE,
        channel_mean_std,
        finish_image_classifier,
        fit_image_classifier,
        flip_and_gain,
        random_affine,
        require_torch,
        seed_everything,
    )

    torch = require_torch()
    seed_everything(args.seed, args.threads)
    if (args.epochs is not None and args.epochs < 1) or args.batch_size < 1 or args.every < 1 or not args.lr > 0:
        raise UsageError(
            f"--epochs, --batch-size and --every must be >= 1 and --lr > 0; got {args.epochs}, {args.batch_size}, "
            f"{args.every}, {args.lr}"
        )
    size = tuple(args.size)
    rows = tuple(args.rows)
    data = load_place_data(args.data, size, holdout=args.holdout, seed=args.seed, every=args.every, key=args.classes,
                           rows=rows)
    train_part = data.splits["train"]
    epochs = default_epochs(len(train_part), args.batch_size, DEFAULT_EPOCHS, args.epochs)
    # the frames stay uint8 (a view, NCHW) and each batch is made float in `prepare`, as the
    # classifier's crops
    raw = torch.from_numpy(train_part.images).permute(0, 3, 1, 2)
    if args.normalise == "image":
        mean, std = torch.zeros(3), torch.ones(3)
    else:
        mean, std = (torch.from_numpy(v).float() for v in channel_mean_std(train_part.images))
    preprocess = {
        "size": list(size),
        "channels": "rgb",
        "scale": 1.0 / 255.0,
        "normalise": args.normalise,
        "mean": [round(float(v), 6) for v in mean],
        "std": [round(float(v), 6) for v in std],
        "layout": "NCHW",
        "resize": "cv2.INTER_AREA, whole frame" if rows == FULL_FRAME else "cv2.INTER_AREA, the band of rows",
    }
    if rows != FULL_FRAME:
        preprocess["rows"] = list(rows)
    val = data.splits.get("val")
    m, s = mean.view(1, 3, 1, 1), std.view(1, 3, 1, 1)

    def prepare(x: Any, generator: Any) -> Any:
        x = flip_and_gain(torch, x.float() / 255.0, generator)
        if args.geometric:
            x = random_affine(torch, x, generator)
        if args.normalise == "image":
            x = (x - x.mean(dim=(2, 3), keepdim=True)) / x.std(dim=(2, 3), keepdim=True, correction=0).clamp_min(1e-3)
        return (x - m) / s

    model = build_model(len(data.classes))
    fitted = fit_image_classifier(
        torch, model, raw, torch.from_numpy(train_part.labels), classes=data.classes, epochs=epochs,
        batch_size=args.batch_size, lr=args.lr, seed=args.seed, prepare=prepare,
        val_x=torch.from_numpy(place_input(list(val.images), preprocess)) if val is not None else None,
        val_labels=val.labels if val is not None else None, tag="place",
    )
    from robot.eval.place import score_images

    report = data.splits[data.report]
    return finish_image_classifier(
        torch, model, torch.from_numpy(place_input(list(report.images[:4]), preprocess)), args.out,
        name="place", input_name="image", preprocess=preprocess, classes=data.classes, dataset=data.dataset,
        fitted=fitted, augment=f"{FLIP_AND_GAIN}; {RANDOM_AFFINE}" if args.geometric else FLIP_AND_GAIN,
        seed=args.seed, threads=args.threads, report_split=data.report,
        score=lambda onnx: score_images(onnx, report, data.classes),
    )

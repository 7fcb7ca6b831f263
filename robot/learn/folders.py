"""The images ``place`` and ``classifier`` learn from: a rendered dataset or one folder per class.

Rendered (``robot dataset``, robot-dataset/1): :func:`read_meta` and :func:`rendered_frames`
read ``dataset.json`` and the ``index.jsonl`` of every sequence of a split.

Real images in "one folder per class": ``DIR/<class>/*.jpg``.

A user retrains on pictures from their own robot by sorting them into one folder per class;
the class names are the folder names (sorted). ``robot train`` holds out a seeded, stratified
part of every class (``--holdout``, default 0.2) and reports its figures on that part; the
card records the seed and the fraction, so ``robot eval`` scores the same held-out images
again. This module reads no PyTorch (``robot eval`` uses it too).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robot.errors import UsageError
from robot.learn.dataset import FORMAT as DATASET_FORMAT

IMAGE_SUFFIXES: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
#: a card's ``dataset.format`` for one folder per class of real images
CLASS_FOLDERS = "class-folders"
#: without ``--epochs``, ``place``, ``classifier`` and ``segment`` train a small training set (a
#: folder of one's own images) for as many epochs as make this many optimiser steps
#: (docs/models.md: 480 photos, 400 crops, CamVid's 71 images)
MIN_STEPS = 640


def default_epochs(images: int, batch_size: int, recipe: int, given: int | None = None) -> int:
    """The epochs to train: ``--epochs`` where it is ``given``, else the shipped ``recipe``'s,
    or more where ``images`` at ``batch_size`` make fewer than :data:`MIN_STEPS` steps in that
    many."""
    if given is not None:
        return given
    return max(recipe, math.ceil(MIN_STEPS / math.ceil(images / batch_size)))


def read_meta(root: Path) -> dict[str, Any]:
    """``DATA/dataset.json``, checked to be robot-dataset/1 (errors name the file)."""
    path = Path(root) / "dataset.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: not found: --data must be a folder written by `robot dataset`") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise UsageError(f"{path}: cannot read it: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != DATASET_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise UsageError(f"{path}: `format` must be {DATASET_FORMAT!r}; got {found!r}")
    return meta


def rendered_frames(root: Path, split: str) -> Iterator[tuple[Path, dict[str, Any]]]:
    """(sequence folder, frame record) of every frame of ``split``, in a stable order."""
    for index in sorted((Path(root) / split).glob("*/index.jsonl")):
        with open(index) as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    record = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise UsageError(f"{index}:{n}: not a JSON frame record: {exc}") from None
                if not isinstance(record, dict) or "frame" not in record:
                    raise UsageError(f"{index}:{n}: a frame record must be an object with a `frame` key")
                yield index.parent, record


def frame_image(folder: Path, record: dict[str, Any], kind: str = "rgb") -> Path:
    """The file of a frame's ``rgb`` or ``labels`` image."""
    return folder / kind / f"{record['frame']}.png"


def read_labels(path: Path) -> np.ndarray:
    """(H, W) uint8 label ids of a rendered frame."""
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None or labels.ndim != 2:
        raise UsageError(f"{path}: not a single-channel label PNG")
    return labels


@dataclass(frozen=True)
class ClassFolder:
    """The images of a class-folder tree: ``paths[i]`` belongs to ``classes[labels[i]]``."""

    root: Path
    classes: tuple[str, ...]
    paths: tuple[Path, ...]
    labels: np.ndarray

    def hash(self) -> str:
        from robot.learn.common import files_hash

        return files_hash(list(self.paths))

    def counts(self) -> dict[str, int]:
        return {name: int(np.sum(self.labels == i)) for i, name in enumerate(self.classes)}


def is_rendered_dataset(root: Path) -> bool:
    return (Path(root) / "dataset.json").is_file()


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def open_class_folder(root: Path) -> ClassFolder:
    root = Path(root)
    if not root.is_dir():
        raise UsageError(f"--data {root}: not a folder")
    classes, paths, labels = [], [], []
    for folder in sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")):
        images = _images(folder)
        if not images:
            continue
        label = len(classes)
        classes.append(folder.name)
        paths.extend(images)
        labels.extend([label] * len(images))
    if len(classes) < 2:
        raise UsageError(
            f"--data {root}: expected a dataset written by `robot dataset` (dataset.json) or one folder per class "
            f"with images ({', '.join(IMAGE_SUFFIXES)}); found {len(classes)} class folder(s) with images"
        )
    return ClassFolder(root, tuple(classes), tuple(paths), np.asarray(labels, np.int64))


def stratified_split(labels: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(kept, held_out) indices: ``round(fraction * n)`` of each class's n items held out (at least
    one when the class has two or more), chosen by a generator seeded with ``seed``."""
    if not 0.0 < fraction < 1.0:
        raise UsageError(f"--holdout must be in (0, 1); got {fraction}")
    rng = np.random.default_rng(seed)
    kept, held = [], []
    for label in np.unique(labels):
        items = np.flatnonzero(labels == label)
        items = items[rng.permutation(len(items))]
        n = int(round(fraction * len(items)))
        n = min(max(n, 1 if len(items) >= 2 else 0), len(items) - 1)
        held.extend(items[:n])
        kept.extend(items[n:])
    return np.sort(np.asarray(kept, np.int64)), np.sort(np.asarray(held, np.int64))


def holdout_split(folder: ClassFolder, holdout: float, seed: int, unit: str) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(kept, held_out, the card's ``dataset``) of a class folder: :func:`stratified_split` of its
    images, and what :func:`scored_selection` needs to find the held-out part again (hash, fraction,
    seed), with the two parts' sizes under ``unit`` (``frames``, ``crops``)."""
    kept, held = stratified_split(folder.labels, holdout, seed)
    dataset = {
        "format": CLASS_FOLDERS,
        "path": str(folder.root),
        "hash": folder.hash(),
        "images": folder.counts(),
        "holdout": holdout,
        "holdout_seed": seed,
        unit: {"train": len(kept), "held-out": len(held)},
    }
    return kept, held, dataset


def scored_selection(folder: ClassFolder, card: Any, data: Path, model_path: Path) -> tuple[np.ndarray, str, np.ndarray]:
    """What ``robot eval`` scores of a class folder for a model whose ``card`` lists its classes:
    (image indices, split name, folder label -> card class index). The held-out part the model
    was trained beside when ``data`` is the folder it was trained on (same hash), else every
    image; a folder class the model does not know is a usage error."""
    unknown = [c for c in folder.classes if c not in card.classes]
    if unknown:
        raise UsageError(f"--data {data}: class folder(s) {unknown} are not classes of {model_path} ({list(card.classes)})")
    indices, split = np.arange(len(folder.labels)), "all"
    if card.dataset_format == CLASS_FOLDERS and card.dataset.get("hash") == folder.hash():
        _, indices = stratified_split(folder.labels, float(card.dataset["holdout"]), int(card.dataset["holdout_seed"]))
        split = "held-out"
    return indices, split, np.asarray([card.classes.index(c) for c in folder.classes], np.int64)


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB image; a file OpenCV cannot decode is a usage error naming it."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise UsageError(f"{path}: not an image OpenCV can read")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

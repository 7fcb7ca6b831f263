"""``robot eval place``: per-room accuracy of the place model (paper 000, Table I).

Runs the ONNX model through onnxruntime (what the robot runs) on the ``test`` split of a
rendered dataset (held-out worlds, lighting randomised; the figures are also given per light
level bin when the frames record it), or on a folder of real images with one folder per class:
the part ``robot train`` held out when the model was trained on that same folder (same hash,
the card's seed and fraction), otherwise every image.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError
from robot.inference import MODELS_DIR, OnnxModel


def score(predicted: np.ndarray, truth: np.ndarray, classes: tuple[str, ...], lighting: list[str | None]) -> dict[str, Any]:
    """accuracy, per_class (accuracy of the frames of each class), counts, the confusion matrix
    (rows: true class, columns: predicted) and, when known, per_lighting."""
    n = len(classes)
    confusion = np.zeros((n, n), np.int64)
    np.add.at(confusion, (truth, predicted), 1)
    totals = confusion.sum(axis=1)
    result: dict[str, Any] = {
        "frames": int(len(truth)),
        "accuracy": round(float(np.mean(predicted == truth)), 5) if len(truth) else None,
        "per_class": {c: round(float(confusion[i, i] / totals[i]), 5) for i, c in enumerate(classes) if totals[i]},
        "counts": {c: int(totals[i]) for i, c in enumerate(classes)},
        "confusion": {"classes": list(classes), "rows_true_cols_predicted": confusion.tolist()},
    }
    bins = sorted({b for b in lighting if b is not None})
    if bins:
        marks = np.asarray([b if b is not None else "" for b in lighting])
        result["per_lighting"] = {
            b: {"accuracy": round(float(np.mean(predicted[marks == b] == truth[marks == b])), 5), "frames": int(np.sum(marks == b))}
            for b in bins
        }
    return result


def score_images(model: OnnxModel, part: Any, classes: tuple[str, ...]) -> dict[str, Any]:
    """:func:`score` of ``model`` on a :class:`robot.learn.place.PlaceImages`."""
    from robot.perception.place import PlaceClassifier

    classifier = PlaceClassifier(model)
    if classifier.classes != tuple(classes):
        raise UsageError(f"{model.path}: its classes {list(classifier.classes)} are not the data's {list(classes)}")
    predicted = [
        np.argmax(classifier.probabilities(list(part.images[i : i + 256])), axis=1) for i in range(0, len(part), 256)
    ]
    predicted = np.concatenate(predicted) if predicted else np.zeros(0, np.int64)
    return score(predicted, part.labels, tuple(classes), part.lighting)


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    from robot.learn.folders import is_rendered_dataset, open_class_folder, scored_selection
    from robot.learn.place import folder_part, rendered_split

    path = Path(args.model) if args.model else MODELS_DIR / "place.onnx"
    model = OnnxModel(path, threads=1)
    card = model.card
    data = args.data if args.data is not None else Path(card.dataset.get("path", ""))
    if args.data is None and not data.is_dir():
        raise UsageError(f"`robot eval place` needs --data DIR (the card's dataset {str(data)!r} is not here)")
    size = tuple(card.preprocess["size"])
    if is_rendered_dataset(data):
        part = rendered_split(data, "test", card.classes, size, key=str(card.dataset.get("classes_from", "place")))
        split = "test"
    else:
        folder = open_class_folder(data)
        indices, split, remap = scored_selection(folder, card, data, path)
        part = folder_part(folder, indices, size)
        part.labels = remap[part.labels]
    if not len(part):
        raise UsageError(f"--data {data}: no images to score")
    return {"model": str(path), "data": str(data), "split": split, **score_images(model, part, card.classes)}


def format_result(result: dict[str, Any]) -> str:
    lines = [
        f"place: {result['model']} on {result['data']} ({result['split']}, {result['frames']} frames)",
        f"  accuracy  {result['accuracy']:.4f}",
        "  per room (paper 000 Table I):",
    ]
    for name, value in result["per_class"].items():
        lines.append(f"    {name:<16} {value:.4f}  ({result['counts'][name]} frames)")
    for name, row in result.get("per_lighting", {}).items():
        lines.append(f"  lighting {name:<8} {row['accuracy']:.4f}  ({row['frames']} frames)")
    return "\n".join(lines)

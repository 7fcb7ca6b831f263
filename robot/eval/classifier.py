"""``robot eval classifier``: confusion matrix, precision and recall of the obstacle classifier
(paper 000 Tables III and IV, the classifier of paper 001).

Runs the ONNX model through onnxruntime on the crops of the ``test`` split of a rendered
dataset (held-out worlds; the same crop selection as training: the card's margin, and the
dataset's object boxes plus background crops), or on a folder of real crops with one folder per
class (the part ``robot train`` held out when the model was trained on that same folder).

``precision`` and ``recall`` are the macro averages over the classes with crops;
``per_class`` gives each class's; ``obstacle_vs_background`` is the two-class table of paper
000 Table III (positive: any obstacle class, negative: background).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError
from robot.inference import MODELS_DIR, OnnxModel
from robot.perception.classify import BACKGROUND


def _ratio(a: int, b: int) -> float:
    return round(a / b, 5) if b else 0.0


def score(predicted: np.ndarray, truth: np.ndarray, classes: tuple[str, ...]) -> dict[str, Any]:
    n = len(classes)
    confusion = np.zeros((n, n), np.int64)
    np.add.at(confusion, (truth, predicted), 1)
    per_class = {}
    for i, name in enumerate(classes):
        support = int(confusion[i].sum())
        if not support:
            continue
        tp = int(confusion[i, i])
        per_class[name] = {
            "precision": _ratio(tp, int(confusion[:, i].sum())),
            "recall": _ratio(tp, support),
            "support": support,
        }
    result: dict[str, Any] = {
        "crops": int(len(truth)),
        "accuracy": round(float(np.mean(predicted == truth)), 5) if len(truth) else None,
        "precision": round(float(np.mean([r["precision"] for r in per_class.values()])), 5) if per_class else None,
        "recall": round(float(np.mean([r["recall"] for r in per_class.values()])), 5) if per_class else None,
        "per_class": per_class,
        "confusion": {"classes": list(classes), "rows_true_cols_predicted": confusion.tolist()},
    }
    if BACKGROUND in classes:
        bg = classes.index(BACKGROUND)
        true_pos, pred_pos = truth != bg, predicted != bg
        tp = int(np.sum(true_pos & pred_pos))
        fp = int(np.sum(~true_pos & pred_pos))
        fn = int(np.sum(true_pos & ~pred_pos))
        tn = int(np.sum(~true_pos & ~pred_pos))
        result["obstacle_vs_background"] = {
            "tp": tp, "fp": fp, "fn": fn, "tn": tn,
            "precision": _ratio(tp, tp + fp), "recall": _ratio(tp, tp + fn),
        }  # fmt: skip
    return result


def score_crops(model: OnnxModel, part: Any, classes: tuple[str, ...]) -> dict[str, Any]:
    """:func:`score` of ``model`` on :class:`robot.learn.classifier.Crops`."""
    from robot.perception.classify import ObstacleClassifier

    classifier = ObstacleClassifier(model)
    if classifier.classes != tuple(classes):
        raise UsageError(f"{model.path}: its classes {list(classifier.classes)} are not the data's {list(classes)}")
    predicted = [np.argmax(classifier.probabilities(part.images[i : i + 1024]), axis=1) for i in range(0, len(part), 1024)]
    predicted = np.concatenate(predicted) if predicted else np.zeros(0, np.int64)
    return score(predicted, part.labels, tuple(classes))


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    from robot.learn.classifier import folder_crops, rendered_crops
    from robot.learn.folders import (
        is_rendered_dataset,
        open_class_folder,
        read_meta,
        scored_selection,
    )

    path = Path(args.model) if args.model else MODELS_DIR / "classifier.onnx"
    model = OnnxModel(path, threads=1)
    card = model.card
    data = args.data if args.data is not None else Path(card.dataset.get("path", ""))
    if args.data is None and not data.is_dir():
        raise UsageError(f"`robot eval classifier` needs --data DIR (the card's dataset {str(data)!r} is not here)")
    size = int(card.preprocess["size"][0])
    if is_rendered_dataset(data):
        meta = read_meta(data)
        unknown = [c for c in meta.get("obstacle_classes") or () if c not in card.classes]
        if unknown:
            raise UsageError(f"{data / 'dataset.json'}: obstacle class(es) {unknown} are not classes of {path} ({list(card.classes)})")
        selection = card.dataset.get("selection", {})
        part = rendered_crops(
            data, "test", meta, card.classes,
            size=size,
            margin=float(card.preprocess.get("margin", 0.15)),
            min_box=int(selection.get("min_box_px", 8)),
            min_pixels=int(selection.get("min_pixels", 60)),
            min_visible=float(selection.get("min_visible", 0.0)),
            background=int(selection.get("background_per_frame", 1)) if BACKGROUND in card.classes else 0,
            jitter=False,
            seed=int(card.training.get("seed", 0)),
        )  # fmt: skip
        split = "test"
    else:
        folder = open_class_folder(data)
        indices, split, remap = scored_selection(folder, card, data, path)
        part = folder_crops(folder, indices, size)
        part.labels = remap[part.labels]
    if not len(part):
        raise UsageError(f"--data {data}: no crops to score")
    return {"model": str(path), "data": str(data), "split": split, **score_crops(model, part, card.classes)}


def format_result(result: dict[str, Any]) -> str:
    classes = result["confusion"]["classes"]
    matrix = result["confusion"]["rows_true_cols_predicted"]
    width = max(10, *(len(c) for c in classes))
    lines = [
        f"classifier: {result['model']} on {result['data']} ({result['split']}, {result['crops']} crops)",
        f"  precision {result['precision']:.4f}  recall {result['recall']:.4f}  (macro; accuracy {result['accuracy']:.4f})",
        "  confusion (rows true, columns predicted):",
        "    " + " " * width + "".join(f" {c[:9]:>9}" for c in classes),
    ]
    for name, row in zip(classes, matrix, strict=True):
        lines.append(f"    {name:<{width}}" + "".join(f" {v:>9}" for v in row))
    lines.append(f"  {'class':<{width}}  precision  recall  crops")
    for name, row in result["per_class"].items():
        lines.append(f"  {name:<{width}}  {row['precision']:>9.4f}  {row['recall']:>6.4f}  {row['support']:>5}")
    if "obstacle_vs_background" in result:
        b = result["obstacle_vs_background"]
        lines.append(
            f"  obstacle vs background (Table III): tp {b['tp']} fp {b['fp']} fn {b['fn']} tn {b['tn']}, "
            f"precision {b['precision']:.4f} recall {b['recall']:.4f}"
        )
    return "\n".join(lines)

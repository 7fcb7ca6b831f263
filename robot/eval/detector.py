"""``robot eval detector``: paper 002's Table 2 on the test split: mAP@0.5, mAP@0.5:0.95,
precision, recall and frames per second of ``models/detector.onnx`` through onnxruntime.

The AP is COCO's: per class and IoU threshold, detections (all scores down to
``EVAL_SCORE_THRESHOLD``, at most ``MAX_DETECTIONS`` per image) are matched greedily by score
to the unmatched ground truth of highest IoU; a detection matching only an ignored object
(a side under ``MIN_SIDE_PX`` pixels) counts neither way, nor do
those objects. AP is the mean of the interpolated (monotone) precision at the 101 recalls
0, 0.01, ..., 1; mAP@0.5 averages it over the classes present in the split, mAP@0.5:0.95 over
them and the ten IoU thresholds 0.5, 0.55, ..., 0.95. Precision and recall are those of the
robot's operating point: the card's score threshold, IoU 0.5, over all classes.

``fps`` is end to end, as the robot runs it: preprocessing, onnxruntime on one thread, decode
and NMS, per test frame (mean); ``fps_pi4_estimate`` divides it by the Pi 4 factor (x10,
DESIGN.md section 10).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robot.errors import UsageError

IOU_THRESHOLDS = np.round(np.arange(0.5, 0.951, 0.05), 2)
RECALL_POINTS = np.linspace(0.0, 1.0, 101)
EVAL_SCORE_THRESHOLD = 0.001
MAX_DETECTIONS = 100


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (N, M) of boxes x0 y0 x1 y1 (continuous coordinates)."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(-1)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(-1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def greedy_assign(iou: np.ndarray, iou_threshold: float, ignore: np.ndarray | None = None) -> np.ndarray:
    """COCO's greedy assignment on an IoU matrix (detections in rows, by descending score, and
    objects in columns): per detection the index of the object it takes, the free one it
    overlaps most at ``iou_threshold`` or more (objects in ``ignore`` are never taken), or -1."""
    n, m = iou.shape
    assigned = np.full(n, -1, np.int64)
    taken = np.zeros(m, bool) if ignore is None else np.asarray(ignore, bool).copy()
    for i in range(n):
        best, best_iou = -1, iou_threshold - 1e-10
        for j in range(m):
            if taken[j] or iou[i, j] < best_iou:
                continue
            best, best_iou = j, iou[i, j]
        if best >= 0:
            taken[best], assigned[i] = True, best
    return assigned


def match(det_boxes: np.ndarray, det_scores: np.ndarray, gt_boxes: np.ndarray, gt_ignore: np.ndarray,
          iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """COCO's greedy matching in one image and class: per detection (in the given order, which
    must be by descending score) True if a true positive, and a mask of detections that matched
    only an ignored object (left out of the count)."""
    n = len(det_boxes)
    if not len(gt_boxes):
        return np.zeros(n, bool), np.zeros(n, bool)
    iou = box_iou(det_boxes, gt_boxes)
    tp = greedy_assign(iou, iou_threshold, gt_ignore) >= 0
    skip = ~tp & (np.asarray(gt_ignore, bool)[None, :] & (iou >= iou_threshold - 1e-10)).any(axis=1)
    return tp, skip


def average_precision(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """101-point interpolated AP of detections with ``scores`` and true-positive flags ``tp``
    against ``n_gt`` objects (NaN when there are none)."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="mergesort")
    hits = np.asarray(tp, bool)[order]
    tps, fps = np.cumsum(hits), np.cumsum(~hits)
    recall = tps / n_gt
    precision = tps / np.maximum(tps + fps, np.finfo(np.float64).eps)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    idx = np.searchsorted(recall, RECALL_POINTS, side="left")
    values = np.where(idx < len(envelope), envelope[np.minimum(idx, len(envelope) - 1)], 0.0)
    return float(values.mean())


def mean_average_precision(dets: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                           gts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], num_classes: int) -> dict[str, Any]:
    """COCO-style AP per class at IoU 0.5 and 0.5:0.95 over images. ``dets`` per image: boxes
    (K, 4), classes (K,), scores (K,); ``gts`` per image: boxes (M, 4), classes (M,), ignore (M,)."""
    ap = np.full((num_classes, len(IOU_THRESHOLDS)), np.nan)
    for c in range(num_classes):
        n_gt = sum(int(((g[1] == c) & ~g[2]).sum()) for g in gts)
        for t, thr in enumerate(IOU_THRESHOLDS):
            all_scores, all_tp = [], []
            for (db, dc, ds), (gb, gc, gi) in zip(dets, gts, strict=True):
                d = dc == c
                order = np.argsort(-ds[d], kind="mergesort")
                boxes, scores = db[d][order], ds[d][order]
                g = gc == c
                tp, skip = match(boxes, scores, gb[g], gi[g], float(thr))
                all_scores.append(scores[~skip])
                all_tp.append(tp[~skip])
            ap[c, t] = average_precision(np.concatenate(all_scores) if all_scores else np.zeros(0),
                                         np.concatenate(all_tp) if all_tp else np.zeros(0, bool), n_gt)
    present = ~np.isnan(ap[:, 0])
    return {
        "map50": float(ap[present, 0].mean()) if present.any() else float("nan"),
        "map50_95": float(ap[present].mean()) if present.any() else float("nan"),
        "ap50": ap[:, 0],
        "ap50_95": np.array([row.mean() for row in ap]),
    }


def precision_recall(dets: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                     gts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], score_threshold: float) -> tuple[float, float]:
    """Precision and recall at IoU 0.5 of the detections scoring at least ``score_threshold``."""
    tp = fp = n_gt = 0
    for (db, dc, ds), (gb, gc, gi) in zip(dets, gts, strict=True):
        n_gt += int((~gi).sum())
        for c in np.unique(np.concatenate([dc, gc])):
            d = (dc == c) & (ds >= score_threshold)
            order = np.argsort(-ds[d], kind="mergesort")
            g = gc == c
            hit, skip = match(db[d][order], ds[d][order], gb[g], gi[g], 0.5)
            tp += int(hit.sum())
            fp += int((~hit & ~skip).sum())
    return (tp / (tp + fp) if tp + fp else 0.0), (tp / n_gt if n_gt else float("nan"))


def score_split(detector: Any, data: Path, split: str, classes: list[str], *, limit: int | None = None) -> dict[str, Any]:
    """Table 2 of ``detector`` (:class:`robot.perception.detector.Detector`) on a split."""
    from robot.learn.dataset import open_dataset
    from robot.learn.detector import gt_objects
    from robot.loop import PI4_FACTOR

    dets, gts, times = [], [], []
    op = detector.score_threshold
    for rec in open_dataset(data).frames(split):
        bgr = cv2.imread(str(rec.rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UsageError(f"{rec.rgb_path}: cannot read the frame's image")
        gts.append(gt_objects(rec.raw, classes, str(rec.episode / "index.jsonl")))
        dets.append(detector.detect_arrays(bgr, score_threshold=EVAL_SCORE_THRESHOLD, max_detections=MAX_DETECTIONS))
        t0 = time.perf_counter()
        detector.detect_arrays(bgr)  # the robot's own call: its threshold, its NMS
        times.append(time.perf_counter() - t0)
        if limit is not None and len(gts) >= limit:
            break
    if not gts:
        return {"frames": 0}
    ap = mean_average_precision(dets, gts, len(classes))
    precision, recall = precision_recall(dets, gts, op)
    fps = 1.0 / float(np.mean(times))
    return {
        "frames": len(gts),
        "objects": int(sum(int((~g[2]).sum()) for g in gts)),
        "ignored": int(sum(int(g[2].sum()) for g in gts)),
        "map50": round(ap["map50"], 4),
        "map50_95": round(ap["map50_95"], 4),
        "precision": round(precision, 4),
        "recall": round(recall, 4),
        "score_threshold": op,
        "per_class": {name: {"ap50": None if np.isnan(a) else round(float(a), 4),
                             "ap50_95": None if np.isnan(b) else round(float(b), 4)}
                      for name, a, b in zip(classes, ap["ap50"], ap["ap50_95"], strict=True)},
        "ms_per_frame": round(1000.0 / fps, 3),
        "fps": round(fps, 1),
        "fps_pi4_estimate": round(fps / PI4_FACTOR, 1),
        "pi4_factor": PI4_FACTOR,
    }


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    from robot.inference import MODELS_DIR
    from robot.learn.dataset import open_dataset
    from robot.perception.detector import Detector

    if args.data is None:
        raise UsageError("`robot eval detector` needs --data DIR (a dataset written by `robot dataset`)")
    path = Path(args.model) if args.model is not None else MODELS_DIR / "detector.onnx"
    detector = Detector.load(path, threads=1)
    classes = list(open_dataset(args.data).obstacle_classes)
    if classes != list(detector.classes):
        raise UsageError(f"{args.data}/dataset.json: obstacle_classes {classes} differ from the classes of {path} "
                         f"{list(detector.classes)}")
    result = score_split(detector, args.data, "test", classes)
    if not result["frames"]:
        raise UsageError(f"{args.data}: the test split has no frames")
    return {"model": str(path), "data": str(args.data), "split": "test", **result}


def format_result(result: dict[str, Any]) -> str:
    rows = [f"detector on {result['data']} ({result['split']} split, {result['frames']} frames, {result['objects']} objects; "
            "paper 002 Table 2)",
            f"  mAP@0.5 {result['map50']:.4f}   mAP@0.5:0.95 {result['map50_95']:.4f}   "
            f"P {result['precision']:.4f}   R {result['recall']:.4f} (score >= {result['score_threshold']})",
            f"  {result['fps']:.1f} fps end to end on one thread ({result['ms_per_frame']:.2f} ms), "
            f"Pi 4 estimate {result['fps_pi4_estimate']:.1f} fps (x{result['pi4_factor']:g})"]
    for name, row in result["per_class"].items():
        if row["ap50"] is not None:
            rows.append(f"    {name:<10} AP@0.5 {row['ap50']:.4f}  AP@0.5:0.95 {row['ap50_95']:.4f}")
    return "\n".join(rows)

"""Obstacle boxes from the learned one-stage detector (``models/detector.onnx``, docs/models.md).

The network (trained by ``robot train detector``, in the spirit of paper 002's GhostNet-YOLOv5s,
sized for the Pi) sees the frame resized to the card's ``preprocess.size`` (RGB scaled to
[0, 1], NCHW; 256 x 192 for the shipped model) and predicts on the grids of the card's
``preprocess.strides`` (stride 8, and stride 4 for small boxes in the shipped model; 192 x 144
and stride 8 alone by default), anchor-free (FCOS-style): per cell
a box (the distances to its four sides, decoded inside the graph to ``x0, y0, x1, y1`` in
input pixels) and per class a score, the geometric mean of the class probability and the
cell's centre-ness. Here each cell keeps its best class; cells scoring below the threshold
are dropped and class-wise non-maximum suppression (``cv2.dnn.NMSBoxesBatched``) keeps the
best of overlapping boxes; boxes come back in the frame's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robot.inference import ModelError, OnnxModel

#: operating point of the robot (also where ``robot eval detector`` reports precision and recall)
SCORE_THRESHOLD = 0.35
IOU_THRESHOLD = 0.5
MAX_DETECTIONS = 50


def preprocess(bgr: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A (1, 3, H, W) float32 RGB tensor in [0, 1] of a BGR uint8 image resized to ``size`` (W, H)."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"detector input must be an (H, W, 3) uint8 BGR image; got {bgr.shape} {bgr.dtype}")
    small = bgr if (bgr.shape[1], bgr.shape[0]) == tuple(size) else cv2.resize(bgr, tuple(size), interpolation=cv2.INTER_AREA)
    rgb = small[:, :, ::-1].astype(np.float32) * np.float32(1.0 / 255.0)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None])


@dataclass(frozen=True, slots=True)
class Detection:
    """One box in the frame's pixels (exclusive ends), its class and score."""

    bbox: tuple[float, float, float, float]
    cls: int
    label: str
    score: float


def decode(
    boxes: np.ndarray,
    scores: np.ndarray,
    *,
    score_threshold: float = SCORE_THRESHOLD,
    iou_threshold: float = IOU_THRESHOLD,
    max_detections: int = MAX_DETECTIONS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's raw outputs, boxes (A, 4) x0 y0 x1 y1 and scores (A, C), to the kept boxes
    (K, 4), their classes (K,) and scores (K,), best first, after class-wise NMS."""
    cls = np.argmax(scores, axis=1)
    best = scores[np.arange(len(scores)), cls]
    keep = best >= score_threshold
    if not keep.any():
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32)
    b, s, c = boxes[keep], best[keep], cls[keep]
    xywh = np.column_stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]]).astype(np.float64)
    picked = cv2.dnn.NMSBoxesBatched(xywh.tolist(), s.astype(float).tolist(), c.astype(int).tolist(),
                                     score_threshold, iou_threshold, top_k=max_detections)
    picked = np.asarray(picked, dtype=np.int64).reshape(-1)
    picked = picked[np.argsort(-s[picked], kind="stable")][:max_detections]
    return b[picked].astype(np.float32), c[picked].astype(np.int64), s[picked].astype(np.float32)


class Detector:
    """The ONNX detector with its card: a BGR frame in, :class:`Detection` boxes out."""

    def __init__(self, model: OnnxModel) -> None:
        card = model.card
        shape = model.input.shape
        outs = [o.name for o in card.outputs]
        if len(shape) != 4 or shape[1] != 3 or outs != ["boxes", "scores"] or not card.classes:
            raise ModelError(
                f"{model.path}: a detector takes (batch, 3, H, W) images and gives `boxes` and `scores` for its card's "
                f"classes; found input {list(shape)}, outputs {outs}, classes {list(card.classes)}"
            )
        self.model = model
        self.size = (int(shape[3]), int(shape[2]))
        self.classes = card.classes
        self.score_threshold = float(card.preprocess.get("score_threshold", SCORE_THRESHOLD))
        self.iou_threshold = float(card.preprocess.get("nms_iou", IOU_THRESHOLD))

    @classmethod
    def load(cls, path: str | Path, *, threads: int = 1) -> Detector:
        return cls(OnnxModel(path, threads=threads))

    def detect_arrays(self, bgr: np.ndarray, *, score_threshold: float | None = None,
                      max_detections: int = MAX_DETECTIONS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Boxes (K, 4) in ``bgr``'s pixels, classes (K,) and scores (K,)."""
        boxes, scores = self.model.run(preprocess(bgr, self.size))
        threshold = self.score_threshold if score_threshold is None else score_threshold
        b, c, s = decode(boxes[0], scores[0], score_threshold=threshold, iou_threshold=self.iou_threshold,
                         max_detections=max_detections)
        scale = np.array([bgr.shape[1] / self.size[0], bgr.shape[0] / self.size[1]] * 2, np.float32)
        return b * scale, c, s

    def __call__(self, frame: Any) -> list[Detection]:
        """Detections in a :class:`drivers.types.Frame` (or a BGR array), best first."""
        bgr = frame.bgr if hasattr(frame, "bgr") else frame
        b, c, s = self.detect_arrays(bgr)
        return [Detection(tuple(float(v) for v in box), int(k), self.classes[int(k)], float(p))  # type: ignore[arg-type]
                for box, k, p in zip(b, c, s, strict=True)]

"""What an obstacle is: paper 001's LeNet-5 on a crop around its box.

The model (``models/classifier.onnx``, trained by ``robot train classifier``, docs/models.md)
takes a square crop centred on the box, ``margin`` of the box's longer side added on every
side, resampled to ``size`` x ``size`` RGB, scaled and normalised per channel as its card says.
Its classes are the obstacle classes plus ``background`` (a crop with no obstacle in it), so a
detection that is really a patch of floor or wall is recognised as such. A card with
``preprocess.mirror_average`` set has each crop's probabilities averaged with those of its
mirror image (one run of twice the batch). :func:`crop_box` and
:func:`classifier_input` are the preprocessing; the trainer and ``robot eval classifier`` use
the same functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from robot.inference import ModelCard, ModelError, OnnxModel
from robot.state import Frame

#: the class of a crop that shows no obstacle
BACKGROUND = "background"

Box = tuple[float, float, float, float]


def crop_box(rgb: np.ndarray, bbox: Sequence[float], *, margin: float, size: int) -> np.ndarray:
    """The (size, size, 3) uint8 square crop around ``bbox`` = (x0, y0, x1, y1) (exclusive ends).

    The square's side is the box's longer side times ``1 + 2 * margin``; the crop keeps the
    object's aspect ratio, and parts outside the image repeat the border pixels.
    """
    x0, y0, x1, y1 = (float(v) for v in bbox)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"crop_box: empty box {list(bbox)}")
    side = max(2, int(round(max(x1 - x0, y1 - y0) * (1.0 + 2.0 * margin))))
    centre = ((x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0)
    patch = cv2.getRectSubPix(rgb, (side, side), centre)
    interpolation = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    return cv2.resize(patch, (size, size), interpolation=interpolation)


def classifier_input(crops: Sequence[np.ndarray], preprocess: dict[str, Any]) -> np.ndarray:
    """(N, 3, size, size) float32 model input from (size, size, 3) uint8 RGB crops."""
    size = int(preprocess["size"][0])
    scale = np.float32(preprocess.get("scale", 1.0 / 255.0))
    mean = np.asarray(preprocess.get("mean", (0.0, 0.0, 0.0)), np.float32).reshape(1, 3, 1, 1)
    std = np.asarray(preprocess.get("std", (1.0, 1.0, 1.0)), np.float32).reshape(1, 3, 1, 1)
    batch = np.stack(list(crops)) if len(crops) else np.zeros((0, size, size, 3), np.uint8)
    if batch.shape[1:] != (size, size, 3) or batch.dtype != np.uint8:
        raise ValueError(f"classifier_input: expected ({size}, {size}, 3) uint8 crops; got {batch.shape[1:]} {batch.dtype}")
    x = batch.transpose(0, 3, 1, 2).astype(np.float32) * scale
    return ((x - mean) / std).astype(np.float32)


@dataclass(frozen=True, slots=True)
class ObstacleClass:
    """The class of one box of the frame taken at ``t``."""

    t: float
    bbox: Box
    label: str
    probability: float
    #: every class's probability, in the card's class order
    probabilities: tuple[float, ...]

    @property
    def is_obstacle(self) -> bool:
        return self.label != BACKGROUND


class ObstacleClassifier:
    """Classifies boxes of a frame with the classifier model (thread-safe)."""

    def __init__(self, model: OnnxModel) -> None:
        card: ModelCard = model.card
        if card.task != "classifier" or not card.classes:
            raise ModelError(
                f"{model.path}: not an obstacle classifier (card task {card.task!r}, {len(card.classes)} classes)"
            )
        self.model = model
        self.classes = card.classes
        self.preprocess = card.preprocess
        self.margin = float(card.preprocess.get("margin", 0.15))
        self.size = int(card.preprocess["size"][0])
        #: average each crop's probabilities with its mirror image's (the card's ``mirror_average``)
        self.mirror_average = bool(card.preprocess.get("mirror_average", False))

    def crops(self, rgb: np.ndarray, boxes: Sequence[Sequence[float]]) -> list[np.ndarray]:
        return [crop_box(rgb, box, margin=self.margin, size=self.size) for box in boxes]

    def probabilities(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """(N, classes) probabilities for crops made by :meth:`crops`."""
        if not len(crops):
            return np.zeros((0, len(self.classes)), np.float32)
        x = classifier_input(crops, self.preprocess)
        if not self.mirror_average:
            return self.model.run(x)[0]
        # one run on the crops and their mirror images (an obstacle seen from its other side)
        p = self.model.run(np.concatenate([x, x[:, :, :, ::-1]]))[0]
        return (p[: len(x)] + p[len(x) :]) / 2

    def classify(self, frame: Frame, boxes: Sequence[Sequence[float]]) -> tuple[ObstacleClass, ...]:
        """One :class:`ObstacleClass` per box (x0, y0, x1, y1), in the boxes' order."""
        if not len(boxes):
            return ()
        rgb = np.ascontiguousarray(frame.bgr[:, :, ::-1])
        p = self.probabilities(self.crops(rgb, boxes))
        out = []
        for box, row in zip(boxes, p, strict=True):
            best = int(np.argmax(row))
            out.append(
                ObstacleClass(
                    frame.t, tuple(float(v) for v in box), self.classes[best], float(row[best]), tuple(float(v) for v in row)
                )
            )
        return tuple(out)

"""Which kind of room the robot is in: paper 000's localisation CNN on the camera frame.

The model (``models/place.onnx``, trained by ``robot train place``, docs/models.md) takes the
whole frame shrunk to the card's ``preprocess.size`` (W, H), RGB, scaled by ``scale`` (with
``normalise: "image"`` standardised per image and channel first) and normalised per channel by
``mean`` / ``std``, in NCHW layout, and returns one probability per
place class. :func:`place_input` is that preprocessing; the trainer and ``robot eval place``
use the same function, so what was trained is what runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from robot.inference import ModelCard, ModelError, OnnxModel
from robot.state import Frame


def place_input(rgb: np.ndarray | list[np.ndarray], preprocess: dict[str, Any]) -> np.ndarray:
    """(N, 3, H, W) float32 model input from one (h, w, 3) uint8 RGB image or a list of them."""
    images = [rgb] if isinstance(rgb, np.ndarray) else list(rgb)
    width, height = (int(v) for v in preprocess["size"])
    scale = float(preprocess.get("scale", 1.0 / 255.0))
    mean = np.asarray(preprocess.get("mean", (0.0, 0.0, 0.0)), np.float32).reshape(1, 3, 1, 1)
    std = np.asarray(preprocess.get("std", (1.0, 1.0, 1.0)), np.float32).reshape(1, 3, 1, 1)
    batch = np.empty((len(images), height, width, 3), np.uint8)
    for i, image in enumerate(images):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"place_input: expected (H, W, 3) uint8 RGB images; got {image.shape} {image.dtype}")
        batch[i] = shrink(image, (width, height))
    x = batch.transpose(0, 3, 1, 2).astype(np.float32) * np.float32(scale)
    if preprocess.get("normalise") == "image":
        # each image by its own per-channel mean and standard deviation: the light level and
        # colour of the scene drop out
        x = (x - x.mean(axis=(2, 3), keepdims=True)) / np.maximum(x.std(axis=(2, 3), keepdims=True), np.float32(1e-3))
    return ((x - mean) / std).astype(np.float32)


def shrink(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` resized to ``size`` (W, H) with area averaging (the card's resampling)."""
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True, slots=True)
class PlaceEstimate:
    """The place class of the frame taken at ``t``: the most probable one and its probability."""

    t: float
    place: str
    probability: float
    #: every class's probability, in the card's class order
    probabilities: tuple[float, ...]


class PlaceClassifier:
    """Runs the place model on frames (thread-safe: onnxruntime sessions allow concurrent runs)."""

    def __init__(self, model: OnnxModel) -> None:
        card: ModelCard = model.card
        if card.task != "place" or not card.classes:
            raise ModelError(f"{model.path}: not a place model (card task {card.task!r}, {len(card.classes)} classes)")
        if card.preprocess.get("channels", "rgb") != "rgb":
            raise ModelError(f"{model.path}: place models take RGB input; the card says {card.preprocess.get('channels')!r}")
        self.model = model
        self.classes = card.classes
        self.preprocess = card.preprocess

    def probabilities(self, rgb: list[np.ndarray]) -> np.ndarray:
        """(N, classes) probabilities for RGB images."""
        if not rgb:
            return np.zeros((0, len(self.classes)), np.float32)
        return self.model.run(place_input(rgb, self.preprocess))[0]

    def classify(self, frame: Frame) -> PlaceEstimate:
        rgb = np.ascontiguousarray(frame.bgr[:, :, ::-1])
        p = self.probabilities([rgb])[0]
        best = int(np.argmax(p))
        return PlaceEstimate(frame.t, self.classes[best], float(p[best]), tuple(float(v) for v in p))

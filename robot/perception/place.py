"""Which kind of room the robot is in: paper 000's localisation CNN on the camera frame.

The model (``models/place.onnx``, trained by ``robot train place``, docs/models.md) takes the
frame (or the band of rows the card's ``preprocess.rows`` names, as fractions of the height from
the top: ``[0.5, 1.0]`` is the lower half) shrunk to the card's ``preprocess.size`` (W, H), RGB,
scaled by ``scale`` (with ``normalise: "image"`` standardised per image and channel first) and
normalised per channel by ``mean`` / ``std``, in NCHW layout, and returns one probability per
place class. :func:`place_input` is that preprocessing; the trainer and ``robot eval place``
use the same function, so what was trained is what runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from robot.inference import ModelCard, ModelError, OnnxModel
from robot.state import Frame

#: ``preprocess.rows`` of a card without one: the whole frame
FULL_FRAME = (0.0, 1.0)


def place_input(rgb: np.ndarray | list[np.ndarray], preprocess: dict[str, Any]) -> np.ndarray:
    """(N, 3, H, W) float32 model input from one (h, w, 3) uint8 RGB image or a list of them
    (frames, or images already cut and shrunk to the input size by :func:`shrink`)."""
    images = [rgb] if isinstance(rgb, np.ndarray) else list(rgb)
    width, height = (int(v) for v in preprocess["size"])
    rows = input_rows(preprocess)
    scale = float(preprocess.get("scale", 1.0 / 255.0))
    mean = np.asarray(preprocess.get("mean", (0.0, 0.0, 0.0)), np.float32).reshape(1, 3, 1, 1)
    std = np.asarray(preprocess.get("std", (1.0, 1.0, 1.0)), np.float32).reshape(1, 3, 1, 1)
    batch = np.empty((len(images), height, width, 3), np.uint8)
    for i, image in enumerate(images):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"place_input: expected (H, W, 3) uint8 RGB images; got {image.shape} {image.dtype}")
        batch[i] = shrink(image, (width, height), rows)
    x = batch.transpose(0, 3, 1, 2).astype(np.float32) * np.float32(scale)
    if preprocess.get("normalise") == "image":
        # each image by its own per-channel mean and standard deviation: the light level and
        # colour of the scene drop out
        x = (x - x.mean(axis=(2, 3), keepdims=True)) / np.maximum(x.std(axis=(2, 3), keepdims=True), np.float32(1e-3))
    return ((x - mean) / std).astype(np.float32)


def input_rows(preprocess: dict[str, Any], where: str = "place card") -> tuple[float, float]:
    """The band of the frame a card's model sees: ``preprocess.rows`` (top, bottom), fractions
    of the height with 0 <= top < bottom <= 1; the whole frame when the card has none. A bad
    value is a :class:`ModelError` naming ``where``."""
    rows = preprocess.get("rows", FULL_FRAME)
    if not (isinstance(rows, list | tuple) and len(rows) == 2 and all(isinstance(v, int | float) for v in rows)
            and 0.0 <= rows[0] < rows[1] <= 1.0):
        raise ModelError(f"{where}: preprocess.rows must be [top, bottom] with 0 <= top < bottom <= 1; got {rows!r}")
    return float(rows[0]), float(rows[1])


def shrink(image: np.ndarray, size: tuple[int, int], rows: tuple[float, float] = FULL_FRAME) -> np.ndarray:
    """The band ``rows`` (fractions of the height, top first) of ``image`` resized to ``size``
    (W, H) with area averaging (the card's resampling). An image already at ``size`` is taken as
    cut and shrunk before and returned as it is."""
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    if tuple(rows) != FULL_FRAME:
        h = image.shape[0]
        image = image[int(round(h * rows[0])) : int(round(h * rows[1]))]
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True, slots=True)
class PlaceEstimate:
    """The place class at ``t`` (the time of the frame it is from): the most probable one and
    its probability. From :meth:`PlaceClassifier.classify` the frame's alone; from
    :meth:`RoomFilter.update` the filtered belief, with the frame's own in ``frame_probabilities``."""

    t: float
    place: str
    probability: float
    #: every class's probability, in the card's class order
    probabilities: tuple[float, ...]
    #: the classifier's probabilities for this frame alone (filtered estimates only)
    frame_probabilities: tuple[float, ...] = ()


class RoomFilter:
    """A discrete Bayes filter (the forward pass of a hidden Markov model) over the place
    classes, fed one :class:`PlaceEstimate` of a single frame at a time.

    The robot stays in a room for a while: between two estimates ``dt`` apart, with probability
    ``1 - exp(-dt / dwell_s)`` its room is drawn afresh (every class alike, its own included),
    otherwise it is where it was. The prediction mixes the belief with the flat one that way,
    then each frame's probabilities (floored at ``floor``, so one confident wrong frame cannot
    zero a class) multiply it in. A long gap (frames stopped, the task late) therefore forgets
    on its own: after a few ``dwell_s`` the belief is flat again and the next frame decides. ``dwell_s = 0`` passes the frames through unfiltered.
    """

    def __init__(self, classes: tuple[str, ...], dwell_s: float, floor: float = 1e-3) -> None:
        if len(classes) < 2:
            raise ValueError(f"RoomFilter: needs at least two classes; got {list(classes)}")
        if not dwell_s >= 0:
            raise ValueError(f"RoomFilter: dwell_s must be >= 0 s; got {dwell_s!r}")
        self.classes = tuple(classes)
        self.dwell_s = float(dwell_s)
        self.floor = float(floor)
        self._belief: np.ndarray | None = None
        self._t = 0.0

    def update(self, estimate: PlaceEstimate) -> PlaceEstimate:
        p = np.maximum(np.asarray(estimate.probabilities, np.float64), self.floor)
        if p.shape != (len(self.classes),):
            raise ValueError(f"RoomFilter: expected {len(self.classes)} probabilities; got {p.shape}")
        p /= p.sum()
        belief = self._belief
        if belief is None or self.dwell_s == 0:
            belief = p
        else:
            leave = 1.0 - math.exp(-max(estimate.t - self._t, 0.0) / self.dwell_s)
            predicted = belief * (1.0 - leave) + leave / len(self.classes)
            belief = predicted * p
            belief /= belief.sum()
        self._belief, self._t = belief, estimate.t
        best = int(np.argmax(belief))
        return PlaceEstimate(estimate.t, self.classes[best], float(belief[best]), tuple(float(v) for v in belief),
                             frame_probabilities=tuple(estimate.probabilities))


class PlaceClassifier:
    """Runs the place model on frames (thread-safe: onnxruntime sessions allow concurrent runs)."""

    def __init__(self, model: OnnxModel) -> None:
        card: ModelCard = model.card
        if card.task != "place" or not card.classes:
            raise ModelError(f"{model.path}: not a place model (card task {card.task!r}, {len(card.classes)} classes)")
        if card.preprocess.get("channels", "rgb") != "rgb":
            raise ModelError(f"{model.path}: place models take RGB input; the card says {card.preprocess.get('channels')!r}")
        input_rows(card.preprocess, str(model.path))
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

"""U-Net tape follower: the path class of a segmentation network, projected onto the floor.

The network (``models/segment.onnx``, trained by ``robot train segment``, docs/models.md) labels
every pixel of a reduced copy of the frame as one of its classes (``other``, ``floor``, ``path``
for the committed model). The path pixels, brought back to the camera's resolution, go through
the same look-ahead and pure-pursuit geometry as the colour-threshold baseline
(:class:`robot.perception.path.ColourPathFollower`): rows below ``roi_top``, floor points up to
``max_range_m``, the mean of the path points near the look-ahead distance, curvature
``2 y / (x^2 + y^2)``. Only the mask differs, so the two are compared like for like.

One :class:`Segmenter` runs the network once per frame; the follower and the obstacle
detector share its :class:`Segmentation` (the detector takes the ``obstacle`` class as its
appearance cue, docs/detection.md).

Nothing here imports PyTorch: the network runs on onnxruntime through
:class:`robot.inference.OnnxModel` (its card says the input size and normalisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from robot.config import PathConfig
from robot.geometry import GroundPlane
from robot.inference import ModelError, OnnxModel
from robot.perception.path import ColourPathFollower
from robot.state import Frame, PathEstimate

#: the card's ``task`` for a segmentation model
TASK = "segmentation"
#: the class the obstacle detector takes as its appearance cue, when the model has it
OBSTACLE_CLASS = "obstacle"
#: the setting that makes the detector take it (what :meth:`Segmenter.require_obstacle_class` names)
APPEARANCE_CUE = '`[detect] appearance = "segment"`'


@dataclass(frozen=True)
class SegmentSpec:
    """How a segmentation model wants its input, read and checked from its card."""

    #: (width, height) of the network's input
    size: tuple[int, int]
    mean: np.ndarray
    std: np.ndarray
    classes: tuple[str, ...]
    #: index of the class the follower steers on (the card's ``preprocess.path_class``)
    path_index: int
    #: index of the :data:`OBSTACLE_CLASS` class, ``None`` if the model has none
    obstacle_index: int | None = None

    @classmethod
    def from_model(cls, model: OnnxModel) -> SegmentSpec:
        card, where = model.card, model.path
        if card.task != TASK:
            raise ModelError(f"{where}: the card's task is {card.task!r}; a path follower needs a {TASK!r} model")
        shape = model.input.shape
        if len(shape) != 4 or shape[1] != 3:
            raise ModelError(f"{where}: input {model.input.name!r} expected shape [batch, 3, H, W], found {list(shape)}")
        pre = card.preprocess
        size = pre.get("size")
        if size != [shape[3], shape[2]]:
            raise ModelError(
                f"{where}: the card's preprocess.size {size!r} does not match the input shape {list(shape)} "
                f"(expected [{shape[3]}, {shape[2]}])"
            )
        if pre.get("channels") != "rgb" or pre.get("layout") != "NCHW":
            raise ModelError(
                f"{where}: preprocess must have channels 'rgb' and layout 'NCHW'; "
                f"got {pre.get('channels')!r}, {pre.get('layout')!r}"
            )
        path_class = pre.get("path_class")
        if path_class not in card.classes:
            raise ModelError(
                f"{where}: preprocess.path_class {path_class!r} is not one of the card's classes {list(card.classes)}"
            )
        out = card.outputs[0].shape
        if len(out) != 4 or out[1] != len(card.classes) or list(out[2:]) != list(shape[2:]):
            raise ModelError(
                f"{where}: output {card.outputs[0].name!r} expected shape [batch, {len(card.classes)}, "
                f"{shape[2]}, {shape[3]}], found {list(out)}"
            )
        mean = np.asarray(pre.get("mean", [0.0, 0.0, 0.0]), np.float32)
        std = np.asarray(pre.get("std", [1.0, 1.0, 1.0]), np.float32)
        if mean.shape != (3,) or std.shape != (3,) or not np.all(std > 0):
            raise ModelError(f"{where}: preprocess mean/std must be 3 numbers each, std > 0; got {mean}, {std}")
        return cls(
            size=(int(shape[3]), int(shape[2])),
            mean=mean,
            std=std,
            classes=tuple(card.classes),
            path_index=card.classes.index(path_class),
            obstacle_index=card.classes.index(OBSTACLE_CLASS) if OBSTACLE_CLASS in card.classes else None,
        )


def prepare(rgb: np.ndarray, size: tuple[int, int], mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """One RGB uint8 image (H, W, 3), or a batch (N, H, W, 3) already at ``size``, as the
    network's float32 NCHW input: resized with pixel-area averaging, scaled to [0, 1], then
    ``(x - mean) / std`` per channel."""
    if rgb.ndim == 3:
        if (rgb.shape[1], rgb.shape[0]) != size:
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        rgb = rgb[None]
    x = rgb.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - mean) / std
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def upsample_logits(logits: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """One image's logits (C, h, w) bilinearly resized to ``size`` (width, height), as (H, W, C)."""
    hwc = np.ascontiguousarray(logits.transpose(1, 2, 0))
    if (hwc.shape[1], hwc.shape[0]) == size:
        return hwc
    out = cv2.resize(hwc, size, interpolation=cv2.INTER_LINEAR)
    return out if out.ndim == 3 else out[:, :, None]


def path_mask_from_logits(logits: np.ndarray, index: int, size: tuple[int, int]) -> np.ndarray:
    """Where class ``index`` wins, at ``size`` (width, height), from one image's logits
    (C, h, w): the margin ``logit[index] - max(other logits)`` is computed at the network's
    resolution, resized bilinearly, and kept where positive (bool). Cheaper than resizing every
    class's logits, and it is what both the follower and ``robot eval segment`` use."""
    others = np.delete(logits, index, axis=0).max(axis=0)
    margin = np.ascontiguousarray(logits[index] - others)
    if (margin.shape[1], margin.shape[0]) != size:
        margin = cv2.resize(margin, size, interpolation=cv2.INTER_LINEAR)
    return margin > 0


@dataclass(frozen=True, slots=True, eq=False)
class Segmentation:
    """The network's answer for one frame: its logits (C, h, w) at the network's resolution.

    ``t`` and ``seq`` are the frame's; :meth:`mask` brings one class back to the frame's
    ``size`` (width, height)."""

    t: float
    seq: int
    logits: np.ndarray
    size: tuple[int, int]

    def mask(self, index: int) -> np.ndarray:
        """Where class ``index`` wins, at the frame's size, bool (H, W)."""
        return path_mask_from_logits(self.logits, index, self.size)


class Segmenter:
    """Runs the segmentation network on a frame (thread-safe: onnxruntime sessions may be run
    from several threads)."""

    def __init__(self, model: OnnxModel) -> None:
        self.model = model
        self.spec = SegmentSpec.from_model(model)

    def segment(self, frame: Frame) -> Segmentation:
        spec = self.spec
        rgb = cv2.cvtColor(np.asarray(frame.bgr), cv2.COLOR_BGR2RGB)
        (logits,) = self.model.run(prepare(rgb, spec.size, spec.mean, spec.std))
        return Segmentation(frame.t, frame.seq, logits[0], frame.size)

    def require_obstacle_class(self, what: str) -> int:
        """The obstacle class's index; a :class:`ModelError` naming the file, the classes found
        and ``what`` needs it when the model has none."""
        if self.spec.obstacle_index is None:
            raise ModelError(
                f"{self.model.path}: {what} needs a segmentation model with an {OBSTACLE_CLASS!r} class; "
                f"its classes are {list(self.spec.classes)}"
            )
        return self.spec.obstacle_index


class SegmentPathFollower(ColourPathFollower):
    """The U-Net's path pixels through the baseline's floor geometry; a :class:`PathEstimate`
    per frame. Thread-safe: onnxruntime sessions may be run from several threads."""

    def __init__(
        self, cfg: PathConfig, ground: GroundPlane, model: OnnxModel, *, lookahead_m: float, black_luma: float
    ) -> None:
        super().__init__(cfg, ground, lookahead_m=lookahead_m, black_luma=black_luma)
        self.model = model
        self.segmenter = Segmenter(model)
        self.spec = self.segmenter.spec

    def path_mask(self, frame: Frame, segmentation: Segmentation | None = None) -> np.ndarray:
        """The network's path class over the whole frame, bool (H, W); ``segmentation`` is
        this frame's if it was already computed."""
        if segmentation is None:
            segmentation = self.segmenter.segment(frame)
        elif segmentation.seq != frame.seq or segmentation.t != frame.t:
            raise ValueError(
                f"segmentation of frame {segmentation.seq} (t={segmentation.t}) given for frame {frame.seq} (t={frame.t})"
            )
        return segmentation.mask(self.spec.path_index)

    def mask(self, frame: Frame, segmentation: Segmentation | None = None) -> np.ndarray:
        """Path mask of the region of interest (rows from ``roi_top`` down), uint8 0/255, as
        the baseline's :meth:`ColourPathFollower.mask` (so its :meth:`estimate` applies)."""
        if frame.size != self.size:
            raise ValueError(f"path follower expects {self.size[0]}x{self.size[1]} frames; got {frame.size}")
        roi = self.path_mask(frame, segmentation)[self.top :] & self.usable
        return roi.astype(np.uint8) * np.uint8(255)

    def estimate_segmented(self, frame: Frame, segmentation: Segmentation) -> PathEstimate:
        """:meth:`estimate` from this frame's segmentation, already computed."""
        return self._estimate(frame, lambda: self.mask(frame, segmentation))

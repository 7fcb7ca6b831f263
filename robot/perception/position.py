"""Where a detected obstacle stands on the floor, from its image box (paper 002, sections 4 and 5).

Two solutions side by side:

* :func:`geometric_position`, the mathematical solution (paper 002 section 4, here on the
  robot's own camera): the box's bottom-centre is taken as the floor contact and
  back-projected through the pinhole camera onto the ground plane
  (:meth:`robot.geometry.GroundPlane.pixel_to_floor`) with the nominal camera height and pitch.
* :class:`PositionModel`, paper 002's MLP (``models/position.onnx``): 4 inputs, the box's
  top-left corner, width and height divided by the image's width and height, through
  128 -> 64 ReLU layers to 2 sigmoid outputs that the graph scales to the floor range written
  in the card (``preprocess.output_range``), in metres in the robot frame.

Boxes are ``(x0, y0, x1, y1)`` in pixels with exclusive ends (``x1 - x0`` is the width), as
the detector and the dataset give them. A box touching the left, right or bottom edge of the
image (within :data:`BORDER_MARGIN_PX`) does not show its floor contact or its horizontal
centre: both solutions refuse it (``valid`` is False, the position NaN) and the tracker falls
back on the sonar. Boxes cut only by the top edge are kept: the camera looks down and tall
objects near the robot always reach above the frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot.geometry import GroundPlane
from robot.inference import ModelError, OnnxModel

#: a box edge this close to the left, right or bottom of the image counts as cut by the border
BORDER_MARGIN_PX = 1.0


def cut_by_border(boxes: np.ndarray, width: int, height: int, margin: float = BORDER_MARGIN_PX) -> np.ndarray:
    """Mask of boxes (N, 4) that touch the left, right or bottom edge of a ``width`` x ``height`` image."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return (boxes[:, 0] <= margin) | (boxes[:, 2] >= width - margin) | (boxes[:, 3] >= height - margin)


def box_features(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """The MLP's inputs (N, 4) float32: x0 / W, y0 / H, (x1 - x0) / W, (y1 - y0) / H."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scale = np.array([width, height, width, height], dtype=np.float64)
    wh = np.column_stack([boxes[:, 0], boxes[:, 1], boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]])
    return (wh / scale).astype(np.float32)


def geometric_position(boxes: np.ndarray, ground: GroundPlane) -> tuple[np.ndarray, np.ndarray]:
    """The mathematical solution: floor points (N, 2) [x forward, y left] in metres of the boxes'
    bottom-centres, and a mask of the valid ones (contact below the horizon, not cut by the
    border). ``ground``'s camera must have the image size the boxes are measured in."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    cam = ground.camera
    # pixel_to_floor takes pixel-centre indices: the continuous point (u, v) is index (u - 0.5, v - 0.5)
    u = (boxes[:, 0] + boxes[:, 2]) / 2.0 - 0.5
    v = boxes[:, 3] - 0.5
    x, y, below = ground.pixel_to_floor(u, v)
    valid = below & ~cut_by_border(boxes, cam.width_px, cam.height_px)
    out = np.column_stack([x, y])
    out[~valid] = np.nan
    return out, valid


@dataclass(frozen=True)
class PositionModel:
    """Paper 002's MLP through onnxruntime: boxes in, floor points (metres, robot frame) out."""

    model: OnnxModel

    @classmethod
    def load(cls, path: str | Path, *, threads: int = 1) -> PositionModel:
        model = OnnxModel(path, threads=threads)
        spec = model.input
        if len(spec.shape) != 2 or spec.shape[1] != 4 or len(model.card.outputs) != 1 or model.card.outputs[0].shape[1:] != (2,):
            raise ModelError(
                f"{model.path}: a position model takes (batch, 4) box features and gives (batch, 2) floor points; "
                f"found input {list(spec.shape)}, outputs {[list(o.shape) for o in model.card.outputs]}"
            )
        return cls(model)

    def __call__(self, boxes: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Floor points (N, 2) of boxes (N, 4) in a ``width`` x ``height`` image and the mask of
        valid ones (not cut by the border; the others are NaN)."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        out = np.full((len(boxes), 2), np.nan)
        valid = ~cut_by_border(boxes, width, height)
        if valid.any():
            out[valid] = self.model.run(box_features(boxes[valid], width, height))[0]
        return out, valid

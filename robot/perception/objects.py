"""What stands in front of the robot, by class and floor position (papers 001 and 002).

One frame goes through three models in turn (docs/models.md): the one-stage detector
(:mod:`robot.perception.detector`) gives boxes and their classes; LeNet-5
(:mod:`robot.perception.classify`) classifies each box's crop, the second opinion of paper
001, whose "background" marks a box that is no obstacle; paper 002's MLP
(:mod:`robot.perception.position`) and, beside it, the mathematical solution (the box's
bottom centre through the pinhole camera onto the floor) give where each box stands. A box cut
by the image's left, right or bottom edge has no floor position (``None``): its contact with
the floor is not in view.

These are the inputs a tracker takes. Nothing steers on them: the stop rules stay with the
sonar and the DCT/DWT detection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.geometry import GroundPlane
from robot.perception.classify import BACKGROUND, ObstacleClassifier
from robot.perception.detector import Detector
from robot.perception.position import PositionModel, geometric_position
from robot.state import Frame

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class SeenObject:
    """One box of a frame: the detector's class and score, the classifier's class and
    probability for its crop, its floor point (x forward, y left, metres, robot frame) from
    the MLP and from the mathematical solution, and its speed across the line of sight from
    the optical flow when it was measured."""

    bbox: tuple[float, float, float, float]
    detector_label: str
    detector_score: float
    #: the classifier's class of the crop; :data:`BACKGROUND` when it sees no obstacle there
    label: str
    probability: float
    floor_m: Point | None
    floor_geometric_m: Point | None
    #: the object's own speed across the line of sight, m/s, positive to the left, from the
    #: optical flow since the task's previous frame (robot.perception.flow); None unmeasured
    flow_across_m_s: float | None = None

    @property
    def is_obstacle(self) -> bool:
        return self.label != BACKGROUND


@dataclass(frozen=True, slots=True)
class Objects:
    """Every box found in the frame taken at ``t``, the detector's best first."""

    t: float
    items: tuple[SeenObject, ...]


def _point(row: np.ndarray, valid: bool) -> Point | None:
    return (float(row[0]), float(row[1])) if valid else None


class ObjectFinder:
    """The detector, the classifier and the position MLP on one frame (thread-safe: the
    sessions are, and it keeps no state between frames)."""

    def __init__(self, detector: Detector, classifier: ObstacleClassifier, position: PositionModel,
                 ground: GroundPlane) -> None:
        self.detector = detector
        self.classifier = classifier
        self.position = position
        self.ground = ground

    @property
    def models(self) -> tuple[object, ...]:
        """The three onnxruntime models (for warming them up)."""
        return (self.detector.model, self.classifier.model, self.position.model)

    def find(self, frame: Frame) -> Objects:
        boxes, classes, scores = self.detector.detect_arrays(frame.bgr)
        if not len(boxes):
            return Objects(frame.t, ())
        h, w = frame.bgr.shape[:2]
        seen = self.classifier.classify(frame, boxes.tolist())
        mlp, mlp_ok = self.position(boxes, w, h)
        geo, geo_ok = geometric_position(boxes.astype(np.float64), self.ground)
        items = tuple(
            SeenObject(
                tuple(float(v) for v in boxes[i]),  # type: ignore[arg-type]
                self.detector.classes[int(classes[i])], float(scores[i]),
                seen[i].label, seen[i].probability,
                _point(mlp[i], bool(mlp_ok[i])), _point(geo[i], bool(geo_ok[i])),
            )
            for i in range(len(boxes))
        )
        return Objects(frame.t, items)

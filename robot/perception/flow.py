"""The motion of a boxed object across the line of sight, from sparse optical flow left over
after the robot's own motion (paper 001's moving-object cue; DESIGN section 6).

Between the objects task's previous frame and the current one (0.2 s apart at 5 Hz), corners
(``cv2.goodFeaturesToTrack``) on the floor and inside each box are tracked back to the previous
frame with pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``, all corners in one call) and
forward again; a corner that does not come back within :data:`FB_MAX_PX` is dropped.

1. **The robot's turn, from the floor.** The odometry is dead-reckoned from the commands: an
   untrimmed motor pair, or a turn it gets wrong by a few per cent, is at 3 m a tenth of a metre
   per second of flow. A floor corner's previous position follows exactly from the robot's
   motion (the floor homography, :func:`robot.perception.motion.floor_homography`), so the turn
   is the one, within :data:`TURN_SEARCH_RAD` of the odometry's, whose homography puts the floor
   corners' columns best (the median column error, refined by a parabola).
2. **Each box's speed.** Where a box's corner would have been in the previous frame had the
   object stood still follows from that motion and the object's distance: the corner's ray
   meets the upright plane through the box's floor point, square to the line of sight, and that
   point, moved by the robot's motion, is projected into the previous frame. What is left, the
   median of the measured minus the predicted column over the corners, is the object's own
   motion across the line of sight, turned into metres per second by the column's rate of
   change per metre at that distance.

Only the motion across the line of sight is measured: along it a monocular camera sees the
object's change of size, which the box's floor point already gives the tracker. A speed is
positive to the left as the camera looks (the robot frame's +y for an object straight ahead).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from robot.geometry import GroundPlane
from robot.perception.motion import PlanarMotion, floor_to_image
from robot.perception.objects import Objects, SeenObject
from robot.state import Frame

Point = tuple[float, float]
Box = Sequence[float]

#: a corner tracked back and forth must land within this many pixels of where it started
FB_MAX_PX = 1.0
#: corners per box: at most, and fewest that make a measurement
BOX_CORNERS = 30
MIN_BOX_CORNERS = 5
#: floor corners for the turn: at most, fewest that measure it, and how far below the horizon
#: they start (the horizon's own rows hold the walls' feet)
FLOOR_CORNERS = 80
MIN_FLOOR_CORNERS = 12
FLOOR_BELOW_HORIZON_PX = 12
#: how far from the odometry's turn the search goes, and its steps (0.2 s at 1 rad/s of error)
TURN_SEARCH_RAD = 0.2
TURN_STEPS = 81
#: Lucas-Kanade window and pyramid depth (0.2 s of a walker at 1 m is about 30 px)
LK_WINDOW = (11, 11)
LK_LEVELS = 3


@dataclass(frozen=True, slots=True)
class FlowMeasurement:
    """What one frame pair gives: the robot's motion (its turn measured on the floor when
    ``turn_measured``, else the odometry's as given) and each box's speed across the line of
    sight (m/s, positive to the left; ``None`` unmeasured)."""

    motion: PlanarMotion
    turn_measured: bool
    speeds: tuple[float | None, ...]


def _corners(gray: np.ndarray, x0: int, y0: int, x1: int, y1: int, most: int, spacing: float,
             mask: np.ndarray | None = None) -> np.ndarray:
    """Corners of the region (x0..x1, y0..y1) of ``gray`` in full-image pixels, (N, 2) float32."""
    if x1 - x0 < 4 or y1 - y0 < 4:
        return np.empty((0, 2), np.float32)
    found = cv2.goodFeaturesToTrack(gray[y0:y1, x0:x1], most, 0.01, spacing,
                                    mask=None if mask is None else mask[y0:y1, x0:x1])
    if found is None:
        return np.empty((0, 2), np.float32)
    return found.reshape(-1, 2) + np.array([x0, y0], np.float32)


class BoxFlow:
    """Measures the robot's turn and each box's speed across the line of sight between two
    frames (see the module's docstring). Stateless: the caller keeps the previous frame."""

    def __init__(self, ground: GroundPlane) -> None:
        self.ground = ground
        self._f = floor_to_image(ground)
        self._f_inv = np.linalg.inv(self._f)

    def annotate(self, objects: Objects, previous: Frame, frame: Frame, motion: PlanarMotion,
                 point_of: Callable[[SeenObject], Point | None]) -> tuple[Objects, FlowMeasurement]:
        """``objects`` (found on ``frame``) with each box's ``flow_across_m_s`` measured against
        ``previous``, the robot having made ``motion`` in between by its odometry; ``point_of``
        gives the floor point a box's distance is taken from. Also the measurement itself
        (the motion with its turn measured on the floor)."""
        if frame.t <= previous.t:
            return objects, FlowMeasurement(motion, False, (None,) * len(objects.items))
        result = self.measure(previous.gray, frame.gray, frame.t - previous.t, motion,
                              [item.bbox for item in objects.items], [point_of(item) for item in objects.items])
        items = tuple(dataclasses.replace(item, flow_across_m_s=speed)
                      for item, speed in zip(objects.items, result.speeds, strict=True))
        return Objects(objects.t, items), result

    def measure(self, previous_gray: np.ndarray, gray: np.ndarray, dt_s: float, motion: PlanarMotion,
                boxes: Sequence[Box], floor_points: Sequence[Point | None]) -> FlowMeasurement:
        """The turn and the speeds for boxes (x0, y0, x1, y1) of the current frame with their
        floor points (robot frame; the box's distance). ``motion`` is the odometry's motion from
        the previous frame to this one, in the previous frame's robot frame; ``dt_s`` the time
        between them."""
        if dt_s <= 0:
            raise ValueError(f"BoxFlow.measure: dt_s must be > 0; got {dt_s}")
        h, w = gray.shape
        # corners: the floor outside the boxes, then each box's middle (its edges hold the
        # background behind the object)
        mask = np.full_like(gray, 255)
        for x0, y0, x1, y1 in boxes:
            mask[max(0, int(y0) - 4):int(y1) + 4, max(0, int(x0) - 4):int(x1) + 4] = 0
        top = int(min(h, max(0.0, self.ground.horizon_v() + FLOOR_BELOW_HORIZON_PX)))
        # the floor's corners are found at half resolution (a quarter of the cost; Lucas-Kanade
        # then tracks them at full resolution)
        half = cv2.pyrDown(gray)
        groups = [_corners(half, 0, top // 2, half.shape[1], half.shape[0], FLOOR_CORNERS, 4.0, mask[::2, ::2]) * 2.0]
        for (x0, y0, x1, y1), floor in zip(boxes, floor_points, strict=True):
            if floor is None:
                groups.append(np.empty((0, 2), np.float32))
                continue
            mx, my = int(x1 - x0) // 8, int(y1 - y0) // 8
            groups.append(_corners(gray, max(0, int(x0) + mx), max(0, int(y0) + my), min(w, int(x1) - mx),
                                   min(h, int(y1) - my), BOX_CORNERS, 3.0))
        corners = np.concatenate(groups).astype(np.float32)
        speeds: list[float | None] = [None] * len(boxes)
        if not len(corners):
            return FlowMeasurement(motion, False, tuple(speeds))
        then, good = self._back(previous_gray, gray, corners)
        bounds = np.cumsum([0, *map(len, groups)])
        floor_now, floor_then = corners[: bounds[1]][good[: bounds[1]]], then[: bounds[1]][good[: bounds[1]]]
        turned = self._turn(floor_now, floor_then, motion)
        if turned is not None:
            motion = turned
        for i, floor in enumerate(floor_points):
            keep = good[bounds[i + 1]:bounds[i + 2]]
            if floor is None or int(keep.sum()) < MIN_BOX_CORNERS:
                continue
            speeds[i] = self._speed(corners[bounds[i + 1]:bounds[i + 2]][keep], then[bounds[i + 1]:bounds[i + 2]][keep],
                                    floor, motion, dt_s)
        return FlowMeasurement(motion, turned is not None, tuple(speeds))

    def _back(self, previous_gray: np.ndarray, gray: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corners of ``gray`` tracked back into ``previous_gray`` (N, 2) and which of them came
        forward again to within ``FB_MAX_PX``."""
        pts = corners.reshape(-1, 1, 2)
        back, ok, _err = cv2.calcOpticalFlowPyrLK(gray, previous_gray, pts, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS)
        again, ok2, _err2 = cv2.calcOpticalFlowPyrLK(previous_gray, gray, back, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS)
        good = (ok.reshape(-1) == 1) & (ok2.reshape(-1) == 1) & (
            np.linalg.norm((again - pts).reshape(-1, 2), axis=1) <= FB_MAX_PX)
        return back.reshape(-1, 2), good

    def _turn(self, now: np.ndarray, then: np.ndarray, motion: PlanarMotion) -> PlanarMotion | None:
        """The motion with the turn whose floor homography fits the floor corners' columns
        best; ``None`` with too few corners or the best turn at the edge of the search."""
        if len(now) < MIN_FLOOR_CORNERS:
            return None
        turns = motion.dtheta_rad + np.linspace(-TURN_SEARCH_RAD, TURN_SEARCH_RAD, TURN_STEPS)
        c, s = np.cos(turns), np.sin(turns)
        m = np.zeros((len(turns), 3, 3))
        m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = c, -s, motion.dx_m
        m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = s, c, motion.dy_m
        m[:, 2, 2] = 1.0
        hom = self._f @ m @ self._f_inv  # (T, 3, 3): current pixel -> previous pixel
        p = np.einsum("tij,nj->tni", hom, np.column_stack([now, np.ones(len(now))]))
        cost = np.median(np.abs(p[..., 0] / p[..., 2] - then[None, :, 0]), axis=1)
        k = int(np.argmin(cost))
        if k in (0, len(turns) - 1):
            return None
        best = float(turns[k])
        a, b, c2 = cost[k - 1], cost[k], cost[k + 1]
        if a - 2 * b + c2 > 1e-12:
            best += 0.5 * float(a - c2) / float(a - 2 * b + c2) * float(turns[1] - turns[0])
        return PlanarMotion(motion.dx_m, motion.dy_m, best)

    def _speed(self, now: np.ndarray, then: np.ndarray, floor: Point, motion: PlanarMotion, dt_s: float) -> float | None:
        ground = self.ground
        cam_x = ground.x_offset_m
        sight = np.array([floor[0] - cam_x, floor[1]])
        distance = float(np.hypot(*sight))
        if distance < 1e-3:
            return None
        sight /= distance
        # each corner on the upright plane through the floor point, square to the line of sight
        rays = np.column_stack(ground.rays(now[:, 0].astype(np.float64), now[:, 1].astype(np.float64)))
        along = rays[:, 0] * sight[0] + rays[:, 1] * sight[1]
        if np.any(along <= 1e-6):
            return None
        points = np.array([cam_x, 0.0, ground.height_m]) + (distance / along)[:, None] * rays
        # where they stood in the previous robot frame had they not moved, and where they
        # stood had they moved 1 cm to the left
        c, s = math.cos(motion.dtheta_rad), math.sin(motion.dtheta_rad)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        before = points @ rot.T + np.array([motion.dx_m, motion.dy_m, 0.0])
        left = rot @ np.array([-sight[1], sight[0], 0.0])
        predicted = self._columns(before)
        per_cm = self._columns(before - 0.01 * left) - predicted
        residual = (then[:, 0] - predicted) / per_cm * 0.01
        residual = residual[np.isfinite(residual)]
        if len(residual) < MIN_BOX_CORNERS:
            return None
        return float(np.median(residual)) / dt_s

    def _columns(self, points: np.ndarray) -> np.ndarray:
        """Image columns of robot-frame points (N, 3); NaN behind the camera."""
        return self.ground.points_to_pixels(points[:, 0], points[:, 1], points[:, 2])[0]

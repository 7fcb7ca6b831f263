"""Distance to a detected obstacle from the camera, and its fusion with the sonar.

Paper 000, eqs 14-20. The paper places the camera at O, the centre of the bottom image row,
takes the obstacle's contact point Q and a second point P, and gives

* eq 18: |OQ| = sqrt((O_x - Q_x)^2 + (O_y - Q_y)^2) (pixels),
* eq 17: b = (P . Q) / (|P| |Q|) (the cosine of the angle between P and Q, called b),
* eq 16: h_i = sqrt((sin(b) * |OQ|)^2),
* eq 19: width w = |OQ| * h / 100, with eq 20 |PQ| the distance between P and Q,
* eq 15: h_s = f_s - f_f from the sonar's echo times, and eq 14: h = mean(h_s, h_i).

As printed, h_i is in pixels and mixes an angle's cosine into a sine; it cannot be a distance
on the floor. :func:`camera_distance_literal` implements it as printed (for comparison only).
The robot uses the reading that gives metres: the contact point is where the obstacle meets
the floor, so the calibrated camera's ground-plane geometry (height, pitch, intrinsics) turns
it into a floor point (:func:`obstacle_on_floor`), whose distance and the mask's bottom width
give the obstacle's distance and width. Eq 14's "mean" becomes an inverse-variance weighted
mean of the two distances when both are valid and agree (:func:`fuse_range`); when they
disagree the nearer one wins, since a missed obstacle is worse than a false stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.types import Range, RangeState
from robot.geometry import GroundPlane

#: one-sigma uncertainty of the contact point's image row (pixels): mask edge and blur
CONTACT_ROW_SIGMA_PX = 1.5


@dataclass(frozen=True, slots=True)
class FloorObstacle:
    """Where an image obstacle stands on the floor, in the robot frame (x ahead, y left)."""

    x_m: float
    y_m: float
    #: distance along the floor from the sonar's face (x_m minus the sonar's offset)
    distance_m: float
    width_m: float
    #: one-sigma uncertainty of ``distance_m``
    sigma_m: float


def obstacle_on_floor(
    ground: GroundPlane, contact_u: float, contact_v: float, left_u: float, right_u: float, *, sonar_x_m: float
) -> FloorObstacle | None:
    """The floor position, distance and width of an obstacle whose mask meets the floor at
    pixel (``contact_u``, ``contact_v``) and spans columns ``left_u`` .. ``right_u`` on that row.

    ``None`` when the contact row is at or above the horizon (no floor point there)."""
    u = np.array([contact_u, left_u, right_u], dtype=np.float64)
    v = np.full(3, contact_v, dtype=np.float64)
    x, y, below = ground.pixel_to_floor(u - 0.5, v - 0.5)
    if not bool(below[0]):
        return None
    # the row's sensitivity: d(distance)/d(row) by finite difference, times the row's sigma
    x_next, _y, below_next = ground.pixel_to_floor(np.array([contact_u - 0.5]), np.array([contact_v + 0.5]))
    drow = abs(float(x[0]) - float(x_next[0])) if bool(below_next[0]) else 0.0
    width = float(math.hypot(x[2] - x[1], y[2] - y[1])) if bool(below[1]) and bool(below[2]) else 0.0
    return FloorObstacle(
        x_m=float(x[0]),
        y_m=float(y[0]),
        distance_m=float(x[0]) - sonar_x_m,
        width_m=width,
        sigma_m=max(drow * CONTACT_ROW_SIGMA_PX, 0.005),
    )


def camera_distance_literal(o: tuple[float, float], p: tuple[float, float], q: tuple[float, float]) -> float:
    """Eqs 16-18 as printed: h_i = sqrt((sin(b) * |OQ|)^2), b = P.Q / (|P| |Q|). Pixels."""
    oq = math.hypot(o[0] - q[0], o[1] - q[1])
    norm = math.hypot(*p) * math.hypot(*q)
    b = (p[0] * q[0] + p[1] * q[1]) / norm if norm > 0 else 0.0
    return math.sqrt((math.sin(b) * oq) ** 2)


def width_literal(oq_px: float, h: float) -> float:
    """Eq 19 as printed: w = |OQ| * h / 100."""
    return oq_px * h / 100.0


@dataclass(frozen=True, slots=True)
class FusedRange:
    """The range ahead from the sonar and the camera together (eq 14, weighted).

    ``state`` follows the sonar's, except that a camera obstacle ahead makes a reading VALID
    even when the sonar heard no echo. ``sources`` names what contributed: "sonar", "camera".
    """

    t: float
    state: RangeState
    range_m: float | None
    sigma_m: float
    sources: tuple[str, ...]


def fuse_range(
    sonar: Range, camera_m: float | None, camera_sigma_m: float, camera_t: float | None, *, max_camera_age_s: float
) -> FusedRange:
    """Combine a sonar reading with the camera's nearest obstacle ahead (both from the sonar's face).

    * both valid and within 3 sigma of each other: inverse-variance weighted mean;
    * both valid but inconsistent: the nearer (a missed obstacle is worse than a false stop);
    * only one valid: that one; the camera never makes a FAILED sonar look healthy, and a
      camera value older than ``max_camera_age_s`` is ignored.
    """
    camera_ok = camera_m is not None and camera_t is not None and sonar.t - camera_t <= max_camera_age_s
    if sonar.state is RangeState.FAILED or sonar.state is RangeState.STALE:
        return FusedRange(sonar.t, sonar.state, None, 0.0, ("sonar",))
    if sonar.state is RangeState.VALID:
        assert sonar.range_m is not None
        if not camera_ok:
            return FusedRange(sonar.t, RangeState.VALID, sonar.range_m, sonar.sigma_m, ("sonar",))
        assert camera_m is not None
        s2 = max(sonar.sigma_m, 1e-3) ** 2
        c2 = max(camera_sigma_m, 1e-3) ** 2
        if abs(sonar.range_m - camera_m) <= 3.0 * math.sqrt(s2 + c2):
            value = (sonar.range_m / s2 + camera_m / c2) / (1 / s2 + 1 / c2)
            sigma = math.sqrt(1.0 / (1 / s2 + 1 / c2))
            return FusedRange(sonar.t, RangeState.VALID, value, sigma, ("sonar", "camera"))
        if camera_m < sonar.range_m:
            return FusedRange(sonar.t, RangeState.VALID, camera_m, camera_sigma_m, ("camera",))
        return FusedRange(sonar.t, RangeState.VALID, sonar.range_m, sonar.sigma_m, ("sonar",))
    # NO_ECHO: the camera's obstacle, if any, is the only distance there is
    if camera_ok:
        assert camera_m is not None
        return FusedRange(sonar.t, RangeState.VALID, camera_m, camera_sigma_m, ("camera",))
    return FusedRange(sonar.t, RangeState.NO_ECHO, None, 0.0, ("sonar",))

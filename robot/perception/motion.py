"""The robot's motion between two frames, and the floor-plane homography it induces.

A point on the floor seen by a camera at a known height and pitch moves between two frames
exactly as the robot's planar motion (dx, dy, dtheta) says: the images of the floor are
related by the homography ``H = F M F^-1``, with ``F`` the floor-to-image homography of the
calibrated camera and ``M`` the rigid motion on the floor. Warping the previous frame by it
aligns its floor with the current frame's; whatever does not lie on the floor (obstacles,
walls) does not align, and that is what the obstacle detector sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot.geometry import GroundPlane


@dataclass(frozen=True, slots=True)
class PlanarMotion:
    """Where the robot is now in the frame it had at the previous image: ``dx_m`` ahead,
    ``dy_m`` to the left, turned by ``dtheta_rad`` (counter-clockwise)."""

    dx_m: float
    dy_m: float
    dtheta_rad: float

    @classmethod
    def from_speeds(cls, linear_m_s: float, angular_rad_s: float, dt_s: float) -> PlanarMotion:
        """Constant-speed arc over ``dt_s`` (unicycle model)."""
        dtheta = angular_rad_s * dt_s
        if abs(dtheta) < 1e-9:
            return cls(linear_m_s * dt_s, 0.0, 0.0)
        radius = linear_m_s / angular_rad_s
        return cls(radius * math.sin(dtheta), radius * (1.0 - math.cos(dtheta)), dtheta)

    def matrix(self) -> np.ndarray:
        """3x3 homogeneous transform from the current robot frame to the previous one."""
        c, s = math.cos(self.dtheta_rad), math.sin(self.dtheta_rad)
        return np.array([[c, -s, self.dx_m], [s, c, self.dy_m], [0.0, 0.0, 1.0]])


def floor_to_image(ground: GroundPlane) -> np.ndarray:
    """3x3 homography from floor points (x ahead, y left, 1) in the robot frame to pixels (u, v, 1).

    Pixel centres are at integer coordinates (OpenCV's convention).
    """
    cam = ground.camera
    s, c = math.sin(math.radians(ground.pitch_deg)), math.cos(math.radians(ground.pitch_deg))
    # rows: the camera's right, down and forward axes in the robot frame
    r = np.array([[0.0, -1.0, 0.0], [-s, 0.0, -c], [c, 0.0, -s]])
    t = -r @ np.array([ground.x_offset_m, 0.0, ground.height_m])
    k = np.array([[cam.fx, 0.0, cam.cx - 0.5], [0.0, cam.fy, cam.cy - 0.5], [0.0, 0.0, 1.0]])
    return k @ np.column_stack([r[:, 0], r[:, 1], t])


def floor_homography(ground: GroundPlane, motion: PlanarMotion) -> np.ndarray:
    """Homography taking a pixel of the current frame to where the same floor point was in the
    previous frame (use with ``cv2.warpPerspective(previous, H, ..., WARP_INVERSE_MAP)``)."""
    f = floor_to_image(ground)
    return f @ motion.matrix() @ np.linalg.inv(f)


def compose(pose: tuple[float, float, float], motion: PlanarMotion) -> tuple[float, float, float]:
    """``pose`` (x, y, yaw) followed by ``motion`` (made in the frame of ``pose``)."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    return (x + c * motion.dx_m - s * motion.dy_m, y + s * motion.dx_m + c * motion.dy_m, th + motion.dtheta_rad)


class Odometry:
    """Dead reckoning from the commanded speeds, with the motors' response lag.

    The firmware has no wheel encoders; what it knows is what it commanded. The wheels follow
    a command with a first-order lag (``lag_s``, from the motor calibration), so the speed used
    here is the command filtered the same way. Poses are kept for ``history_s`` so the motion
    between two frame times can be looked up.
    """

    def __init__(self, *, lag_s: float, history_s: float = 2.0) -> None:
        self.lag_s = lag_s
        self.history_s = history_s
        self._t: float | None = None
        #: the time of the first command: the robot stood at the start pose until then
        self.start_t: float | None = None
        self._v = 0.0
        self._w = 0.0
        self._pose = (0.0, 0.0, 0.0)
        self._cmd = (0.0, 0.0)
        self._log: list[tuple[float, float, float, float, float]] = []  # t, x, y, theta, |speed|

    @property
    def pose(self) -> tuple[float, float, float]:
        """Dead-reckoned (x, y, yaw) since the start, metres and radians, at the last advance."""
        return self._pose

    def advance(self, t: float, linear_m_s: float, angular_rad_s: float) -> None:
        """The command ``(linear_m_s, angular_rad_s)`` applies from ``t`` on."""
        if self.start_t is None:
            self.start_t = t
        if self._t is not None and t > self._t:
            dt = t - self._t
            # first-order lag towards the command in force since self._t: the exact speed at
            # the end, and the exact mean speed over the interval (which moves the robot)
            decay = math.exp(-dt / self.lag_s) if self.lag_s > 0 else 0.0
            mean_factor = (self.lag_s / dt) * (1.0 - decay) if self.lag_s > 0 else 0.0
            cv, cw = self._cmd
            v = cv + (self._v - cv) * mean_factor
            w = cw + (self._w - cw) * mean_factor
            self._pose = compose(self._pose, PlanarMotion.from_speeds(v, w, dt))
            self._v = cv + (self._v - cv) * decay
            self._w = cw + (self._w - cw) * decay
        if self._t is None or t >= self._t:
            self._t = t
            self._cmd = (linear_m_s, angular_rad_s)
            # the speed now, and the command from now on (either may be the larger one)
            self._log.append((t, *self._pose, max(abs(self._v) + abs(self._w) * 0.1, abs(linear_m_s) + abs(angular_rad_s) * 0.1)))
            while self._log and self._log[0][0] < t - self.history_s:
                self._log.pop(0)

    def pose_at(self, t: float) -> tuple[float, float, float] | None:
        """Interpolated pose at ``t`` (``None`` outside the kept history)."""
        log = self._log
        if not log or t < log[0][0]:
            return None
        for (t0, x0, y0, th0, _s0), (t1, x1, y1, th1, _s1) in zip(log, log[1:], strict=False):
            if t0 <= t <= t1:
                f = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
                return (x0 + f * (x1 - x0), y0 + f * (y1 - y0), th0 + f * (th1 - th0))
        # after the last command: extrapolate at the current speed
        t_last, x, y, th, _s = log[-1]
        return compose((x, y, th), PlanarMotion.from_speeds(self._v, self._w, t - t_last))

    def speed_at(self, t: float) -> tuple[float, float]:
        """(linear, angular) speed at ``t`` >= the last command, following the lag."""
        if self._t is None:
            return (0.0, 0.0)
        decay = math.exp(-max(0.0, t - self._t) / self.lag_s) if self.lag_s > 0 else 0.0
        cv, cw = self._cmd
        return (cv + (self._v - cv) * decay, cw + (self._w - cw) * decay)

    def moving_between(self, t0: float, t1: float, *, speed_m_s: float, arm_m: float = 0.1) -> bool:
        """Whether the (lagged) speed exceeded ``speed_m_s`` between ``t0`` and ``t1``; a turn
        counts by the speed of a point ``arm_m`` from the axle."""
        def fast(v: float, w: float) -> bool:
            return abs(v) > speed_m_s or abs(w) * arm_m > speed_m_s

        if fast(*self.speed_at(t1)):
            return True
        return any(t0 <= entry[0] <= t1 and entry[4] > speed_m_s for entry in self._log)

    def motion_between(self, t0: float, t1: float) -> PlanarMotion | None:
        """The robot's motion from ``t0`` to ``t1`` in its frame at ``t0``."""
        a, b = self.pose_at(t0), self.pose_at(t1)
        if a is None or b is None:
            return None
        c, s = math.cos(a[2]), math.sin(a[2])
        dx, dy = b[0] - a[0], b[1] - a[1]
        return PlanarMotion(c * dx + s * dy, -s * dx + c * dy, b[2] - a[2])

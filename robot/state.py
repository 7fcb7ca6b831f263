"""The values that cross task boundaries: small frozen dataclasses with measurement timestamps.

Tasks publish the latest value on the :class:`Board`; consumers read the latest and check its
age. Times are loop seconds (monotonic on the robot, virtual in simulation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivers.types import Frame, Range, RangeState, WheelCommand

__all__ = [
    "Board",
    "Command",
    "Frame",
    "PathEstimate",
    "Range",
    "RangeState",
    "SafetyVerdict",
    "WheelCommand",
]


@dataclass(frozen=True, slots=True)
class PathEstimate:
    """Where the tape is, from one frame, on the floor in the robot frame (x ahead, y left).

    ``t`` is the timestamp of the frame it came from. When ``found``, ``target_x_m`` /
    ``target_y_m`` is the look-ahead point on the tape and ``curvature_1_m`` the pure-pursuit
    curvature to reach it; ``visible_m`` is how far ahead the tape is seen.
    """

    t: float
    found: bool
    pixels: int = 0
    target_x_m: float = 0.0
    target_y_m: float = 0.0
    curvature_1_m: float = 0.0
    visible_m: float = 0.0
    #: the frame was not usable at all (black, covered)
    frame_ok: bool = True


@dataclass(frozen=True, slots=True)
class Command:
    """A motion command chosen by the arbiter at ``t``.

    ``source`` is the arbiter level that won ("safety", "evasion", "path", "plan", "idle");
    ``reason`` says why (a safety rule's name, or the behaviour); ``input_t`` is the
    timestamp of the frame the command was computed from, if any.
    """

    t: float
    linear_m_s: float
    angular_rad_s: float
    source: str
    reason: str
    input_t: float | None = None

    @property
    def is_stop(self) -> bool:
        return self.linear_m_s == 0.0 and self.angular_rad_s == 0.0


@dataclass(frozen=True, slots=True)
class SafetyVerdict:
    """The safety layer's decision at ``t``: ``reasons`` is empty when motion is allowed."""

    t: float
    reasons: tuple[str, ...] = ()
    #: speed cap from the range ahead (m/s), ``None`` for no cap
    speed_cap_m_s: float | None = None

    @property
    def stop(self) -> bool:
        return bool(self.reasons)


@dataclass
class Board:
    """The latest value of each kind. Written and read on the loop thread only."""

    frame: Frame | None = None
    range: Range | None = None
    path: PathEstimate | None = None
    command: Command | None = None
    wheels: WheelCommand | None = None
    verdict: SafetyVerdict | None = None
    #: the last VALID range reading
    last_valid_range: Range | None = None
    #: the obstacle detector's latest result (robot.perception.obstacles.Obstacles)
    obstacles: Any = None
    #: the sonar reading fused with the camera's nearest obstacle ahead (eq 14)
    fused: Any = None
    #: the room classifier's latest estimate (robot.perception.place.PlaceEstimate)
    place: Any = None
    #: the detector, classifier and position MLP's latest result (robot.perception.objects.Objects)
    objects: Any = None
    #: the tracker's tracks after the latest objects (robot.perception.tracking.Tracks)
    tracks: Any = None
    #: the localization's latest belief (robot.perception.localize.PoseEstimate)
    pose: Any = None
    #: distance travelled (integrated commanded speed) since the start
    odometry_m: float = 0.0
    #: ``odometry_m`` when ``last_valid_range`` arrived
    last_valid_odometry_m: float = 0.0

"""The measurements drivers produce and the commands they take.

Every value carries the timestamp of the measurement it came from, in seconds on the
clock of the event loop that owns the driver (``time.monotonic()`` on the robot, the
virtual clock in simulation). Values are frozen; arrays inside them are read-only.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

#: HC-SR04 limits (datasheet): 2 cm to 4 m, at most one ping per 60 ms.
SONAR_MIN_RANGE_M = 0.02
SONAR_MAX_RANGE_M = 4.0
SONAR_MIN_PERIOD_S = 0.060
#: speed of sound in air at 20 degrees C
SPEED_OF_SOUND_M_S = 343.0


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@dataclass(frozen=True, slots=True, eq=False)
class Frame:
    """One camera frame.

    ``t`` is the sensor timestamp (start of exposure) in seconds; ``seq`` counts frames
    delivered by the driver; ``bgr`` is (H, W, 3) uint8 in OpenCV's B, G, R order and
    ``gray`` is the (H, W) uint8 luma plane of the same frame.
    """

    t: float
    seq: int
    bgr: np.ndarray
    gray: np.ndarray

    def __post_init__(self) -> None:
        if self.bgr.ndim != 3 or self.bgr.shape[2] != 3 or self.bgr.dtype != np.uint8:
            raise ValueError(f"Frame.bgr must be (H, W, 3) uint8; got {self.bgr.shape} {self.bgr.dtype}")
        if self.gray.shape != self.bgr.shape[:2] or self.gray.dtype != np.uint8:
            raise ValueError(
                f"Frame.gray must be {self.bgr.shape[:2]} uint8; got {self.gray.shape} {self.gray.dtype}"
            )
        _readonly(self.bgr)
        _readonly(self.gray)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.bgr.shape[1], self.bgr.shape[0]


class RangeState(enum.Enum):
    """What a range reading means. Only ``VALID`` carries a distance.

    ``NO_ECHO`` means nothing within range *or* a failed ping: never "clear".
    ``STALE`` is given by consumers to a reading older than they accept.
    ``FAILED`` means the sensor did not answer at all (no echo pulse started).
    """

    VALID = "valid"
    NO_ECHO = "no_echo"
    STALE = "stale"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class Range:
    """One range reading: ``t`` is the time of the ping, ``range_m`` is set only when VALID."""

    t: float
    state: RangeState
    range_m: float | None = None
    #: one-sigma uncertainty of ``range_m`` in metres
    sigma_m: float = 0.0

    def __post_init__(self) -> None:
        if self.state is RangeState.VALID:
            if self.range_m is None or not (self.range_m >= 0.0):
                raise ValueError(f"a VALID Range needs range_m >= 0; got {self.range_m!r}")
        elif self.range_m is not None:
            raise ValueError(f"a {self.state.name} Range carries no range_m; got {self.range_m!r}")

    def age(self, now: float) -> float:
        return now - self.t


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """Normalised wheel drive in [-1, 1] per side (duty, sign is direction), as sent at ``t``."""

    t: float
    left: float
    right: float

    def __post_init__(self) -> None:
        for name, value in (("left", self.left), ("right", self.right)):
            if not (-1.0 <= value <= 1.0):
                raise ValueError(f"WheelCommand.{name} must be in [-1, 1]; got {value!r}")

    @property
    def is_stop(self) -> bool:
        return self.left == 0.0 and self.right == 0.0

"""The protocols every driver kind implements. The loop sees only these.

All methods are called from the thread that runs the event loop. A driver whose hardware
library calls back on its own thread hands the data to the loop with
``loop.call_soon_threadsafe``; fakes are driven by the loop itself (timers on the loop's
clock), never by threads of their own, so virtual time sees everything they do.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from drivers.types import Frame, Range, WheelCommand


@runtime_checkable
class Camera(Protocol):
    """Delivers frames to the running event loop after :meth:`start`."""

    #: (width, height) of delivered frames
    size: tuple[int, int]
    #: nominal time between frames, seconds
    frame_period_s: float

    def start(self) -> None:
        """Start streaming; must be called from inside the running event loop."""

    def latest(self) -> Frame | None:
        """The newest frame delivered so far (``None`` before the first). Never blocks."""

    async def wait_frame(self, after_seq: int, timeout_s: float) -> Frame | None:
        """The first frame with ``seq > after_seq``, or ``None`` after ``timeout_s``."""

    def close(self) -> None:
        """Stop streaming and release the device; safe to call twice."""


@runtime_checkable
class RangeSensor(Protocol):
    """An ultrasonic ranger pinged by the loop."""

    #: shortest allowed time between pings, seconds
    min_period_s: float

    async def measure(self) -> Range:
        """Fire one ping and return its reading (bounded wait, never raises for a lost echo)."""

    def close(self) -> None:
        """Release the pins; safe to call twice."""


@runtime_checkable
class Motors(Protocol):
    """Differential drive, commanded with normalised wheel duties."""

    @property
    def link_ok(self) -> bool:
        """False once the driver knows its commands no longer reach the wheels."""

    def drive(self, command: WheelCommand) -> None:
        """Apply ``command`` now. Raises :class:`drivers.errors.MotorLinkLost` if the link is gone."""

    def stop(self) -> None:
        """Command both wheels to zero. Best effort: never raises a driver error."""

    def close(self) -> None:
        """Stop the motors first, then release; safe to call twice."""

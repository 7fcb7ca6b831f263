"""One flat error tree for the hardware boundary (after gpiozero's ``exc.py``).

Every error is also a builtin, so ``except ConnectionError`` and ``except MotorLinkLost``
both work. Errors carry their data as attributes. Warnings form a parallel tree for
"degraded but running" conditions.
"""

from __future__ import annotations


class DriverError(Exception):
    """Base of every error raised by a driver."""


class DriverClosed(DriverError, RuntimeError):
    """The driver was used after ``close()``."""


class DriverConfigError(DriverError, ValueError):
    """A driver was given a bad parameter; the message names it, the value and what is allowed."""

    def __init__(self, parameter: str, value: object, allowed: str) -> None:
        self.parameter = parameter
        self.value = value
        self.allowed = allowed
        super().__init__(f"`{parameter}` must be {allowed}; got {value!r}")


class CameraError(DriverError, OSError):
    """The camera failed to open, configure or deliver."""


class CameraUnavailable(CameraError):
    """The camera library or device is not present on this machine."""


class FrameFormatError(CameraError, ValueError):
    """A frame of the wrong shape, dtype or layout reached the camera driver."""


class SonarError(DriverError, OSError):
    """The range sensor failed to open."""


class MotorError(DriverError, OSError):
    """The motor driver failed."""


class MotorLinkLost(MotorError, ConnectionError):
    """The link to the motor controller is gone (port vanished, no acknowledgement in time)."""

    def __init__(self, message: str, *, port: str | None = None) -> None:
        self.port = port
        super().__init__(message)


class ProtocolError(MotorError, ValueError):
    """A malformed or out-of-range frame on the motor controller link."""


class DriverWarning(Warning):
    """Base of the warnings a driver emits while it keeps running."""


class MissedEcho(DriverWarning):
    """A sonar ping got no usable echo."""


class DroppedFrame(DriverWarning):
    """The camera skipped a frame."""

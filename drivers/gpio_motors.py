"""Differential drive through an H-bridge on GPIO pins, on gpiozero's ``Robot``.

Two kinds of bridge (see ``docs/wiring.md`` for which boards are which):

* ``kind="robot"``: two inputs per motor (L298N, L9110S, DRV8833, TB6612FNG): each side is
  a gpiozero ``Motor(forward, backward, enable=None)``; ``left``/``right`` are
  ``(forward, backward)`` or ``(forward, backward, enable)``.
* ``kind="phase_enable"``: a direction and a speed input per motor (DRV8835 in
  phase/enable mode, Cytron MDD10A, MC33926): each side is a gpiozero
  ``PhaseEnableMotor(phase, enable)``; ``left``/``right`` are ``(phase, enable)``.

Both are wrapped in one gpiozero ``Robot`` (gpiozero 2.x takes the two motor instances;
its ``PhaseEnableRobot`` is only a deprecated alias of that).

Safety: :meth:`GpioMotors.stop` drives *every* pin this driver owns low, including the
``enable`` pin of a ``Motor`` (gpiozero otherwise holds it high for the motor's lifetime)
and the ``phase`` pin, so a stopped bridge is off on two independent lines. A command
that fails validation stops the motors before the error is raised. :meth:`close` stops
first, then releases the pins.
"""

from __future__ import annotations

import logging
import math

from gpiozero import Motor, PhaseEnableMotor, Robot
from gpiozero.exc import GPIOZeroError

from drivers.errors import DriverClosed, DriverConfigError, MotorError
from drivers.types import WheelCommand

log = logging.getLogger(__name__)

#: the bridge kinds and the pins each side takes
KINDS = {
    "phase_enable": "(phase, enable)",
    "robot": "(forward, backward) or (forward, backward, enable)",
}
#: lgpio's software PWM (``tx_pwm``) accepts up to 10 kHz
MAX_FREQUENCY_HZ = 10_000.0


def _pin_ok(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | str) and value != ""


def _check_side(name: str, pins: object, kind: str) -> tuple:
    sizes = (2, 3) if kind == "robot" else (2,)
    if not isinstance(pins, tuple) or len(pins) not in sizes or not all(_pin_ok(p) for p in pins):
        raise DriverConfigError(name, pins, f"a tuple {KINDS[kind]} of GPIO numbers or pin names")
    return pins


def _check_wheel(name: str, value: object, pwm: bool) -> float:
    """A wheel duty in [-1, 1] (only -1, 0, 1 without PWM); anything else is refused."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"`command.{name}` must be a finite number in [-1, 1]; got {value!r}")
    if not -1.0 <= value <= 1.0:
        raise ValueError(f"`command.{name}` must be in [-1, 1]; got {value!r}")
    if not pwm and value not in (-1.0, 0.0, 1.0):
        raise ValueError(f"`command.{name}` must be one of -1, 0, 1 with pwm=False; got {value!r}")
    return float(value)


class GpioMotors:
    """Two DC motors on an H-bridge; implements :class:`drivers.base.Motors`.

    ``pin_factory`` defaults to gpiozero's ``Device.pin_factory``. ``frequency_hz`` sets
    the PWM frequency of the speed pins (gpiozero's default is 100 Hz); it needs
    ``pwm=True``. ``link_ok`` is True until :meth:`close`: a direct GPIO connection
    cannot be lost without the process knowing.
    """

    def __init__(
        self,
        left: tuple,
        right: tuple,
        *,
        kind: str = "robot",
        pwm: bool = True,
        pin_factory=None,
        frequency_hz: float | None = None,
    ) -> None:
        self._robot: Robot | None = None
        self._motors: tuple = ()
        self.last_command: WheelCommand | None = None

        if kind not in KINDS:
            choices = ", ".join(repr(k) for k in sorted(KINDS))
            raise DriverConfigError("kind", kind, f"one of {choices}")
        if not isinstance(pwm, bool):
            raise DriverConfigError("pwm", pwm, "True or False")
        left = _check_side("left", left, kind)
        right = _check_side("right", right, kind)
        if frequency_hz is not None:
            if not pwm:
                raise DriverConfigError("frequency_hz", frequency_hz, "None when pwm=False")
            if (isinstance(frequency_hz, bool) or not isinstance(frequency_hz, int | float)
                    or not 0 < frequency_hz <= MAX_FREQUENCY_HZ):
                raise DriverConfigError(
                    "frequency_hz", frequency_hz, f"None or a number in (0, {MAX_FREQUENCY_HZ:g}]"
                )
        seen: dict[object, str] = {}
        for side, pins in (("left", left), ("right", right)):
            for pin in pins:
                if pin in seen:
                    raise DriverConfigError(side, pins, f"pins not already used by `{seen[pin]}`")
                seen[pin] = side

        self.kind = kind
        self.pwm = pwm
        self.left_pins = left
        self.right_pins = right
        opened: list = []
        try:
            for pins in (left, right):
                if kind == "robot":
                    forward, backward, *enable = pins
                    motor = Motor(
                        forward, backward, enable=enable[0] if enable else None,
                        pwm=pwm, pin_factory=pin_factory,
                    )
                else:
                    phase, enable = pins
                    motor = PhaseEnableMotor(phase, enable, pwm=pwm, pin_factory=pin_factory)
                opened.append(motor)
            self._robot = Robot(opened[0], opened[1], pin_factory=pin_factory)
            self._motors = tuple(opened)
            if frequency_hz is not None:
                for device in self._speed_devices():
                    device.frequency = float(frequency_hz)
            self.stop()
        except GPIOZeroError as exc:
            self._close_partial(opened)
            raise MotorError(
                f"GPIO motors ({kind}) on left={left!r}, right={right!r} failed to open: {exc}"
            ) from exc
        except BaseException:
            self._close_partial(opened)
            raise

    def _close_partial(self, opened: list) -> None:
        robot, self._robot = self._robot, None
        self._motors = ()
        if robot is not None:
            robot.close()
            return
        for motor in opened:
            motor.close()

    def _speed_devices(self) -> list:
        """The PWM outputs that set the speed: forward/backward of a Motor, enable of a PhaseEnableMotor."""
        devices = []
        for motor in self._motors:
            if isinstance(motor, PhaseEnableMotor):
                devices.append(motor.enable_device)
            else:
                devices += [motor.forward_device, motor.backward_device]
        return devices

    @property
    def closed(self) -> bool:
        return self._robot is None

    @property
    def link_ok(self) -> bool:
        """True while open: commands to GPIO pins always reach the bridge."""
        return self._robot is not None

    def drive(self, command: WheelCommand) -> None:
        """Set both wheels from ``command`` (duties in [-1, 1], sign is direction).

        A value out of range (or not -1/0/1 with ``pwm=False``) stops the motors and raises
        ``ValueError``; :class:`DriverClosed` after :meth:`close`.
        """
        robot = self._robot
        if robot is None:
            raise DriverClosed(f"GPIO motors on left={self.left_pins!r} are closed")
        try:
            left = _check_wheel("left", command.left, self.pwm)
            right = _check_wheel("right", command.right, self.pwm)
        except (ValueError, AttributeError):
            self.stop()
            raise
        try:
            for motor, value in zip(self._motors, (left, right), strict=True):
                # a Motor's enable line is dropped by stop(): raise it again to drive
                enable = getattr(motor, "enable_device", None) if isinstance(motor, Motor) else None
                if enable is not None and value != 0.0:
                    enable.on()
            robot.value = (left, right)
        except (GPIOZeroError, OSError) as exc:
            self.stop()
            raise MotorError(f"GPIO motors on left={self.left_pins!r}: driving failed: {exc}") from exc
        self.last_command = command

    def stop(self) -> None:
        """Both wheels to zero (``Robot.stop()``), then every pin low. Logs failures, never raises."""
        robot = self._robot
        if robot is None:
            return
        try:
            robot.stop()
        except (GPIOZeroError, OSError):
            log.exception("Robot.stop() failed on left=%r, right=%r; driving each pin low",
                          self.left_pins, self.right_pins)
        for motor in self._motors:
            for device in motor:
                try:
                    device.off()
                except (GPIOZeroError, OSError):
                    log.exception("could not drive %r low", device)

    def close(self) -> None:
        """Stop the motors, then release the pins; safe to call twice."""
        robot = self._robot
        if robot is None:
            return
        try:
            self.stop()
        finally:
            self._robot = None
            self._motors = ()
            robot.close()

    def __enter__(self) -> GpioMotors:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return (
            f"<GpioMotors kind={getattr(self, 'kind', None)!r} left={getattr(self, 'left_pins', None)!r} "
            f"right={getattr(self, 'right_pins', None)!r} {state}>"
        )

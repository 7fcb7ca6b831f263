"""Contract tests for motor drivers, and the GPIO H-bridge driver's own behaviour on mock pins.

The ``check_*`` functions are what any :class:`drivers.base.Motors` must do; they run for
every backend in the ``motors_kind`` fixture. A backend comes as a :class:`MotorsRig`: a
way to make the driver and a way to read what the wheels are really being told, here
decoded from the states of gpiozero ``MockPWMPin`` pins (``MockFactory(pin_class=MockPWMPin)``,
as in gpiozero's own output-device tests).
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
from gpiozero import Device, DigitalOutputDevice
from gpiozero.exc import GPIOPinInUse
from gpiozero.pins.mock import MockFactory, MockPWMPin

from drivers.base import Motors
from drivers.errors import DriverClosed, DriverConfigError, MotorError
from drivers.gpio_motors import GpioMotors
from drivers.types import WheelCommand

#: (forward, backward, enable) per side for an L298N-style bridge
ROBOT_LEFT = ("GPIO17", "GPIO27", "GPIO12")
ROBOT_RIGHT = ("GPIO22", "GPIO25", "GPIO13")
#: (phase, enable) per side for a DRV8835-style bridge
PHASE_LEFT = ("GPIO5", "GPIO12")
PHASE_RIGHT = ("GPIO6", "GPIO13")


def command(left: float, right: float, t: float = 0.0) -> WheelCommand:
    return WheelCommand(t=t, left=left, right=right)


# -- the contract: what any Motors backend must do -------------------------------------------

@dataclass
class MotorsRig:
    """How to make a backend, and what its wheels are actually being driven with."""

    make: Callable[[], Motors]
    #: (left, right) duty the outputs command right now, sign is direction
    wheels: Callable[[], tuple[float, float]]
    #: (left, right) as they were when the backend started releasing its outputs
    wheels_at_release: Callable[[], tuple[float, float] | None]


def check_starts_stopped(rig: MotorsRig) -> None:
    motors = rig.make()
    try:
        assert isinstance(motors, Motors)
        assert motors.link_ok
        assert rig.wheels() == (0.0, 0.0)
    finally:
        motors.close()


def check_drive_then_stop_gives_zero(rig: MotorsRig) -> None:
    motors = rig.make()
    try:
        motors.drive(command(0.5, -0.75))
        assert rig.wheels() == pytest.approx((0.5, -0.75))
        motors.stop()
        assert rig.wheels() == (0.0, 0.0)
        motors.drive(command(-1.0, 1.0))
        assert rig.wheels() == pytest.approx((-1.0, 1.0))
        motors.drive(command(0.0, 0.0))
        assert rig.wheels() == (0.0, 0.0)
    finally:
        motors.close()


def check_close_stops_first(rig: MotorsRig) -> None:
    motors = rig.make()
    motors.drive(command(0.6, 0.6))
    motors.close()
    assert rig.wheels_at_release() == (0.0, 0.0)
    assert not motors.link_ok


def check_close_twice(rig: MotorsRig) -> None:
    motors = rig.make()
    motors.close()
    motors.close()
    motors.stop()  # best effort, never raises
    with pytest.raises(DriverClosed):
        motors.drive(command(0.1, 0.1))


CONTRACT = (
    check_starts_stopped,
    check_drive_then_stop_gives_zero,
    check_close_stops_first,
    check_close_twice,
)


@pytest.fixture
def mock_factory():
    """A fresh ``MockFactory`` with PWM-capable pins, injected rather than set globally."""
    factory = MockFactory(pin_class=MockPWMPin)
    try:
        yield factory
    finally:
        factory.reset()
        factory.close()


@dataclass
class PinWatch:
    """Reads mock pins; records every pin's state when the first of them is released."""

    factory: MockFactory
    names: tuple[str, ...]
    at_release: dict[str, float] | None = None
    _originals: dict[str, Callable[[], None]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in self.names:
            pin = self.factory.pin(name)
            self._originals[name] = pin.close
            # an instance attribute shadows MockPin.close: gpiozero's GPIODevice.close()
            # calls pin.close() when it releases the pin
            pin.close = lambda name=name: self._released(name)

    def _released(self, name: str) -> None:
        if self.at_release is None:
            self.at_release = self.states()
        self._originals[name]()

    def states(self) -> dict[str, float]:
        return {name: float(self.factory.pin(name).state) for name in self.names}


def robot_wheels(states: dict[str, float], left=ROBOT_LEFT, right=ROBOT_RIGHT) -> tuple[float, float]:
    """Duty an L298N-style bridge applies: (forward - backward), gated by enable if wired."""

    def side(pins: tuple[str, ...]) -> float:
        duty = states[pins[0]] - states[pins[1]]
        return duty * states[pins[2]] if len(pins) == 3 else duty

    return side(left), side(right)


def phase_enable_wheels(states: dict[str, float]) -> tuple[float, float]:
    """Duty a phase/enable bridge applies: enable duty, reversed while phase is high."""

    def side(pins: tuple[str, str]) -> float:
        phase, enable = states[pins[0]], states[pins[1]]
        return -enable if phase else enable

    return side(PHASE_LEFT), side(PHASE_RIGHT)


def gpio_rig(factory: MockFactory, kind: str) -> MotorsRig:
    if kind == "gpio-robot-mock":
        watch = PinWatch(factory, ROBOT_LEFT + ROBOT_RIGHT)
        decode = robot_wheels

        def make() -> Motors:
            return GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, kind="robot", pin_factory=factory)
    else:
        watch = PinWatch(factory, PHASE_LEFT + PHASE_RIGHT)
        decode = phase_enable_wheels

        def make() -> Motors:
            return GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable", pin_factory=factory)

    def at_release() -> tuple[float, float] | None:
        return None if watch.at_release is None else decode(watch.at_release)

    return MotorsRig(make=make, wheels=lambda: decode(watch.states()), wheels_at_release=at_release)


# Another backend (the simulated wheels, a serial controller) adds its name here and a
# branch in `motors_rig` that reads its wheels.
@pytest.fixture(params=["gpio-robot-mock", "gpio-phase-enable-mock"])
def motors_kind(request) -> str:
    return request.param


@pytest.fixture
def motors_rig(motors_kind, mock_factory) -> MotorsRig:
    if motors_kind.startswith("gpio-"):
        return gpio_rig(mock_factory, motors_kind)
    raise AssertionError(f"no backend for motors_kind {motors_kind!r}")


@pytest.mark.parametrize("check", CONTRACT, ids=lambda check: check.__name__)
def test_motors_contract(motors_rig, check):
    check(motors_rig)


# -- GPIO H-bridge specifics -----------------------------------------------------------------

def pin_states(factory: MockFactory, names) -> dict[str, float]:
    return {name: float(factory.pin(name).state) for name in names}


def test_robot_duties_appear_on_the_right_pins(mock_factory):
    names = ROBOT_LEFT + ROBOT_RIGHT
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory) as motors:
        motors.drive(command(0.6, 0.6))  # forward
        assert pin_states(mock_factory, names) == {
            "GPIO17": 0.6, "GPIO27": 0.0, "GPIO12": 1.0,
            "GPIO22": 0.6, "GPIO25": 0.0, "GPIO13": 1.0,
        }
        motors.drive(command(-0.4, -0.4))  # backward
        assert pin_states(mock_factory, names) == {
            "GPIO17": 0.0, "GPIO27": 0.4, "GPIO12": 1.0,
            "GPIO22": 0.0, "GPIO25": 0.4, "GPIO13": 1.0,
        }
        motors.drive(command(0.5, -0.5))  # spin right
        assert pin_states(mock_factory, names) == {
            "GPIO17": 0.5, "GPIO27": 0.0, "GPIO12": 1.0,
            "GPIO22": 0.0, "GPIO25": 0.5, "GPIO13": 1.0,
        }
        motors.drive(command(0.3, 0.0))  # pivot on the right wheel
        states = pin_states(mock_factory, names)
        assert (states["GPIO17"], states["GPIO27"]) == (0.3, 0.0)
        assert (states["GPIO22"], states["GPIO25"]) == (0.0, 0.0)
        assert motors.last_command == command(0.3, 0.0)


def test_robot_without_enable_pins(mock_factory):
    left, right = ROBOT_LEFT[:2], ROBOT_RIGHT[:2]
    with GpioMotors(left, right, pin_factory=mock_factory) as motors:
        motors.drive(command(0.25, -1.0))
        assert robot_wheels(pin_states(mock_factory, left + right), left, right) == (0.25, -1.0)
        motors.stop()
        assert set(pin_states(mock_factory, left + right).values()) == {0.0}


def test_stop_drives_every_pin_low(mock_factory, motors_kind):
    names, make = (
        (ROBOT_LEFT + ROBOT_RIGHT, lambda: GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory))
        if motors_kind == "gpio-robot-mock" else
        (PHASE_LEFT + PHASE_RIGHT,
         lambda: GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable", pin_factory=mock_factory))
    )
    with make() as motors:
        assert set(pin_states(mock_factory, names).values()) == {0.0}  # low from the start
        motors.drive(command(-0.8, 0.9))
        assert set(pin_states(mock_factory, names).values()) != {0.0}
        motors.stop()
        # enable and phase lines too, not only the speed pins
        assert set(pin_states(mock_factory, names).values()) == {0.0}


def test_phase_enable_direction_and_duty(mock_factory):
    names = PHASE_LEFT + PHASE_RIGHT
    with GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable", pin_factory=mock_factory) as motors:
        motors.drive(command(0.7, 0.7))  # forward: phase low
        assert pin_states(mock_factory, names) == {
            "GPIO5": 0.0, "GPIO12": 0.7, "GPIO6": 0.0, "GPIO13": 0.7,
        }
        motors.drive(command(-0.2, -0.2))  # backward: phase high
        assert pin_states(mock_factory, names) == {
            "GPIO5": 1.0, "GPIO12": 0.2, "GPIO6": 1.0, "GPIO13": 0.2,
        }
        motors.drive(command(-0.5, 0.5))  # spin left
        assert pin_states(mock_factory, names) == {
            "GPIO5": 1.0, "GPIO12": 0.5, "GPIO6": 0.0, "GPIO13": 0.5,
        }


def test_frequency_applies_to_the_speed_pins(mock_factory):
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory, frequency_hz=1000):
        for name in ("GPIO17", "GPIO27", "GPIO22", "GPIO25"):
            assert mock_factory.pin(name).frequency == 1000.0
        for name in ("GPIO12", "GPIO13"):  # enable lines are plain on/off
            assert mock_factory.pin(name).frequency is None
    with GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable", pin_factory=mock_factory,
                    frequency_hz=2000):
        assert mock_factory.pin("GPIO12").frequency == mock_factory.pin("GPIO13").frequency == 2000.0
        assert mock_factory.pin("GPIO5").frequency is None


def test_without_pwm_only_full_or_zero(mock_factory):
    left, right = ROBOT_LEFT[:2], ROBOT_RIGHT[:2]
    with GpioMotors(left, right, pwm=False, pin_factory=mock_factory) as motors:
        motors.drive(command(1.0, -1.0))
        assert robot_wheels(pin_states(mock_factory, left + right), left, right) == (1.0, -1.0)
        with pytest.raises(ValueError, match=r"`command.left` must be one of -1, 0, 1 with pwm=False; got 0.5"):
            motors.drive(command(0.5, 1.0))
        # the refused command stopped the motors
        assert set(pin_states(mock_factory, left + right).values()) == {0.0}


def out_of_range(left: float, right: float) -> WheelCommand:
    """A WheelCommand whose frozen fields were forced past its own validation."""
    cmd = command(0.0, 0.0)
    object.__setattr__(cmd, "left", left)
    object.__setattr__(cmd, "right", right)
    return cmd


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (out_of_range(1.5, 0.0), r"`command.left` must be in \[-1, 1\]; got 1.5"),
        (out_of_range(0.0, -2.0), r"`command.right` must be in \[-1, 1\]; got -2.0"),
        (out_of_range(math.nan, 0.0), r"`command.left` must be a finite number in \[-1, 1\]; got nan"),
        (types.SimpleNamespace(t=0.0, left="0.5", right=0.0), r"`command.left` must be a finite number"),
    ],
)
def test_out_of_range_command_is_refused_and_stops(mock_factory, bad, match):
    names = ROBOT_LEFT + ROBOT_RIGHT
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory) as motors:
        motors.drive(command(0.9, 0.9))
        with pytest.raises(ValueError, match=match):
            motors.drive(bad)
        assert set(pin_states(mock_factory, names).values()) == {0.0}
        assert motors.link_ok  # refused, not broken: the next good command drives
        motors.drive(command(0.2, 0.2))
        assert robot_wheels(pin_states(mock_factory, names)) == (0.2, 0.2)


@pytest.mark.parametrize(
    ("kwargs", "parameter", "allowed"),
    [
        ({"kind": "tank"}, "kind", "one of 'phase_enable', 'robot'"),
        ({"left": ("GPIO17",)}, "left", "a tuple (forward, backward) or (forward, backward, enable)"),
        ({"left": ["GPIO17", "GPIO27"]}, "left", "a tuple"),
        ({"right": ("GPIO22", None)}, "right", "a tuple"),
        ({"kind": "phase_enable"}, "left", "a tuple (phase, enable)"),  # three pins given
        ({"right": ("GPIO17", "GPIO26")}, "right", "pins not already used by `left`"),
        ({"pwm": "yes"}, "pwm", "True or False"),
        ({"frequency_hz": 0}, "frequency_hz", "None or a number in (0, 10000]"),
        ({"frequency_hz": 50_000}, "frequency_hz", "None or a number in (0, 10000]"),
        ({"frequency_hz": 100, "pwm": False}, "frequency_hz", "None when pwm=False"),
    ],
)
def test_bad_parameters_are_named(mock_factory, kwargs, parameter, allowed):
    args = {"left": ROBOT_LEFT, "right": ROBOT_RIGHT, "pin_factory": mock_factory, **kwargs}
    with pytest.raises(DriverConfigError) as failure:
        GpioMotors(**args)
    assert failure.value.parameter == parameter
    assert str(failure.value).startswith(f"`{parameter}` must be {allowed}")
    assert str(failure.value).endswith(f"got {args[parameter]!r}")
    # nothing was opened
    with DigitalOutputDevice("GPIO17", pin_factory=mock_factory):
        pass


def test_constructor_failing_half_way_releases_what_it_opened(mock_factory):
    with DigitalOutputDevice("GPIO25", pin_factory=mock_factory):  # right backward is taken
        with pytest.raises(MotorError, match="failed to open") as failure:
            GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory)
        assert isinstance(failure.value.__cause__, GPIOPinInUse)
    # the left motor and the right forward pin it had opened are free again
    for name in ROBOT_LEFT + ROBOT_RIGHT:
        with DigitalOutputDevice(name, pin_factory=mock_factory):
            pass


def test_close_releases_the_pins(mock_factory):
    motors = GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory)
    with pytest.raises(MotorError):
        GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory)  # in use
    motors.close()
    assert motors.closed and not motors.link_ok
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_factory) as again:
        assert again.link_ok


def test_default_pin_factory_is_gpiozeros(mock_factory):
    saved = Device.pin_factory
    Device.pin_factory = mock_factory
    try:
        with GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable") as motors:
            motors.drive(command(0.4, -0.4))
            assert phase_enable_wheels(pin_states(mock_factory, PHASE_LEFT + PHASE_RIGHT)) == (0.4, -0.4)
    finally:
        Device.pin_factory = saved

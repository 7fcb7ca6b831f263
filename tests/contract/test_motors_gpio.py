"""The GPIO H-bridge motor driver's own behaviour on gpiozero mock pins.

What every Motors backend must do is checked in ``test_motors.py`` (this driver is its
``gpio-robot-mock`` and ``gpio-phase-enable-mock`` backends); here are the pin-level details
of :class:`drivers.gpio_motors.GpioMotors`, on ``MockFactory(pin_class=MockPWMPin)`` pins
as in gpiozero's own output-device tests.
"""

from __future__ import annotations

import math
import types

import pytest
from gpiozero import Device, DigitalOutputDevice
from gpiozero.exc import GPIOPinInUse
from gpiozero.pins.mock import MockFactory

from drivers.errors import DriverConfigError, MotorError
from drivers.gpio_motors import GpioMotors
from drivers.types import WheelCommand
from tests.contract.test_motors import (
    PHASE_LEFT,
    PHASE_RIGHT,
    ROBOT_LEFT,
    ROBOT_RIGHT,
    phase_enable_wheels,
    robot_wheels,
)


def command(left: float, right: float, t: float = 0.0) -> WheelCommand:
    return WheelCommand(t=t, left=left, right=right)


def pin_states(factory: MockFactory, names) -> dict[str, float]:
    return {name: float(factory.pin(name).state) for name in names}


def test_robot_duties_appear_on_the_right_pins(mock_pwm_factory):
    names = ROBOT_LEFT + ROBOT_RIGHT
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_pwm_factory) as motors:
        motors.drive(command(0.6, 0.6))  # forward
        assert pin_states(mock_pwm_factory, names) == {
            "GPIO17": 0.6, "GPIO27": 0.0, "GPIO12": 1.0,
            "GPIO22": 0.6, "GPIO25": 0.0, "GPIO13": 1.0,
        }
        motors.drive(command(-0.4, -0.4))  # backward
        assert pin_states(mock_pwm_factory, names) == {
            "GPIO17": 0.0, "GPIO27": 0.4, "GPIO12": 1.0,
            "GPIO22": 0.0, "GPIO25": 0.4, "GPIO13": 1.0,
        }
        motors.drive(command(0.5, -0.5))  # spin right
        assert pin_states(mock_pwm_factory, names) == {
            "GPIO17": 0.5, "GPIO27": 0.0, "GPIO12": 1.0,
            "GPIO22": 0.0, "GPIO25": 0.5, "GPIO13": 1.0,
        }
        motors.drive(command(0.3, 0.0))  # pivot on the right wheel
        states = pin_states(mock_pwm_factory, names)
        assert (states["GPIO17"], states["GPIO27"]) == (0.3, 0.0)
        assert (states["GPIO22"], states["GPIO25"]) == (0.0, 0.0)
        assert motors.last_command == command(0.3, 0.0)


def test_robot_without_enable_pins(mock_pwm_factory):
    left, right = ROBOT_LEFT[:2], ROBOT_RIGHT[:2]
    with GpioMotors(left, right, pin_factory=mock_pwm_factory) as motors:
        motors.drive(command(0.25, -1.0))
        assert robot_wheels(pin_states(mock_pwm_factory, left + right), left, right) == (0.25, -1.0)
        motors.stop()
        assert set(pin_states(mock_pwm_factory, left + right).values()) == {0.0}


@pytest.mark.parametrize("kind", ["robot", "phase_enable"])
def test_stop_drives_every_pin_low(mock_pwm_factory, kind):
    left, right = (ROBOT_LEFT, ROBOT_RIGHT) if kind == "robot" else (PHASE_LEFT, PHASE_RIGHT)
    names = left + right
    with GpioMotors(left, right, kind=kind, pin_factory=mock_pwm_factory) as motors:
        assert set(pin_states(mock_pwm_factory, names).values()) == {0.0}  # low from the start
        motors.drive(command(-0.8, 0.9))
        assert set(pin_states(mock_pwm_factory, names).values()) != {0.0}
        motors.stop()
        # enable and phase lines too, not only the speed pins
        assert set(pin_states(mock_pwm_factory, names).values()) == {0.0}


def test_phase_enable_direction_and_duty(mock_pwm_factory):
    names = PHASE_LEFT + PHASE_RIGHT
    with GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable", pin_factory=mock_pwm_factory) as motors:
        motors.drive(command(0.7, 0.7))  # forward: phase low
        assert pin_states(mock_pwm_factory, names) == {
            "GPIO5": 0.0, "GPIO12": 0.7, "GPIO6": 0.0, "GPIO13": 0.7,
        }
        motors.drive(command(-0.2, -0.2))  # backward: phase high
        assert pin_states(mock_pwm_factory, names) == {
            "GPIO5": 1.0, "GPIO12": 0.2, "GPIO6": 1.0, "GPIO13": 0.2,
        }
        motors.drive(command(-0.5, 0.5))  # spin left
        assert pin_states(mock_pwm_factory, names) == {
            "GPIO5": 1.0, "GPIO12": 0.5, "GPIO6": 0.0, "GPIO13": 0.5,
        }


def test_frequency_applies_to_the_speed_pins(mock_pwm_factory):
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_pwm_factory, frequency_hz=1000):
        for name in ("GPIO17", "GPIO27", "GPIO22", "GPIO25"):
            assert mock_pwm_factory.pin(name).frequency == 1000.0
        for name in ("GPIO12", "GPIO13"):  # enable lines are plain on/off
            assert mock_pwm_factory.pin(name).frequency is None
    with GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable", pin_factory=mock_pwm_factory,
                    frequency_hz=2000):
        assert mock_pwm_factory.pin("GPIO12").frequency == mock_pwm_factory.pin("GPIO13").frequency == 2000.0
        assert mock_pwm_factory.pin("GPIO5").frequency is None


def test_without_pwm_only_full_or_zero(mock_pwm_factory):
    left, right = ROBOT_LEFT[:2], ROBOT_RIGHT[:2]
    with GpioMotors(left, right, pwm=False, pin_factory=mock_pwm_factory) as motors:
        motors.drive(command(1.0, -1.0))
        assert robot_wheels(pin_states(mock_pwm_factory, left + right), left, right) == (1.0, -1.0)
        with pytest.raises(ValueError, match=r"`command.left` must be one of -1, 0, 1 with pwm=False; got 0.5"):
            motors.drive(command(0.5, 1.0))
        # the refused command stopped the motors
        assert set(pin_states(mock_pwm_factory, left + right).values()) == {0.0}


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
def test_out_of_range_command_is_refused_and_stops(mock_pwm_factory, bad, match):
    names = ROBOT_LEFT + ROBOT_RIGHT
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_pwm_factory) as motors:
        motors.drive(command(0.9, 0.9))
        with pytest.raises(ValueError, match=match):
            motors.drive(bad)
        assert set(pin_states(mock_pwm_factory, names).values()) == {0.0}
        assert motors.link_ok  # refused, not broken: the next good command drives
        motors.drive(command(0.2, 0.2))
        assert robot_wheels(pin_states(mock_pwm_factory, names)) == (0.2, 0.2)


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
def test_bad_parameters_are_named(mock_pwm_factory, kwargs, parameter, allowed):
    args = {"left": ROBOT_LEFT, "right": ROBOT_RIGHT, "pin_factory": mock_pwm_factory, **kwargs}
    with pytest.raises(DriverConfigError) as failure:
        GpioMotors(**args)
    assert failure.value.parameter == parameter
    assert str(failure.value).startswith(f"`{parameter}` must be {allowed}")
    assert str(failure.value).endswith(f"got {args[parameter]!r}")
    # nothing was opened
    with DigitalOutputDevice("GPIO17", pin_factory=mock_pwm_factory):
        pass


def test_constructor_failing_half_way_releases_what_it_opened(mock_pwm_factory):
    with DigitalOutputDevice("GPIO25", pin_factory=mock_pwm_factory):  # right backward is taken
        with pytest.raises(MotorError, match="failed to open") as failure:
            GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_pwm_factory)
        assert isinstance(failure.value.__cause__, GPIOPinInUse)
    # the left motor and the right forward pin it had opened are free again
    for name in ROBOT_LEFT + ROBOT_RIGHT:
        with DigitalOutputDevice(name, pin_factory=mock_pwm_factory):
            pass


def test_close_releases_the_pins(mock_pwm_factory):
    motors = GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_pwm_factory)
    with pytest.raises(MotorError):
        GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_pwm_factory)  # in use
    motors.close()
    assert motors.closed and not motors.link_ok
    with GpioMotors(ROBOT_LEFT, ROBOT_RIGHT, pin_factory=mock_pwm_factory) as again:
        assert again.link_ok


def test_default_pin_factory_is_gpiozeros(mock_pwm_factory):
    saved = Device.pin_factory
    Device.pin_factory = mock_pwm_factory
    try:
        with GpioMotors(PHASE_LEFT, PHASE_RIGHT, kind="phase_enable") as motors:
            motors.drive(command(0.4, -0.4))
            assert phase_enable_wheels(pin_states(mock_pwm_factory, PHASE_LEFT + PHASE_RIGHT)) == (0.4, -0.4)
    finally:
        Device.pin_factory = saved

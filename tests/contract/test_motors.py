"""The Motors contract: what every :class:`drivers.base.Motors` backend must do, run on each.

A backend comes as a rig (:class:`MotorsRig`): it makes the driver and shows what the
wheels are really being driven with, read on the far side of the driver:

``gpio-robot-mock``, ``gpio-phase-enable-mock``
    :class:`~drivers.gpio_motors.GpioMotors` on gpiozero ``MockPWMPin`` pins
    (``MockFactory(pin_class=MockPWMPin)``, as in gpiozero's own output-device tests); the
    wheels are decoded from the pin states.
``serial-pty``
    :class:`~drivers.serial_motors.SerialMotors` opening the slave of a pty pair whose
    master is :class:`~drivers.fake_controller.FakeMotorController`; the wheels are the
    duties the controller applied.
``sim``
    :class:`~drivers.sim.fakes.SimMotors` on a small :class:`~drivers.sim.engine.SimWorld`;
    the wheels are the world's wheel duty.

Every check is a coroutine run on a fresh loop (:func:`tests.contract.support.run`): real
time for the GPIO and serial rigs, the simulation's virtual-time loop for ``sim``. Checks
that need a link which can be lost run only on the rigs that have one (serial and sim);
GPIO pins have no link to lose.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
import serial
from gpiozero.pins.mock import MockFactory

from drivers.base import Motors
from drivers.errors import DriverClosed, MotorLinkLost
from drivers.fake_controller import FakeMotorController
from drivers.gpio_motors import GpioMotors
from drivers.serial_motors import SerialMotors
from drivers.sim.engine import SimWorld
from drivers.sim.fakes import SimFaults, SimMotors
from drivers.types import WheelCommand
from tests.contract.support import eventually, run, sim_world

#: (forward, backward, enable) per side for an L298N-style bridge
ROBOT_LEFT = ("GPIO17", "GPIO27", "GPIO12")
ROBOT_RIGHT = ("GPIO22", "GPIO25", "GPIO13")
#: (phase, enable) per side for a DRV8835-style bridge
PHASE_LEFT = ("GPIO5", "GPIO12")
PHASE_RIGHT = ("GPIO6", "GPIO13")
#: the controller's watchdog in the serial and sim rigs: far longer than any check, so only
#: the driver's own commands can stop the wheels there
CONTROLLER_TIMEOUT_S = 5.0

Wheels = tuple[float, float]


def cmd(left: float, right: float) -> WheelCommand:
    """A command stamped with the running loop's time, as the control loop stamps them."""
    return WheelCommand(t=asyncio.get_running_loop().time(), left=left, right=right)


# -- the rigs ---------------------------------------------------------------------------------


class MotorsRig:
    """A backend under test: makes drivers and shows what the wheels are driven with."""

    kind: str
    #: True for backends with a link to a controller that can be lost
    has_link: bool = False
    #: run checks on the simulation's virtual-time loop
    virtual: bool = False

    def make(self) -> Motors:
        """A new driver; called inside the check's running loop."""
        raise NotImplementedError

    def wheels(self) -> Wheels:
        """(left, right) duty the wheels are driven with now; the sign is the direction."""
        raise NotImplementedError

    async def delivered(self) -> None:
        """Return once everything the driver sent so far has reached the wheels."""

    def released(self) -> Wheels | None:
        """What the wheels were left driven with when the backend let go of them, or
        ``None`` if it has not let go (or something other than the driver stopped them)."""
        raise NotImplementedError

    def lose_link(self) -> None:
        """Cut the link between the driver and the wheels (backends with ``has_link``)."""
        raise NotImplementedError(f"{self.kind} has no link to lose")

    def close(self) -> None:
        """Release whatever the rig opened; safe to call twice."""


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


def robot_wheels(states: dict[str, float], left=ROBOT_LEFT, right=ROBOT_RIGHT) -> Wheels:
    """Duty an L298N-style bridge applies: (forward - backward), gated by enable if wired."""

    def side(pins: tuple[str, ...]) -> float:
        duty = states[pins[0]] - states[pins[1]]
        return duty * states[pins[2]] if len(pins) == 3 else duty

    return side(left), side(right)


def phase_enable_wheels(states: dict[str, float]) -> Wheels:
    """Duty a phase/enable bridge applies: enable duty, reversed while phase is high."""

    def side(pins: tuple[str, str]) -> float:
        phase, enable = states[pins[0]], states[pins[1]]
        return -enable if phase else enable

    return side(PHASE_LEFT), side(PHASE_RIGHT)


class GpioRig(MotorsRig):
    """GpioMotors on mock pins; the wheels are what the bridge makes of the pin states."""

    def __init__(self, factory: MockFactory, kind: str) -> None:
        self.kind = kind
        self.factory = factory
        if kind == "gpio-robot-mock":
            self.pins, self.bridge, self.decode = (ROBOT_LEFT, ROBOT_RIGHT), "robot", robot_wheels
        else:
            self.pins, self.bridge, self.decode = (PHASE_LEFT, PHASE_RIGHT), "phase_enable", phase_enable_wheels
        self.watch = PinWatch(factory, self.pins[0] + self.pins[1])

    def make(self) -> Motors:
        return GpioMotors(*self.pins, kind=self.bridge, pin_factory=self.factory)

    def wheels(self) -> Wheels:
        return self.decode(self.watch.states())

    def released(self) -> Wheels | None:
        at_release = self.watch.at_release
        return None if at_release is None else self.decode(at_release)


class SerialRig(MotorsRig):
    """SerialMotors on a pty whose far end is the fake controller; the wheels are its duties."""

    kind = "serial-pty"
    has_link = True

    def __init__(self) -> None:
        self.controller: FakeMotorController | None = None
        self.motors: SerialMotors | None = None
        self.ports: list[serial.Serial] = []

    def _open_port(self, url: str, **kwargs) -> serial.Serial:
        self.ports.append(serial.serial_for_url(url, **kwargs))
        return self.ports[-1]

    def make(self) -> Motors:
        self.close()
        self.ports = []
        self.controller = FakeMotorController(heartbeat_timeout_s=CONTROLLER_TIMEOUT_S)
        self.controller.start()
        self.motors = SerialMotors(self.controller.port, serial_factory=self._open_port)
        return self.motors

    def wheels(self) -> Wheels:
        return self.controller.wheels

    async def delivered(self) -> None:
        """Wait until the controller has taken in every frame the driver wrote (a stop
        written by ``close()`` included: the controller holds the pty's slave open too)."""
        controller, motors = self.controller, self.motors

        def all_read() -> bool:
            taken = sum(controller.received.values()) + sum(controller.rejected.values())
            return taken >= motors.stats.frames_sent

        if controller.connected:
            await eventually(all_read)

    def released(self) -> Wheels | None:
        if any(port.is_open for port in self.ports) or self.controller.watchdog_trips:
            return None
        return self.controller.wheels

    def lose_link(self) -> None:
        self.controller.disconnect()  # as an unplugged USB adapter: reads and writes fail

    def close(self) -> None:
        motors, self.motors = self.motors, None
        controller, self.controller = self.controller, None
        if motors is not None:
            motors.close()
        if controller is not None:
            controller.close()


class SimRig(MotorsRig):
    """SimMotors on a SimWorld; the wheels are the world's wheel duty."""

    kind = "sim"
    has_link = True
    virtual = True

    def __init__(self) -> None:
        self.world: SimWorld = sim_world(render=False)
        self.faults = SimFaults()
        self.motors: SimMotors | None = None

    def make(self) -> Motors:
        self.motors = SimMotors(self.world, self.faults, heartbeat_timeout_s=CONTROLLER_TIMEOUT_S)
        return self.motors

    def wheels(self) -> Wheels:
        return self.world.wheel_duty

    def released(self) -> Wheels | None:
        motors = self.motors
        if motors is None or motors.link_ok or motors.controller_timeouts:
            return None
        return self.world.wheel_duty

    def lose_link(self) -> None:
        self.faults.motor_disconnect = True

    def close(self) -> None:
        motors, self.motors = self.motors, None
        if motors is not None:
            motors.close()
        self.world.close()


# -- the contract -----------------------------------------------------------------------------


async def check_is_motors_with_a_live_link_at_rest(rig: MotorsRig) -> None:
    motors = rig.make()
    try:
        assert isinstance(motors, Motors)
        assert motors.link_ok
        await rig.delivered()
        assert rig.wheels() == (0.0, 0.0)
    finally:
        motors.close()


async def check_drive_reaches_the_wheels_then_stop_gives_zero(rig: MotorsRig) -> None:
    motors = rig.make()
    try:
        motors.drive(cmd(0.5, -0.75))
        await rig.delivered()
        assert rig.wheels() == pytest.approx((0.5, -0.75))
        motors.stop()
        await rig.delivered()
        assert rig.wheels() == (0.0, 0.0)
        motors.drive(cmd(-1.0, 1.0))  # the ends of the range are commands like any other
        await rig.delivered()
        assert rig.wheels() == pytest.approx((-1.0, 1.0))
        motors.drive(cmd(0.0, 0.0))  # a zero command stops as well
        await rig.delivered()
        assert rig.wheels() == (0.0, 0.0)
        assert motors.link_ok
    finally:
        motors.close()


async def check_close_stops_the_wheels_first(rig: MotorsRig) -> None:
    motors = rig.make()
    motors.drive(cmd(0.6, 0.6))
    await rig.delivered()
    assert rig.wheels() == pytest.approx((0.6, 0.6))
    assert rig.released() is None
    motors.close()
    await rig.delivered()
    assert rig.released() == (0.0, 0.0)
    assert not motors.link_ok


async def check_close_twice_then_drive_raises_driver_closed(rig: MotorsRig) -> None:
    motors = rig.make()
    motors.close()
    motors.close()
    motors.stop()  # best effort, never raises
    with pytest.raises(DriverClosed):
        motors.drive(cmd(0.1, 0.1))
    await rig.delivered()
    assert rig.wheels() == (0.0, 0.0)


async def check_out_of_range_command_cannot_be_built(rig: MotorsRig) -> None:
    motors = rig.make()
    try:
        motors.drive(cmd(0.4, -0.4))
        for left, right in ((1.5, 0.0), (0.0, -1.01), (math.nan, 0.0), (0.0, math.inf)):
            with pytest.raises(ValueError, match=r"WheelCommand\.(left|right) must be in \[-1, 1\]"):
                cmd(left, right)
        await rig.delivered()
        assert rig.wheels() == pytest.approx((0.4, -0.4))  # nothing else reached the wheels
        assert motors.link_ok
    finally:
        motors.close()


CONTRACT = (
    check_is_motors_with_a_live_link_at_rest,
    check_drive_reaches_the_wheels_then_stop_gives_zero,
    check_close_stops_the_wheels_first,
    check_close_twice_then_drive_raises_driver_closed,
    check_out_of_range_command_cannot_be_built,
)


async def check_link_loss_raises_motor_link_lost(rig: MotorsRig) -> None:
    motors = rig.make()
    try:
        motors.drive(cmd(0.3, 0.3))
        await rig.delivered()
        assert rig.wheels() == pytest.approx((0.3, 0.3))
        rig.lose_link()
        with pytest.raises(ConnectionError) as info:  # `except ConnectionError` catches it
            motors.drive(cmd(0.3, 0.3))
        assert isinstance(info.value, MotorLinkLost)
        assert not motors.link_ok
        with pytest.raises(MotorLinkLost):  # a lost link stays lost, for a stop command too
            motors.drive(cmd(0.0, 0.0))
        motors.stop()  # best effort on a dead link: no driver error
        assert not motors.link_ok
    finally:
        motors.close()
    motors.close()
    with pytest.raises(DriverClosed):
        motors.drive(cmd(0.1, 0.1))


LINK_CONTRACT = (check_link_loss_raises_motor_link_lost,)


#: every backend the contract runs on, and how to build its rig
RIGS: dict[str, Callable[[MockFactory], MotorsRig]] = {
    "gpio-robot-mock": lambda factory: GpioRig(factory, "gpio-robot-mock"),
    "gpio-phase-enable-mock": lambda factory: GpioRig(factory, "gpio-phase-enable-mock"),
    "serial-pty": lambda factory: SerialRig(),
    "sim": lambda factory: SimRig(),
}
MOTORS_KINDS = list(RIGS)
#: the backends with a link that can be lost
LINK_KINDS = ["serial-pty", "sim"]


def run_check(rig: MotorsRig, check) -> None:
    async def body() -> None:
        try:
            await check(rig)
        finally:
            rig.close()  # inside the loop: the serial rig's controller reads from it

    run(body(), virtual=rig.virtual)


@pytest.mark.parametrize("check", CONTRACT, ids=lambda check: check.__name__.removeprefix("check_"))
@pytest.mark.parametrize("motors_kind", MOTORS_KINDS)
def test_motors_contract(motors_kind: str, check, mock_pwm_factory) -> None:
    run_check(RIGS[motors_kind](mock_pwm_factory), check)


@pytest.mark.parametrize("check", LINK_CONTRACT, ids=lambda check: check.__name__.removeprefix("check_"))
@pytest.mark.parametrize("motors_kind", LINK_KINDS)
def test_motors_link_contract(motors_kind: str, check, mock_pwm_factory) -> None:
    run_check(RIGS[motors_kind](mock_pwm_factory), check)


def test_the_link_checks_run_on_every_backend_with_a_link(mock_pwm_factory) -> None:
    rigs = {kind: make(mock_pwm_factory) for kind, make in RIGS.items()}
    try:
        assert [kind for kind, rig in rigs.items() if rig.has_link] == LINK_KINDS
        with pytest.raises(NotImplementedError, match="gpio-robot-mock has no link to lose"):
            rigs["gpio-robot-mock"].lose_link()
    finally:
        for rig in rigs.values():
            rig.close()

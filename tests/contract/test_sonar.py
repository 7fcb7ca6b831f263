"""The RangeSensor contract: what every :class:`drivers.base.RangeSensor` must do, run on each.

Backends (``sensor_kind``):

``hcsr04-mock``
    :class:`~drivers.sonar.HCSR04` on gpiozero's ``MockFactory`` with a ``MockTriggerPin``
    (as in gpiozero's own ``tests/test_inputs.py``), injected as the pin factory. Real
    time: the mock times its echo with ``time.sleep`` on a thread of its own, which never
    returns early but overshoots by about 0.1 ms here (0.02 m of range) and by several ms
    when the machine is busy, so distances are checked tightly on the short side and
    loosely on the long side.
``sim``
    :class:`~drivers.sim.fakes.SimSonar` in a :class:`~drivers.sim.engine.SimWorld` room,
    facing a wall at a known distance, on the simulation's virtual-time loop.

Every check is a coroutine run on a fresh loop in asyncio's debug mode
(:func:`tests.contract.support.run`), which also refuses loop calls made from any thread
but the loop's (the pin factory's edge thread must hand over, not call). With
``ROBOT_HW_TESTS=1`` on the robot the general checks also run on the real sensor
(gpiozero's ``test_real_pins.py`` pattern).
"""

from __future__ import annotations

import asyncio
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import pytest
from gpiozero.pins.mock import MockFactory, MockTriggerPin

from drivers.base import RangeSensor
from drivers.errors import DriverClosed, MissedEcho
from drivers.sim.engine import SimWorld
from drivers.sim.fakes import SimFaults, SimSonar
from drivers.sonar import HCSR04
from drivers.types import SONAR_MAX_RANGE_M, SONAR_MIN_PERIOD_S, Range, RangeState
from tests.contract.support import run, sim_world

TRIGGER = "GPIO23"
ECHO = "GPIO24"
#: a 2 ms echo pulse is a reflector at 0.343 m
ECHO_TIME_S = 0.002
ECHO_RANGE_M = 0.343
#: the mock's sleep never returns early: only float rounding below the true width
SHORT_SIDE_M = 0.001
#: the least-late of five pings stays within this of the truth even on a busy machine
LONG_SIDE_M = 0.10
#: the sim sonar's wall, and its noise (one sigma)
SIM_WALL_M = 1.5
SIM_NOISE_SIGMA_M = 0.005
#: a ping always returns within this, whatever the sensor faces (bounded wait, real time
#: on a busy machine included)
PING_BOUND_S = SONAR_MIN_PERIOD_S + 0.25

MakeSensor = Callable[[], RangeSensor]


# -- the contract: what any range sensor must do --------------------------------------------


async def check_returns_range(make: MakeSensor) -> None:
    sensor = make()
    try:
        assert isinstance(sensor, RangeSensor)
        assert sensor.min_period_s >= SONAR_MIN_PERIOD_S
        reading = await sensor.measure()
        assert isinstance(reading, Range)
        assert isinstance(reading.state, RangeState)
        assert reading.state is not RangeState.STALE  # only consumers give STALE
    finally:
        sensor.close()


async def check_t_is_loop_time_of_ping(make: MakeSensor) -> None:
    sensor = make()
    try:
        loop = asyncio.get_running_loop()
        for _ in range(2):
            before = loop.time()
            reading = await sensor.measure()
            after = loop.time()
            assert before <= reading.t <= after
    finally:
        sensor.close()


async def check_min_period(make: MakeSensor) -> None:
    sensor = make()
    try:
        readings = [await sensor.measure() for _ in range(3)]
        # in the drivers' own terms: no ping before the previous one plus min_period_s
        # (``b.t - a.t >= min_period_s`` can fail by float rounding when a ping starts the
        # very instant it is due, as it does on a virtual clock)
        pairs = list(zip(readings, readings[1:], strict=False))
        assert all(b.t >= a.t + sensor.min_period_s for a, b in pairs), [b.t - a.t for a, b in pairs]
    finally:
        sensor.close()


async def check_valid_only_with_distance(make: MakeSensor) -> None:
    sensor = make()
    try:
        for _ in range(3):
            reading = await sensor.measure()
            if reading.state is RangeState.VALID:
                assert reading.range_m is not None and math.isfinite(reading.range_m)
                assert reading.range_m > 0.0
                assert reading.sigma_m > 0.0
            else:
                assert reading.range_m is None
    finally:
        sensor.close()


async def check_close_twice(make: MakeSensor) -> None:
    sensor = make()
    await sensor.measure()
    sensor.close()
    sensor.close()
    with pytest.raises(DriverClosed):
        await sensor.measure()


#: checks that hold whatever the sensor faces (so they run on the real sensor too)
CONTRACT = (
    check_returns_range,
    check_t_is_loop_time_of_ping,
    check_min_period,
    check_valid_only_with_distance,
    check_close_twice,
)


@dataclass
class SensorBackend:
    """How to make sensors of one kind in known surroundings, and the loop they run on."""

    #: a sensor facing a reflector at ``reflector_m``
    make: MakeSensor
    reflector_m: float
    #: how far below and above ``reflector_m`` the nearest of five readings may be
    tolerance_m: tuple[float, float]
    #: sensors facing nothing within range, each in a different way
    facing_nothing: tuple[MakeSensor, ...]
    #: run the checks on the simulation's virtual-time loop
    virtual: bool = False


async def check_sees_the_reflector_at_its_distance(backend: SensorBackend) -> None:
    sensor = backend.make()
    try:
        readings = [await sensor.measure() for _ in range(5)]
    finally:
        sensor.close()
    assert [r.state for r in readings] == [RangeState.VALID] * 5
    nearest_m = min(r.range_m for r in readings)
    below_m, above_m = backend.tolerance_m
    assert backend.reflector_m - below_m <= nearest_m <= backend.reflector_m + above_m, readings


async def check_facing_nothing_is_never_valid(backend: SensorBackend) -> None:
    """Safety: nothing within range must never read as a distance (NO_ECHO is never "clear",
    and no reading may make one up), and the ping still returns in bounded time."""
    loop = asyncio.get_running_loop()
    with warnings.catch_warnings():
        # whether a driver also warns about the misses is its own business
        warnings.simplefilter("ignore", MissedEcho)
        for make in backend.facing_nothing:
            sensor = make()
            try:
                for _ in range(3):
                    asked_at = loop.time()
                    reading = await sensor.measure()
                    assert reading.state in (RangeState.NO_ECHO, RangeState.FAILED), reading
                    assert reading.range_m is None
                    assert loop.time() - asked_at < PING_BOUND_S
            finally:
                sensor.close()


SURROUNDINGS = (check_sees_the_reflector_at_its_distance, check_facing_nothing_is_never_valid)


# -- the backends ----------------------------------------------------------------------------


def mock_hcsr04(factory: MockFactory, echo_time_s: float = ECHO_TIME_S, **kwargs) -> HCSR04:
    """An HC-SR04 on a ``MockTriggerPin`` that answers every ping with an ``echo_time_s`` pulse.

    Without ``echo_timeout_s`` the longest allowed is used: the mock's echo thread may be
    scheduled late on a busy machine, and a late pulse must not turn into NO_ECHO where a
    test expects VALID.
    """
    echo_pin = factory.pin(ECHO)
    trigger_pin = factory.pin(TRIGGER, pin_class=MockTriggerPin, echo_pin=echo_pin)
    trigger_pin.echo_time = echo_time_s  # the pin may be left from an earlier sensor
    kwargs.setdefault("echo_timeout_s", 0.1)
    return HCSR04(TRIGGER, ECHO, pin_factory=factory, **kwargs)


def hcsr04_mock_backend(factory: MockFactory) -> SensorBackend:
    return SensorBackend(
        make=lambda: mock_hcsr04(factory),
        reflector_m=ECHO_RANGE_M,
        tolerance_m=(SHORT_SIDE_M, LONG_SIDE_M),
        facing_nothing=(
            # the echo line stays high past the driver's default 40 ms echo_timeout_s, as
            # an HC-SR04 facing nothing holds it (38 ms, up to 200 ms on some modules)
            lambda: mock_hcsr04(factory, echo_time_s=0.060, echo_timeout_s=0.040),
            # a pulse that ends in time but is the round trip to 5.1 m, beyond the 4 m range
            lambda: mock_hcsr04(factory, echo_time_s=0.030),
        ),
    )


def sim_backend(worlds: list[SimWorld]) -> SensorBackend:
    def world(sonar_to_wall_m: float) -> SimWorld:
        worlds.append(sim_world(sonar_to_wall_m))
        return worlds[-1]

    return SensorBackend(
        make=lambda: SimSonar(world(SIM_WALL_M), noise_sigma_m=SIM_NOISE_SIGMA_M, dropout=0.0),
        reflector_m=SIM_WALL_M,
        tolerance_m=(4 * SIM_NOISE_SIGMA_M, 4 * SIM_NOISE_SIGMA_M),
        facing_nothing=(
            # an open direction: the wall ahead is beyond the sonar's 4 m
            lambda: SimSonar(world(SONAR_MAX_RANGE_M + 0.5)),
            # a wall in range that gives no echo back (soft, slanted): the no-echo fault
            lambda: SimSonar(world(SIM_WALL_M), SimFaults(sonar_no_echo=True), dropout=0.0),
        ),
        virtual=True,
    )


SENSOR_KINDS = ["hcsr04-mock", "sim"]


@pytest.fixture(params=SENSOR_KINDS)
def sensor_kind(request) -> str:
    return request.param


@pytest.fixture
def sensor_backend(sensor_kind, mock_factory):
    if sensor_kind == "hcsr04-mock":
        yield hcsr04_mock_backend(mock_factory)
    elif sensor_kind == "sim":
        worlds: list[SimWorld] = []
        try:
            yield sim_backend(worlds)
        finally:
            for world in worlds:
                world.close()
    else:
        raise ValueError(f"`sensor_kind` must be one of {sorted(SENSOR_KINDS)}; got {sensor_kind!r}")


@pytest.mark.parametrize("check", CONTRACT, ids=lambda check: check.__name__.removeprefix("check_"))
def test_range_sensor_contract(sensor_backend: SensorBackend, check) -> None:
    run(check(sensor_backend.make), virtual=sensor_backend.virtual)


@pytest.mark.parametrize("check", SURROUNDINGS, ids=lambda check: check.__name__.removeprefix("check_"))
def test_range_sensor_contract_in_known_surroundings(sensor_backend: SensorBackend, check) -> None:
    run(check(sensor_backend), virtual=sensor_backend.virtual)


@pytest.mark.hw
def test_real_hcsr04_contract():
    """The general checks on the real sensor with gpiozero's default pin factory (lgpio);
    pins from ``ROBOT_SONAR_TRIGGER`` / ``ROBOT_SONAR_ECHO``, default GPIO23 / GPIO24."""
    trigger = os.environ.get("ROBOT_SONAR_TRIGGER", TRIGGER)
    echo = os.environ.get("ROBOT_SONAR_ECHO", ECHO)

    async def ten_pings() -> list[Range]:
        with HCSR04(trigger, echo) as sensor:
            return [await sensor.measure() for _ in range(10)]

    with warnings.catch_warnings():
        # whatever the sensor faces decides VALID or NO_ECHO; the warnings are not the point
        warnings.simplefilter("ignore", MissedEcho)
        for check in CONTRACT:
            run(check(lambda: HCSR04(trigger, echo)))
        readings = run(ten_pings())
    # a wired, powered sensor always starts an echo pulse, whatever it faces
    assert all(r.state is not RangeState.FAILED for r in readings), readings

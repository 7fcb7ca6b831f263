"""The HC-SR04 driver's own behaviour on gpiozero mock pins, and its pure functions.

What every range sensor must do is checked in ``test_sonar.py`` (this driver on a
``MockTriggerPin`` is its ``hcsr04-mock`` backend). These use gpiozero's ``MockFactory``
and ``MockTriggerPin`` (as in gpiozero's own ``tests/test_inputs.py``), injected as the pin
factory rather than set globally, on a real asyncio loop in real time and debug mode. The
mock times its echo with ``time.sleep`` on a thread of its own, so a range is checked
exactly against the pulse the mock pin really produced (its state history).
"""

from __future__ import annotations

import asyncio
import math
import warnings

import pytest
from gpiozero import Device, GPIODevice, InputDevice
from gpiozero.exc import GPIOPinInUse

from drivers.errors import DriverClosed, DriverConfigError, MissedEcho, SonarError
from drivers.sonar import (
    HCSR04,
    classify_echo,
    echo_range_m,
    range_sigma_m,
    round_trip_s,
)
from drivers.types import SONAR_MIN_PERIOD_S, Range, RangeState
from tests.contract.support import run
from tests.contract.test_sonar import ECHO, ECHO_RANGE_M, ECHO_TIME_S, TRIGGER, mock_hcsr04

# -- the HC-SR04 driver on mock pins ---------------------------------------------------------

def echo_pulse_widths_s(echo_pin) -> list[float]:
    """The high times a mock pin went through, from its own state history."""
    return [
        now.timestamp
        for before, now in zip(echo_pin.states, echo_pin.states[1:], strict=False)
        if before.state and not now.state
    ]


def test_echo_of_2ms_reads_the_pulse_the_pin_produced(mock_factory):
    async def pings() -> list[Range]:
        with mock_hcsr04(mock_factory) as sensor:
            return [await sensor.measure() for _ in range(5)]

    readings = run(pings())
    assert [r.state for r in readings] == [RangeState.VALID] * 5
    ranges = [r.range_m for r in readings]
    # exact: each reading is the pulse the mock echo pin really produced (how near that is
    # to the 2 ms aim, 0.343 m, is in the contract's reflector check)
    widths_s = echo_pulse_widths_s(mock_factory.pin(ECHO))
    assert ranges == pytest.approx([echo_range_m(w) for w in widths_s], abs=1e-9)
    for r in readings:
        assert r.sigma_m == pytest.approx(range_sigma_m(r.range_m))


def test_counters_add_up(mock_factory):
    async def pings(sensor: HCSR04) -> None:
        for _ in range(3):
            await sensor.measure()

    with mock_hcsr04(mock_factory) as sensor:
        run(pings(sensor))
        assert sensor.pings == 3
        assert sensor.valid == 3
        assert sensor.no_echo == sensor.failed == 0


def test_no_rising_edge_is_failed(mock_factory):
    # a plain mock trigger pin: nothing answers the ping
    async def ping(sensor: HCSR04) -> tuple[Range, float]:
        reading = await sensor.measure()
        return reading, asyncio.get_running_loop().time()

    with HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, echo_timeout_s=0.03) as sensor:
        with pytest.warns(MissedEcho, match="FAILED"):
            reading, returned_at = run(ping(sensor))
        assert reading.state is RangeState.FAILED
        assert reading.range_m is None
        # the wait is bounded by echo_timeout_s (plus the loop's wake-up on a busy machine)
        assert 0.03 <= returned_at - reading.t < 0.03 + 0.1
        assert (sensor.pings, sensor.failed, sensor.valid, sensor.no_echo) == (1, 1, 0, 0)


def test_rise_without_fall_is_no_echo_then_a_stuck_line_fails(mock_factory):
    echo_pin = mock_factory.pin(ECHO)

    async def pings(sensor: HCSR04) -> tuple[Range, float, Range]:
        loop = asyncio.get_running_loop()
        # the echo rises 2 ms after the ping and never falls
        loop.call_later(0.002, echo_pin.drive_high)
        first = await sensor.measure()
        first_returned = loop.time()
        second = await sensor.measure()
        return first, first_returned, second

    with HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, echo_timeout_s=0.03) as sensor:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", MissedEcho)
            first, first_returned, second = run(pings(sensor))
    assert first.state is RangeState.NO_ECHO
    assert first.range_m is None
    assert 0.03 <= first_returned - first.t < 0.03 + 0.1
    # still high at the next ping, for a whole echo_timeout_s: the line is stuck
    assert second.state is RangeState.FAILED
    assert second.t - first.t >= 0.03 + SONAR_MIN_PERIOD_S
    assert [type(w.message) for w in caught] == [MissedEcho]  # one warning, not one per miss


def test_pulse_longer_than_max_range_is_no_echo(mock_factory):
    async def ping(sensor: HCSR04) -> Range:
        return await sensor.measure()

    # 8 ms is 1.37 m: beyond max_range_m=1.0, within echo_timeout_s
    with mock_hcsr04(mock_factory, echo_time_s=0.008, max_range_m=1.0) as sensor:
        with pytest.warns(MissedEcho, match="NO_ECHO"):
            reading = run(ping(sensor))
        assert reading.state is RangeState.NO_ECHO
        assert reading.range_m is None
        assert sensor.no_echo == 1


def test_pulse_shorter_than_min_range_is_failed(mock_factory):
    echo_pin = mock_factory.pin(ECHO)

    def glitch() -> None:
        # both edges from the loop's own thread, back to back. Still not reliably below
        # the datasheet's 2 cm (117 us): the edge callbacks run in between (slower in debug
        # mode), and a busy machine can preempt the thread, so the floor is raised to 1 m.
        echo_pin.drive_high()
        echo_pin.drive_low()

    async def ping(sensor: HCSR04) -> Range:
        asyncio.get_running_loop().call_later(0.001, glitch)
        return await sensor.measure()

    with (
        HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, min_range_m=1.0) as sensor,
        pytest.warns(MissedEcho, match="FAILED"),
    ):
        reading = run(ping(sensor))
    assert echo_range_m(echo_pulse_widths_s(echo_pin)[0]) < 1.0
    assert reading.state is RangeState.FAILED
    assert reading.range_m is None
    assert sensor.failed == 1


def test_min_period_waits_on_the_loop_clock(mock_factory):
    async def pings(sensor: HCSR04) -> tuple[Range, float, Range]:
        first = await sensor.measure()
        asked_at = asyncio.get_running_loop().time()
        second = await sensor.measure()
        return first, asked_at, second

    with mock_hcsr04(mock_factory) as sensor:
        first, asked_at, second = run(pings(sensor))
    assert asked_at - first.t < SONAR_MIN_PERIOD_S / 2  # asked early...
    assert second.t - first.t >= SONAR_MIN_PERIOD_S  # ...and the ping waited
    assert second.t - first.t < SONAR_MIN_PERIOD_S + 0.05
    assert first.state is second.state is RangeState.VALID


def test_missed_echo_warns_once_per_n_misses(mock_factory):
    async def pings(sensor: HCSR04) -> None:
        for _ in range(4):
            await sensor.measure()

    with HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, echo_timeout_s=0.025,
                warn_every_misses=3) as sensor:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", MissedEcho)
            run(pings(sensor))
        assert sensor.failed == 4
    # misses 1 and 4 warn; 2 and 3 do not
    assert len(caught) == 2
    assert all(issubclass(w.category, MissedEcho) for w in caught)
    assert "4 failed in 4 pings" in str(caught[1].message)


def test_concurrent_measure_is_refused(mock_factory):
    async def two_at_once(sensor: HCSR04) -> None:
        first = asyncio.ensure_future(sensor.measure())
        await asyncio.sleep(0)
        with pytest.raises(RuntimeError, match="already running"):
            await sensor.measure()
        assert (await first).state is RangeState.VALID

    with mock_hcsr04(mock_factory) as sensor:
        run(two_at_once(sensor))


def test_close_during_a_ping_raises_driver_closed(mock_factory):
    async def close_midway(sensor: HCSR04) -> float:
        loop = asyncio.get_running_loop()
        loop.call_later(0.005, sensor.close)
        start = loop.time()
        with pytest.raises(DriverClosed):
            await sensor.measure()
        return loop.time() - start

    sensor = HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, echo_timeout_s=0.1)
    waited_s = run(close_midway(sensor))
    assert waited_s < 0.09  # woken by close(), not by the timeout
    assert sensor.closed


def test_close_twice_releases_the_pins(mock_factory):
    sensor = mock_hcsr04(mock_factory)
    assert not sensor.closed
    sensor.close()
    sensor.close()
    assert sensor.closed
    # both pins are free again
    with GPIODevice(TRIGGER, pin_factory=mock_factory), InputDevice(ECHO, pin_factory=mock_factory):
        pass


def test_context_manager_closes(mock_factory):
    with mock_hcsr04(mock_factory) as sensor:
        assert not sensor.closed
    assert sensor.closed


def test_constructor_failing_half_way_releases_the_trigger(mock_factory):
    with InputDevice(ECHO, pin_factory=mock_factory):
        with pytest.raises(SonarError, match="echo='GPIO24'") as failure:
            HCSR04(TRIGGER, ECHO, pin_factory=mock_factory)
        assert isinstance(failure.value.__cause__, GPIOPinInUse)
    # the trigger the failed constructor had opened was released
    with GPIODevice(TRIGGER, pin_factory=mock_factory):
        pass


def test_default_pin_factory_is_gpiozeros(mock_factory):
    saved = Device.pin_factory
    Device.pin_factory = mock_factory
    try:
        with HCSR04(TRIGGER, ECHO) as sensor:
            with pytest.raises(GPIOPinInUse):
                GPIODevice(TRIGGER, pin_factory=mock_factory)
            assert not sensor.closed
    finally:
        Device.pin_factory = saved


@pytest.mark.parametrize(
    ("kwargs", "parameter"),
    [
        ({"echo_timeout_s": -1}, "echo_timeout_s"),
        ({"echo_timeout_s": 0}, "echo_timeout_s"),
        ({"echo_timeout_s": 0.2}, "echo_timeout_s"),
        ({"echo_timeout_s": "0.04"}, "echo_timeout_s"),
        ({"echo_timeout_s": 0.02}, "echo_timeout_s"),  # shorter than the 4 m round trip
        ({"max_range_m": 0}, "max_range_m"),
        ({"max_range_m": 5.0}, "max_range_m"),
        ({"min_range_m": 0.01}, "min_range_m"),
        ({"min_range_m": 4.0}, "min_range_m"),
        ({"speed_of_sound_m_s": 100.0}, "speed_of_sound_m_s"),
        ({"speed_of_sound_m_s": math.nan}, "speed_of_sound_m_s"),
        ({"warn_every_misses": 0}, "warn_every_misses"),
        ({"trigger": None}, "trigger"),
        ({"trigger": True}, "trigger"),
        ({"echo": TRIGGER}, "echo"),
    ],
)
def test_bad_parameters_are_named(mock_factory, kwargs, parameter):
    args = {"trigger": TRIGGER, "echo": ECHO, "pin_factory": mock_factory, **kwargs}
    with pytest.raises(DriverConfigError) as failure:
        HCSR04(**args)
    assert failure.value.parameter == parameter
    message = str(failure.value)
    assert message.startswith(f"`{parameter}` must be ")
    assert message.endswith(f"got {kwargs[parameter]!r}")
    # nothing was opened
    with GPIODevice(TRIGGER, pin_factory=mock_factory):
        pass


def test_bad_pin_name_is_a_sonar_error(mock_factory):
    with pytest.raises(SonarError, match="trigger='GPIO99'"):
        HCSR04("GPIO99", ECHO, pin_factory=mock_factory)


# -- the pure functions ----------------------------------------------------------------------

def test_range_from_pulse_width():
    assert echo_range_m(ECHO_TIME_S) == pytest.approx(ECHO_RANGE_M)
    assert echo_range_m(round_trip_s(2.5)) == pytest.approx(2.5)
    assert round_trip_s(4.0, 343.0) == pytest.approx(0.023324, abs=1e-6)


def test_classify_echo_limits():
    just_in = classify_echo(1.0, round_trip_s(3.99))
    assert (just_in.t, just_in.state) == (1.0, RangeState.VALID)
    assert just_in.range_m == pytest.approx(3.99)
    assert just_in.sigma_m == pytest.approx(range_sigma_m(3.99))
    assert classify_echo(1.0, round_trip_s(4.01)) == Range(1.0, RangeState.NO_ECHO)
    assert classify_echo(1.0, round_trip_s(0.019)).state is RangeState.FAILED
    assert classify_echo(1.0, round_trip_s(0.021)).state is RangeState.VALID
    assert classify_echo(1.0, math.inf).state is RangeState.FAILED
    # a slower speed of sound puts the same pulse nearer
    assert classify_echo(0.0, 0.01, speed_of_sound_m_s=331.3).range_m == pytest.approx(1.6565)


def test_sigma_grows_with_range():
    assert range_sigma_m(0.0) == pytest.approx(0.005)
    assert range_sigma_m(0.5) < range_sigma_m(2.0) < range_sigma_m(4.0)
    assert range_sigma_m(4.0) == pytest.approx(math.hypot(0.005, 0.04))

"""HC-SR04 ultrasonic ranger on two gpiozero pins, pinged by the event loop.

The echo pulse is timed the way gpiozero's own ``DistanceSensor._read`` does it (edge
callbacks on the echo pin record the rising and falling ticks; the width comes from the
factory's ``ticks_diff``), but without its background thread and median queue: each
:meth:`HCSR04.measure` is one ping whose reading is returned at once, and a lost echo is
reported as such instead of repeating the last median.

Threads. The pin factory may call ``when_changed(ticks, state)`` on a thread of its own
(lgpio's callback thread on the Pi, the echo thread of gpiozero's ``MockTriggerPin`` in
tests). That callback touches nothing but ``loop.call_soon_threadsafe``; everything else
runs on the thread of the event loop.

Readings (``Range.t`` is the loop time at which the trigger pulse was sent):

* ``VALID``: a whole echo pulse within ``echo_timeout_s`` of the ping, its width giving a
  range in ``[min_range_m, max_range_m]``; ``sigma_m`` from :func:`range_sigma_m`.
* ``NO_ECHO``: the pulse started but did not end within ``echo_timeout_s``, or it was
  longer than the round trip to ``max_range_m``. Nothing within range *or* a lost echo:
  never "clear".
* ``FAILED``: no pulse started at all (sensor absent, unpowered or broken); the echo line
  was still high from an earlier pulse for a whole ``echo_timeout_s`` before the ping
  (stuck line); or the pulse was shorter than the round trip to ``min_range_m``. The
  module cannot produce such a pulse (its receiver is blanked while the burst rings), so
  it is a glitch on the echo line or something touching the transducers; either way the
  reading cannot be trusted and the safety layer must treat it as a fault.

Calibration. ``scale`` and ``offset_m`` (from ``robot calibrate sonar``) map the raw range
of the echo width to the distance from the sensor's face: ``range = scale * raw + offset_m``.
The limits ``min_range_m`` / ``max_range_m`` and the sigma apply to the calibrated range. The
defaults (1, 0) give the raw range; calibration itself reads the sensor that way.

Ping rate. The datasheet asks for at least 60 ms between pings (echoes of the previous
burst die down). :meth:`HCSR04.measure` called earlier *waits* on the loop clock until
``min_period_s`` has passed since the previous ping; it never raises for that, so a
sonar task scheduled slightly early just pings a little later.
"""

from __future__ import annotations

import asyncio
import math
import warnings
from dataclasses import dataclass

from gpiozero import Device, GPIODevice, InputDevice
from gpiozero.exc import GPIOZeroError

from drivers.errors import DriverClosed, DriverConfigError, MissedEcho, SonarError
from drivers.types import (
    SONAR_MAX_RANGE_M,
    SONAR_MIN_PERIOD_S,
    SONAR_MIN_RANGE_M,
    SPEED_OF_SOUND_M_S,
    Range,
    RangeState,
)

#: HC-SR04 datasheet: a trigger pulse of at least 10 us starts a ping
TRIGGER_PULSE_S = 10e-6
#: largest accepted ``echo_timeout_s``
MAX_ECHO_TIMEOUT_S = 0.1
#: accepted speed of sound: dry air from about -50 C to +100 C (331.3 * sqrt(1 + T / 273.15))
SPEED_OF_SOUND_RANGE_M_S = (300.0, 400.0)
#: one-sigma range error independent of distance: the datasheet's 3 mm resolution plus
#: edge-timestamp jitter of a few microseconds (1 us of pulse width is 0.17 mm)
SIGMA_FLOOR_M = 0.005
#: one-sigma range error proportional to distance: the speed of sound changes by 0.17 %
#: per degree C, and the air temperature is not measured (about +-6 C around the default)
SIGMA_RELATIVE = 0.01
#: accepted calibration: ``scale`` and ``offset_m`` (the bounds of ``[robot] sonar_scale`` and
#: ``sonar_offset_m``)
SCALE_RANGE = (0.5, 1.5)
OFFSET_RANGE_M = (-0.5, 0.5)


def echo_range_m(width_s: float, speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S) -> float:
    """Distance to the reflector from the echo pulse width: sound travels there and back."""
    return width_s * speed_of_sound_m_s / 2.0


def round_trip_s(range_m: float, speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S) -> float:
    """Echo pulse width for a reflector at ``range_m`` (the inverse of :func:`echo_range_m`)."""
    return 2.0 * range_m / speed_of_sound_m_s


def range_sigma_m(range_m: float) -> float:
    """One-sigma uncertainty of an HC-SR04 range: a floor and a part that grows with distance."""
    return math.hypot(SIGMA_FLOOR_M, SIGMA_RELATIVE * range_m)


def classify_echo(
    t: float,
    width_s: float,
    *,
    speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S,
    min_range_m: float = SONAR_MIN_RANGE_M,
    max_range_m: float = SONAR_MAX_RANGE_M,
    scale: float = 1.0,
    offset_m: float = 0.0,
) -> Range:
    """The reading for a complete echo pulse of ``width_s`` seconds from a ping sent at ``t``.

    The range is ``scale * raw + offset_m`` (the calibration; raw from the pulse width).
    Beyond ``max_range_m``: ``NO_ECHO`` (nothing within range). Below ``min_range_m``:
    ``FAILED`` (see the module docstring).
    """
    range_m = scale * echo_range_m(width_s, speed_of_sound_m_s) + offset_m
    if not math.isfinite(range_m) or range_m < min_range_m:
        return Range(t, RangeState.FAILED)
    if range_m > max_range_m:
        return Range(t, RangeState.NO_ECHO)
    return Range(t, RangeState.VALID, range_m, range_sigma_m(range_m))


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _check_pin(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int | str) or value == "":
        raise DriverConfigError(name, value, "a GPIO number or a gpiozero pin name such as 'GPIO23'")


@dataclass(eq=False)
class _Ping:
    """The edges seen for one armed ping (touched on the loop thread only)."""

    rose: asyncio.Future[None]
    fell: asyncio.Future[None]
    rise_ticks: float | None = None
    fall_ticks: float | None = None


class HCSR04:
    """HC-SR04 on a trigger output and an echo input; implements :class:`drivers.base.RangeSensor`.

    ``trigger`` and ``echo`` are gpiozero pin names or numbers; ``pin_factory`` defaults
    to ``Device.pin_factory`` (gpiozero picks lgpio on a Pi 4). ``echo_timeout_s`` bounds
    the wait for the whole echo pulse after the ping and must be longer than the round
    trip to ``max_range_m``. ``warn_every_misses`` limits the :class:`MissedEcho`
    warnings to one for the first miss and one per that many further misses. ``scale`` and
    ``offset_m`` are the calibration (``range = scale * raw + offset_m``, see the module
    docstring), in :data:`SCALE_RANGE` and :data:`OFFSET_RANGE_M`.

    The counters ``pings``, ``valid``, ``no_echo`` and ``failed`` count returned readings.
    """

    #: shortest time between pings (datasheet), seconds
    min_period_s: float = SONAR_MIN_PERIOD_S

    def __init__(
        self,
        trigger: int | str,
        echo: int | str,
        *,
        pin_factory=None,
        echo_timeout_s: float = 0.040,
        max_range_m: float = SONAR_MAX_RANGE_M,
        min_range_m: float = SONAR_MIN_RANGE_M,
        speed_of_sound_m_s: float = SPEED_OF_SOUND_M_S,
        warn_every_misses: int = 20,
        scale: float = 1.0,
        offset_m: float = 0.0,
    ) -> None:
        # every attribute close() touches exists before anything can raise
        self._trigger: GPIODevice | None = None
        self._echo: InputDevice | None = None
        self._factory = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ping: _Ping | None = None
        self._low_waiter: asyncio.Future[None] | None = None
        self._busy = False
        self._last_ping_t: float | None = None
        self._misses = 0
        self.pings = 0
        self.valid = 0
        self.no_echo = 0
        self.failed = 0

        _check_pin("trigger", trigger)
        _check_pin("echo", echo)
        if trigger == echo:
            raise DriverConfigError("echo", echo, f"a pin other than `trigger` ({trigger!r})")
        if not (_number(speed_of_sound_m_s)
                and SPEED_OF_SOUND_RANGE_M_S[0] <= speed_of_sound_m_s <= SPEED_OF_SOUND_RANGE_M_S[1]):
            lo, hi = SPEED_OF_SOUND_RANGE_M_S
            raise DriverConfigError("speed_of_sound_m_s", speed_of_sound_m_s, f"a number in [{lo:g}, {hi:g}]")
        if not (_number(max_range_m) and 0 < max_range_m <= SONAR_MAX_RANGE_M):
            raise DriverConfigError("max_range_m", max_range_m, f"a number in (0, {SONAR_MAX_RANGE_M:g}]")
        if not (_number(min_range_m) and SONAR_MIN_RANGE_M <= min_range_m < max_range_m):
            raise DriverConfigError(
                "min_range_m", min_range_m,
                f"a number in [{SONAR_MIN_RANGE_M:g}, max_range_m={max_range_m:g})",
            )
        if not (_number(echo_timeout_s) and 0 < echo_timeout_s <= MAX_ECHO_TIMEOUT_S):
            raise DriverConfigError("echo_timeout_s", echo_timeout_s, f"a number in (0, {MAX_ECHO_TIMEOUT_S:g}]")
        longest_s = round_trip_s(max_range_m, speed_of_sound_m_s)
        if echo_timeout_s <= longest_s:
            raise DriverConfigError(
                "echo_timeout_s", echo_timeout_s,
                f"longer than the round trip to max_range_m={max_range_m:g} ({longest_s:.4f} s)",
            )
        if isinstance(warn_every_misses, bool) or not isinstance(warn_every_misses, int) or warn_every_misses < 1:
            raise DriverConfigError("warn_every_misses", warn_every_misses, "an integer >= 1")
        if not (_number(scale) and SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]):
            raise DriverConfigError("scale", scale, f"a number in [{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}]")
        if not (_number(offset_m) and OFFSET_RANGE_M[0] <= offset_m <= OFFSET_RANGE_M[1]):
            raise DriverConfigError(
                "offset_m", offset_m, f"a number in [{OFFSET_RANGE_M[0]:g}, {OFFSET_RANGE_M[1]:g}] m"
            )

        self.trigger_pin = trigger
        self.echo_pin = echo
        self.echo_timeout_s = float(echo_timeout_s)
        self.max_range_m = float(max_range_m)
        self.min_range_m = float(min_range_m)
        self.speed_of_sound_m_s = float(speed_of_sound_m_s)
        self.warn_every_misses = warn_every_misses
        self.scale = float(scale)
        self.offset_m = float(offset_m)

        try:
            if pin_factory is None:
                Device.ensure_pin_factory()
                pin_factory = Device.pin_factory
            self._factory = pin_factory
            # as DistanceSensor: a plain GPIODevice for the trigger, driven as an output
            self._trigger = GPIODevice(trigger, pin_factory=pin_factory)
            self._trigger.pin.function = "output"
            self._trigger.pin.state = False
            # the echo is actively driven by the module (through the divider): pull down so
            # an unplugged sensor reads low rather than floating
            self._echo = InputDevice(echo, pull_up=False, pin_factory=pin_factory)
            self._echo.pin.edges = "both"
            self._echo.pin.bounce = None
            # a bound method: gpiozero keeps only a weak reference to it
            self._echo.pin.when_changed = self._echo_changed
        except GPIOZeroError as exc:
            self.close()
            raise SonarError(
                f"HC-SR04 on trigger={trigger!r}, echo={echo!r} failed to open: {exc}"
            ) from exc
        except BaseException:
            self.close()
            raise

    # -- the pin factory's thread ---------------------------------------------------------

    def _echo_changed(self, ticks: float, state: bool) -> None:
        """``when_changed`` callback; may run on the pin factory's thread: hand over, nothing else."""
        loop = self._loop
        if loop is None:
            return
        try:
            loop.call_soon_threadsafe(self._on_edge, ticks, bool(state))
        except RuntimeError:
            # the loop that last pinged is closed: nobody is waiting for this edge
            return

    # -- the loop's thread ----------------------------------------------------------------

    def _on_edge(self, ticks: float, state: bool) -> None:
        ping = self._ping
        if ping is None:
            waiter = self._low_waiter
            if not state and waiter is not None and not waiter.done():
                waiter.set_result(None)
            return
        if state:
            if ping.rise_ticks is None and not ping.rose.done():
                ping.rise_ticks = ticks
                ping.rose.set_result(None)
        # a fall before this ping's rise belongs to an earlier pulse and is ignored
        elif ping.rise_ticks is not None and ping.fall_ticks is None and not ping.fell.done():
            ping.fall_ticks = ticks
            ping.fell.set_result(None)

    @property
    def closed(self) -> bool:
        return self._echo is None or self._trigger is None

    def _check_open(self) -> None:
        if self.closed:
            raise DriverClosed(f"HC-SR04 on trigger={self.trigger_pin!r}, echo={self.echo_pin!r} is closed")

    async def _wait_min_period(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._last_ping_t is None:
            return
        due = self._last_ping_t + self.min_period_s
        # a deadline on the loop clock, not polling: asyncio may run a timer up to the
        # clock's resolution early, so sleep again until it is really due
        while (remaining := due - loop.time()) > 0:  # noqa: ASYNC110
            await asyncio.sleep(remaining)

    async def _wait_echo_low(self, loop: asyncio.AbstractEventLoop) -> bool:
        """Let queued edges run, then wait up to ``echo_timeout_s`` for a high echo line to fall."""
        await asyncio.sleep(0)
        self._check_open()
        if not self._echo.pin.state:
            return True
        waiter = loop.create_future()
        self._low_waiter = waiter
        try:
            async with asyncio.timeout_at(loop.time() + self.echo_timeout_s):
                await waiter
        except TimeoutError:
            pass
        finally:
            self._low_waiter = None
        await asyncio.sleep(0)
        self._check_open()
        return not self._echo.pin.state

    def _pulse_trigger(self) -> None:
        """Hold the trigger high for :data:`TRIGGER_PULSE_S`, timed on the factory's ticks.

        Ten microseconds is far below what the loop can sleep, so this spins; it does not
        touch the loop's clock, so a virtual clock is unaffected.
        """
        factory = self._factory
        pin = self._trigger.pin
        pin.state = True
        try:
            start = factory.ticks()
            while factory.ticks_diff(factory.ticks(), start) < TRIGGER_PULSE_S:
                pass
        finally:
            pin.state = False

    def _record(self, reading: Range) -> Range:
        self.pings += 1
        if reading.state is RangeState.VALID:
            self.valid += 1
            return reading
        if reading.state is RangeState.NO_ECHO:
            self.no_echo += 1
        else:
            self.failed += 1
        self._misses += 1
        if (self._misses - 1) % self.warn_every_misses == 0:
            warnings.warn(
                MissedEcho(
                    f"HC-SR04 on trigger={self.trigger_pin!r}, echo={self.echo_pin!r}: "
                    f"{reading.state.name} ({self.no_echo} no echo, {self.failed} failed in "
                    f"{self.pings} pings; next warning after {self.warn_every_misses} more misses)"
                ),
                stacklevel=3,
            )
        return reading

    async def measure(self) -> Range:
        """Fire one ping and return its reading; waits out ``min_period_s`` first.

        The wait for the echo is bounded by ``echo_timeout_s``; a lost echo is a reading,
        not an exception. Raises :class:`DriverClosed` after :meth:`close` (also when the
        sensor is closed while a ping is in flight) and ``RuntimeError`` if another
        ``measure()`` of the same sensor is still running.
        """
        self._check_open()
        if self._busy:
            raise RuntimeError(
                f"HC-SR04 on trigger={self.trigger_pin!r}: measure() is already running; "
                "await it before pinging again"
            )
        loop = asyncio.get_running_loop()
        self._busy = True
        self._loop = loop
        try:
            await self._wait_min_period(loop)
            if not await self._wait_echo_low(loop):
                t = loop.time()
                self._last_ping_t = t
                return self._record(Range(t, RangeState.FAILED))
            ping = _Ping(loop.create_future(), loop.create_future())
            t = loop.time()
            deadline = t + self.echo_timeout_s
            self._ping = ping
            self._last_ping_t = t
            self._pulse_trigger()
            try:
                async with asyncio.timeout_at(deadline):
                    await ping.rose
            except TimeoutError:
                self._check_open()
                # a rise that happened but is still queued still shows on the pin
                state = RangeState.NO_ECHO if self._echo.pin.state else RangeState.FAILED
                return self._record(Range(t, state))
            self._check_open()
            try:
                async with asyncio.timeout_at(deadline):
                    await ping.fell
            except TimeoutError:
                self._check_open()
                return self._record(Range(t, RangeState.NO_ECHO))
            self._check_open()
            width_s = self._factory.ticks_diff(ping.fall_ticks, ping.rise_ticks)
            return self._record(classify_echo(
                t, width_s, speed_of_sound_m_s=self.speed_of_sound_m_s,
                min_range_m=self.min_range_m, max_range_m=self.max_range_m,
                scale=self.scale, offset_m=self.offset_m,
            ))
        finally:
            self._ping = None
            self._busy = False

    def close(self) -> None:
        """Stop listening to the echo and release both pins; safe to call twice."""
        echo, self._echo = self._echo, None
        trigger, self._trigger = self._trigger, None
        # wake a measure() in flight; it finds the sensor closed and raises DriverClosed
        ping, self._ping = self._ping, None
        waiters = [self._low_waiter] + ([ping.rose, ping.fell] if ping is not None else [])
        for future in waiters:
            if future is not None and not future.done():
                future.set_result(None)
        try:
            if echo is not None:
                try:
                    echo.pin.when_changed = None
                finally:
                    echo.close()
        finally:
            if trigger is not None:
                try:
                    trigger.pin.state = False
                finally:
                    trigger.close()

    def __enter__(self) -> HCSR04:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return (
            f"<HCSR04 trigger={getattr(self, 'trigger_pin', None)!r} "
            f"echo={getattr(self, 'echo_pin', None)!r} {state} pings={self.pings}>"
        )

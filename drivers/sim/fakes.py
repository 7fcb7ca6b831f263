"""Fake twins of the camera, the sonar and the motors, all looking into one :class:`SimWorld`.

Each implements its protocol from :mod:`drivers.base` and is driven by the asyncio event
loop only (``loop.call_at`` timers and ``asyncio.sleep`` on the loop's clock), never by a
thread of its own, so the simulation's virtual clock sees everything they do. Every event
first advances the shared world to the event's time (``world.sim_time_at(loop.time())``),
so physics follows the loop clock whoever asks first.

Timestamps on the values they deliver are loop-clock seconds, like the real drivers'.

:class:`SimFaults` holds switches the fakes read at every event, so a test (or a scenario)
can break a device mid-run and mend it again.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.camera import FrameFeed
from drivers.errors import DriverClosed, DriverConfigError, MotorLinkLost
from drivers.sim.engine import SimWorld
from drivers.types import (
    SONAR_MIN_PERIOD_S,
    SPEED_OF_SOUND_M_S,
    Frame,
    Range,
    RangeState,
    WheelCommand,
)
from drivers.yuv import frame_from_yuv420, yuv420_from_rgb

#: the HC-SR04 gives up on an echo after ~38 ms (its echo pin drops)
ECHO_TIMEOUT_S = 0.038
#: how long a driver waits for an echo pulse to start before calling the sensor dead
DEAD_SENSOR_WAIT_S = 0.040
#: fixed latency of a ping on top of the sound's round trip (trigger pulse, burst, edges)
PING_OVERHEAD_S = 0.0005


@dataclass(slots=True)
class SimFaults:
    """Fault switches, read by the fakes at every event."""

    #: frames arrive but are all black (lens covered, sensor fault)
    camera_black: bool = False
    #: no new frames are delivered
    camera_stalled: bool = False
    #: the echo never comes back: NO_ECHO after the HC-SR04's timeout
    sonar_no_echo: bool = False
    #: no echo pulse at all: FAILED
    sonar_dead: bool = False
    #: ``measure()`` never returns until cancelled (a hung driver call)
    sonar_stall: bool = False
    #: the motor controller link is lost: ``drive`` raises ``MotorLinkLost``
    motor_disconnect: bool = False


def _check_number(name: str, value: object, lo: float, hi: float) -> float:
    if not (isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
            and lo <= value <= hi):
        raise DriverConfigError(name, value, f"a number in [{lo:g}, {hi:g}]")
    return float(value)


def add_sensor_noise(rgb: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``rgb`` plus zero-mean Gaussian noise of ``sigma`` grey levels, clipped to uint8."""
    if sigma <= 0:
        return rgb
    noisy = rgb.astype(np.float32)
    noisy += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(sigma)
    np.clip(noisy, 0.0, 255.0, out=noisy)
    return np.rint(noisy, out=noisy).astype(np.uint8)


class SimCamera(FrameFeed):
    """The camera twin: renders the world at ``phase_s + k * frame_period_s`` on the loop clock.

    Each frame event advances the world to now, renders RGB, adds sensor noise, converts to
    I420 and back exactly like the real lores stream, and wakes ``wait_frame`` callers.
    Frames are stamped with their nominal frame time. If the loop runs late, the frame gets
    the newest frame time that has passed and the missed ones are dropped (``frames_late``
    counts them), never delivered in a burst.
    """

    def __init__(
        self,
        world: SimWorld,
        faults: SimFaults | None = None,
        *,
        seed: int = 0,
        noise_sigma: float = 2.0,
        phase_s: float = 0.0,
        on_frame: Callable[[Frame, SimWorld], None] | None = None,
    ) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        #: called with each delivered frame while the world is still at its frame time (ground
        #: truth for evaluation and datasets: ``world.render_labels()``, ``world.truth()``)
        self.on_frame = on_frame
        self._handle: asyncio.TimerHandle | None = None
        self._init_feed()
        if not world.render_enabled:
            raise DriverConfigError("world", world, "a SimWorld built with render=True (the camera renders it)")
        self.world = world
        self.faults = SimFaults() if faults is None else faults
        self.noise_sigma = _check_number("noise_sigma", noise_sigma, 0.0, 64.0)
        self.phase_s = _check_number("phase_s", phase_s, -1e9, 1e9)
        self.size: tuple[int, int] = (world.body.camera_width_px, world.body.camera_height_px)
        self.frame_period_s: float = 1.0 / world.body.camera_fps
        self._rng = np.random.default_rng(seed)
        self._black = np.zeros((self.size[1], self.size[0], 3), dtype=np.uint8)
        self._k = 0
        #: of the frames handed out (``frames_delivered``), the all-black ones
        self.frames_black = 0
        #: frame times that passed without a frame because of ``camera_stalled``
        self.frames_stalled = 0
        #: frame times skipped because the loop was late
        self.frames_late = 0

    def start(self) -> None:
        """Start the frame timer; call from inside the running loop. Starting twice is a no-op."""
        if self._closed:
            raise DriverClosed("SimCamera is closed")
        if self._loop is not None:
            return
        self._loop = asyncio.get_running_loop()
        now = self._loop.time()
        self._k = math.ceil((now - self.phase_s) / self.frame_period_s - 1e-9)
        self._schedule()

    def _frame_time(self, k: int) -> float:
        return self.phase_s + k * self.frame_period_s

    def _schedule(self) -> None:
        assert self._loop is not None
        self._handle = self._loop.call_at(self._frame_time(self._k), self._on_frame)

    def _on_frame(self) -> None:
        assert self._loop is not None
        self._handle = None
        if self._closed or self.world.closed:
            return
        now = self._loop.time()
        # a late loop gets the newest frame time that has passed; the ones before are lost
        k_now = max(self._k, math.floor((now - self.phase_s) / self.frame_period_s + 1e-9))
        self.frames_late += k_now - self._k
        self._deliver(self._frame_time(k_now), now)
        self._k = k_now + 1
        self._schedule()

    def _deliver(self, t_frame: float, now: float) -> None:
        world = self.world
        world.advance_to(world.sim_time_at(now))
        if self.faults.camera_stalled:
            self.frames_stalled += 1
            return
        if self.faults.camera_black:
            rgb = self._black
            self.frames_black += 1
        else:
            rgb = add_sensor_noise(world.render_rgb(), self.noise_sigma, self._rng)
        frame = frame_from_yuv420(t_frame, self._next_seq(), yuv420_from_rgb(rgb), self.size)
        self._publish(frame)  # waiters resume after this call returns, on_frame first
        if self.on_frame is not None:
            self.on_frame(frame, world)

    def close(self) -> None:
        """Stop the frame timer; pending ``wait_frame`` calls return ``None``. Safe to call twice."""
        self._closed = True
        handle, self._handle = self._handle, None
        if handle is not None:
            handle.cancel()
        self._wake_all()

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class SimSonar:
    """The HC-SR04 twin: one ping per :meth:`measure`, timed on the loop clock.

    The ping is cast at its start ``t0`` (the world is advanced to ``t0``); the call then
    takes the sound's round trip (``2 d / 343 m/s + 0.5 ms``) or the 38 ms echo timeout, and
    returns ``Range(t=t0, ...)``: VALID with Gaussian noise, NO_ECHO (nothing within range,
    a random dropout, or ``sonar_no_echo``), or FAILED after 40 ms (``sonar_dead``). Pings
    closer together than ``min_period_s`` wait for the sensor first (``early_pings``).
    """

    min_period_s: float = SONAR_MIN_PERIOD_S

    def __init__(
        self,
        world: SimWorld,
        faults: SimFaults | None = None,
        *,
        seed: int = 0,
        noise_sigma_m: float = 0.005,
        dropout: float = 0.01,
    ) -> None:
        self._closed = False
        self._lock: asyncio.Lock | None = None
        self._last_ping_t: float | None = None
        self.world = world
        self.faults = SimFaults() if faults is None else faults
        self.noise_sigma_m = _check_number("noise_sigma_m", noise_sigma_m, 0.0, 0.5)
        self.dropout = _check_number("dropout", dropout, 0.0, 1.0)
        self._rng = np.random.default_rng(seed)
        self.pings = 0
        self.valid = 0
        self.no_echo = 0
        self.failed = 0
        self.early_pings = 0

    async def measure(self) -> Range:
        if self._closed:
            raise DriverClosed("SimSonar is closed")
        if self._lock is None:
            self._lock = asyncio.Lock()
        async with self._lock:
            return await self._ping()

    async def _ping(self) -> Range:
        loop = asyncio.get_running_loop()
        if self._last_ping_t is not None:
            ready_t = self._last_ping_t + self.min_period_s
            if loop.time() < ready_t:
                self.early_pings += 1
                await asyncio.sleep(ready_t - loop.time())
        t0 = loop.time()
        self._last_ping_t = t0
        self.pings += 1
        if self.faults.sonar_stall:
            await loop.create_future()  # never completes: only cancellation ends it
        if self.faults.sonar_dead:
            await asyncio.sleep(DEAD_SENSOR_WAIT_S)
            self.failed += 1
            return Range(t=t0, state=RangeState.FAILED)
        world = self.world
        world.advance_to(world.sim_time_at(t0))
        true_m = world.sonar_cast()
        dropped = self.dropout > 0 and self._rng.random() < self.dropout
        if true_m is None or dropped or self.faults.sonar_no_echo:
            await asyncio.sleep(ECHO_TIMEOUT_S)
            self.no_echo += 1
            return Range(t=t0, state=RangeState.NO_ECHO)
        measured_m = max(0.0, true_m + self._rng.normal(0.0, self.noise_sigma_m)) if self.noise_sigma_m > 0 else true_m
        await asyncio.sleep(2.0 * true_m / SPEED_OF_SOUND_M_S + PING_OVERHEAD_S)
        self.valid += 1
        return Range(t=t0, state=RangeState.VALID, range_m=measured_m, sigma_m=self.noise_sigma_m)

    def close(self) -> None:
        """Release the (simulated) pins; safe to call twice."""
        self._closed = True

    def __enter__(self) -> SimSonar:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class SimMotors:
    """The motor twin: a simulated controller that applies duties to the world's wheels.

    Like the real serial controller it stops the wheels by itself ``heartbeat_timeout_s``
    after the last command it received (``controller_timeouts`` records when), so lost
    links and a stalled loop both end with the robot standing still. ``trace`` holds every
    command the firmware issued, including the zero commands of :meth:`stop` and
    :meth:`close`. ``clock`` defaults to the running loop's ``time``.
    """

    def __init__(
        self,
        world: SimWorld,
        faults: SimFaults | None = None,
        *,
        heartbeat_timeout_s: float = 0.25,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self._closed = False
        self._watchdog: asyncio.TimerHandle | None = None
        self.world = world
        self.faults = SimFaults() if faults is None else faults
        self.heartbeat_timeout_s = _check_number("heartbeat_timeout_s", heartbeat_timeout_s, 0.01, 10.0)
        self._clock = clock
        self._link_ok = True
        self.trace: list[WheelCommand] = []
        #: sim-side times (loop clock) at which the controller stopped the wheels by itself
        self.controller_timeouts: list[float] = []

    @property
    def link_ok(self) -> bool:
        return self._link_ok and not self.faults.motor_disconnect and not self._closed

    def _now(self) -> float:
        if self._clock is not None:
            return self._clock()
        return asyncio.get_running_loop().time()

    def drive(self, command: WheelCommand) -> None:
        """Send ``command`` to the controller now; raises ``MotorLinkLost`` if the link is down.

        The command goes into ``trace`` either way (the trace is what the firmware sent).
        """
        if self._closed:
            raise DriverClosed("SimMotors is closed")
        if not isinstance(command, WheelCommand):
            raise DriverConfigError("command", command, "a WheelCommand")
        self.trace.append(command)
        if self.faults.motor_disconnect:
            self._link_ok = False
            raise MotorLinkLost("simulated motor controller link lost (motor_disconnect)", port="sim://motors")
        self._link_ok = True
        self._apply(command.left, command.right, self._now())

    def _apply(self, left: float, right: float, now: float) -> None:
        world = self.world
        world.advance_to(world.sim_time_at(now))
        world.set_wheel_duty(left, right)
        self._arm_watchdog(now)

    def _arm_watchdog(self, now: float) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return  # no loop (a final stop after the loop ended): nothing left to time out
        self._watchdog = loop.call_at(now + self.heartbeat_timeout_s, self._on_heartbeat_timeout)

    def _on_heartbeat_timeout(self) -> None:
        """The controller heard nothing for ``heartbeat_timeout_s``: it stops the wheels."""
        self._watchdog = None
        world = self.world
        if world.closed:
            return
        now = self._now()
        world.advance_to(world.sim_time_at(now))
        if world.wheel_duty != (0.0, 0.0):
            world.set_wheel_duty(0.0, 0.0)
            self.controller_timeouts.append(now)

    def stop(self) -> None:
        """Command zero to both wheels; never raises a driver error (with the link down the
        controller's own timeout stops them)."""
        if self._closed:
            return
        world = self.world
        try:
            now: float | None = self._now()
        except RuntimeError:  # no running loop (a last stop after the loop ended)
            now = None
        if now is not None:
            stamp = now
        elif not world.closed and world.loop_offset_s is not None:
            stamp = world.t + world.loop_offset_s
        else:
            stamp = math.nan
        self.trace.append(WheelCommand(t=stamp, left=0.0, right=0.0))
        if self.faults.motor_disconnect:
            self._link_ok = False
            return
        if world.closed:
            return
        if now is None:
            world.set_wheel_duty(0.0, 0.0)
        else:
            self._apply(0.0, 0.0, now)

    def close(self) -> None:
        """Stop the motors, then release; safe to call twice."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

    def __enter__(self) -> SimMotors:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

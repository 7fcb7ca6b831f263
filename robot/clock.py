"""Time for the control loop: the monotonic clock on the robot, a virtual one in simulation.

The loop never reads a clock of its own: every task takes time from ``loop.time()``. On the
robot that is asyncio's monotonic clock (the same clock as the GPIO edge ticks of lgpio and
picamera2's ``SensorTimestamp``). In simulation :func:`new_virtual_loop` builds an asyncio
event loop whose ``time()`` is virtual:

* when nothing is ready to run and no compute job is in flight, the virtual clock jumps to
  the next timer instead of sleeping (so a minute of driving takes seconds);
* while a compute job runs on the thread pool, virtual time stands still (the loop waits for
  the job for real), and the job's cost is then charged by :class:`robot.loop.Runtime`;
* :meth:`VirtualClock.busy` advances the clock while the loop thread itself is working, so a
  task that holds the loop thread makes the others wake late, as on the robot;
* I/O on real file descriptors (a pty pair standing in for a serial port, the signal wake-up
  fd) is polled on every pass, so fakes that talk over file descriptors keep working.

With ``realtime=True`` the same loop paces the virtual clock against the wall clock (for
watching a run), without changing what happens in virtual time.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from dataclasses import dataclass


@dataclass
class VirtualClock:
    """Virtual seconds since the start of the run, plus the bookkeeping of compute in flight."""

    now: float = 0.0
    #: compute jobs submitted to the thread pool and not yet collected by the loop
    jobs_in_flight: int = 0
    #: real seconds the loop spent waiting for compute jobs (virtual time frozen)
    wall_waiting_s: float = 0.0

    def busy(self, seconds: float) -> None:
        """Charge ``seconds`` of loop-thread work: the clock moves on without yielding."""
        if seconds < 0:
            raise ValueError(f"busy `seconds` must be >= 0; got {seconds!r}")
        self.now += seconds


class _VirtualSelector(selectors.BaseSelector):
    """Wraps a real selector; turns timeouts into virtual-time jumps."""

    def __init__(self, clock: VirtualClock, realtime: bool) -> None:
        self._real = selectors.DefaultSelector()
        self._clock = clock
        self._realtime = realtime
        self._wall0 = time.perf_counter()
        self._virtual0 = clock.now

    # -- registration is the real selector's ----------------------------------------------
    def register(self, fileobj, events, data=None):  # type: ignore[no-untyped-def]
        return self._real.register(fileobj, events, data)

    def unregister(self, fileobj):  # type: ignore[no-untyped-def]
        return self._real.unregister(fileobj)

    def modify(self, fileobj, events, data=None):  # type: ignore[no-untyped-def]
        return self._real.modify(fileobj, events, data)

    def get_map(self):  # type: ignore[no-untyped-def]
        return self._real.get_map()

    def close(self) -> None:
        self._real.close()

    # -- the virtual part --------------------------------------------------------------------
    def select(self, timeout: float | None = None):  # type: ignore[no-untyped-def]
        events = self._real.select(0)
        if events or timeout == 0:
            return events
        if self._clock.jobs_in_flight > 0:
            # A compute job is running on a worker thread: wait for it for real, with
            # virtual time frozen. Its completion arrives through the loop's self-pipe.
            wall0 = time.perf_counter()
            events = self._real.select(None if timeout is None else max(timeout, 0.05))
            self._clock.wall_waiting_s += time.perf_counter() - wall0
            return events
        if timeout is None:
            # Nothing scheduled and nothing in flight: only outside events (signals, fds)
            # can wake the loop.
            return self._real.select(None)
        if self._realtime:
            target = self._wall0 + (self._clock.now + timeout - self._virtual0)
            wait = target - time.perf_counter()
            if wait > 0:
                events = self._real.select(wait)
                if events:
                    # woken early by I/O: advance only by the real time that passed
                    elapsed = time.perf_counter() - (target - wait)
                    self._clock.now += max(0.0, min(timeout, elapsed))
                    return events
        self._clock.now += timeout
        return []


class VirtualEventLoop(asyncio.SelectorEventLoop):
    """An asyncio event loop on a :class:`VirtualClock`."""

    def __init__(self, clock: VirtualClock | None = None, *, realtime: bool = False) -> None:
        self.clock = clock if clock is not None else VirtualClock()
        super().__init__(selector=_VirtualSelector(self.clock, realtime))

    def time(self) -> float:
        return self.clock.now


def new_virtual_loop(*, realtime: bool = False, start_s: float = 0.0) -> VirtualEventLoop:
    """A fresh event loop whose ``time()`` starts at ``start_s`` virtual seconds."""
    return VirtualEventLoop(VirtualClock(now=start_s), realtime=realtime)


def virtual_clock_of(loop: asyncio.AbstractEventLoop) -> VirtualClock | None:
    """The loop's :class:`VirtualClock`, or ``None`` for a loop on real time."""
    return loop.clock if isinstance(loop, VirtualEventLoop) else None


async def sleep_until(deadline: float) -> None:
    """Sleep until ``loop.time() >= deadline`` (an absolute deadline, never a relative nap)."""
    loop = asyncio.get_running_loop()
    if loop.time() >= deadline:
        await asyncio.sleep(0)
        return
    future = loop.create_future()
    handle = loop.call_at(deadline, _wake, future)
    try:
        await future
    finally:
        handle.cancel()


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)

"""A fake serial motor controller on a pty pair, driven by the asyncio event loop.

The host driver opens :attr:`FakeMotorController.port` (the pty's slave, e.g.
``/dev/pts/3``) exactly as it would open ``/dev/serial0``; it cannot tell the difference.
The controller side reads the master from ``loop.add_reader``, parses frames with
:mod:`drivers.motor_protocol`, answers ``A``/``E``/``W`` frames and applies the wheel values
to ``on_wheels(t, left, right)`` (duties in [-1, 1]; the simulator plugs in here). Its
heartbeat watchdog is a ``loop.call_at`` timer, and every time comes from ``loop.time()``,
so it runs unchanged on a virtual clock.

What the controller does with each frame (as the firmware of ``docs/serial-protocol.md``):

- a valid ``M`` applies its values; ``S`` applies zero; ``H`` changes nothing. Each is
  acknowledged with the values now applied and re-arms the watchdog.
- a frame that fails framing or CRC is answered with ``E`` and otherwise ignored (line
  noise; the watchdog bounds how long noise can hold the last command).
- a verified frame with a bad field, an out-of-range value or a type the controller does
  not take is answered with ``E`` and stops the wheels: the host is confused.
- no valid frame for ``heartbeat_timeout_s``: the wheels stop, a ``W`` frame goes out, and
  the wheels stay stopped until a fresh ``M`` frame arrives (heartbeats do not move them).

Fault knobs: :meth:`disconnect` (the host's next read or write fails, as with a vanished
USB adapter), :attr:`mute` (frames are still obeyed but never answered), and
:attr:`corrupt_next` (flip a bit in each of the next n replies).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import os
import tty
from collections.abc import Callable

from drivers import motor_protocol as mp
from drivers.errors import DriverClosed, DriverConfigError

logger = logging.getLogger(__name__)

WheelsCallback = Callable[[float, float, float], None]


class FakeMotorController:
    """The controller end of a pty pair; see the module docstring for its behaviour."""

    def __init__(
        self,
        *,
        heartbeat_timeout_s: float = mp.HEARTBEAT_TIMEOUT_S,
        on_wheels: WheelsCallback | None = None,
    ) -> None:
        self._master: int | None = None
        self._slave: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reading = False
        self._timer: asyncio.TimerHandle | None = None
        self._deadline: float | None = None
        self._closed = False
        #: the path the host opens, like ``/dev/serial0``
        self.port = ""

        if (
            isinstance(heartbeat_timeout_s, bool)
            or not isinstance(heartbeat_timeout_s, int | float)
            or not math.isfinite(heartbeat_timeout_s)
            or not 0.0 < heartbeat_timeout_s <= mp.TIMEOUT_MS_MAX / 1000
        ):
            raise DriverConfigError(
                "heartbeat_timeout_s", heartbeat_timeout_s, f"a number in (0, {mp.TIMEOUT_MS_MAX / 1000}]"
            )
        if on_wheels is not None and not callable(on_wheels):
            raise DriverConfigError("on_wheels", on_wheels, "a callable (t, left, right) or None")
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self._timeout_ms = max(1, round(self.heartbeat_timeout_s * 1000))
        self.on_wheels = on_wheels
        #: (t, left, right) for every application of wheel values, duties in [-1, 1]
        self.trace: list[tuple[float, float, float]] = []
        #: answer nothing (frames are still obeyed): the host sees acknowledgement timeouts
        self.mute = False
        #: flip one bit in each of this many next replies
        self.corrupt_next = 0
        #: valid frames received, by type letter
        self.received: collections.Counter[str] = collections.Counter()
        #: frames rejected, by error code
        self.rejected: collections.Counter[mp.ErrorCode] = collections.Counter()
        self.replies_sent = 0
        self.replies_dropped = 0
        self.watchdog_trips = 0
        #: True after the watchdog fired until the next drive frame
        self.tripped = False
        self._left = 0
        self._right = 0
        self._last_seq = 0
        self._splitter = mp.LineSplitter()
        try:
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.port = os.ttyname(self._slave)
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Start answering; call from inside the running event loop."""
        if self._closed:
            raise DriverClosed(f"FakeMotorController on {self.port!r} is closed")
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            raise RuntimeError(
                "FakeMotorController.start() must be called inside a running event loop"
            ) from None
        if self._loop is loop:
            return
        if self._loop is not None:
            raise RuntimeError(f"FakeMotorController on {self.port!r} already runs on another loop")
        self._loop = loop
        if self._master is not None:
            loop.add_reader(self._master, self._on_readable)
            self._reading = True

    def disconnect(self) -> None:
        """Close the master end: the host's next read or write fails like a vanished adapter.

        The controller keeps running: its watchdog still stops the wheels.
        """
        self._stop_reading()
        master, self._master = self._master, None
        if master is not None:
            os.close(master)

    def close(self) -> None:
        """Disconnect, cancel the watchdog and release the pty. Safe to call twice."""
        self._closed = True
        self.disconnect()
        timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()
        self._deadline = None
        slave, self._slave = self._slave, None
        if slave is not None:
            os.close(slave)

    def __enter__(self) -> FakeMotorController:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ----------------------------------------------------------------- state

    @property
    def wheels(self) -> tuple[float, float]:
        """The duties now applied, (left, right) in [-1, 1]."""
        return mp.duty_from_permille(self._left), mp.duty_from_permille(self._right)

    @property
    def connected(self) -> bool:
        return self._master is not None

    # ----------------------------------------------------------------- internals

    def _now(self) -> float:
        assert self._loop is not None, "start() sets the loop before any frame is handled"
        return self._loop.time()

    def _stop_reading(self) -> None:
        if self._reading and self._loop is not None and self._master is not None:
            if not self._loop.is_closed():
                self._loop.remove_reader(self._master)
        self._reading = False

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            # the far end is gone for good: stop the wheels, stop watching
            logger.warning("fake controller on %r: read failed (%s); stopping", self.port, exc)
            self._stop_reading()
            self._apply(0, 0)
            return
        for line in self._splitter.feed(data):
            self._handle_line(line)

    def _handle_line(self, line: bytes) -> None:
        try:
            message = mp.decode(line)
        except mp.FrameError as exc:
            self._reject(exc.code, stop=exc.code is not mp.ErrorCode.BAD_CHECKSUM)
            return
        if not isinstance(message, mp.HOST_MESSAGES):
            self._reject(mp.ErrorCode.UNKNOWN_TYPE, stop=True)
            return
        self.received[type(message).__name__] += 1
        self._last_seq = message.seq
        self._feed_watchdog()
        if isinstance(message, mp.Drive):
            self.tripped = False
            self._apply(message.left, message.right)
        elif isinstance(message, mp.Stop):
            self._apply(0, 0)
        self._reply(mp.encode_ack(message.seq, self._left, self._right))

    def _reject(self, code: mp.ErrorCode, *, stop: bool) -> None:
        self.rejected[code] += 1
        if stop and (self._left or self._right):
            self._apply(0, 0)
        self._reply(mp.encode_error(self._last_seq, code))

    def _apply(self, left: int, right: int) -> None:
        self._left, self._right = left, right
        t = self._now()
        duties = (mp.duty_from_permille(left), mp.duty_from_permille(right))
        self.trace.append((t, *duties))
        if self.on_wheels is not None:
            self.on_wheels(t, *duties)

    def _feed_watchdog(self) -> None:
        self._deadline = self._now() + self.heartbeat_timeout_s
        if self._timer is None:
            self._timer = self._loop.call_at(self._deadline, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        if self._deadline is None:
            return
        if self._loop.time() < self._deadline:
            # fed since the timer was set: wait for the newer deadline
            self._timer = self._loop.call_at(self._deadline, self._on_timer)
            return
        self._deadline = None
        self.watchdog_trips += 1
        self.tripped = True
        self._apply(0, 0)
        self._reply(mp.encode_watchdog(self._last_seq, self._timeout_ms))

    def _reply(self, frame: bytes) -> None:
        if self.mute or self._master is None:
            return
        if self.corrupt_next > 0:
            self.corrupt_next -= 1
            # flip the low bit of the last digit before "*": still a digit, wrong CRC
            index = len(frame) - 5
            frame = frame[:index] + bytes([frame[index] ^ 0x01]) + frame[index + 1 :]
        try:
            written = os.write(self._master, frame)
        except BlockingIOError:
            # the host is not reading and its buffer is full
            self.replies_dropped += 1
            return
        except OSError as exc:
            logger.warning("fake controller on %r: write failed: %s", self.port, exc)
            self.replies_dropped += 1
            return
        self.replies_sent += 1
        if written != len(frame):
            self.replies_dropped += 1

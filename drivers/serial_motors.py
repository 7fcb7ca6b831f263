"""Host driver for a serial motor controller speaking :mod:`drivers.motor_protocol`.

The port is a pyserial URL, opened with :func:`serial.serial_for_url`: ``/dev/serial0`` on
the robot, ``spy:///dev/serial0?file=...`` for a hex dump of the real traffic, the path of
a pty for the fake controller, ``loop://`` for a loopback. Nothing here blocks the event
loop: the port has ``timeout=0``; a write is one small frame (bounded by
``write_timeout_s`` only when the transmit buffer is full, which means the link is jammed);
reads take only what ``in_waiting`` says is there.

Every frame sent is also the controller's heartbeat, so the loop must call :meth:`drive`
(or :meth:`heartbeat`) more often than the controller's ``heartbeat_timeout_s`` (0.25 s by
default; the control loop's 20 Hz gives 5 frames per timeout).

The link is lost, and stays lost until :meth:`reset_link`, when a sent frame got no
acknowledgement within ``ack_timeout_s``, when the controller reports that its watchdog
fired, when an acknowledgement reports values other than those sent, or when the port
fails (pyserial raises a bare :class:`OSError` from ``in_waiting`` on a vanished port and
:class:`serial.SerialException` from reads and writes).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial

from drivers import motor_protocol as mp
from drivers.errors import DriverClosed, DriverConfigError, MotorError, MotorLinkLost, ProtocolError
from drivers.types import WheelCommand

logger = logging.getLogger(__name__)

#: more frames in flight than this means the controller is gone, whatever the clock says
_MAX_PENDING = 256


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of one :class:`SerialMotors` since it was opened."""

    #: frames written (drive, stop, heartbeat)
    frames_sent: int
    #: acknowledgements matched to a sent frame
    acks: int
    #: ``E`` frames received
    errors: int
    #: lines that did not decode (corrupted on the wire), plus bytes the splitter dropped
    bad_replies: int
    #: host frames read back (a loopback port echoes what it is sent); never taken as acks
    echoes: int
    #: acknowledgements for no frame in flight (late, duplicated or from before a reset)
    unmatched_acks: int
    #: ``W`` frames received
    watchdog_reports: int
    #: send-to-read time of the newest acknowledgement, seconds (``None`` before the first)
    last_ack_latency_s: float | None
    #: the largest such time so far, seconds
    max_ack_latency_s: float | None


def _check_number(name: str, value: object, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DriverConfigError(name, value, f"a number in ({low:g}, {high:g}]")
    if not low < value <= high:
        raise DriverConfigError(name, value, f"a number in ({low:g}, {high:g}]")
    return float(value)


class SerialMotors:
    """:class:`drivers.base.Motors` over a serial line to a motor controller.

    ``url`` is any pyserial URL. ``ack_timeout_s`` is how long a sent frame may go without
    an acknowledgement before the link counts as lost. ``serial_factory`` opens the port
    (``serial.serial_for_url`` or anything with its signature). ``clock`` gives the time in
    seconds; by default the running event loop's ``time()`` (virtual in simulation), or
    ``time.monotonic()`` when no loop runs (asyncio's default clock, so the two agree).
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 115200,
        ack_timeout_s: float = 0.15,
        write_timeout_s: float = 0.01,
        serial_factory: Callable[..., Any] = serial.serial_for_url,
        clock: Callable[[], float] | None = None,
    ) -> None:
        # every attribute first, so close() works whatever fails below
        self._port: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reader_fd: int | None = None
        #: the loop attach() was given, kept to re-attach after reset_link() reopens the port
        self._attach_loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._lost: str | None = None
        self._broken = False
        self._seq = 0
        #: (seq, sent_t, expected (left, right) or None for a heartbeat), oldest first
        self._pending: collections.deque[tuple[int, float, tuple[int, int] | None]] = (
            collections.deque()
        )
        self._splitter = mp.LineSplitter()
        self._frames_sent = 0
        self._acks = 0
        self._errors = 0
        self._bad_lines = 0
        self._echoes = 0
        self._unmatched_acks = 0
        self._watchdog_reports = 0
        self._last_latency_s: float | None = None
        self._max_latency_s: float | None = None
        self._applied: tuple[int, int] | None = None

        if not isinstance(url, str) or not url:
            raise DriverConfigError("url", url, "a non-empty pyserial URL or device path")
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise DriverConfigError("baudrate", baudrate, "a positive integer")
        self.url = url
        self.baudrate = baudrate
        self.ack_timeout_s = _check_number("ack_timeout_s", ack_timeout_s, 0.0, 5.0)
        self.write_timeout_s = _check_number("write_timeout_s", write_timeout_s, 0.0, 0.1)
        self._factory = serial_factory
        self._clock = clock
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- lifecycle

    def _open(self) -> None:
        try:
            self._port = self._factory(
                self.url, baudrate=self.baudrate, timeout=0, write_timeout=self.write_timeout_s
            )
            # replies from before we opened (a previous run's watchdog report) mean nothing now
            self._port.reset_input_buffer()
        except ValueError as exc:
            raise DriverConfigError("url", self.url, f"a pyserial URL or device path ({exc})") from exc
        except (serial.SerialException, OSError) as exc:
            raise MotorError(f"SerialMotors could not open port {self.url!r}: {exc}") from exc

    def close(self) -> None:
        """Stop the motors, then close the port. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._port is not None:
            self.stop()
        self._detach()
        self._attach_loop = None
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError) as exc:
                logger.warning("closing motor port %r failed: %s", self.url, exc)

    def __enter__(self) -> SerialMotors:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("lost" if self._lost else "ok")
        return f"<SerialMotors {self.url!r} {state}>"

    # ----------------------------------------------------------------- Motors

    @property
    def link_ok(self) -> bool:
        """False once commands are known not to reach the wheels (reads pending replies first)."""
        if self._closed or self._lost is not None:
            return False
        self._service(self._now())
        return self._lost is None

    @property
    def lost_reason(self) -> str | None:
        """Why the link was lost, or ``None`` while it is up."""
        return self._lost

    def drive(self, command: WheelCommand) -> None:
        """Send ``command`` as a drive frame (also the heartbeat), then read pending replies.

        Raises :class:`~drivers.errors.MotorLinkLost` (naming the port) if the link is lost,
        :class:`~drivers.errors.DriverClosed` after :meth:`close`.
        """
        if not isinstance(command, WheelCommand):
            raise DriverConfigError("command", command, "a drivers.types.WheelCommand")
        left = mp.permille_from_duty(command.left)
        right = mp.permille_from_duty(command.right)
        self._send(lambda seq: mp.Drive(seq, left, right), (left, right))

    def heartbeat(self) -> None:
        """Send a heartbeat frame (changes nothing on the wheels); raises like :meth:`drive`."""
        self._send(mp.Heartbeat, None)

    def stop(self) -> None:
        """Send a stop frame. Best effort: never raises a driver error (a lost link included)."""
        if self._port is None:
            return
        now = self._now()
        try:
            self._write(mp.Stop(self._next_seq()), (0, 0), now)
            self._read_replies(now)
        except (serial.SerialException, OSError) as exc:
            self._lose(f"port failed while stopping: {exc}", broken=True)

    # ----------------------------------------------------------------- extras

    @property
    def stats(self) -> LinkStats:
        """A snapshot of the link counters."""
        return LinkStats(
            frames_sent=self._frames_sent,
            acks=self._acks,
            errors=self._errors,
            bad_replies=self._bad_lines,
            echoes=self._echoes,
            unmatched_acks=self._unmatched_acks,
            watchdog_reports=self._watchdog_reports,
            last_ack_latency_s=self._last_latency_s,
            max_ack_latency_s=self._max_latency_s,
        )

    @property
    def applied(self) -> tuple[float, float] | None:
        """The duties the controller last acknowledged applying, or ``None`` before any."""
        if self._applied is None:
            return None
        return mp.duty_from_permille(self._applied[0]), mp.duty_from_permille(self._applied[1])

    def attach(self, loop: asyncio.AbstractEventLoop | None = None) -> bool:
        """Read replies as they arrive, from ``loop.add_reader`` on the port's file descriptor.

        Optional: without it replies are read on each call. With it acknowledgement
        latencies are true round trips and a watchdog report turns :attr:`link_ok` False at
        once. Returns False for ports without a file descriptor (``loop://``). Call from the
        loop's thread; :meth:`close` detaches.
        """
        if self._closed:
            raise DriverClosed(f"SerialMotors on {self.url!r} is closed")
        try:
            fd = self._port.fileno()
        except (OSError, ValueError, AttributeError):
            # loop:// and other virtual ports raise io.UnsupportedOperation (OSError, ValueError)
            return False
        self._detach()
        self._loop = loop if loop is not None else asyncio.get_running_loop()
        self._loop.add_reader(fd, self._on_readable)
        self._reader_fd = fd
        self._attach_loop = self._loop
        return True

    def reset_link(self) -> None:
        """Clear a lost link: reopen the port if it failed, drop replies in flight.

        The loop's safety logic decides when to try again; the controller itself refuses to
        move until it gets a fresh drive frame. Raises :class:`~drivers.errors.MotorError`
        if the port cannot be reopened.
        """
        if self._closed:
            raise DriverClosed(f"SerialMotors on {self.url!r} is closed")
        if self._broken:
            self._detach()
            port, self._port = self._port, None
            if port is not None:
                try:
                    port.close()
                except (serial.SerialException, OSError) as exc:
                    logger.warning("closing failed motor port %r: %s", self.url, exc)
            self._open()
            self._broken = False
            if self._attach_loop is not None and not self._attach_loop.is_closed():
                self.attach(self._attach_loop)
        else:
            try:
                self._port.reset_input_buffer()
            except (serial.SerialException, OSError) as exc:
                self._lose(f"port failed: {exc}", broken=True)
                raise self._link_lost() from exc
        self._pending.clear()
        self._splitter.reset()
        self._lost = None

    # ----------------------------------------------------------------- internals

    def _now(self) -> float:
        if self._clock is not None:
            return self._clock()
        try:
            return asyncio.get_running_loop().time()
        except RuntimeError:
            return time.monotonic()

    def _next_seq(self) -> int:
        self._seq = self._seq % mp.SEQ_MAX + 1
        return self._seq

    def _link_lost(self) -> MotorLinkLost:
        return MotorLinkLost(
            f"motor controller link on {self.url!r} is lost: {self._lost}", port=self.url
        )

    def _lose(self, reason: str, *, broken: bool = False) -> None:
        if broken:
            self._broken = True
            # a vanished port is readable for ever; stop watching it
            self._detach()
        if self._lost is None:
            self._lost = reason
            logger.error("motor controller link on %r lost: %s", self.url, reason)

    def _send(self, build: Callable[[int], mp.Message], expect: tuple[int, int] | None) -> None:
        if self._closed:
            raise DriverClosed(f"SerialMotors on {self.url!r} is closed")
        now = self._now()
        if self._lost is None:
            self._service(now)
        if self._lost is not None:
            raise self._link_lost()
        try:
            self._write(build(self._next_seq()), expect, now)
            self._read_replies(now)
        except (serial.SerialException, OSError) as exc:
            self._lose(f"port failed: {exc}", broken=True)
            raise self._link_lost() from exc
        if self._lost is not None:
            raise self._link_lost()

    def _write(self, message: mp.Message, expect: tuple[int, int] | None, now: float) -> None:
        frame = mp.encode(message)
        written = self._port.write(frame)
        if written is not None and written != len(frame):
            raise serial.SerialException(f"wrote {written} of {len(frame)} bytes")
        self._frames_sent += 1
        self._pending.append((message.seq, now, expect))
        if len(self._pending) > _MAX_PENDING:
            self._lose(f"{len(self._pending)} frames in flight without an acknowledgement")

    def _service(self, now: float) -> None:
        """Read what has arrived and judge the acknowledgement deadline; latches a loss."""
        try:
            self._read_replies(now)
        except (serial.SerialException, OSError) as exc:
            self._lose(f"port failed: {exc}", broken=True)
            return
        if self._pending and self._lost is None:
            seq, sent_t, _ = self._pending[0]
            waited_s = now - sent_t
            if waited_s > self.ack_timeout_s:
                self._lose(
                    f"no acknowledgement of frame {seq} for {waited_s:.3f} s "
                    f"(ack_timeout_s={self.ack_timeout_s})"
                )

    def _on_readable(self) -> None:
        if self._port is None or self._broken:
            self._detach()
            return
        self._service(self._now())

    def _detach(self) -> None:
        loop, fd = self._loop, self._reader_fd
        self._loop = self._reader_fd = None
        if loop is not None and fd is not None and not loop.is_closed():
            loop.remove_reader(fd)

    def _read_replies(self, now: float) -> None:
        waiting = self._port.in_waiting
        if not waiting:
            return
        data = self._port.read(waiting)
        dropped_before = self._splitter.discarded_bytes
        lines = self._splitter.feed(data)
        if self._splitter.discarded_bytes != dropped_before:
            self._bad_lines += 1
        for line in lines:
            self._handle_line(line, now)

    def _handle_line(self, line: bytes, now: float) -> None:
        try:
            message = mp.decode(line)
        except ProtocolError as exc:
            self._bad_lines += 1
            logger.debug("bad reply on %r: %s", self.url, exc)
            return
        if isinstance(message, mp.HOST_MESSAGES):
            self._echoes += 1
        elif isinstance(message, mp.Ack):
            self._handle_ack(message, now)
        elif isinstance(message, mp.ErrorReply):
            self._errors += 1
            logger.warning(
                "motor controller on %r rejected a frame after %d: %s",
                self.url,
                message.seq,
                message.code.name,
            )
        elif isinstance(message, mp.WatchdogFired):
            self._watchdog_reports += 1
            self._lose(
                f"the controller's watchdog fired (no valid frame for {message.timeout_ms} ms "
                f"after frame {message.seq}) and stopped the wheels"
            )

    def _handle_ack(self, ack: mp.Ack, now: float) -> None:
        if not any(seq == ack.seq for seq, _, _ in self._pending):
            self._unmatched_acks += 1
            return
        # acknowledgements come in order: older frames in flight were lost or rejected
        while True:
            seq, sent_t, expect = self._pending.popleft()
            if seq == ack.seq:
                break
        self._acks += 1
        latency_s = now - sent_t
        self._last_latency_s = latency_s
        if self._max_latency_s is None or latency_s > self._max_latency_s:
            self._max_latency_s = latency_s
        self._applied = (ack.left, ack.right)
        if expect is not None and (ack.left, ack.right) != expect:
            self._lose(
                f"frame {ack.seq} asked for {expect} per mille but the controller "
                f"applied {(ack.left, ack.right)}"
            )

"""The serial motor driver against the fake controller on a pty pair: frames, acks, faults.

Real asyncio loop, real time, real pyserial: the host driver opens the pty's slave by path
as it would open ``/dev/serial0``. What every Motors backend must do is checked in
``test_motors.py`` (this driver is its ``serial-pty`` backend); here are the protocol, the
controller's watchdog and answers, the link's faults, URLs, construction and clocks.
"""

from __future__ import annotations

import asyncio
import functools
import os
import statistics
import tty

import pytest
import serial
from serial.urlhandler import protocol_loop

from drivers import motor_protocol as mp
from drivers.errors import DriverConfigError, MotorError, MotorLinkLost
from drivers.fake_controller import FakeMotorController
from drivers.serial_motors import SerialMotors
from drivers.types import WheelCommand
from tests.contract.support import WAIT_S, eventually, run
from tests.contract.test_motors import cmd


def loop_test(fn):
    """Run an ``async def`` test on a fresh real-time loop (bounded, in debug mode)."""

    @functools.wraps(fn)
    def run_test(*args, **kwargs):
        run(fn(*args, **kwargs))

    return run_test


# ----------------------------------------------------------------- frames and acks


@loop_test
async def test_drive_frames_reach_the_controller_with_the_right_values():
    seen = []
    with FakeMotorController(on_wheels=lambda t, left, right: seen.append((left, right))) as ctl:
        ctl.start()
        with SerialMotors(ctl.port) as motors:
            commands = [(0.25, 0.25), (1.0, -1.0), (-0.3334, 0.0015), (0.0, 0.0)]
            for i, (left, right) in enumerate(commands):
                motors.drive(cmd(left, right))
                await eventually(lambda n=i + 1: ctl.received["Drive"] == n)
            expected = [(0.25, 0.25), (1.0, -1.0), (-0.333, 0.002), (0.0, 0.0)]
            assert [(left, right) for _, left, right in ctl.trace] == expected
            assert seen == expected
            assert motors.link_ok  # reads the last acknowledgement
            stats = motors.stats
            assert stats.frames_sent == 4
            assert stats.acks == 4
            assert stats.errors == stats.bad_replies == stats.echoes == 0
            assert 0.0 < stats.last_ack_latency_s < WAIT_S
            assert motors.applied == (0.0, 0.0)
            times = [t for t, _, _ in ctl.trace]
            assert times == sorted(times)


@loop_test
async def test_attached_reader_measures_the_round_trip():
    with FakeMotorController() as ctl:
        ctl.start()
        with SerialMotors(ctl.port) as motors:
            assert motors.attach()
            latencies = []
            for i in range(20):
                motors.drive(cmd(0.01 * i, 0.0))
                await eventually(lambda n=i + 1: motors.stats.acks == n)
                latencies.append(motors.stats.last_ack_latency_s)
            # a pty round trip on the loop is well under a millisecond on this machine;
            # the bound leaves room for a loaded CI runner
            assert statistics.median(latencies) < 0.02
            assert ctl.trace[-1][1:] == (0.19, 0.0)


@loop_test
async def test_heartbeat_feeds_the_watchdog_without_moving_the_wheels():
    with FakeMotorController(heartbeat_timeout_s=0.1) as ctl:
        ctl.start()
        with SerialMotors(ctl.port) as motors:
            motors.drive(cmd(0.3, 0.3))
            for _ in range(6):  # 0.3 s of heartbeats alone, three watchdog timeouts
                await asyncio.sleep(0.05)
                motors.heartbeat()
            await eventually(lambda: ctl.received["Heartbeat"] == 6)
            assert ctl.watchdog_trips == 0
            assert ctl.wheels == (0.3, 0.3)
            assert ctl.received["Heartbeat"] == 6
            assert motors.link_ok


# ----------------------------------------------------------------- the controller's watchdog


@loop_test
async def test_watchdog_stops_the_wheels_when_the_host_goes_quiet():
    timeout_s = 0.1
    with FakeMotorController(heartbeat_timeout_s=timeout_s) as ctl:
        ctl.start()
        with SerialMotors(ctl.port) as motors:
            motors.attach()
            motors.drive(cmd(0.5, 0.5))
            await eventually(lambda: ctl.wheels == (0.5, 0.5))
            last_frame_t = ctl.trace[-1][0]
            await eventually(lambda: ctl.wheels == (0.0, 0.0), timeout_s=10 * timeout_s)
            stop_t = ctl.trace[-1][0]
            # the fake controller's thread polls its heartbeat (a loaded test machine delays it);
            # its trace stamps and its timeout check read the clock at slightly different points
            assert timeout_s - 0.002 <= stop_t - last_frame_t < timeout_s + 0.1
            assert ctl.tripped and ctl.watchdog_trips == 1
            # the W frame reaches the host: the link is lost, drive refuses
            await eventually(lambda: not motors.link_ok)
            assert "watchdog fired" in motors.lost_reason
            assert motors.stats.watchdog_reports == 1
            with pytest.raises(MotorLinkLost, match="watchdog fired"):
                motors.drive(cmd(0.5, 0.5))
            assert ctl.wheels == (0.0, 0.0)
            # once the loop decides to go on, a fresh drive frame moves the wheels again
            motors.reset_link()
            motors.drive(cmd(0.2, 0.2))
            await eventually(lambda: ctl.wheels == (0.2, 0.2))
            assert not ctl.tripped
            assert motors.link_ok


@loop_test
async def test_after_a_trip_only_a_fresh_drive_frame_moves_the_wheels():
    with FakeMotorController(heartbeat_timeout_s=0.05) as ctl:
        ctl.start()
        with serial.serial_for_url(ctl.port, baudrate=115200, timeout=0) as port:
            replies = RawReplies(port)
            port.write(mp.encode_drive(1, 400, 400))
            assert await replies.next() == mp.Ack(1, 400, 400)
            assert await replies.next() == mp.WatchdogFired(1, 50)
            assert ctl.wheels == (0.0, 0.0)
            port.write(mp.encode_heartbeat(2))
            assert await replies.next() == mp.Ack(2, 0, 0)
            port.write(mp.encode_drive(3, 100, 200))
            assert await replies.next() == mp.Ack(3, 100, 200)
            assert ctl.wheels == (0.1, 0.2)


# ----------------------------------------------------------------- the controller's answers


class RawReplies:
    """Controller replies read from a plain pyserial port, without blocking the loop."""

    def __init__(self, port: serial.Serial) -> None:
        self.port = port
        self.splitter = mp.LineSplitter()
        self.lines: list[bytes] = []

    async def next(self) -> mp.Message:
        def ready() -> bool:
            waiting = self.port.in_waiting
            if waiting:
                self.lines += self.splitter.feed(self.port.read(waiting))
            return bool(self.lines)

        await eventually(ready)
        return mp.decode(self.lines.pop(0))


def _framed(body: bytes) -> bytes:
    return b"$%s*%02X\n" % (body, mp.crc8(body))


@loop_test
async def test_controller_answers_bad_frames_with_error_codes():
    with FakeMotorController() as ctl:
        ctl.start()
        with serial.serial_for_url(ctl.port, baudrate=115200, timeout=0) as port:
            replies = RawReplies(port)
            port.write(mp.encode_drive(1, 300, 300))
            assert await replies.next() == mp.Ack(1, 300, 300)
            # line noise: rejected, the wheels keep the last command
            bad_crc = mp.encode_drive(2, 900, 900).replace(b"900,", b"901,")
            port.write(bad_crc)
            assert await replies.next() == mp.ErrorReply(1, mp.ErrorCode.BAD_CHECKSUM)
            assert ctl.wheels == (0.3, 0.3)
            # a verified frame that makes no sense: rejected and the wheels stop
            port.write(_framed(b"M,3,1500,0"))
            assert await replies.next() == mp.ErrorReply(1, mp.ErrorCode.OUT_OF_RANGE)
            assert ctl.wheels == (0.0, 0.0)
            port.write(_framed(b"M,4,x,0"))
            assert await replies.next() == mp.ErrorReply(1, mp.ErrorCode.BAD_FIELD)
            port.write(_framed(b"Q,5"))
            assert await replies.next() == mp.ErrorReply(1, mp.ErrorCode.UNKNOWN_TYPE)
            port.write(mp.encode_ack(6, 0, 0))  # a controller frame is no command
            assert await replies.next() == mp.ErrorReply(1, mp.ErrorCode.UNKNOWN_TYPE)
            # garbage, then a good frame: the splitter resyncs on "$"
            port.write(b"\x00\xffnoise$M,7,1" + mp.encode_drive(8, -250, 250))
            assert await replies.next() == mp.Ack(8, -250, 250)
            assert ctl.wheels == (-0.25, 0.25)
            assert sum(ctl.rejected.values()) == 5


# ----------------------------------------------------------------- faults


@loop_test
async def test_disconnect_names_the_port_and_the_controller_stops_by_itself():
    # MotorLinkLost on a disconnect is in the Motors contract (test_motors.py); here: what
    # the error says, and the controller side, cut off, stops the wheels on its own
    with FakeMotorController(heartbeat_timeout_s=0.1) as ctl:
        ctl.start()
        motors = SerialMotors(ctl.port)
        motors.drive(cmd(0.5, 0.5))
        await eventually(lambda: ctl.wheels == (0.5, 0.5))
        ctl.disconnect()
        with pytest.raises(MotorLinkLost) as info:
            motors.drive(cmd(0.5, 0.5))
        assert info.value.port == ctl.port
        assert ctl.port in str(info.value)
        assert "port failed" in motors.lost_reason
        motors.close()
        await eventually(lambda: ctl.wheels == (0.0, 0.0), timeout_s=0.5)
        assert ctl.watchdog_trips == 1


@loop_test
async def test_reset_link_reopens_a_failed_port_and_attaches_again():
    ports = []

    def keep(url, **kwargs):
        ports.append(serial.serial_for_url(url, **kwargs))
        return ports[-1]

    with FakeMotorController() as ctl:
        ctl.start()
        with SerialMotors(ctl.port, serial_factory=keep) as motors:
            assert motors.attach()
            # the port's descriptor turns into something that is no tty: ioctl fails
            null = os.open(os.devnull, os.O_RDWR)
            try:
                os.dup2(null, ports[0].fd)
            finally:
                os.close(null)
            with pytest.raises(MotorLinkLost, match="port failed"):
                motors.drive(cmd(0.2, 0.2))
            motors.reset_link()
            assert len(ports) == 2 and not ports[0].is_open
            motors.drive(cmd(0.2, 0.2))
            # counted without a call into the driver: the reader is attached again
            await eventually(lambda: motors.stats.acks == 1)
            assert ctl.wheels == (0.2, 0.2)
            assert motors.link_ok


@loop_test
async def test_a_vanished_port_fails_reset_link():
    with FakeMotorController() as ctl:
        ctl.start()
        with SerialMotors(ctl.port) as motors:
            ctl.close()  # the pty is gone, as an unplugged adapter's device node
            assert not motors.link_ok
            for _ in range(2):  # and again: the failed reopen left nothing half-open
                with pytest.raises(MotorError, match="could not open port"):
                    motors.reset_link()
            with pytest.raises(MotorLinkLost):
                motors.drive(cmd(0.1, 0.1))


@loop_test
async def test_mute_controller_loses_the_link_after_the_ack_timeout():
    ack_timeout_s = 0.15
    with FakeMotorController() as ctl:
        ctl.start()
        with SerialMotors(ctl.port, ack_timeout_s=ack_timeout_s) as motors:
            motors.drive(cmd(0.2, 0.2))
            await eventually(lambda: motors.stats.acks == 1 or not motors.link_ok)
            ctl.mute = True
            loop = asyncio.get_running_loop()
            muted_t = loop.time()
            with pytest.raises(MotorLinkLost, match="no acknowledgement"):
                while True:  # the control loop at 20 Hz
                    motors.drive(cmd(0.3, 0.3))
                    await asyncio.sleep(0.05)
            lost_after_s = loop.time() - muted_t
            assert ack_timeout_s < lost_after_s < ack_timeout_s + 0.1
            assert not motors.link_ok
            # the frames still arrive: the host's stop is obeyed
            assert ctl.wheels == (0.3, 0.3)
            motors.stop()
            await eventually(lambda: ctl.wheels == (0.0, 0.0))
            ctl.mute = False
            motors.reset_link()
            motors.drive(cmd(0.1, 0.1))
            await eventually(lambda: motors.link_ok and motors.stats.acks == 2)


@loop_test
async def test_corrupted_replies_are_counted_and_do_not_crash():
    with FakeMotorController() as ctl:
        ctl.start()
        with SerialMotors(ctl.port) as motors:
            ctl.corrupt_next = 3
            for i in range(6):
                motors.drive(cmd(0.1 * i, 0.0))
                await eventually(lambda n=i + 1: ctl.replies_sent == n)
            assert motors.link_ok
            stats = motors.stats
            assert stats.bad_replies == 3
            assert stats.acks == 3  # the 4th ack also covers the three lost ones
            assert ctl.corrupt_next == 0


@loop_test
async def test_an_ack_with_other_values_than_sent_loses_the_link():
    # a controller that applies something else than it was told: a raw pty plays it
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with SerialMotors(os.ttyname(slave)) as motors:
            motors.drive(cmd(0.5, 0.5))
            assert mp.decode(os.read(master, 64)) == mp.Drive(1, 500, 500)
            os.write(master, mp.encode_ack(1, 500, -500))
            await eventually(lambda: not motors.link_ok)
            assert "asked for (500, 500) per mille but the controller applied (500, -500)" in (
                motors.lost_reason
            )
    finally:
        os.close(master)
        os.close(slave)


# ----------------------------------------------------------------- URLs


def test_loop_url_opens_and_its_echo_is_not_an_ack():
    now_s = [100.0]
    with SerialMotors("loop://", ack_timeout_s=0.15, clock=lambda: now_s[0]) as motors:
        assert motors.attach() is False  # loop:// has no file descriptor
        motors.drive(WheelCommand(t=now_s[0], left=0.5, right=0.5))
        assert motors.stats.echoes == 1  # read back at once, and not taken as an ack
        now_s[0] += 0.1
        motors.drive(WheelCommand(t=now_s[0], left=0.5, right=0.5))
        assert motors.stats.echoes == 2
        assert motors.link_ok
        now_s[0] += 0.1
        with pytest.raises(MotorLinkLost, match="no acknowledgement of frame 1 for 0.200 s"):
            motors.drive(WheelCommand(t=now_s[0], left=0.5, right=0.5))
        stats = motors.stats
        assert stats.echoes == 2 and stats.acks == 0 and stats.frames_sent == 2
        assert not motors.link_ok


@loop_test
async def test_spy_url_dumps_the_traffic(tmp_path):
    dump = tmp_path / "spy.txt"
    ports = []

    def keep(url, **kwargs):
        ports.append(serial.serial_for_url(url, **kwargs))
        return ports[-1]

    with FakeMotorController() as ctl:
        ctl.start()
        try:
            with SerialMotors(f"spy://{ctl.port}?file={dump}", serial_factory=keep) as motors:
                motors.drive(cmd(0.5, 0.5))
                await eventually(lambda: motors.stats.acks == 1 or not motors.link_ok)
                assert motors.link_ok
        finally:
            # pyserial's spy:// opens its ?file= and never closes it, not even on close()
            ports[0].formatter.output.close()
    # pyserial's hex dump shows each frame's bytes and text: drive, ack, then close's stop
    lines = dump.read_text().splitlines()
    tx = [line for line in lines if " TX " in line]
    rx = [line for line in lines if " RX " in line]
    assert tx[0].endswith(mp.encode_drive(1, 500, 500).decode().replace("\n", "."))
    assert rx[0].endswith(mp.encode_ack(1, 500, 500).decode().replace("\n", "."))
    assert mp.encode_stop(2).decode().replace("\n", ".") in tx[-1]


# ----------------------------------------------------------------- construction


@pytest.mark.parametrize(
    ("kwargs", "text"),
    [
        ({"ack_timeout_s": -1}, "`ack_timeout_s` must be a number in (0, 5]; got -1"),
        ({"ack_timeout_s": float("nan")}, "`ack_timeout_s` must be a number in (0, 5]; got nan"),
        ({"write_timeout_s": 1.0}, "`write_timeout_s` must be a number in (0, 0.1]; got 1.0"),
        ({"baudrate": 0}, "`baudrate` must be a positive integer; got 0"),
    ],
)
def test_bad_parameters_are_named(kwargs, text):
    with pytest.raises(DriverConfigError) as info:
        SerialMotors("loop://", **kwargs)
    assert str(info.value) == text


def test_an_unknown_url_scheme_is_a_config_error():
    with pytest.raises(DriverConfigError, match="`url` must be a pyserial URL"):
        SerialMotors("nosuch://port")


def test_a_missing_device_is_a_motor_error_naming_it(tmp_path):
    missing = str(tmp_path / "ttyNONE")
    with pytest.raises(MotorError, match="could not open port") as info:
        SerialMotors(missing)
    assert missing in str(info.value)
    assert isinstance(info.value, OSError)


def test_a_constructor_that_fails_half_way_closes_the_port():
    opened = []

    class FailingLoop(protocol_loop.Serial):
        """pyserial's loopback, failing once it is open, as a port whose ioctl breaks."""

        broken = False

        def reset_input_buffer(self):
            if self.broken:
                raise serial.SerialException("reset_input_buffer failed")
            super().reset_input_buffer()

    def factory(url, **kwargs):
        port = FailingLoop(url, **kwargs)
        port.broken = True
        opened.append(port)
        return port

    with pytest.raises(MotorError, match="reset_input_buffer failed"):
        SerialMotors("loop://", serial_factory=factory)
    assert len(opened) == 1 and not opened[0].is_open


# ----------------------------------------------------------------- clocks


class OffsetClockLoop(asyncio.SelectorEventLoop):
    """A loop whose clock is far from ``time.monotonic()``, as a virtual clock is."""

    def time(self) -> float:
        return super().time() + 1.0e6


def test_the_fake_and_the_driver_keep_time_on_the_loop_clock():
    async def scenario():
        loop = asyncio.get_running_loop()
        with FakeMotorController(heartbeat_timeout_s=0.1) as ctl:
            ctl.start()
            with SerialMotors(ctl.port) as motors:
                motors.drive(cmd(0.5, 0.5))
                await eventually(lambda: ctl.wheels == (0.5, 0.5))
                await asyncio.sleep(0.05)
                assert ctl.wheels == (0.5, 0.5), "the watchdog fired before its timeout"
                assert motors.link_ok  # the ack's age is judged on the same clock
                await eventually(lambda: ctl.wheels == (0.0, 0.0))
                assert all(t > 1.0e6 for t, _, _ in ctl.trace)
                assert ctl.trace[-1][0] - ctl.trace[0][0] >= 0.1
                assert loop.time() > 1.0e6

    with asyncio.Runner(loop_factory=OffsetClockLoop) as runner:
        runner.run(asyncio.wait_for(scenario(), 10))


def test_the_fake_controller_needs_a_running_loop():
    with FakeMotorController() as ctl:
        with pytest.raises(RuntimeError, match="inside a running event loop"):
            ctl.start()
    with pytest.raises(DriverConfigError, match="`heartbeat_timeout_s` must be a number in"):
        FakeMotorController(heartbeat_timeout_s=0)

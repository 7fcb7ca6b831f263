"""The service: requests, the hardware lock, sd_notify, sessions over the socket, the dead-man.

The service runs here with the simulated drivers on the loop's real clock (a MuJoCo world
tied to monotonic time), in a thread of the test process (``run_service`` with
``signals=False``) or as a ``robot run`` subprocess.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import threading
import time
from pathlib import Path

import pytest

from robot.config import Config, load_config
from robot.hardware import HardwareBusy, hardware_lock
from robot.notify import Notifier, watchdog_period_s
from robot.record import MemoryRecorder
from robot.service import (
    RequestError,
    RunOptions,
    format_status_line,
    run_service,
    validate_command,
    validate_request,
)

pytestmark = pytest.mark.timeout(240)


def service_config(tmp_path: Path, **service: object) -> Config:
    cfg = load_config(None)
    cfg = cfg.replace("drivers", camera="sim", sonar="sim", motors="sim")
    return cfg.replace(
        "service",
        socket_path=str(tmp_path / "robot.sock"),
        lock_path=str(tmp_path / "hardware.lock"),
        runs_dir=str(tmp_path / "runs"),
        **service,
    )


def write_config(tmp_path: Path, **service: object) -> Path:
    lines = ['[drivers]\ncamera = "sim"\nsonar = "sim"\nmotors = "sim"\n', "[service]"]
    values = {
        "socket_path": str(tmp_path / "robot.sock"),
        "lock_path": str(tmp_path / "hardware.lock"),
        "runs_dir": str(tmp_path / "runs"),
        **service,
    }
    lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path = tmp_path / "robot.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


# -- requests ---------------------------------------------------------------------------------


def test_requests_are_validated_against_the_config_bounds() -> None:
    cfg = Config()
    request = validate_request({"op": "drive", "duration_s": 30, "speed_m_s": 0.2}, cfg, client="me")
    assert (request.kind, request.duration_s, request.goal, request.speed_m_s, request.client) == (
        "drive", 30.0, "tape", 0.2, "me"
    )
    cases = {
        "duration_s": ({"op": "drive", "duration_s": 1e6}, "[0.5, 600]"),
        "negative": ({"op": "drive", "duration_s": -1}, "`duration_s`"),
        "nan": ({"op": "drive", "duration_s": float("nan")}, "`duration_s`"),
        "bool": ({"op": "drive", "duration_s": True}, "`duration_s`"),
        "text": ({"op": "drive", "duration_s": "30"}, "`duration_s`"),
        "speed": ({"op": "drive", "speed_m_s": 2.0}, "`speed_m_s` must be a number in [0.01, 0.25]"),
        "goal": ({"op": "drive", "goal": "kitchen"}, "`goal` must be one of tape; got 'kitchen'"),
        "unknown": ({"op": "drive", "durration_s": 3}, "unknown key 'durration_s'"),
        "teleop goal": ({"op": "teleop", "goal": "tape"}, "unknown key 'goal'"),
        "op": ({"op": "fly"}, "`op` must be 'drive' or 'teleop'"),
    }
    for name, (msg, expected) in cases.items():
        with pytest.raises(RequestError, match=None) as info:
            validate_request(msg, cfg)
        assert expected in str(info.value), (name, str(info.value))
    assert validate_command({"op": "cmd", "linear_m_s": -0.1, "angular_rad_s": 1.0}, cfg) == (-0.1, 1.0)
    for msg in ({"linear_m_s": -0.5}, {"angular_rad_s": 99}, {"linear_m_s": 0.1, "speed": 1}):
        with pytest.raises(RequestError):
            validate_command(msg, cfg)


def test_status_line_shows_mode_speed_range_room_rates_and_overruns() -> None:
    line = format_status_line(
        {
            "mode": "drive",
            "command": {"source": "path", "reason": "follow"},
            "speed_m_s": 0.21,
            "range_m": 1.234,
            "room": None,
            "safety": [],
            "tasks": {"camera": {"hz": 30.0}, "sonar": {"hz": 15.9}, "path": {"hz": None}},
            "overruns": 2,
            "session": {"left_s": 12.4},
        },
        width=400,
    )
    for part in ("drive", "path:follow", "+0.21 m/s", "1.23 m", "room -", "camera:30", "sonar:16", "path:-", "overruns 2", "left 12 s"):
        assert part in line, (part, line)
    assert " at " not in line
    located = format_status_line({"mode": "drive", "pose": {"x_m": 1.234, "y_m": 5.0, "yaw_rad": 0.1, "sigma_m": 0.02,
                                                            "room": "Hall"}}, width=400)
    assert "at 1.23,5.00 (Hall)" in located


# -- the hardware lock ------------------------------------------------------------------------


def test_a_second_holder_of_the_hardware_is_refused_with_the_holder_named(tmp_path: Path) -> None:
    path = tmp_path / "run" / "hardware.lock"
    with hardware_lock(path, "robot run (service)"):
        info = json.loads(path.read_text())
        assert info["pid"] == os.getpid() and info["purpose"] == "robot run (service)"
        with pytest.raises(HardwareBusy, match=rf"in use by robot run \(service\) \(pid {os.getpid()}, user "):
            with hardware_lock(path, "robot drive (standalone)"):
                pass
    with hardware_lock(path, "robot calibrate motors"):  # released on exit: free again
        assert "calibrate" in path.read_text()


def test_an_unwritable_lock_path_names_the_path_and_the_key(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(Exception, match=r"cannot open the hardware lock .*file/lock.*`\[service\] lock_path`"):
        with hardware_lock(blocker / "lock", "x"):
            pass


# -- sd_notify --------------------------------------------------------------------------------


def _bind_notify_socket(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(5)
    return sock


def test_notifier_sends_to_a_path_and_to_an_abstract_socket(tmp_path: Path) -> None:
    path = str(tmp_path / "notify.sock")
    with contextlib.closing(_bind_notify_socket(path)) as server:
        n = Notifier(address=path)
        assert n.ready(status="holding") and n.watchdog() and n.stopping()
        assert [server.recv(4096) for _ in range(3)] == [b"READY=1\nSTATUS=holding", b"WATCHDOG=1", b"STOPPING=1"]
        n.close()
    name = f"robot-test-{os.getpid()}"
    with contextlib.closing(_bind_notify_socket(b"\0" + name.encode())) as server:
        n = Notifier(address="@" + name)
        assert n.watchdog()
        assert server.recv(4096) == b"WATCHDOG=1"
        n.close()
    silent = Notifier(address="")
    assert not silent.enabled and silent.ready() is False


def test_notifier_reports_a_send_failure_instead_of_swallowing_it(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    n = Notifier(address=str(tmp_path / "nobody-listens.sock"))
    assert n.watchdog() is False
    assert "sd_notify" in caplog.text


def test_watchdog_period_comes_from_systemd_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_period_s() == 2.0
    monkeypatch.setenv("WATCHDOG_PID", "1")  # meant for another process
    assert watchdog_period_s() is None


def test_a_watchdog_rate_too_slow_for_systemd_is_refused_before_touching_hardware(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    cfg = service_config(tmp_path).replace("loop", watchdog_hz=1.0)
    with pytest.raises(Exception, match=r"`\[loop\] watchdog_hz` = 1 .*WatchdogSec is 1 s"):
        run_service(RunOptions(cfg, signals=False))
    assert not (tmp_path / "hardware.lock").exists()


class NotifyListener:
    """systemd's side of sd_notify: every datagram on ``path`` with the time it arrived."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.received: list[tuple[float, bytes]] = []
        self._server = _bind_notify_socket(path)
        self._server.settimeout(0.05)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                message = self._server.recv(4096)
            except TimeoutError:
                continue
            self.received.append((time.monotonic(), message))  # stamped on arrival

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._server.close()


# -- the service in a thread of this process --------------------------------------------------


class ThreadService:
    """``run_service`` on a thread, with the sim drivers, memory recordings and no plots."""

    def __init__(self, cfg: Config, notify: str | None = None) -> None:
        self.cfg = cfg
        self.ready = threading.Event()
        self.service = None
        self.recorders: list[MemoryRecorder] = []
        self.error: Exception | None = None

        def factory(run_dir: Path, cfg: Config, kind: str) -> MemoryRecorder:
            recorder = MemoryRecorder()
            self.recorders.append(recorder)
            return recorder

        def on_ready(service) -> None:  # type: ignore[no-untyped-def]
            self.service = service
            self.ready.set()

        self.options = RunOptions(cfg, signals=False, plots=False, recorder_factory=factory, on_ready=on_ready)
        self.notify = notify
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.status = run_service(self.options)
        except Exception as exc:  # noqa: BLE001 -- reported by the test
            self.error = exc
        finally:
            self.ready.set()

    def __enter__(self) -> ThreadService:
        self.thread.start()
        assert self.ready.wait(180), "service did not become ready"
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc: object) -> None:
        if self.options.stop is not None:
            self.options.stop("test_end")
        self.thread.join(60)
        assert not self.thread.is_alive()

    @property
    def fw(self):  # type: ignore[no-untyped-def]
        return self.service.fw  # type: ignore[union-attr]

    def trace(self) -> list:
        return list(self.fw.motors.trace)

    def call(self, fn, *args):  # type: ignore[no-untyped-def]
        """Run ``fn(*args)`` on the service's loop thread and return its result."""
        loop = self.fw.runtime._loop
        done = threading.Event()
        box: list = []

        def job() -> None:
            box.append(fn(*args))
            done.set()

        loop.call_soon_threadsafe(job)
        assert done.wait(10)
        return box[0]


async def _request(path: str, *messages: dict, read_until_end: bool = False, limit_s: float = 60.0) -> list[dict]:
    reader, writer = await asyncio.open_unix_connection(path)
    replies: list[dict] = []
    try:
        for msg in messages:
            writer.write((json.dumps(msg) + "\n").encode())
            await writer.drain()
            while True:
                reply = json.loads(await asyncio.wait_for(reader.readline(), 10))
                replies.append(reply)
                if "ok" in reply:
                    break
        if read_until_end:
            async with asyncio.timeout(limit_s):
                while True:
                    line = await reader.readline()
                    if not line:
                        break
                    replies.append(json.loads(line))
                    if replies[-1].get("event") == "end":
                        break
    finally:
        writer.close()
    return replies


def request(path: str, *messages: dict, **kw: object) -> list[dict]:
    return asyncio.run(_request(path, *messages, **kw))  # type: ignore[arg-type]


def moving(trace: list) -> list:
    return [c for c in trace if not c.is_stop]


def test_service_holds_the_motors_runs_a_bounded_drive_and_refuses_a_second(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level("INFO", logger="robot")  # as `robot run` sets it
    cfg = service_config(tmp_path)
    path = cfg.service.socket_path
    with ThreadService(cfg) as svc:
        assert oct(os.stat(path).st_mode & 0o777) == "0o660"
        time.sleep(1.5)
        status = request(path, {"op": "status"})[0]["status"]
        assert status["mode"] == "hold" and status["command"]["reason"] in ("held", "range_missing")
        assert moving(svc.trace()) == [], "the motors moved before any drive was requested"
        assert status["tasks"]["control"]["hz"] == pytest.approx(20, abs=3)

        results: dict[str, list[dict]] = {}
        first = threading.Thread(
            target=lambda: results.setdefault(
                "first", request(path, {"op": "drive", "duration_s": 3.0}, read_until_end=True)
            )
        )
        first.start()
        time.sleep(1.0)
        second = request(path, {"op": "drive", "duration_s": 5})
        assert second[0]["ok"] is False and second[0]["error"].startswith("busy: a drive started by ")
        first.join(30)
        events = results["first"]
        assert events[0]["ok"] and events[0]["event"] == "started"
        statuses = [e for e in events if e.get("event") == "status"]
        assert len(statuses) >= 8 and statuses[-1]["mode"] == "drive"
        end = events[-1]
        assert end["event"] == "end" and end["reason"] == "duration"
        run_dir = Path(end["run_dir"])
        assert run_dir.parent == tmp_path / "runs" and "summary.json" in end["files"]
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["end_reason"] == "duration" and summary["duration_s"] == pytest.approx(3.0, abs=0.1)
        assert summary["distance_m"] > 0.2
        assert moving(svc.trace()), "the drive never moved the robot"
        # after the drive: held again, the last command zero, and it stays zero
        time.sleep(0.5)
        after = svc.trace()
        assert after[-1].is_stop
        time.sleep(0.5)
        assert moving(svc.trace()[len(after):]) == []
        assert request(path, {"op": "status"})[0]["status"]["mode"] == "hold"
        assert svc.recorders and svc.recorders[0].get("command")
        assert any("drive started" in v["message"] for _, v in svc.recorders[0].get("log")), "log lines not recorded"


def test_bad_requests_get_one_line_errors_and_the_service_keeps_holding(tmp_path: Path) -> None:
    cfg = service_config(tmp_path)
    path = cfg.service.socket_path
    with ThreadService(cfg) as svc:
        replies = asyncio.run(_raw_lines(path, [b"{not json\n", b"[1, 2]\n", b'{"op": "fly"}\n', b'{"op": "drive", "duration_s": 1e9}\n',
                                                b'{"op": "cmd", "linear_m_s": 0.1}\n', b'{"op": "status"}\n']))
        errors = [r.get("error", "") for r in replies[:5]]
        assert errors[0].startswith("malformed JSON")
        assert "JSON object" in errors[1]
        assert "`op` must be one of" in errors[2]
        assert "`duration_s` must be a number in [0.5, 600]" in errors[3]
        assert "only on the connection that started a teleop" in errors[4]
        assert all("\n" not in e for e in errors)
        assert replies[5]["ok"] and replies[5]["status"]["mode"] == "hold"
        too_long = asyncio.run(_raw_lines(path, [b'{"op": "status", "x": "' + b"a" * 70000 + b'"}\n']))
        assert "longer than" in too_long[0]["error"]
        assert request(path, {"op": "status"})[0]["ok"]
        assert moving(svc.trace()) == []


async def _raw_lines(path: str, lines: list[bytes]) -> list[dict]:
    reader, writer = await asyncio.open_unix_connection(path)
    out = []
    try:
        for line in lines:
            writer.write(line)
            await writer.drain()
            out.append(json.loads(await asyncio.wait_for(reader.readline(), 10)))
    finally:
        writer.close()
    return out


def test_closing_the_connection_ends_the_drive_and_stops_the_motors(tmp_path: Path) -> None:
    cfg = service_config(tmp_path)
    path = cfg.service.socket_path

    async def drive_then_vanish() -> float:
        reader, writer = await asyncio.open_unix_connection(path)
        writer.write(b'{"op": "drive", "duration_s": 30}\n')
        await writer.drain()
        assert json.loads(await reader.readline())["ok"]
        await asyncio.sleep(2.0)
        writer.transport.abort()  # as a killed client or a dropped ssh session does
        return time.monotonic()

    with ThreadService(cfg) as svc:
        time.sleep(1.0)
        gone_at = asyncio.run(drive_then_vanish())
        time.sleep(0.5)
        trace = svc.trace()
        assert moving(trace), "never drove"
        last_moving = max(c.t for c in moving(trace))
        assert last_moving < gone_at + 0.1, f"motors still driven {last_moving - gone_at:.3f} s after the client vanished"
        assert trace[-1].is_stop
        assert request(path, {"op": "status"})[0]["status"]["mode"] == "hold"


def test_teleop_dead_man_stops_within_its_time_and_only_the_owner_commands(tmp_path: Path) -> None:
    cfg = service_config(tmp_path)
    path = cfg.service.socket_path
    deadman = cfg.service.deadman_s

    async def session() -> tuple[list[float], list[dict]]:
        reader, writer = await asyncio.open_unix_connection(path)

        async def send(obj: dict) -> dict:
            writer.write((json.dumps(obj) + "\n").encode())
            await writer.drain()
            while True:
                reply = json.loads(await reader.readline())
                if "ok" in reply:
                    return reply

        replies = [await send({"op": "teleop", "duration_s": 20})]
        sent: list[float] = []
        # a held key: auto-repeat at 30 Hz for 1 s, then released
        for _ in range(30):
            replies.append(await send({"op": "cmd", "linear_m_s": 0.2, "angular_rad_s": 0.0}))
            sent.append(time.monotonic())
            await asyncio.sleep(1 / 30)
        await asyncio.sleep(1.0)
        # another key, then the space bar
        replies.append(await send({"op": "cmd", "linear_m_s": 0.0, "angular_rad_s": 1.0}))
        await asyncio.sleep(0.1)
        replies.append(await send({"op": "cmd", "linear_m_s": 0.0, "angular_rad_s": 0.0}))
        sent.append(time.monotonic())
        other = await _request(path, {"op": "cmd", "linear_m_s": 0.2})
        replies.append(other[0])
        replies.append(await send({"op": "stop"}))
        writer.close()
        return sent, replies

    with ThreadService(cfg) as svc:
        time.sleep(1.5)
        sent, replies = asyncio.run(session())
        time.sleep(0.3)
        assert replies[0]["ok"] and replies[0]["event"] == "started"
        assert all(r["ok"] for r in replies[1:-2])
        assert replies[-2]["ok"] is False and "only on the connection" in replies[-2]["error"]
        trace = svc.trace()
        forward = [c for c in trace if c.left > 0 and c.right > 0]
        assert forward, "the held key never drove the robot"
        release = sent[29]  # the last repeat of the held key
        first_stop = min(c.t for c in trace if c.t > release and c.is_stop)
        assert first_stop - release <= deadman + 0.02, f"stopped {first_stop - release:.3f} s after the release"
        assert not [c for c in trace if c.left > 0 and c.right > 0 and c.t > release + deadman + 0.02]
        spin = [c for c in trace if c.left < 0 < c.right]
        assert spin, "the turn key did nothing"
        space = sent[30]
        assert max(c.t for c in spin) <= space + 0.02
        recorder = svc.recorders[-1]
        sources = {v.source for _, v in recorder.get("command")}
        assert "operator" in sources


def test_teleop_under_an_obstacle_stop_allows_backing_away_only(tmp_path: Path) -> None:
    from robot.control import Arbiter
    from robot.state import Command, SafetyVerdict

    cfg = Config()
    arbiter = Arbiter(cfg.control)
    ahead = SafetyVerdict(1.0, ("obstacle",))
    forward = Command(1.0, 0.2, 0.0, "operator", "teleop")
    back = Command(1.0, -0.3, 0.5, "operator", "teleop")
    assert arbiter.decide(1.0, ahead, operator=forward).is_stop
    backing = arbiter.decide(1.0, ahead, operator=back)
    assert backing.linear_m_s == -cfg.control.slow_m_s and backing.angular_rad_s == 0.5
    for reasons in (("frame_stale",), ("obstacle", "motor_link"), ("range_stale",)):
        assert arbiter.decide(1.0, SafetyVerdict(1.0, reasons), operator=back).is_stop


def test_watchdog_pings_come_from_the_loop_and_stop_when_it_freezes(tmp_path: Path) -> None:
    cfg = service_config(tmp_path)
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    notify_path, received = listener.path, listener.received
    old = os.environ.get("NOTIFY_SOCKET")
    os.environ["NOTIFY_SOCKET"] = notify_path
    try:
        with ThreadService(cfg) as svc:
            time.sleep(2.6)
            frozen_at = time.monotonic()
            svc.call(time.sleep, 2.0)  # the loop thread blocked for 2 s
            thawed_at = frozen_at + 2.0
            time.sleep(2.0)
            # the control task killed: the loop runs on but the watchdog is no longer fed
            killed_at = time.monotonic()
            svc.call(svc.fw.loop.tasks["control"].kill)
            time.sleep(1.5)
    finally:
        if old is None:
            os.environ.pop("NOTIFY_SOCKET", None)
        else:
            os.environ["NOTIFY_SOCKET"] = old
        listener.close()
    kinds = [m.split(b"\n")[0] for _, m in received]
    assert kinds[0] == b"STATUS=warming the Numba kernels" and b"READY=1" in kinds
    assert kinds.index(b"STATUS=warming the models") < kinds.index(b"READY=1")
    pings = [t for t, m in received if m == b"WATCHDOG=1"]
    before = [t for t in pings if t < frozen_at]
    gaps = [b - a for a, b in zip(before, before[1:], strict=False)]
    period = 1 / cfg.loop.watchdog_hz
    assert len(before) >= 3 and all(abs(g - period) < 0.1 for g in gaps), gaps
    assert not [t for t in pings if frozen_at + 0.05 < t < thawed_at - 0.05], "pinged while the loop was frozen"
    assert [t for t in pings if thawed_at < t < killed_at], "pings did not resume after the freeze"
    assert not [t for t in pings if t > killed_at + period + 0.1], "pinged with the control task dead"
    assert kinds[-1] == b"STOPPING=1"


# -- `robot run` as systemd starts it, and `robot drive` against it ----------------------------


def _robot(*args: str, **kw):  # type: ignore[no-untyped-def]
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), **kw.pop("env", {})}
    return subprocess.Popen([sys.executable, "-m", "robot", *args], env=env, **kw)


def _wait_for(predicate, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_robot_run_under_a_notify_socket_ready_watchdog_freeze_and_sigterm(tmp_path: Path) -> None:
    import signal
    import subprocess

    from robot.recording import Recording

    config = write_config(tmp_path)
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    notify_path, received = listener.path, listener.received
    proc = _robot(
        "run", "--config", str(config), "--no-plots",
        env={"NOTIFY_SOCKET": notify_path, "WATCHDOG_USEC": "2000000"},
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        _wait_for(lambda: any(m.startswith(b"READY=1") for _, m in received), 180, "READY=1")
        time.sleep(2.2)
        # a drive, so that SIGTERM catches the motors turning (the connection stays open: it is
        # the drive's lifeline)
        client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        client.connect(str(tmp_path / "robot.sock"))
        client.sendall(b'{"op": "drive", "duration_s": 60}\n')
        assert json.loads(client.makefile().readline())["ok"]
        time.sleep(1.5)
        frozen_at = time.monotonic()
        proc.send_signal(signal.SIGSTOP)  # the whole process frozen
        time.sleep(1.6)
        proc.send_signal(signal.SIGCONT)
        thawed_at = time.monotonic()
        time.sleep(1.6)
        term_at = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    assert proc.returncode == 128 + signal.SIGTERM, stderr.decode()[-2000:]
    ready_at = next(t for t, m in received if m.startswith(b"READY=1"))
    pings = [t for t, m in received if m == b"WATCHDOG=1"]
    steady = [t for t in pings if ready_at < t < frozen_at]
    assert len(steady) >= 6
    rate = (len(steady) - 1) / (steady[-1] - steady[0])
    assert rate == pytest.approx(2.0, rel=0.1), f"watchdog pings at {rate:.2f} Hz, configured 2 Hz"
    assert not [t for t in pings if frozen_at + 0.05 < t < thawed_at - 0.05], "pinged while frozen"
    assert [t for t in pings if thawed_at < t < term_at], "pings did not come back after the freeze"
    stopping = [t for t, m in received if m.startswith(b"STOPPING=1")]
    assert stopping and stopping[0] >= term_at, stderr.decode()[-3000:]
    # the interrupted drive's recording: the wheels end at zero
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 1
    summary = json.loads((runs[0] / "summary.json").read_text())
    assert summary["end_reason"] == "SIGTERM"
    wheels = [m.value for m in Recording(runs[0], topics=["/wheels"])]
    assert any(w["left"] != 0 or w["right"] != 0 for w in wheels), "the drive never moved the wheels"
    assert wheels[-1]["left"] == 0.0 and wheels[-1]["right"] == 0.0


def test_robot_drive_through_the_service_live_status_run_folder_and_a_refused_second(tmp_path: Path) -> None:
    import signal
    import subprocess

    config = write_config(tmp_path)
    service = _robot("run", "--config", str(config), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_for(lambda: (tmp_path / "robot.sock").exists(), 180, "the service's socket")
        time.sleep(1.0)
        drive = _robot("drive", "--config", str(config), "--duration", "5", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(2.0)
        second = _robot("drive", "--config", str(config), "--duration", "5", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        _, second_err = second.communicate(timeout=60)
        _, drive_err = drive.communicate(timeout=120)
    finally:
        service.send_signal(signal.SIGTERM)
        _, service_err = service.communicate(timeout=60)
    assert second.returncode == 2
    assert "refused the drive: busy: a drive started by " in second_err.decode()
    text = drive_err.decode()
    assert drive.returncode == 0, text
    status_lines = [line for line in text.splitlines() if line.startswith("drive ") and " m/s " in line]
    assert len(status_lines) >= 3, text  # not a terminal: one line a second
    assert "range" in status_lines[-1] and "Hz camera:" in status_lines[-1] and "overruns" in status_lines[-1]
    assert "drive ended: duration" in text
    run_dir = Path(text.split("run folder: ")[1].split()[0])
    assert run_dir.parent == tmp_path / "runs"
    files = {p.name for p in run_dir.iterdir()}
    assert {"summary.json", "recording-0000.mcap", "report"} <= files, files
    plots = {p.name for p in (run_dir / "report").iterdir()}
    assert {"report.html", "trajectory.png", "range.png", "commands.png", "timing.png", "detections.png"} <= plots, plots
    assert json.loads((run_dir / "summary.json").read_text())["end_reason"] == "duration"


def test_standalone_drive_owns_the_hardware_and_a_second_process_is_told_who_has_it(tmp_path: Path) -> None:
    import subprocess

    config = write_config(tmp_path)
    first = _robot("drive", "--config", str(config), "--duration", "4", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for(lambda: (tmp_path / "hardware.lock").exists() and (tmp_path / "hardware.lock").read_text(), 120, "the lock")
    second = _robot("drive", "--config", str(config), "--duration", "4", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, second_err = second.communicate(timeout=120)
    _, first_err = first.communicate(timeout=180)
    assert first.returncode == 0, first_err.decode()[-2000:]
    assert "no service on" in first_err.decode() and "run folder: " in first_err.decode()
    assert second.returncode == 2
    line = second_err.decode().strip().splitlines()[-1]
    assert line.startswith("robot: error: the robot's hardware is in use by robot drive (standalone) (pid ")


def test_keys_decode_to_commands() -> None:
    from robot.teleop import KeyDecoder, key_command

    decoder = KeyDecoder()
    assert list(decoder.feed(b"w \x1b[A\x1b")) == ["w", "space", "up"]
    assert list(decoder.feed(b"[Dx\x03")) == ["left", "x", "ctrl-c"]  # an escape split across reads
    assert key_command("w", 0.2, 1.5, 0.1) == (0.2, 0.0)
    assert key_command("down", 0.2, 1.5, 0.1) == (-0.1, 0.0)
    assert key_command("d", 0.2, 1.5, 0.1) == (0.0, -1.5)
    assert key_command("space", 0.2, 1.5, 0.1) == (0.0, 0.0)
    assert key_command("z", 0.2, 1.5, 0.1) is None


def test_robot_teleop_in_a_terminal_drives_while_a_key_is_held_and_records_demonstrations(tmp_path: Path) -> None:
    import signal
    import subprocess

    from robot.recording import read_demonstrations

    config = write_config(tmp_path)
    service = _robot("run", "--config", str(config), "--no-plots", stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    master, slave = os.openpty()
    output = bytearray()
    try:
        _wait_for(lambda: (tmp_path / "robot.sock").exists(), 180, "the service's socket")
        time.sleep(1.0)
        teleop = _robot("teleop", "--config", str(config), "--duration", "30", stdin=slave, stdout=slave, stderr=slave)
        os.close(slave)

        def drain() -> None:
            while True:
                try:
                    data = os.read(master, 4096)
                except OSError:
                    return
                if not data:
                    return
                output.extend(data)

        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
        _wait_for(lambda: b"teleop: w/a/s/d" in output, 60, "the teleop prompt")
        for _ in range(45):  # 'w' held for 1.5 s (auto-repeat at 30 Hz)
            os.write(master, b"w")
            time.sleep(1 / 30)
        time.sleep(1.0)
        os.write(master, b"x")
        assert teleop.wait(60) == 0, output.decode(errors="replace")[-2000:]
        reader.join(5)
    finally:
        os.close(master)
        service.send_signal(signal.SIGTERM)
        service.communicate(timeout=60)
    text = output.decode(errors="replace")
    assert "teleop ended: stop_request" in text
    run_dir = Path(text.split("run folder (demonstrations): ")[1].split()[0])
    demos = list(read_demonstrations(run_dir))
    assert len(demos) >= 20, len(demos)  # every frame recorded (30 per second on an idle machine)
    assert all(d.bgr.shape == (240, 320, 3) for d in demos[:3])
    driven = [d for d in demos if d.source == "operator" and d.linear_m_s > 0]
    assert len(driven) >= 10, "too few frames paired with the operator's forward command"
    # after the key was let go, the frames are paired with a stop
    assert demos[-1].linear_m_s == 0.0


def test_a_boot_mission_starts_once_per_boot_never_again_after_a_restart(tmp_path: Path) -> None:
    from robot.service import claim_boot_mission

    boot = tmp_path / "boot_id"
    boot.write_text("1111-aaaa\n")
    runs = tmp_path / "runs"
    assert claim_boot_mission(runs, boot)
    assert not claim_boot_mission(runs, boot)  # the service restarted in the same boot
    boot.write_text("2222-bbbb\n")  # rebooted
    assert claim_boot_mission(runs, boot)
    assert not claim_boot_mission(runs, tmp_path / "missing")


def test_robot_drive_flags_out_of_bounds_are_one_line_usage_errors(tmp_path: Path) -> None:
    import subprocess
    import sys

    config = write_config(tmp_path)
    cases = {
        ("--duration", "100000"): "robot: error: `--duration` must be a number in [0.5, 600] s; got 100000.0",
        ("--speed", "3"): "robot: error: `--speed` must be a number in [0.01, 0.25] m/s; got 3.0",
        ("--goal", "moon"): "robot: error: `--goal` must be one of tape; got 'moon'",
    }
    for args, expected in cases.items():
        done = subprocess.run(
            [sys.executable, "-m", "robot", "drive", "--config", str(config), *args], capture_output=True, text=True, timeout=60
        )
        assert done.returncode == 2 and done.stderr.strip() == expected, (args, done.stderr)
    assert not (tmp_path / "hardware.lock").exists(), "a refused request touched the hardware"


def test_an_ssh_drop_sighup_to_robot_drive_stops_the_drive_and_prints_the_run_folder(tmp_path: Path) -> None:
    import signal
    import subprocess

    config = write_config(tmp_path)
    service = _robot("run", "--config", str(config), "--no-plots", stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_for(lambda: (tmp_path / "robot.sock").exists(), 180, "the service's socket")
        time.sleep(1.0)
        drive = _robot("drive", "--config", str(config), "--duration", "60", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(3.0)
        hup_at = time.monotonic()
        drive.send_signal(signal.SIGHUP)
        _, err = drive.communicate(timeout=60)
        ended_in = time.monotonic() - hup_at
        status = request(str(tmp_path / "robot.sock"), {"op": "status"})[0]["status"]
    finally:
        service.send_signal(signal.SIGTERM)
        service.communicate(timeout=60)
    text = err.decode()
    assert drive.returncode == 128 + signal.SIGHUP, text
    assert "drive ended: stop_request" in text and "run folder: " in text
    assert ended_in < 5.0
    assert status["mode"] == "hold" and status["command"]["linear_m_s"] == 0.0
    run_dir = Path(text.split("run folder: ")[1].split()[0])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["end_reason"].startswith("stop_request") and summary["duration_s"] < 10

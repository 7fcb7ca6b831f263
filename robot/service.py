"""The service on the robot (``robot run``) and the sessions it runs: drives and tele-operation.

On start the service takes the hardware lock, opens the drivers, warms the Numba kernels and
starts the control loop with the motors **held**: perception and safety run, every command is
zero, until a session is requested. systemd hears ``READY=1`` at the loop's first watchdog tick,
``WATCHDOG=1`` from every later one (only while the control task keeps ticking) and
``STOPPING=1`` on the way out. A restart therefore never resumes motion by itself: a new process
starts held.

Sessions come over a local Unix socket (``[service] socket_path``, mode 0660, group
``[service] socket_group``; no network listener), one JSON object per line (docs/service.md):

``{"op": "status"}``                                    the status (mode, speed, range, tasks)
``{"op": "drive", "duration_s": 30, "goal": "tape", "speed_m_s": 0.2}``  a bounded drive
``{"op": "teleop", "duration_s": 120}``                 tele-operation from this connection
``{"op": "cmd", "linear_m_s": 0.2, "angular_rad_s": 0}`` an operator command (teleop only)
``{"op": "stop"}``                                      end the running session

Replies are ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``; a session's connection
then receives ``{"event": "status", ...}`` lines and a final ``{"event": "end", "reason": ...,
"run_dir": ...}``. One session at a time: a second request is refused naming the first. The
connection that started a session is its lifeline: when it closes (Ctrl-C, ssh drop, a killed
client) the session ends and the motors stop. An operator command expires ``[service]
deadman_s`` after it arrived (the dead-man), stopping the motors at that instant.

Each session writes a run folder under ``[service] runs_dir``: the MCAP recording, its
``summary.json`` and the report's plots.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import grp
import json
import logging
import math
import os
import shutil
import signal
import socket
import struct
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from drivers.types import RangeState
from robot.app import Firmware
from robot.config import Config
from robot.errors import UsageError
from robot.loop import Runtime
from robot.notify import Notifier, watchdog_period_s
from robot.record import NullRecorder, Recorder
from robot.state import Command

log = logging.getLogger(__name__)

#: longest request line accepted on the socket
MAX_LINE_BYTES = 64 * 1024
#: goals a drive can be given; "tape" follows the floor tape (the room goals come with the
#: place model)
GOALS: tuple[str, ...] = ("tape",)
#: how often a session's client gets a status line
STATUS_PERIOD_S = 0.25
#: longest a run's report may take before it is given up
REPORT_TIMEOUT_S = 300.0


def _objects_status(objects: Any) -> list[dict[str, Any]] | None:
    """The latest frame's obstacles by class and floor point (MLP), for the status line;
    ``None`` while the objects task is off or has not run."""
    if objects is None:
        return None
    return [
        {"label": o.label, "x_m": round(o.floor_m[0], 2), "y_m": round(o.floor_m[1], 2)}
        if o.floor_m is not None else {"label": o.label, "x_m": None, "y_m": None}
        for o in objects.items if o.is_obstacle
    ]


def _tracks_status(tracks: Any) -> list[dict[str, Any]] | None:
    """The confirmed tracks by id, class, floor point and velocity, for the status line;
    ``None`` while the objects task is off or has not run."""
    if tracks is None:
        return None
    return [
        {"id": t.id, "label": t.label, "x_m": round(t.floor_m[0], 2), "y_m": round(t.floor_m[1], 2),
         "vx_m_s": round(t.velocity_m_s[0], 2), "vy_m_s": round(t.velocity_m_s[1], 2), "moving": t.moving}
        for t in tracks.confirmed
    ]


def _pose_status(pose: Any) -> dict[str, Any] | None:
    """The localization's belief for the status line; ``None`` while it is off or has not run."""
    if pose is None:
        return None
    return {"x_m": round(pose.x, 3), "y_m": round(pose.y, 3), "yaw_rad": round(pose.yaw, 3),
            "sigma_m": round(pose.sigma_m, 3), "room": pose.room}


class RequestError(UsageError):
    """A request the service refuses; the message goes back to the client, the service goes on."""


@dataclass(frozen=True)
class SessionRequest:
    kind: str  # "drive" or "teleop"
    duration_s: float
    goal: str = "tape"
    speed_m_s: float | None = None
    #: who asked: pid, uid of the peer process (``SO_PEERCRED``), or this process
    client: str = ""


def _number(msg: dict[str, Any], key: str, default: float | None, lo: float, hi: float, unit: str) -> float | None:
    value = msg.get(key, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or not lo <= value <= hi:
        raise RequestError(f"`{key}` must be a number in [{lo:g}, {hi:g}] {unit}; got {value!r}")
    return float(value)


def validate_request(msg: Any, cfg: Config, *, client: str = "") -> SessionRequest:
    """A ``drive`` or ``teleop`` request checked against the config's bounds."""
    op = msg.get("op") if isinstance(msg, dict) else None
    if op not in ("drive", "teleop"):
        raise RequestError(f"`op` must be 'drive' or 'teleop' to start a session; got {op!r}")
    allowed = {"op", "duration_s", "speed_m_s"} | ({"goal"} if op == "drive" else set())
    unknown = sorted(set(msg) - allowed)
    if unknown:
        raise RequestError(f"unknown key {unknown[0]!r} in a {op} request; allowed: {', '.join(sorted(allowed))}")
    duration = _number(msg, "duration_s", 30.0, 0.5, cfg.service.max_drive_s, "s")
    speed = _number(msg, "speed_m_s", None, 0.01, cfg.control.cruise_m_s, "m/s")
    goal = msg.get("goal", "tape")
    if goal not in GOALS:
        raise RequestError(f"`goal` must be one of {', '.join(GOALS)}; got {goal!r}")
    assert duration is not None
    return SessionRequest(op, duration, goal, speed, client)


def validate_command(msg: dict[str, Any], cfg: Config) -> tuple[float, float]:
    unknown = sorted(set(msg) - {"op", "linear_m_s", "angular_rad_s"})
    if unknown:
        raise RequestError(f"unknown key {unknown[0]!r} in a cmd request; allowed: angular_rad_s, linear_m_s, op")
    c = cfg.control
    linear = _number(msg, "linear_m_s", 0.0, -c.slow_m_s, c.cruise_m_s, "m/s")
    angular = _number(msg, "angular_rad_s", 0.0, -c.max_angular_rad_s, c.max_angular_rad_s, "rad/s")
    assert linear is not None and angular is not None
    return linear, angular


@dataclass
class Session:
    id: str
    request: SessionRequest
    run_dir: Path
    started_t: float
    started_utc: str
    recorder: Recorder
    odometry_start_m: float
    stop_events_start: int
    deadline: asyncio.TimerHandle | None = None
    end_reason: str | None = None
    ended_t: float | None = None
    #: receives the session's status and end events (the client's connection, or a printer)
    sink: Callable[[dict[str, Any]], None] | None = None
    done: asyncio.Event = field(default_factory=asyncio.Event)
    result: dict[str, Any] = field(default_factory=dict)

    def describe(self, now: float) -> dict[str, Any]:
        left = self.started_t + self.request.duration_s - now
        return {
            "id": self.id,
            "kind": self.request.kind,
            "goal": self.request.goal,
            "speed_m_s": self.request.speed_m_s,
            "duration_s": self.request.duration_s,
            "elapsed_s": round(now - self.started_t, 2),
            "left_s": round(max(0.0, left), 2),
            "client": self.request.client,
            "run_dir": str(self.run_dir),
        }


RecorderFactory = Callable[[Path, Config, str], Recorder]


def mcap_recorder(run_dir: Path, cfg: Config, kind: str) -> Recorder:
    """The run's MCAP recorder (every frame for tele-operation: they are the demonstrations)."""
    from robot.recording import McapRecorder

    s = cfg.service
    return McapRecorder(
        run_dir,
        frame_every=1 if kind == "teleop" else s.frame_every,
        jpeg_quality=s.jpeg_quality,
        flush_s=s.flush_s,
        max_file_mb=s.max_file_mb,
        min_free_mb=s.min_free_mb,
    )


class Service:
    """Holds the firmware, runs one session at a time, answers the socket."""

    def __init__(
        self,
        cfg: Config,
        fw: Firmware,
        *,
        notifier: Notifier | None = None,
        recorder_factory: RecorderFactory = mcap_recorder,
        plots: bool = True,
        world: Any = None,
    ) -> None:
        self.cfg = cfg
        self.fw = fw
        self.notifier = notifier or Notifier(address="")
        self.recorder_factory = recorder_factory
        self.plots = plots
        self.world = world
        self.session: Session | None = None
        self.sessions_run = 0
        self.ready = asyncio.Event()
        self.watchdog_pings = 0
        self._rates: dict[str, float] = {}
        self._rate_snapshot: tuple[float, dict[str, int]] | None = None
        self._operator_timer: asyncio.TimerHandle | None = None
        self._log_handler: logging.Handler | None = None
        #: the process is on its way out (a signal): sessions end without their report
        self.stopping = False
        self._server: asyncio.AbstractServer | None = None
        self._clients: set[asyncio.Task[None]] = set()
        self._background: set[asyncio.Future[Any]] = set()
        fw.motors_enabled = False
        fw.watchdog_hook = self._watchdog_tick

    # -- systemd ------------------------------------------------------------------------------
    def _watchdog_tick(self) -> None:
        """Called by the loop's watchdog task: READY the first time, then WATCHDOG=1 while the
        control task is alive and ticking (a stalled control task stops the pings, and systemd
        restarts the service; its ExecStopPost drives the motor pins low)."""
        fw = self.fw
        now = fw.runtime.now()
        control = fw.loop.tasks["control"]
        last = control.last_step_end if control.last_step_end is not None else fw.loop.start_time or now
        healthy = control.alive and now - last <= 3 * control.period_s
        if not self.ready.is_set():
            self.ready.set()
            self.notifier.ready(status="holding: motors stopped until a drive is requested")
            log.info("ready: holding, motors stopped")
            return
        if healthy:
            self.notifier.watchdog()
            self.watchdog_pings += 1
        else:
            log.error("control task not ticking (last step %.3f s ago): not feeding the watchdog", now - last)
        self._update_rates(now)

    def _update_rates(self, now: float) -> None:
        ticks = {name: t.stats.ticks for name, t in self.fw.loop.tasks.items()}
        if self._rate_snapshot is not None:
            t0, before = self._rate_snapshot
            if now - t0 >= 0.9:
                self._rates = {n: round((ticks[n] - before.get(n, 0)) / (now - t0), 1) for n in ticks}
                self._rate_snapshot = (now, ticks)
        else:
            self._rate_snapshot = (now, ticks)

    # -- status -------------------------------------------------------------------------------
    def mode(self) -> str:
        return self.session.request.kind if self.session is not None else "hold"

    def status(self) -> dict[str, Any]:
        fw = self.fw
        board = fw.board
        now = fw.runtime.now() if fw.runtime.started else 0.0
        command = board.command
        fused = board.fused
        reading = board.range
        range_m = None
        if fused is not None and fused.range_m is not None:
            range_m = round(fused.range_m, 3)
        elif reading is not None and reading.state is RangeState.VALID and reading.range_m is not None:
            range_m = round(reading.range_m, 3)
        tasks = {
            name: {"hz": self._rates.get(name), "overruns": t.stats.overruns, "alive": t.alive}
            for name, t in fw.loop.tasks.items()
        }
        recorder = self.session.recorder if self.session is not None else None
        return {
            "mode": self.mode(),
            "ready": self.ready.is_set(),
            "command": None
            if command is None
            else {
                "source": command.source,
                "reason": command.reason,
                "linear_m_s": round(command.linear_m_s, 3),
                "angular_rad_s": round(command.angular_rad_s, 3),
            },
            "speed_m_s": round(command.linear_m_s, 3) if command is not None else 0.0,
            "range_m": range_m,
            "range_state": reading.state.value if reading is not None else None,
            "room": board.place.place if board.place is not None else None,
            "objects": _objects_status(board.objects),
            "tracks": _tracks_status(board.tracks),
            "pose": _pose_status(board.pose),
            "safety": list(board.verdict.reasons) if board.verdict is not None else [],
            "tasks": tasks,
            "overruns": sum(t.stats.overruns for t in fw.loop.tasks.values()),
            "uptime_s": round(now - (fw.loop.start_time or now), 1),
            "session": self.session.describe(now) if self.session is not None else None,
            "recording": getattr(recorder, "status", lambda: None)() if recorder is not None else None,
            "sessions_run": self.sessions_run,
        }

    # -- sessions -----------------------------------------------------------------------------
    def start_session(self, request: SessionRequest, sink: Callable[[dict[str, Any]], None] | None = None) -> Session:
        if not self.ready.is_set():
            raise RequestError("the service is still starting (drivers, kernels); try again in a few seconds")
        if self.session is not None:
            s = self.session
            now = self.fw.runtime.now()
            raise RequestError(
                f"busy: a {s.request.kind} started by {s.request.client or 'this service'} is running "
                f"({now - s.started_t:.1f} s in, {max(0.0, s.started_t + s.request.duration_s - now):.1f} s left); "
                "wait for it or stop it with `robot drive --stop`"
            )
        fw = self.fw
        now = fw.runtime.now()
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")[:-4] + "Z"
        run_dir = Path(self.cfg.service.runs_dir) / f"{stamp}-{request.kind}"
        try:
            run_dir.mkdir(parents=True, exist_ok=False)
        except OSError as exc:
            raise RequestError(f"cannot create the run folder {run_dir}: {exc.strerror}") from None
        self._prune_runs(run_dir)
        try:
            recorder = self.recorder_factory(run_dir, self.cfg, request.kind)
        except OSError as exc:
            log.warning("recording disabled for %s: %s", run_dir, exc)
            recorder = NullRecorder()
        session = Session(
            id=run_dir.name,
            request=request,
            run_dir=run_dir,
            started_t=now,
            started_utc=datetime.now(UTC).isoformat(timespec="milliseconds"),
            recorder=recorder,
            odometry_start_m=fw.board.odometry_m,
            stop_events_start=len(fw.stop_events),
            sink=sink,
        )
        self.session = session
        self.sessions_run += 1
        self._log_handler = _log_handler(recorder)
        loop = asyncio.get_running_loop()
        session.deadline = loop.call_at(now + request.duration_s, self.end_session, "duration")
        fw.recorder = recorder
        recorder.write("session", now, {"event": "start", **session.describe(now)})
        fw.speed_limit_m_s = request.speed_m_s
        fw.operator = None
        fw.autonomous = request.kind == "drive"
        fw.motors_enabled = True
        log.info("%s started: %s", request.kind, session.describe(now))
        self.notifier.status(f"{request.kind}: {request.duration_s:g} s ({run_dir})")
        task = asyncio.ensure_future(self._stream_status(session))
        self._background.add(task)
        task.add_done_callback(self._background.discard)
        return session

    def end_session(self, reason: str) -> None:
        """Stop the motors now and close the session (its files are finished in the background)."""
        session = self.session
        if session is None:
            return
        fw = self.fw
        fw.motors_enabled = False
        fw.autonomous = True
        fw.speed_limit_m_s = None
        self._cancel_operator_timer()
        fw.operator = None
        fw.hold(f"session_end:{reason}")
        now = fw.runtime.now() if fw.runtime.started else session.started_t
        session.end_reason = reason
        session.ended_t = now
        if session.deadline is not None:
            session.deadline.cancel()
        self.session = None
        summary = self._session_summary(session)
        session.recorder.write("session", now, {"event": "end", "reason": reason})
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            self._log_handler = None
        fw.recorder = NullRecorder()
        log.info("%s ended (%s): %s", session.request.kind, reason, session.run_dir)
        self.notifier.status("holding: motors stopped until a drive is requested")
        job = asyncio.ensure_future(self._finish(session, summary))
        self._background.add(job)
        job.add_done_callback(self._background.discard)

    async def _finish(self, session: Session, summary: dict[str, Any]) -> None:
        """Close the recording and write the summary (on a thread), then the report (in a
        niced child process: plotting holds the GIL for seconds, which would starve the loop),
        then tell the client."""
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(None, self._finish_files, session, summary)
            if self.plots and not self.stopping:
                # (a stopping service has seconds to exit: `robot report RUN_DIR` makes it later)
                await self._report(session.run_dir)
        except (OSError, ValueError) as exc:
            log.error("finishing %s failed: %s", session.run_dir, exc)
        session.result = {
            "event": "end",
            "reason": session.end_reason,
            "run_dir": str(session.run_dir),
            "files": sorted(p.name for p in session.run_dir.iterdir()) if session.run_dir.is_dir() else [],
        }
        if session.sink is not None:
            with contextlib.suppress(ConnectionError, RuntimeError):
                session.sink(session.result)
        session.done.set()

    async def _report(self, run_dir: Path) -> None:
        command = [sys.executable, "-m", "robot", "report", str(run_dir)]
        nice = shutil.which("nice")
        if nice is not None:
            command = [nice, "-n", "10", *command]
        proc = await asyncio.create_subprocess_exec(
            *command, stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE
        )
        try:
            async with asyncio.timeout(REPORT_TIMEOUT_S):
                _, stderr = await proc.communicate()
        except TimeoutError:
            proc.kill()
            await proc.wait()
            log.warning("report for %s took longer than %.0f s: stopped", run_dir, REPORT_TIMEOUT_S)
            return
        if proc.returncode != 0:
            log.warning("report for %s failed: %s", run_dir, stderr.decode(errors="replace").strip()[-300:])

    def _session_summary(self, session: Session) -> dict[str, Any]:
        fw = self.fw
        events = fw.stop_events[session.stop_events_start :]
        reasons: dict[str, int] = {}
        for _, reason in events:
            reasons[reason] = reasons.get(reason, 0) + 1
        return {
            "session": session.id,
            "kind": session.request.kind,
            "request": dataclasses.asdict(session.request),
            "started_utc": session.started_utc,
            "ended_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "duration_s": round((session.ended_t or session.started_t) - session.started_t, 3),
            "end_reason": session.end_reason,
            "distance_m": round(fw.board.odometry_m - session.odometry_start_m, 3),
            "stops": {"count": len(events), "reasons": reasons},
            "loop": fw.loop.stats(),
            "drivers": dataclasses.asdict(self.cfg.drivers),
        }

    def _finish_files(self, session: Session, summary: dict[str, Any]) -> None:
        """Off the loop thread: close the recording, write the summary."""
        session.recorder.close()
        status = getattr(session.recorder, "status", None)
        if status is not None:
            summary["recording"] = status()
        (session.run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    def _prune_runs(self, current: Path) -> None:
        try:
            from robot.recording import prune_runs
        except ImportError:
            return
        s = self.cfg.service
        try:
            prune_runs(Path(s.runs_dir), keep_runs=s.keep_runs, keep_mb=s.keep_mb, current=current)
        except OSError as exc:
            log.warning("pruning %s failed: %s", s.runs_dir, exc)

    async def _stream_status(self, session: Session) -> None:
        last_timing = -math.inf
        while self.session is session:
            now = self.fw.runtime.now()
            status = self.status()
            if session.sink is not None:
                try:
                    session.sink({"event": "status", **status})
                except (ConnectionError, RuntimeError):
                    pass
            session.recorder.write("status", now, status)
            x, y, yaw = self.fw.odometry.pose
            session.recorder.write("pose", now, {"x": round(x, 4), "y": round(y, 4), "yaw": round(yaw, 4), "source": "odometry"})
            if now - last_timing >= 1.0:
                session.recorder.write("timing", now, self.fw.loop.stats())
                last_timing = now
            await asyncio.sleep(STATUS_PERIOD_S)

    # -- tele-operation -----------------------------------------------------------------------
    def operator_command(self, session: Session, linear: float, angular: float) -> None:
        fw = self.fw
        now = fw.runtime.now()
        self._cancel_operator_timer()
        if linear == 0.0 and angular == 0.0:
            fw.operator_stop("operator_stop")
            return
        fw.operator = Command(now, linear, angular, "operator", "teleop")
        # the dead-man: no fresh command within deadman_s stops the motors at that instant
        loop = asyncio.get_running_loop()
        self._operator_timer = loop.call_at(now + self.cfg.service.deadman_s, fw.operator_stop, "deadman")

    def _cancel_operator_timer(self) -> None:
        if self._operator_timer is not None:
            self._operator_timer.cancel()
            self._operator_timer = None

    # -- the socket ---------------------------------------------------------------------------
    async def serve(self, path: str | Path) -> None:
        path = Path(path)
        with contextlib.suppress(FileNotFoundError):
            if path.is_socket():
                path.unlink()  # a socket left by a process that died; the hardware lock is ours
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._server = await asyncio.start_unix_server(self._client, path=str(path), limit=MAX_LINE_BYTES)
        except OSError as exc:
            raise UsageError(f"cannot listen on `[service] socket_path` {path}: {exc.strerror}") from None
        os.chmod(path, 0o660)
        group = self.cfg.service.socket_group
        try:
            gid = grp.getgrnam(group).gr_gid
        except KeyError:
            log.warning("socket group %r does not exist: %s stays in group %d", group, path, os.getgid())
        else:
            try:
                os.chown(path, -1, gid)
            except PermissionError:
                log.warning("cannot give %s to group %r (not a member?)", path, group)
        self.socket_path = path

    async def close_server(self) -> None:
        if self._server is not None:
            self._server.close()
            for task in list(self._clients):
                task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.gather(*self._clients, return_exceptions=True)
            await self._server.wait_closed()
            with contextlib.suppress(FileNotFoundError):
                self.socket_path.unlink()

    async def wait_background(self, timeout_s: float = 30.0) -> None:
        """Wait for the sessions' files to be finished."""
        if self._background:
            await asyncio.wait(list(self._background), timeout=timeout_s)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._clients.add(task)
        peer = _peer_text(writer)
        owned: Session | None = None

        def send(obj: dict[str, Any]) -> None:
            if not writer.is_closing():
                writer.write((json.dumps(obj) + "\n").encode())

        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, asyncio.LimitOverrunError):
                    send({"ok": False, "error": f"request longer than {MAX_LINE_BYTES} bytes"})
                    break
                if not line:
                    break
                try:
                    msg = json.loads(line)
                    if not isinstance(msg, dict):
                        raise RequestError(f"a request must be a JSON object; got {type(msg).__name__}")
                    reply = self._handle(msg, peer, send, owned)
                    if isinstance(reply, Session):
                        owned = reply
                        reply = {"ok": True, "event": "started", "session": reply.describe(reply.started_t)}
                except json.JSONDecodeError as exc:
                    reply = {"ok": False, "error": f"malformed JSON: {exc.msg} at column {exc.colno}"}
                except RequestError as exc:
                    reply = {"ok": False, "error": str(exc)}
                send(reply)
                await writer.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            if owned is not None and self.session is owned:
                self.end_session("client_gone")
            writer.close()
            self._clients.discard(task)

    def _handle(
        self, msg: dict[str, Any], peer: str, send: Callable[[dict[str, Any]], None], owned: Session | None
    ) -> dict[str, Any] | Session:
        op = msg.get("op")
        if op == "status":
            return {"ok": True, "status": self.status()}
        if op == "stop":
            running = self.session
            if running is None:
                return {"ok": True, "stopped": None}
            self.end_session(f"stop_request:{peer}")
            return {"ok": True, "stopped": running.id, "run_dir": str(running.run_dir)}
        if op in ("drive", "teleop"):
            request = validate_request(msg, self.cfg, client=peer)
            return self.start_session(request, sink=send)
        if op == "cmd":
            if owned is None or self.session is not owned or owned.request.kind != "teleop":
                raise RequestError("`cmd` is accepted only on the connection that started a teleop session")
            linear, angular = validate_command(msg, self.cfg)
            self.operator_command(owned, linear, angular)
            return {"ok": True}
        raise RequestError(f"`op` must be one of cmd, drive, status, stop, teleop; got {op!r}")


def _log_handler(recorder: Recorder) -> logging.Handler | None:
    """Record the process's log lines (INFO and up from the robot, warnings from the rest) on
    the session's ``log`` channel."""
    try:
        from robot.recording import RecorderLogHandler
    except ImportError:
        return None
    handler = RecorderLogHandler(recorder)
    logging.getLogger().addHandler(handler)
    return handler


def _peer_text(writer: asyncio.StreamWriter) -> str:
    sock = writer.get_extra_info("socket")
    try:
        pid, uid, _ = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    except (OSError, AttributeError):
        return "a local client"
    try:
        import pwd

        user = pwd.getpwuid(uid).pw_name
    except KeyError:
        user = str(uid)
    return f"{user} (pid {pid})"


# -- running ----------------------------------------------------------------------------------


@dataclass
class RunOptions:
    config: Config
    #: listen on the config's socket (the service); False for a standalone drive
    listen: bool = True
    #: start this session as soon as the loop is ready (standalone drives, boot missions)
    session: SessionRequest | None = None
    #: receives the standalone session's status and end events
    sink: Callable[[dict[str, Any]], None] | None = None
    purpose: str = "robot run (service)"
    seed: int = 0
    plots: bool = True
    recorder_factory: RecorderFactory = mcap_recorder
    #: called with the service once it is ready (tests, the standalone client)
    on_ready: Callable[[Service], None] | None = None
    #: listen here instead of ``[service] socket_path`` (a standalone drive's private socket)
    socket_path: str | Path | None = None
    #: handle SIGTERM/SIGINT/SIGHUP (only possible on the main thread)
    signals: bool = True
    #: set by run_service in its loop's thread: call ``stop(reason)`` from any thread to end it
    stop: Callable[[str], None] | None = None


def run_service(options: RunOptions) -> int:
    """Own the hardware and run the loop until SIGTERM/SIGINT/SIGHUP (or, with
    ``options.session`` and no socket, until that session ends). Returns the exit status."""
    from robot.hardware import hardware_lock

    cfg = options.config
    period = watchdog_period_s()
    if period is not None and 1.0 / cfg.loop.watchdog_hz > period / 2:
        raise UsageError(
            f"`[loop] watchdog_hz` = {cfg.loop.watchdog_hz:g} pings every {1 / cfg.loop.watchdog_hz:g} s, but systemd's "
            f"WatchdogSec is {period:g} s: ping at least every {period / 2:g} s (watchdog_hz >= {2 / period:g})"
        )
    with hardware_lock(cfg.service.lock_path, options.purpose):
        return asyncio.run(_serve(options))


async def _serve(options: RunOptions) -> int:
    from kernels import warm_up
    from robot.hardware import open_drivers

    cfg = options.config
    notifier = Notifier()
    loop = asyncio.get_running_loop()
    exit_reason = "stopped"
    with contextlib.ExitStack() as stack:
        stack.callback(notifier.close)
        drivers = open_drivers(cfg, stack, seed=options.seed)
        notifier.status("warming the Numba kernels")
        seconds = await loop.run_in_executor(None, warm_up)
        log.info("kernels warm in %.1f s", seconds)
        runtime = Runtime(workers=cfg.loop.workers)
        fw = Firmware(cfg, camera=drivers.camera, sonar=drivers.sonar, motors=drivers.motors, runtime=runtime)
        notifier.status("warming the models")
        seconds = await loop.run_in_executor(None, fw.warm_up_models)
        log.info("models warm in %.2f s", seconds)
        service = Service(
            cfg,
            fw,
            notifier=notifier,
            recorder_factory=options.recorder_factory,
            plots=options.plots,
            world=drivers.world,
        )
        if options.listen:
            await service.serve(options.socket_path or cfg.service.socket_path)

        def on_signal(name: str) -> None:
            log.info("%s: stopping", name)
            service.stopping = True
            service.end_session(name)
            fw.loop.request_stop(name)

        def stop_from_any_thread(reason: str) -> None:
            with contextlib.suppress(RuntimeError):  # the loop has already ended
                loop.call_soon_threadsafe(on_signal, reason)

        options.stop = stop_from_any_thread
        signals = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP) if options.signals else ()
        for sig in signals:
            loop.add_signal_handler(sig, on_signal, sig.name)
        try:
            run = asyncio.ensure_future(fw.run(None))
            ready = asyncio.ensure_future(service.ready.wait())
            await asyncio.wait([run, ready], return_when=asyncio.FIRST_COMPLETED)
            if service.ready.is_set() and not run.done():
                if options.on_ready is not None:
                    options.on_ready(service)
                session = options.session
                if session is None and cfg.service.mission_s > 0 and claim_boot_mission(Path(cfg.service.runs_dir)):
                    session = SessionRequest("drive", cfg.service.mission_s, client="boot mission")
                if session is not None:
                    started = service.start_session(session, sink=options.sink)
                    if not options.listen:
                        done = asyncio.ensure_future(started.done.wait())
                        await asyncio.wait([run, done], return_when=asyncio.FIRST_COMPLETED)
                        if not run.done():
                            fw.loop.request_stop(started.end_reason or "session_end")
            ready.cancel()
            exit_reason = await run
        finally:
            for sig in signals:
                loop.remove_signal_handler(sig)
            notifier.stopping(status=f"stopping: {fw.loop.stop_reason or exit_reason}")
            service.stopping = True
            service.end_session(fw.loop.stop_reason or "exit")
            fw.stop_motors()
            await service.close_server()
            await service.wait_background()
    log.info("stopped: %s", exit_reason)
    return 128 + int(getattr(signal, exit_reason)) if exit_reason in ("SIGTERM", "SIGHUP", "SIGINT") else 0


BOOT_ID_PATH = Path("/proc/sys/kernel/random/boot_id")


def claim_boot_mission(runs_dir: Path, boot_id_path: Path = BOOT_ID_PATH) -> bool:
    """True the first time in this boot (``[service] mission_s``): a service restarted after a
    crash or a watchdog kill must not start the mission drive again. The boot's id is kept in
    ``runs_dir/.mission-boot``; without a readable boot id the mission is refused (holding is
    the safe side)."""
    try:
        boot = boot_id_path.read_text().strip()
    except OSError as exc:
        log.warning("boot mission refused: cannot read %s: %s", boot_id_path, exc)
        return False
    marker = runs_dir / ".mission-boot"
    with contextlib.suppress(OSError):
        if marker.read_text().strip() == boot:
            log.warning("boot mission already started in this boot (a restart): holding")
            return False
    try:
        runs_dir.mkdir(parents=True, exist_ok=True)
        marker.write_text(boot + "\n")
    except OSError as exc:
        log.warning("boot mission refused: cannot write %s: %s", marker, exc)
        return False
    return True


def format_status_line(status: dict[str, Any], width: int = 120) -> str:
    """One line for a terminal: mode, speed, range, room, the localization's pose (when it
    runs), per-task rates and overruns."""
    command = status.get("command") or {}
    range_m = status.get("range_m")
    range_text = f"{range_m:.2f} m" if isinstance(range_m, int | float) else str(status.get("range_state") or "-")
    session = status.get("session") or {}
    left = session.get("left_s")
    rates = " ".join(
        f"{name}:{row['hz']:.0f}" if isinstance(row.get("hz"), int | float) else f"{name}:-"
        for name, row in (status.get("tasks") or {}).items()
    )
    safety = ",".join(status.get("safety") or []) or "ok"
    pose = status.get("pose")
    at = f"at {pose['x_m']:.2f},{pose['y_m']:.2f} ({pose['room'] or '-'})  " if pose else ""
    line = (
        f"{status.get('mode', '?'):<6} {command.get('source', '-')}:{command.get('reason', '-'):<10.10} "
        f"v {status.get('speed_m_s', 0.0):+.2f} m/s  range {range_text:<8} room {status.get('room') or '-'}  {at}"
        f"safety {safety:<10.10}  Hz {rates}  overruns {status.get('overruns', 0)}"
        + (f"  left {left:.0f} s" if isinstance(left, int | float) else "")
    )
    return line[:width]

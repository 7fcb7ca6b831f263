"""The operator's side: ``robot drive`` and ``robot teleop`` talk to the service's socket.

When no service answers on ``[service] socket_path``, the client starts the service's loop in
this process (on a thread, under the same exclusive hardware lock, listening on a private
socket) and talks to that instead, so a standalone drive follows exactly the same path as one
through the service. If the hardware is held by some other process, the lock's error names it.

The connection is the session's lifeline: Ctrl-C, an ssh drop (SIGHUP) or SIGTERM send
``stop`` and wait for the run folder; a client killed outright closes the connection, which
ends the session on the service's side too.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from robot.config import Config
from robot.errors import UsageError
from robot.service import MAX_LINE_BYTES, RunOptions, format_status_line, run_service

log = logging.getLogger(__name__)

#: exit status when the service refuses the request (busy, out of bounds)
EXIT_REFUSED = 2


class StatusPrinter:
    """The live status line: redrawn in place on a terminal, one line a second otherwise."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self._last = -1e9
        self._drawn = False

    def status(self, status: dict[str, Any]) -> None:
        width = os.get_terminal_size(self.stream.fileno()).columns - 1 if self.tty else 160
        line = format_status_line(status, width=max(40, width))
        loop_t = asyncio.get_running_loop().time()
        try:
            if self.tty:
                self.stream.write("\r\x1b[2K" + line)
                self._drawn = True
            elif loop_t - self._last >= 1.0:
                self.stream.write(line + "\n")
                self._last = loop_t
            self.stream.flush()
        except OSError:
            pass  # the terminal went away (ssh drop): the stop still goes out

    def message(self, text: str) -> None:
        try:
            if self._drawn:
                self.stream.write("\n")
                self._drawn = False
            self.stream.write(text + "\n")
            self.stream.flush()
        except OSError:
            pass


async def _open(path: str | Path) -> tuple[asyncio.StreamReader, asyncio.StreamWriter] | None:
    try:
        return await asyncio.open_unix_connection(str(path), limit=MAX_LINE_BYTES)
    except (FileNotFoundError, ConnectionRefusedError):
        return None
    except PermissionError:
        raise UsageError(
            f"cannot reach the service at {path}: permission denied; operators need the group "
            "`robot` (sudo usermod -aG robot $USER, then log in again)"
        ) from None


class Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer

    async def send(self, obj: dict[str, Any]) -> None:
        self.writer.write((json.dumps(obj) + "\n").encode())
        await self.writer.drain()

    async def receive(self) -> dict[str, Any] | None:
        line = await self.reader.readline()
        if not line:
            return None
        return json.loads(line)

    async def request(self, obj: dict[str, Any]) -> dict[str, Any]:
        await self.send(obj)
        while True:
            reply = await self.receive()
            if reply is None:
                raise ConnectionError("the service closed the connection")
            if "ok" in reply:
                return reply

    def close(self) -> None:
        self.writer.close()


class _Standalone:
    """The service's loop on a thread of this process, on a private socket."""

    def __init__(self, cfg: Config, purpose: str) -> None:
        self.dir = tempfile.mkdtemp(prefix="robot-")
        self.socket_path = Path(self.dir) / "robot.sock"
        self.ready = threading.Event()
        self.error: Exception | None = None
        self.status = 0
        self.options = RunOptions(
            cfg, listen=True, purpose=purpose, socket_path=self.socket_path, signals=False,
            on_ready=lambda _service: self.ready.set(),
        )
        self.thread = threading.Thread(target=self._run, name="robot-loop", daemon=True)

    def _run(self) -> None:
        try:
            self.status = run_service(self.options)
        except Exception as exc:  # noqa: BLE001 -- re-raised in the client's thread by stop()/start()
            self.error = exc
        finally:
            self.ready.set()

    async def start(self) -> None:
        self.thread.start()
        await asyncio.get_running_loop().run_in_executor(None, self.ready.wait)
        if self.error is not None:
            raise self.error

    async def stop(self) -> None:
        if self.options.stop is not None and self.thread.is_alive():
            self.options.stop("client_exit")
        await asyncio.get_running_loop().run_in_executor(None, self.thread.join, 60.0)
        with contextlib.suppress(OSError):
            os.rmdir(self.dir)
        if self.error is not None:
            raise self.error


@contextlib.asynccontextmanager
async def connect_or_standalone(cfg: Config, purpose: str, socket_path: str | Path | None, out: StatusPrinter):
    path = socket_path or cfg.service.socket_path
    opened = await _open(path)
    if opened is not None:
        connection = Connection(*opened)
        try:
            yield connection
        finally:
            connection.close()
        return
    out.message(f"no service on {path}: running the loop in this process ({purpose})")
    standalone = _Standalone(cfg, purpose)
    await standalone.start()
    try:
        opened = await _open(standalone.socket_path)
        if opened is None:
            raise UsageError(f"the standalone loop did not open {standalone.socket_path}")
        connection = Connection(*opened)
        try:
            yield connection
        finally:
            connection.close()
    finally:
        await standalone.stop()


def install_stop_signals(on_signal: Callable[[str], None]) -> Callable[[], None]:
    loop = asyncio.get_running_loop()
    sigs = (signal.SIGINT, signal.SIGHUP, signal.SIGTERM)
    for sig in sigs:
        loop.add_signal_handler(sig, on_signal, sig.name)

    def remove() -> None:
        for sig in sigs:
            loop.remove_signal_handler(sig)

    return remove


async def follow_session(connection: Connection, out: StatusPrinter) -> dict[str, Any] | None:
    """Print status lines until the session's end event; None if the connection dropped."""
    while True:
        event = await connection.receive()
        if event is None:
            return None
        if event.get("event") == "status":
            out.status(event)
        elif event.get("event") == "end":
            return event
        elif event.get("ok") is False:
            out.message(f"robot: service: {event.get('error')}")


def exit_status(interrupted: list[str]) -> int:
    if interrupted:
        return 128 + int(getattr(signal, interrupted[0]))
    return 0


async def drive(
    cfg: Config, request: dict[str, Any], *, socket_path: str | Path | None = None, stream: TextIO = sys.stderr
) -> int:
    """``robot drive``: a bounded drive with a live status line; prints the run folder."""
    out = StatusPrinter(stream)
    interrupted: list[str] = []
    async with connect_or_standalone(cfg, "robot drive (standalone)", socket_path, out) as connection:
        reply = await connection.request({"op": "drive", **request})
        if not reply.get("ok"):
            out.message(f"robot: error: the service refused the drive: {reply.get('error')}")
            return EXIT_REFUSED
        session = reply["session"]
        out.message(f"driving for {session['duration_s']:g} s (goal {session['goal']}); Ctrl-C stops")

        def on_signal(name: str) -> None:
            if not interrupted:
                interrupted.append(name)
                asyncio.ensure_future(connection.send({"op": "stop"}))

        remove = install_stop_signals(on_signal)
        try:
            end = await follow_session(connection, out)
        finally:
            remove()
        if end is None:
            out.message("robot: error: lost the service before the drive ended (the service stopped the motors)")
            return 1
        out.message(f"drive ended: {end.get('reason')}")
        out.message(f"run folder: {end.get('run_dir')}")
    return exit_status(interrupted)


async def _ask(cfg: Config, socket_path: str | Path | None, request: dict[str, Any]) -> dict[str, Any]:
    """One request to the running service and its reply; a usage error if none listens."""
    path = socket_path or cfg.service.socket_path
    opened = await _open(path)
    if opened is None:
        raise UsageError(f"no service is listening on {path}")
    connection = Connection(*opened)
    try:
        return await connection.request(request)
    finally:
        connection.close()


async def stop(cfg: Config, *, socket_path: str | Path | None = None, stream: TextIO = sys.stderr) -> int:
    """``robot drive --stop``: end whatever session the service runs."""
    reply = await _ask(cfg, socket_path, {"op": "stop"})
    stream.write(f"stopped: {reply.get('stopped')}\n" if reply.get("stopped") else "nothing was running\n")
    return 0


async def status(cfg: Config, *, socket_path: str | Path | None = None, as_json: bool = False) -> int:
    reply = await _ask(cfg, socket_path, {"op": "status"})
    print(json.dumps(reply["status"], indent=2) if as_json else format_status_line(reply["status"], width=400))
    return 0

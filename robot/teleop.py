"""``robot teleop``: keyboard driving in the (ssh) terminal, through the service.

Keys: ``w``/up forward, ``s``/down back (slowly: the sonar looks forward only), ``a``/left and
``d``/right turn on the spot, ``q``/``e`` forward arcs, space stops, ``x`` or Ctrl-C ends.

A terminal sends key *presses* only (and the keyboard's auto-repeat while a key is held), never
releases. Every press or repeat is sent to the service as one ``cmd``; the service keeps a
command for ``[service] deadman_s`` (0.3 s) after it arrived and then stops the motors, so
letting go of the key stops the robot within the dead-man time of the last repeat. The first
press of a key is followed by the keyboard's repeat delay (typically 0.25-0.6 s) before
repeats start: with a delay longer than the dead-man the robot pauses once at the start of a
held key. Raise ``deadman_s`` to the keyboard's repeat delay if that matters more than the
stopping time.

The safety arbiter stays in charge: an obstacle ahead stops forward motion (the operator can
still back away and turn), and every other stop rule stops everything. The session records every
frame with the command in force (docs/recordings.md: demonstrations for behaviour cloning).
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
import termios
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from robot.client import (
    EXIT_REFUSED,
    StatusPrinter,
    connect_or_standalone,
    exit_status,
    follow_session,
    install_stop_signals,
)
from robot.config import Config
from robot.errors import UsageError

#: (linear factor of the speed, angular factor of the turn rate) per key
KEYS: dict[str, tuple[float, float]] = {
    "w": (1.0, 0.0),
    "up": (1.0, 0.0),
    "s": (-1.0, 0.0),
    "down": (-1.0, 0.0),
    "a": (0.0, 1.0),
    "left": (0.0, 1.0),
    "d": (0.0, -1.0),
    "right": (0.0, -1.0),
    "q": (1.0, 0.5),
    "e": (1.0, -0.5),
    "space": (0.0, 0.0),
}
QUIT_KEYS = frozenset({"x", "ctrl-c"})
_ESCAPES = {"[A": "up", "[B": "down", "[C": "right", "[D": "left", "OA": "up", "OB": "down", "OC": "right", "OD": "left"}


class KeyDecoder:
    """Bytes from a raw terminal to key names (arrows arrive as ``ESC [ A`` and friends)."""

    def __init__(self) -> None:
        self._pending = ""

    def feed(self, data: bytes) -> Iterator[str]:
        text = self._pending + data.decode("latin-1")
        self._pending = ""
        i = 0
        while i < len(text):
            ch = text[i]
            if ch == "\x1b":
                if i + 2 >= len(text):
                    self._pending = text[i:]
                    return
                name = _ESCAPES.get(text[i + 1 : i + 3])
                i += 3
                if name:
                    yield name
                continue
            i += 1
            if ch == " ":
                yield "space"
            elif ch == "\x03":
                yield "ctrl-c"
            else:
                yield ch.lower()


def key_command(key: str, speed_m_s: float, turn_rad_s: float, back_m_s: float) -> tuple[float, float] | None:
    """The (linear, angular) command for ``key``, or None for keys that mean nothing."""
    factors = KEYS.get(key)
    if factors is None:
        return None
    linear = factors[0] * (speed_m_s if factors[0] > 0 else back_m_s)
    return linear, factors[1] * turn_rad_s


@contextlib.contextmanager
def raw_terminal(stream: TextIO) -> Iterator[None]:
    """cbreak mode on ``stream`` (no echo, keys as they come), restored on every exit."""
    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


async def teleop(
    cfg: Config,
    *,
    duration_s: float,
    speed_m_s: float,
    turn_rad_s: float,
    socket_path: str | Path | None = None,
    keys: TextIO = sys.stdin,
    stream: TextIO = sys.stderr,
) -> int:
    if not keys.isatty():
        raise UsageError("`robot teleop` needs a terminal for the keys (ssh -t robot robot teleop)")
    out = StatusPrinter(stream)
    interrupted: list[str] = []
    back = min(speed_m_s, cfg.control.slow_m_s)
    async with connect_or_standalone(cfg, "robot teleop (standalone)", socket_path, out) as connection:
        reply = await connection.request({"op": "teleop", "duration_s": duration_s})
        if not reply.get("ok"):
            out.message(f"robot: error: the service refused tele-operation: {reply.get('error')}")
            return EXIT_REFUSED
        out.message("teleop: w/a/s/d or arrows drive while held, space stops, x ends")
        loop = asyncio.get_running_loop()
        decoder = KeyDecoder()

        def end(reason: str) -> None:
            if not interrupted:
                interrupted.append(reason)
                asyncio.ensure_future(connection.send({"op": "stop"}))

        def on_keys() -> None:
            data = keys.buffer.read1(64) if hasattr(keys, "buffer") else keys.read(1).encode()
            if not data:
                end("SIGHUP")
                return
            for key in decoder.feed(data):
                if key in QUIT_KEYS:
                    end("SIGINT" if key == "ctrl-c" else "quit")
                    continue
                command = key_command(key, speed_m_s, turn_rad_s, back)
                if command is not None:
                    asyncio.ensure_future(
                        connection.send({"op": "cmd", "linear_m_s": command[0], "angular_rad_s": command[1]})
                    )

        remove = install_stop_signals(end)
        with raw_terminal(keys):
            loop.add_reader(keys.fileno(), on_keys)
            try:
                result = await follow_session(connection, out)
            finally:
                loop.remove_reader(keys.fileno())
                remove()
        if result is None:
            out.message("robot: error: lost the service (it stopped the motors)")
            return 1
        out.message(f"teleop ended: {result.get('reason')}")
        out.message(f"run folder (demonstrations): {result.get('run_dir')}")
    if interrupted and interrupted[0] == "quit":
        return 0
    return exit_status(interrupted)

"""``robot drive``: a bounded drive through the running service (or standalone without one)."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from pathlib import Path

from robot.commands.run import add_config_argument, load


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("drive", help="start a bounded drive and follow it live (Ctrl-C stops)")
    add_config_argument(p)
    p.add_argument("--duration", type=float, default=30.0, help="seconds (default 30, at most [service] max_drive_s)")
    p.add_argument("--goal", default="tape", help="where to go (default: follow the tape)")
    p.add_argument("--speed", type=float, default=None, help="forward speed limit, m/s (default [control] cruise_m_s)")
    p.add_argument("--socket", type=Path, default=None, help="the service's socket (default [service] socket_path)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--stop", action="store_true", help="stop the service's running drive and exit")
    what.add_argument("--status", action="store_true", help="print the service's status and exit")
    p.add_argument("--json", action="store_true", help="with --status: the whole status as JSON")
    p.set_defaults(func=run)


@contextlib.contextmanager
def flag_names(flags: dict[str, str]) -> Iterator[None]:
    """Re-raise a request error with the command line's flag names in place of the keys."""
    from robot.errors import UsageError
    from robot.service import RequestError

    try:
        yield
    except RequestError as exc:
        text = str(exc)
        for key, flag in flags.items():
            text = text.replace(f"`{key}`", f"`{flag}`")
        raise UsageError(text) from None


def run(args: argparse.Namespace) -> int:
    import asyncio

    from robot import client

    cfg = load(args)
    if args.stop:
        return asyncio.run(client.stop(cfg, socket_path=args.socket))
    if args.status:
        return asyncio.run(client.status(cfg, socket_path=args.socket, as_json=args.json))
    request = {"duration_s": args.duration, "goal": args.goal}
    if args.speed is not None:
        request["speed_m_s"] = args.speed
    # the request is validated where it is served; validate here too for a fast, local error
    from robot.service import validate_request

    with flag_names({"duration_s": "--duration", "speed_m_s": "--speed", "goal": "--goal"}):
        validate_request({"op": "drive", **request}, cfg)
    return asyncio.run(client.drive(cfg, request, socket_path=args.socket))

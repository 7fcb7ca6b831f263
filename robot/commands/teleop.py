"""``robot teleop``: keyboard driving in the terminal, safety still in charge, demonstrations recorded."""

from __future__ import annotations

import argparse
from pathlib import Path

from robot.commands.drive import flag_names
from robot.commands.run import add_config_argument, load


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("teleop", help="drive with the keyboard (w/a/s/d, arrows; space stops; x ends)")
    add_config_argument(p)
    p.add_argument("--duration", type=float, default=300.0, help="longest session, s (default 300)")
    p.add_argument("--speed", type=float, default=None, help="forward speed, m/s (default [control] cruise_m_s)")
    p.add_argument("--turn", type=float, default=1.5, help="turn rate, rad/s (default 1.5)")
    p.add_argument("--socket", type=Path, default=None, help="the service's socket (default [service] socket_path)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from robot.service import validate_command, validate_request
    from robot.teleop import teleop

    cfg = load(args)
    speed = cfg.control.cruise_m_s if args.speed is None else args.speed
    with flag_names({"duration_s": "--duration", "linear_m_s": "--speed", "angular_rad_s": "--turn"}):
        validate_request({"op": "teleop", "duration_s": args.duration}, cfg)
        validate_command({"linear_m_s": speed, "angular_rad_s": args.turn}, cfg)
    return asyncio.run(
        teleop(cfg, duration_s=args.duration, speed_m_s=speed, turn_rad_s=args.turn, socket_path=args.socket)
    )

"""``robot run``: the service (systemd's ``ExecStart``): own the hardware, hold, serve drives."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", type=Path, action="append", default=None, metavar="FILE",
        help="config TOML over the defaults (repeatable: later files override earlier ones; "
        "default: /etc/robot/robot.toml and /var/lib/robot/calibration.toml when installed)",
    )


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("run", help="run the service: hold the motors, serve drives on the local socket")
    add_config_argument(p)
    p.add_argument("--socket", type=Path, default=None, help="listen here instead of [service] socket_path")
    p.add_argument("--no-plots", action="store_true", help="skip each run's PNG report")
    p.set_defaults(func=run)


#: read when no ``--config`` is given, if the first exists: the robot's config as
#: scripts/install-pi writes it, then the calibration over it (so that `robot drive` on the
#: robot finds the service's socket and bounds without options)
INSTALLED_CONFIGS = (Path("/etc/robot/robot.toml"), Path("/var/lib/robot/calibration.toml"))


def load(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from robot.config import load_config

    paths = args.config
    if paths is None and INSTALLED_CONFIGS[0].is_file():
        paths = [p for p in INSTALLED_CONFIGS if p.is_file()]
    return load_config(paths)


def run(args: argparse.Namespace) -> int:
    import logging

    from robot.service import RunOptions, run_service

    logging.getLogger("robot").setLevel(logging.DEBUG if args.debug else logging.INFO)
    cfg = load(args)
    return run_service(RunOptions(cfg, socket_path=args.socket, plots=not args.no_plots))

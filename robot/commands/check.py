"""``robot check``: the preflight table (``robot/check.py``); exit 1 naming the failing rows."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "check",
        help="preflight: config, models, Numba cache, camera, GPIO, UART, disk, socket",
        description=(
            "Check that the robot can start: one row per concern (ok, fail, or skip when it does "
            "not apply). Exit status 0 when nothing failed, 1 naming the failed rows."
        ),
    )
    parser.add_argument(
        "--config", type=Path, action="append", default=[], metavar="FILE",
        help="config TOML over the defaults (repeatable: later files override earlier ones)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from robot.check import failed, format_table, run_checks

    rows = run_checks(args.config)
    bad = failed(rows)
    if args.json:
        print(json.dumps({"ok": not bad, "failed": bad, "rows": [row.as_dict() for row in rows]}, indent=2))
    else:
        print(format_table(rows))
    return 1 if bad else 0

"""``robot report RUN_DIR``: PNG plots and a one-page HTML summary of a run (docs/recordings.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "report",
        help="PNG plots and a one-page HTML summary of a run folder's recordings",
        description=(
            "Read the MCAP files of RUN_DIR (and its summary.json) and write trajectory, range, commands, "
            "per-task timing and detection plots and report.html."
        ),
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder (or one .mcap file)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default RUN_DIR/report)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from robot.report import write_report

    report = write_report(args.run_dir, args.out)
    print(f"{report.html} ({len(report.plots)} plots: {', '.join(p.name for p in report.plots) or 'none'})")
    if report.missing:
        print("not plotted: " + "; ".join(report.missing))
    if report.recording.truncated:
        print(f"cut short: {report.recording.describe()}")
    return 0

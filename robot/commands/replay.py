"""``robot replay FILE``: the perception run offline on a recording or a video (docs/recordings.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "replay",
        help="run the perception offline on a recording or a video; its outputs go to a new recording",
        description=(
            "Run the path follower and the obstacle detector on every frame of FILE (an MCAP recording, "
            "a run folder, or any video OpenCV reads) and write the frames, /path, /detections and "
            "/detections/mask to a new recording. A recording cut short is read up to its last complete chunk."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE", help="an MCAP recording, a run folder or a video file")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/replay-<UTC time>-<name>)")
    p.add_argument(
        "--config", type=Path, action="append", default=None, metavar="FILE",
        help="config TOML over the defaults (repeatable; later files override earlier ones)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from robot.config import load_config
    from robot.errors import UsageError
    from robot.replay import default_out_dir, replay

    cfg = load_config(args.config)
    out = args.out if args.out is not None else default_out_dir(args.file)
    if out.exists() and not out.is_dir():
        raise UsageError(f"`--out` {out}: is a file; give a folder for the new recording")
    if out.is_dir() and any(out.glob("*.mcap")):
        raise UsageError(f"`--out` {out}: already holds a recording; give a new or empty folder")
    result = replay(args.file, out, cfg)
    print(json.dumps(result.as_dict(), indent=2) if args.json else result.format())
    return 1 if result.recording_stopped else 0

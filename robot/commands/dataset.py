"""``robot dataset --out DIR``: render labelled frames from the simulated worlds
(robot-dataset/1, ``docs/datasets.md``) for ``robot train``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from robot.errors import UsageError


def _names(flag: str, text: str) -> list[str]:
    items = [s.strip() for s in text.split(",")]
    if any(not s for s in items):
        raise UsageError(f"`{flag}` must be comma-separated names without empty entries; got {text!r}")
    return items


def world_names(text: str) -> list[str]:
    """``--worlds``: names and paths, with ``bundled`` for every bundled world and
    ``generated:A-B`` for generated worlds A to B."""
    from drivers.sim.generate import expand_generated
    from drivers.sim.world import WorldError, bundled_worlds

    out: list[str] = []
    for item in _names("--worlds", text):
        try:
            expanded = expand_generated(item)
        except WorldError:
            raise UsageError(f"`--worlds`: {item!r} must be a range generated:A-B with A <= B") from None
        out.extend(bundled_worlds() if item == "bundled" else expanded or [item])
    return out


def _seeds(text: str, flag: str = "--seeds") -> list[int]:
    """``0,1,2`` or a range ``0-9``."""
    seeds: list[int] = []
    for part in _names(flag, text):
        lo, sep, hi = part.partition("-")
        try:
            if sep:
                a, b = int(lo), int(hi)
                if b < a or b - a > 10_000:
                    raise ValueError
                seeds.extend(range(a, b + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise UsageError(f"`{flag}` must be non-negative integers or ranges like 0-9, comma-separated; got {text!r}") from None
    if any(s < 0 for s in seeds):
        raise UsageError(f"`{flag}` must be non-negative; got {text!r}")
    return seeds


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("dataset", help="render a labelled dataset from the simulated worlds (robot-dataset/1)")
    p.add_argument("--out", type=Path, required=True, help="folder to write (missing or empty)")
    p.add_argument("--worlds", default=None,
                   help="comma-separated world names: bundled names, `bundled` (all of them), generated:N or "
                        "generated:A-B (procedural layouts), .toml files (default: every bundled world)")
    p.add_argument("--frames-per-world", type=int, default=300,
                   help="frames per world, spread evenly over the seeds (default 300)")
    p.add_argument("--seeds", default="0,1,2", help="episode seeds, comma-separated or a range 0-9 (default 0,1,2)")
    p.add_argument("--split-test", default=None,
                   help="comma-separated worlds held out for testing (default: office_c,atrium; \"\" for none); never trained on")
    p.add_argument("--split-val", default=None, help="comma-separated worlds for validation (default: lab_b; \"\" for none)")
    p.add_argument("--val-seeds", default="",
                   help="seeds whose episodes of the training worlds go to val (held-out randomisations; default none)")
    p.add_argument("--test-seeds", default="",
                   help="seeds whose episodes of the training worlds go to test (later visits of trained buildings; default none)")
    p.add_argument("--looks", choices=("kind", "fixed"), default="kind",
                   help="kind: each episode draws the rooms' looks from their kinds' palettes (default); "
                        "fixed: the rooms keep the world file's looks (one building visited again)")
    p.add_argument("--augment", type=float, default=0.4,
                   help="fraction of frames given paper 000's augmentations (default 0.4)")
    p.add_argument("--height-jitter-m", type=float, default=0.01,
                   help="camera height offset per frame, at most, m (default 0.01)")
    p.add_argument("--pitch-jitter-deg", type=float, default=2.0,
                   help="camera pitch offset per frame, at most, degrees (default 2; a calibrated mount: 0.25)")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset already in --out")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drivers.sim.world import WorldError, bundled_worlds
    from robot.learn.dataset import make_plan, prepare_out, write_dataset

    worlds = world_names(args.worlds) if args.worlds is not None else bundled_worlds()
    test = _names("--split-test", args.split_test) if args.split_test else ([] if args.split_test == "" else None)
    val = _names("--split-val", args.split_val) if args.split_val else ([] if args.split_val == "" else None)
    plan = make_plan(
        worlds, _seeds(args.seeds), args.frames_per_world, test, val, args.augment,
        height_jitter_m=args.height_jitter_m, pitch_jitter_deg=args.pitch_jitter_deg,
        val_seeds=_seeds(args.val_seeds, "--val-seeds") if args.val_seeds else (),
        test_seeds=_seeds(args.test_seeds, "--test-seeds") if args.test_seeds else (),
        looks=args.looks,
    )
    prepare_out(args.out, args.overwrite)
    tty = sys.stderr.isatty()

    def progress(episode: str, done: int, total: int) -> None:
        if tty and (done % 25 == 0 or done == total):
            print(f"\r{episode}: {done}/{total} frames", end="" if done < total else "\n", file=sys.stderr, flush=True)

    try:
        summary = write_dataset(args.out, plan, progress=progress)
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        c = summary["counts"]
        print(f"wrote {summary['frames']} frames ({c['train']} train, {c['val']} val, {c['test']} test; "
              f"{summary['objects']} objects) to {summary['out']} in {summary['seconds']} s "
              f"({summary['frames_per_s']} frames/s, {summary['bytes'] / 1e6:.1f} MB)")
    return 0

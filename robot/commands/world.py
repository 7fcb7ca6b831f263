"""``robot world generate --seed N``: write a procedurally generated world as TOML
(``drivers/sim/generate.py``, ``docs/worlds.md``), to read, edit or drive (``robot sim
--world FILE``; ``--world generated:N`` drives the same world without the file)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robot.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("world", help="simulated worlds: generate one from a seed")
    actions = p.add_subparsers(dest="action", required=True)
    g = actions.add_parser("generate", help="print (or write) generated world N as TOML")
    g.add_argument("--seed", type=int, required=True, help="which world of the family (a non-negative integer)")
    g.add_argument("--out", type=Path, default=None, help="write the TOML here instead of printing it")
    g.add_argument("--plot", type=Path, default=None, help="also draw its map (rooms, doors, tape, obstacles) to this PNG")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drivers.sim.generate import ECHO_RANGE_M, generate_world, longest_echo_gap, world_toml
    from drivers.sim.world import WorldError

    if args.seed < 0:
        raise UsageError(f"`--seed` must be a non-negative integer; got {args.seed}")
    try:
        data, spec = generate_world(args.seed)
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    text = world_toml(data)
    gap = longest_echo_gap(spec)
    if args.out is not None:
        args.out.write_text(text)
        print(f"wrote {data['name']} ({len(data['rooms'])} rooms, {len(data.get('obstacles', []))} obstacles) to {args.out}",
              file=sys.stderr)
    else:
        sys.stdout.write(text)
    if gap > 0.6:
        print(f"note: {gap:.2f} m of its tape face nothing within {ECHO_RANGE_M:g} m: the sonar hears no echo there "
              "and a drive stops (no_echo); it is a layout for datasets more than for drives", file=sys.stderr)
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from robot.plots import _draw_map

        fig, ax = plt.subplots(figsize=(8, 8))
        _draw_map(ax, spec)
        ax.autoscale()
        ax.set_aspect("equal")
        ax.set_title(spec.name)
        fig.savefig(args.plot, dpi=80, bbox_inches="tight")
        plt.close(fig)
    return 0

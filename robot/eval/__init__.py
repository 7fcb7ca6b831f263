"""``robot eval``: the perception stages measured on real data and on simulated drives."""

from __future__ import annotations

import argparse
import io
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robot.errors import UsageError


def require_drive(args: argparse.Namespace, stage: str) -> None:
    """A stage scored only along simulated drives (``tracking``, ``localize``) needs ``--world``
    and takes no ``--data`` or ``--model``."""
    if not getattr(args, "world", None):
        raise UsageError(f"`robot eval {stage}` needs --world NAME (a simulated drive)")
    if args.data is not None or args.model is not None:
        raise UsageError(f"`robot eval {stage}` takes --world, --duration, --seed and --config; "
                         "--data and --model do not apply")


def drive_with(world: str, switch_on: str, *, duration_s: float, seed: int, config: list[Path] | None = None,
               on_frame: Callable[[Any, Any], None] | None = None) -> Any:
    """``robot sim``'s drive on ``world`` with the TOML ``switch_on`` (the stage's task turned
    on) layered over the ``config`` files, quietly; returns the :class:`~robot.sim.SimRun`,
    whose ``config`` is the configuration it ran with. ``on_frame`` is :func:`robot.sim.run_sim`'s."""
    from robot.sim import SimOptions, run_sim

    with tempfile.TemporaryDirectory(prefix="robot-eval-") as tmp:
        on = Path(tmp) / "on.toml"
        on.write_text(switch_on)
        options = SimOptions(world=world, duration_s=duration_s, seed=seed, config=[*(config or []), on],
                             progress=False, plots=False)
        return run_sim(options, stream=io.StringIO(), on_frame=on_frame)

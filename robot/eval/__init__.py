"""``robot eval``: the perception stages measured on real data and on simulated drives."""

from __future__ import annotations

import argparse

from robot.errors import UsageError


def require_drive(args: argparse.Namespace, stage: str) -> None:
    """A stage scored only along simulated drives (``tracking``, ``localize``) needs ``--world``
    and takes no ``--data`` or ``--model``."""
    if not getattr(args, "world", None):
        raise UsageError(f"`robot eval {stage}` needs --world NAME (a simulated drive)")
    if args.data is not None or args.model is not None:
        raise UsageError(f"`robot eval {stage}` takes --world, --duration, --seed and --config; "
                         "--data and --model do not apply")

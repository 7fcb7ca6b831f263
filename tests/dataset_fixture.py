"""A tiny robot-dataset/1 dataset rendered by the real renderer, for the trainers' and
evaluators' tests: ``write_tiny_dataset(tmp_path / "data")``.

Three bundled worlds, one seed each: ``office`` for training, ``corridor`` for validation,
``clutter`` for testing (so every split is non-empty and none shares a world); a few frames
each, about 2 s on one core.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def write_tiny_dataset(
    out: Path,
    *,
    frames_per_world: int = 4,
    worlds: Sequence[str] = ("office", "corridor", "clutter"),
    test: Sequence[str] = ("clutter",),
    val: Sequence[str] = ("corridor",),
    seeds: Sequence[int] = (0,),
    augment: float = 0.4,
    pitch_jitter_deg: float = 2.0,
    height_jitter_m: float = 0.01,
) -> Path:
    """Render the dataset into ``out`` (missing or empty) and return ``out``; the camera
    jitter defaults are ``robot dataset``'s."""
    from robot.learn.dataset import make_plan, write_dataset

    plan = make_plan(list(worlds), list(seeds), frames_per_world, list(test), list(val), augment,
                     pitch_jitter_deg=pitch_jitter_deg, height_jitter_m=height_jitter_m)
    write_dataset(Path(out), plan)
    return Path(out)

"""``robot bench``: measurements on this machine.

``robot bench tasks`` drives the simulator with ``--charge measured`` and takes, per task, the
median wall time of its loop-thread work and of its compute jobs: that is the cost model the
simulation charges by default (``robot/costs.toml``), so runs reproduce from their seed.
"""

from __future__ import annotations

import io
import platform
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from robot.loop import COST_PERCENTILES, CostModel, TaskCost


def bench_tasks(*, world: str, duration_s: float, seed: int, write: Path | None) -> dict[str, Any]:
    from robot.sim import SimOptions, run_sim

    run = run_sim(
        SimOptions(world=world, duration_s=duration_s, seed=seed, charge="measured", progress=False),
        stream=io.StringIO(),
    )
    measured = run.firmware.runtime.measured
    tasks: dict[str, TaskCost] = {}
    rows: dict[str, Any] = {}
    for name, kinds in sorted(measured.items()):
        loop_s = kinds.get("loop", [])
        compute_s = kinds.get("compute", [])
        cost = TaskCost(
            loop_ms=float(np.median(loop_s)) * 1e3 if loop_s else 0.0,
            compute_ms=float(np.median(compute_s)) * 1e3 if compute_s else 0.0,
            loop_quantiles=_quantiles_ms(loop_s),
            compute_quantiles=_quantiles_ms(compute_s),
        )
        tasks[name] = cost
        rows[name] = {
            "loop_ms": cost.loop_ms,
            "loop_p99_ms": cost.loop_quantiles[-1] if cost.loop_quantiles else 0.0,
            "compute_ms": cost.compute_ms,
            "compute_p99_ms": cost.compute_quantiles[-1] if cost.compute_quantiles else 0.0,
            "steps": len(loop_s),
        }
    model = CostModel(tasks=tasks, source="bench")
    if write is not None:
        header = (
            "Per-task step costs on the machine that ran `robot bench tasks` (medians, ms).\n"
            f"Measured {datetime.now(UTC):%Y-%m-%d} on {platform.machine()} {platform.processor() or ''}".rstrip()
            + f", world {world}, {duration_s:g} s, seed {seed}.\n"
            "loop_ms: work on the loop thread; compute_ms: jobs on the compute pool; *_quantiles at\n"
            f"percentiles {', '.join(f'{p:g}' for p in COST_PERCENTILES)}."
        )
        write.write_text(model.dumps(header))
    return {"world": world, "duration_s": duration_s, "tasks": rows}


def _quantiles_ms(samples_s: list[float]) -> tuple[float, ...]:
    if len(samples_s) < 20:
        return ()
    return tuple(float(v) * 1e3 for v in np.percentile(samples_s, COST_PERCENTILES))

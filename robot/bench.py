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
            # a compute job of its own (the shared segmentation) has no loop step: count its jobs
            "steps": len(loop_s) or len(compute_s),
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


def _synthetic_stream(width: int, height: int, frames: int, seed: int) -> list[np.ndarray]:
    """A textured static scene with sensor noise and a bright object crossing it."""
    from robot.bench_kernels import scene

    rng = np.random.default_rng(seed)
    background = scene(width, height, seed)
    out = []
    for k in range(frames):
        frame = background + rng.normal(0.0, 2.0, background.shape).astype(np.float32)
        x = (k * 3) % max(1, width - 64)
        frame[height // 3 : height // 3 + 48, x : x + 64] = 235.0
        out.append(np.ascontiguousarray(np.clip(frame, 0, 255).astype(np.float32)))
    return out


def bench_stage(width: int, height: int, *, repeats: int = 300, seed: int = 0) -> dict[str, Any]:
    """The whole detection stage of a robot standing still (``ChangeDetector.static``: the
    fused kernel, pixel refinement, morphology, background update, the rolling refresh of the
    background's features, the absorption of still blocks), per frame, one thread; and the
    same stage on :mod:`kernels.reference` ("doing the same work")."""
    import time

    import numba

    import kernels
    from kernels import reference
    from robot.config import DetectConfig
    from robot.perception.obstacles import ChangeDetector

    cfg = DetectConfig()
    frames = _synthetic_stream(width, height, cfg.background_frames + repeats + 1, seed)

    def run(ops: Any, count: int) -> np.ndarray:
        detector = ChangeDetector(cfg, (height, width), ops=ops)
        for frame in frames[: cfg.background_frames]:
            detector.static(frame)
        times = []
        for frame in frames[cfg.background_frames : cfg.background_frames + count]:
            t0 = time.perf_counter_ns()
            detector.static(frame)
            times.append(time.perf_counter_ns() - t0)
        return np.array(times) / 1e6

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        kernels.warm_up()
        fast = run(kernels, repeats)
        slow = run(reference, max(20, repeats // 10))
    finally:
        numba.set_num_threads(before)
    from robot.bench_kernels import PI4_FACTOR

    median = float(np.median(fast))
    ref = float(np.median(slow))
    return {
        "median_ms": round(median, 4),
        "p99_ms": round(float(np.percentile(fast, 99)), 4),
        "reference_ms": round(ref, 4),
        "speedup": round(ref / median, 1),
        "pi4_ms_estimate": round(median * PI4_FACTOR, 3),
        "threads": 1,
        "frames": int(fast.size),
    }


def bench_all(*, repeats: int = 200, seed: int = 0, model_threads: int = 1, models_dir: Path | None = None,
              camera_hz: float = 30.0, place_hz: float = 2.0) -> dict[str, Any]:
    """``robot bench``: every kernel, the whole detection stage at 320x240 and 640x480, each
    ONNX model, and the whole per-frame perception projected to the Pi 4."""
    from robot.bench_kernels import bench_kernels
    from robot.bench_models import bench_models, perception_budget

    result = bench_kernels(repeats=repeats, seed=seed)
    for width, height in ((320, 240), (640, 480)):
        result["kernels"][f"detect_{width}x{height}"] = bench_stage(width, height, repeats=max(100, repeats), seed=seed)
    result["models"] = bench_models(models_dir=models_dir, threads=model_threads, repeats=max(20, repeats // 2))
    result["perception"] = perception_budget(result["kernels"]["detect_320x240"]["median_ms"], result["models"],
                                             camera_hz=camera_hz, place_hz=place_hz)
    return result

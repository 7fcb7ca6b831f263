"""The run summary (``summary.json``); its schema is documented in ``docs/summary.md``."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from robot.sim import SimRun, options_dict


def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if values else None


def arc_length_progress(points: list[tuple[float, float]], x: float, y: float) -> tuple[float, float]:
    """(distance along the polyline of the closest point to (x, y), distance to it)."""
    best = (0.0, math.inf)
    along = 0.0
    for (x0, y0), (x1, y1) in zip(points[:-1], points[1:], strict=True):
        dx, dy = x1 - x0, y1 - y0
        seg = math.hypot(dx, dy)
        if seg == 0:
            continue
        u = min(max(((x - x0) * dx + (y - y0) * dy) / (seg * seg), 0.0), 1.0)
        px, py = x0 + u * dx, y0 + u * dy
        d = math.hypot(x - px, y - py)
        if d < best[1]:
            best = (along + u * seg, d)
        along += seg
    return best


def obstacle_to_stop_events(run: SimRun) -> list[dict[str, float]]:
    """Each time the true range ahead drops below the stop distance while the wheels are
    driving forward: how long until the wheels were commanded to zero.

    The true range comes from the simulator (100 Hz samples); the wheel commands from the
    fake motors' trace.
    """
    stop_m = run.config.safety.stop_distance_m
    trace = run.motor_trace
    times = np.array([c.t for c in trace]) if trace else np.zeros(0)
    events = []
    prev_range = math.inf
    for t, _x, _y, _yaw, _err, rng in run.truth:
        rng = math.inf if rng is None else rng
        if prev_range >= stop_m > rng and times.size:
            i = int(np.searchsorted(times, t, side="right")) - 1
            driving = i >= 0 and (trace[i].left + trace[i].right) > 0
            if driving:
                later = [c for c in trace[i + 1 :] if c.left == 0.0 and c.right == 0.0]
                stop_t = later[0].t if later else None
                events.append(
                    {
                        "t_s": round(t, 4),
                        "stop_s": round(stop_t, 4) if stop_t is not None else None,
                        "latency_ms": round((stop_t - t) * 1e3, 2) if stop_t is not None else None,
                    }
                )
        prev_range = rng
    return events


def goal_reached_at(run: SimRun) -> float | None:
    """The first truth sample's time with the robot within the goal's radius, ``None`` if never."""
    goal = run.spec.goal
    return next((t for t, x, y, *_ in run.truth if math.hypot(x - goal.at[0], y - goal.at[1]) <= goal.radius_m), None)


def summarize(run: SimRun) -> dict[str, Any]:
    fw = run.firmware
    spec = run.spec
    loop_stats = fw.loop.stats()
    path_points = [tuple(p) for p in spec.path.points]
    errors = [s[4] for s in run.truth]
    progress = 0.0
    for _t, x, y, _yaw, _err, _r in run.truth:
        along, d = arc_length_progress(path_points, x, y)
        if d <= 0.15:
            progress = max(progress, along)
    goal_reached = goal_reached_at(run) is not None
    commands = [c for _t, c in run.recorder.get("command")]
    frame_latency = [c.t - c.input_t for c in commands if c.source == "path" and c.input_t is not None]
    events = obstacle_to_stop_events(run)
    latencies = [e["latency_ms"] for e in events if e["latency_ms"] is not None]
    safety_reasons = Counter(r.partition(":")[2] for _t, r in fw.stop_events if r.startswith("safety:"))
    other_reasons = Counter(r.partition(":")[2] for _t, r in fw.stop_events if not r.startswith("safety:"))
    clearances = [c for _t, c in run.clearance if c is not None]
    collisions = [
        {"t_s": round(c.t, 4), "x_m": round(c.x, 3), "y_m": round(c.y, 3), "other": c.other}
        for c in run.world.collisions
    ]
    duration = run.ended_s - run.started_s
    ranges = [r for _t, r in run.recorder.get("range")]
    localize = None
    if steps := run.recorder.get("localize"):
        from robot.eval.localize import pose_errors

        pos_err, yaw_err = pose_errors(steps, run.truth)
        localize = {"steps": len(steps), "position_err_m": {"mean": round(float(np.mean(pos_err)), 4),
                                                             "p95": _percentile(pos_err, 95), "final": round(pos_err[-1], 4)},
                    "yaw_err_deg": {"mean": round(float(np.mean(yaw_err)), 3), "final": round(yaw_err[-1], 3)}}
    return {
        "world": spec.name,
        "seed": run.options.seed,
        "duration_s": round(duration, 4),
        "wall_s": round(run.wall_s, 3),
        "realtime_factor": round(duration / run.wall_s, 2) if run.wall_s > 0 else None,
        "device_speed": {"name": run.device.name, "python": run.device.python, "numeric": run.device.numeric},
        "charge": run.options.charge,
        "stop_reason": run.stop_reason,
        "distance_m": round(run.world.distance_m, 4),
        "path_progress_m": round(progress, 4),
        "path_length_m": round(spec.path_length_m, 4),
        "collisions": len(collisions),
        "collision_events": collisions,
        "min_clearance_m": round(min(clearances), 4) if clearances else None,
        "goal_reached": goal_reached,
        "path_error_m": {"mean": round(float(np.mean(errors)), 4) if errors else None, "p95": _percentile(errors, 95)},
        "loop": loop_stats,
        "latency_ms": {
            "frame_to_command_p50": _percentile([v * 1e3 for v in frame_latency], 50),
            "frame_to_command_p99": _percentile([v * 1e3 for v in frame_latency], 99),
            "obstacle_to_stop_max": max(latencies) if latencies else None,
            "obstacle_events": len(events),
            "obstacle_events_unstopped": sum(1 for e in events if e["latency_ms"] is None),
        },
        "safety": {
            "stops": sum(safety_reasons.values()),
            "reasons": dict(sorted(safety_reasons.items())),
            "other_stops": dict(sorted(other_reasons.items())),
        },
        "sensors": {
            "frames": run.camera_frames,
            "pings": len(ranges),
            "pings_valid": sum(1 for r in ranges if r.state.value == "valid"),
            "pings_no_echo": sum(1 for r in ranges if r.state.value == "no_echo"),
            "pings_failed": sum(1 for r in ranges if r.state.value == "failed"),
        },
        #: the localization's belief against the simulator's pose (``[localize] enabled``; else None)
        "localize": localize,
        "options": options_dict(run.options),
    }

"""``robot eval localize --world W``: the Monte Carlo localization along a simulated drive,
against the simulator's pose.

The drive is ``robot sim``'s with ``[localize] enabled`` (its map the simulated world unless a
``--config`` file names another, and the room CNN only if a config turns ``[models] place``
on). Each step of the ``localize`` task is scored against the simulator's pose at the step's
time, until the goal:

- ``position_err_m`` (mean, median, p95, max, final) and ``yaw_err_deg`` (mean, p95, final) of
  the belief's mean pose;
- ``dead_reckoning``: the same position figures for the firmware's dead reckoning alone (its
  commands, replayed from the recording through :class:`~robot.perception.motion.Odometry`
  and started at the map's start pose), what the robot would know without the filter;
- ``room_accuracy``: the share of steps whose most probable room (by the particles' weight) is
  the one the simulator has the robot in (steps in a doorway, in no room, left out);
- ``ranges_taken``, ``paths_taken``, ``places_taken``: the sonar readings, path estimates and
  room frames the filter took; ``redrawn``: the particles it drew afresh to recover;
- ``within_2_sigma``: the share of steps whose error is under twice the belief's own spread
  (``sigma_m``): whether the filter knows how sure it is;
- ``task``: the localize task's step times (p50, p99 ms; charged as measured on this machine).
"""

from __future__ import annotations

import argparse
import bisect
import math
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError
from robot.eval import drive_with, require_drive


def _figures(err: list[float]) -> dict[str, Any]:
    if not err:
        return {"mean": None, "median": None, "p95": None, "max": None, "final": None}
    a = np.asarray(err)
    return {"mean": round(float(a.mean()), 4), "median": round(float(np.median(a)), 4),
            "p95": round(float(np.percentile(a, 95)), 4), "max": round(float(a.max()), 4), "final": round(float(a[-1]), 4)}


def _angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def dead_reckoning(commands: list[tuple[float, Any]], start: tuple[float, float, float], lag_s: float,
                   times: list[float]) -> list[tuple[float, float, float]]:
    """The dead reckoning of ``commands`` (the recording's ``command`` channel) from ``start``
    in the map's frame, at each of ``times`` (increasing)."""
    from robot.perception.motion import Odometry, PlanarMotion, compose

    odo = Odometry(lag_s=lag_s, history_s=math.inf)
    for t, command in commands:
        odo.advance(t, command.linear_m_s, command.angular_rad_s)
    poses = [odo.pose_at(t) for t in times]
    return [start if pose is None else compose(start, PlanarMotion(*pose)) for pose in poses]


def truth_at(truth: list[tuple[float, ...]], t: float) -> tuple[float, ...]:
    """The sample of a run's ``truth`` (``SimRun.truth``: t, x, y, yaw, ... every 10 ms) at or
    just after ``t``."""
    i = bisect.bisect_left(truth, (t,))
    return truth[min(i, len(truth) - 1)]


def pose_errors(steps: list[tuple[float, Any]], truth: list[tuple[float, ...]]) -> tuple[list[float], list[float]]:
    """The position error (m) and the yaw error (degrees) of each localize step's estimate
    against the simulator's pose at its time."""
    pos, yaw = [], []
    for t, est in steps:
        _, x, y, th, *_ = truth_at(truth, t)
        pos.append(math.hypot(est.x - x, est.y - y))
        yaw.append(abs(math.degrees(_angle(est.yaw - th))))
    return pos, yaw


def evaluate_drive(world: str, *, duration_s: float, seed: int, config: list[Path] | None = None) -> dict[str, Any]:
    """The localization's figures along one drive on ``world`` (see the module's docstring)."""
    from robot.summary import goal_reached_at

    run = drive_with(world, "[localize]\nenabled = true\n", duration_s=duration_s, seed=seed, config=config)
    spec, cfg = run.spec, run.config
    goal_t = goal_reached_at(run)
    end_t = math.inf if goal_t is None else goal_t
    steps = [(t, e) for t, e in run.recorder.get("localize") if t <= end_t]
    if not steps:
        raise UsageError(f"--world {world}: the drive gave no localize step before the goal")
    loc = run.firmware.localizer
    assert loc is not None
    start = loc.map.start
    reckoned = dead_reckoning(run.recorder.get("command"), start, cfg.robot.motor_lag_s, [t for t, _ in steps])
    pos_err, yaw_err = pose_errors(steps, run.truth)
    dr_err, sigma_ok = [], 0
    rooms_right = rooms_scored = 0
    for (t, est), (dx, dy, _dth), err in zip(steps, reckoned, pos_err, strict=True):
        _, x, y, *_ = truth_at(run.truth, t)
        dr_err.append(math.hypot(dx - x, dy - y))
        sigma_ok += err <= 2 * est.sigma_m
        room = spec.room_at(x, y)
        if room is not None:
            rooms_scored += 1
            rooms_right += est.room == room
    stats = run.firmware.loop.tasks["localize"].stats.as_dict()
    last = steps[-1][1]
    yaw_fig = _figures(yaw_err)
    return {
        "world": spec.name, "seed": seed, "duration_s": duration_s, "hz": cfg.loop.localize_hz,
        "map": loc.map.name, "particles": cfg.localize.particles, "start": cfg.localize.start,
        "place": cfg.models.place == "on", "steps": len(steps), "goal_reached": math.isfinite(end_t),
        "ranges_taken": last.ranges, "paths_taken": last.paths, "places_taken": last.places, "redrawn": last.redrawn,
        "position_err_m": _figures(pos_err),
        "yaw_err_deg": {k: yaw_fig[k] for k in ("mean", "p95", "final")},
        "dead_reckoning": {"position_err_m": _figures(dr_err)},
        "room_accuracy": round(rooms_right / rooms_scored, 4) if rooms_scored else None,
        "within_2_sigma": round(sigma_ok / len(steps), 4),
        "sigma_m_median": round(float(np.median([e.sigma_m for _, e in steps])), 4),
        "drift_rad_m": round(last.drift_rad_m, 4),
        "task": {"p50_ms": stats["p50_ms"], "p99_ms": stats["p99_ms"], "overruns": stats["overruns"]},
    }


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    require_drive(args, "localize")
    return evaluate_drive(args.world, duration_s=args.duration, seed=args.seed, config=args.config)


def format_result(result: dict[str, Any]) -> str:
    pos, dr, yaw = result["position_err_m"], result["dead_reckoning"]["position_err_m"], result["yaw_err_deg"]
    return "\n".join([
        f"localization on a drive on {result['world']} (seed {result['seed']}, {result['steps']} steps at "
        f"{result['hz']:g} Hz, {result['particles']} particles, map {result['map']}, start {result['start']}, "
        f"room CNN {'on' if result['place'] else 'off'})",
        f"  position error m     mean {pos['mean']}, median {pos['median']}, p95 {pos['p95']}, max {pos['max']}, "
        f"final {pos['final']}",
        f"  dead reckoning alone mean {dr['mean']}, median {dr['median']}, p95 {dr['p95']}, max {dr['max']}, "
        f"final {dr['final']}",
        f"  yaw error deg        mean {yaw['mean']}, p95 {yaw['p95']}, final {yaw['final']}",
        f"  room right {result['room_accuracy']}, error within 2 sigma {result['within_2_sigma']} "
        f"(sigma median {result['sigma_m_median']} m), drift learnt {result['drift_rad_m']} rad/m",
        f"  {result['ranges_taken']} sonar readings, {result['paths_taken']} path estimates and {result['places_taken']} "
        f"room frames taken, {result['redrawn']} particles drawn afresh; task p50 "
        f"{result['task']['p50_ms']} ms, p99 {result['task']['p99_ms']} ms, {result['task']['overruns']} overruns",
    ])

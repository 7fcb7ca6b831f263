"""``robot eval tracking --world W``: the objects task's tracker (paper 001's global nearest
neighbour) along a simulated drive, against the simulator's obstacles.

The drive is ``robot sim``'s with the objects task on (``[models] objects = "on"``, at ``[loop]
objects_hz``): the shipped detector, classifier and position MLP, then the firmware's tracker
(:class:`~robot.perception.tracking.GnnTracker`, ``[track]``) on the firmware's own odometry,
dead-reckoned from its commands. Each run of the task is scored against the simulator's truth
when its frame was taken, until the goal. The figures:

- ``measurement`` and ``track``: the mean error in X and Y (cm, robot frame) of the floor points
  the tracker takes (the mathematical solution within ``geometry_below_m``, the MLP beyond) and of
  the confirmed tracks measured in that frame, each against the floor point of the obstacle it
  looks at (:func:`robot.eval.position.true_floor_point`: the plan-view ray from the camera
  through the point, where it enters the obstacle's footprint);
- ``recall``: of the (frame, obstacle) pairs some box measured, the share with a confirmed track
  on that obstacle in that frame;
- ``false_tracks``: of the confirmed tracks' frames, the share on no obstacle;
- ``id_switches``: how often a confirmed track passes from one obstacle to another, and
  ``tracks_per_obstacle``: how many confirmed tracks each obstacle that had one was given over the
  drive (1 is an unbroken track);
- ``flow``: the mean absolute error of the optical flow's speed across the line of sight
  (``flow_across_m_s`` of the boxes the tracker takes) on walking and on standing obstacles;
- ``moving``: on obstacles walking faster than ``moving_speed_m_s``, the share of their confirmed
  tracks' frames flagged ``moving`` and the mean velocity error; on standing obstacles (slower
  than :data:`STANDING_M_S`, a walker holding still included) the share wrongly flagged; both
  over the frames that measured the track (a coasting track grows unsure of its velocity).
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from robot.config import Config
from robot.errors import UsageError
from robot.eval import drive_with, require_drive
from robot.perception.objects import Objects
from robot.perception.tracking import Tracks

#: an obstacle slower than this is standing (a walker holding still counts)
STANDING_M_S = 0.02


def _mean_errors(pred: list[tuple[float, float]], truth: list[tuple[float, float]]) -> dict[str, Any]:
    if not truth:
        return {"mean_err_x_cm": None, "mean_err_y_cm": None, "scored": 0}
    err = np.abs(np.asarray(pred) - np.asarray(truth)) * 100.0
    return {"mean_err_x_cm": round(float(err[:, 0].mean()), 3), "mean_err_y_cm": round(float(err[:, 1].mean()), 3),
            "scored": len(truth)}


def _ratio(num: int, den: int) -> float | None:
    return round(num / den, 4) if den else None


def drive_tracks(world: str, *, duration_s: float, seed: int,
                 config: list[Path] | None = None) -> tuple[Any, Config, list[tuple[Objects, Tracks, Any]]]:
    """Drive ``world`` as ``robot sim`` does with the objects task on, and pair each run of it
    (the objects and the tracks the firmware made of them, in its floor frame: the dead
    reckoning with the turns measured on the floor) with the simulator's truth when its frame
    was taken, until the goal: (the world spec, the configuration it ran with, [(objects,
    tracks, truth)])."""
    truths: dict[float, Any] = {}
    done = {"t": math.inf}

    def on_frame(frame: Any, sim_world: Any) -> None:
        if frame.t > done["t"]:
            return
        truth = sim_world.truth()
        goal = sim_world.spec.goal
        if math.hypot(truth.x - goal.at[0], truth.y - goal.at[1]) <= goal.radius_m:
            done["t"] = frame.t
        truths[frame.t] = truth

    run = drive_with(world, '[models]\nobjects = "on"\n', duration_s=duration_s, seed=seed, config=config,
                     on_frame=on_frame)
    tracks = dict(run.recorder.get("tracks"))
    rows = [(objects, tracks[t], truths[t]) for t, objects in run.recorder.get("objects")
            if t in truths and t in tracks and t <= done["t"]]
    return run.spec, run.config, rows


def score_tracks(spec: Any, rows: list[tuple[Objects, Tracks, Any]], cfg: Config) -> dict[str, Any]:
    """Score a drive's tracks (:func:`drive_tracks`) against the simulator's obstacles (see the
    module's docstring); ``cfg`` is the configuration they were made with."""
    from robot.app import ground_plane
    from robot.eval.position import AMBIGUOUS, true_floor_point
    from robot.learn.render import footprint_robot_frame
    from robot.perception.tracking import GnnTracker

    ground = ground_plane(cfg)
    taker = GnnTracker(ground, cfg.track)  # for the measurements it takes, not run
    by_name = {ob.name: ob for ob in spec.obstacles}
    cam_x = ground.x_offset_m

    def look(point: tuple[float, float], footprints: list[Any]) -> Any:
        dx, dy = point[0] - cam_x, point[1]
        norm = math.hypot(dx, dy)
        return None if norm < 1e-6 else true_floor_point((cam_x, 0.0, dx / norm, dy / norm), footprints)

    meas_pred, meas_true, track_pred, track_true = [], [], [], []
    measured_pairs = covered_pairs = track_frames = false_frames = 0
    last_obstacle: dict[int, str] = {}
    switches = 0
    tracks_of: dict[str, set[int]] = defaultdict(set)
    walk_flagged = walk_frames = still_flagged = still_frames = 0
    speed_err: list[float] = []
    flow_err: dict[str, list[float]] = {"walking": [], "standing": []}
    previous: dict[str, tuple[float, float, float]] = {}
    for found, tracks, state in rows:
        pose = (state.x, state.y, state.yaw)
        names = [o.name for o in state.obstacles]
        footprints = [footprint_robot_frame(by_name[o.name], pose, (o.x, o.y)) for o in state.obstacles]
        # each obstacle's velocity since the previous frame; a walker's first frame has none
        velocity = {}
        for o in state.obstacles:
            before = previous.get(o.name)
            if before is not None and state.t > before[2]:
                velocity[o.name] = ((o.x - before[0]) / (state.t - before[2]), (o.y - before[1]) / (state.t - before[2]))
            elif not o.moving:
                velocity[o.name] = (0.0, 0.0)
            previous[o.name] = (o.x, o.y, state.t)
        measured: set[str] = set()
        c, s = math.cos(state.yaw), math.sin(state.yaw)
        for item, point in taker.measurements(found):
            match = look(point, footprints)
            if match is None or match == AMBIGUOUS:
                continue
            index, at = match
            meas_pred.append(point)
            meas_true.append(at)
            measured.add(names[index])
            true_v = velocity.get(names[index])
            if item.flow_across_m_s is not None and true_v is not None:
                # the obstacle's own velocity across the line of sight, robot axes
                vx, vy = c * true_v[0] + s * true_v[1], -s * true_v[0] + c * true_v[1]
                norm = math.hypot(point[0] - cam_x, point[1]) or 1.0
                across = (-point[1] * vx + (point[0] - cam_x) * vy) / norm
                walking = math.hypot(*true_v) > cfg.track.moving_speed_m_s
                flow_err["walking" if walking else "standing"].append(abs(item.flow_across_m_s - across))
        measured_pairs += len(measured)
        covered: set[str] = set()
        for track in tracks.confirmed:
            match = look(track.floor_m, footprints)
            if match == AMBIGUOUS:
                continue
            track_frames += 1
            if match is None:
                false_frames += 1
                continue
            index, at = match
            name = names[index]
            if track.unseen_s == 0.0:
                track_pred.append(track.floor_m)
                track_true.append(at)
            covered.add(name)
            if last_obstacle.get(track.id, name) != name:
                switches += 1
            last_obstacle[track.id] = name
            tracks_of[name].add(track.id)
            vx, vy = track.velocity_m_s
            world_v = (c * vx - s * vy, s * vx + c * vy)
            true_v = velocity.get(name)
            if true_v is None or track.unseen_s > 0:  # a walker's first frame; a coasting track
                continue
            if math.hypot(*true_v) > cfg.track.moving_speed_m_s:
                walk_frames += 1
                walk_flagged += int(track.moving)
                speed_err.append(math.dist(world_v, true_v))
            elif math.hypot(*true_v) < STANDING_M_S:
                still_frames += 1
                still_flagged += int(track.moving)
        covered_pairs += len(covered & measured)
    return {
        "measurement": _mean_errors(meas_pred, meas_true),
        "track": _mean_errors(track_pred, track_true),
        "recall": _ratio(covered_pairs, measured_pairs),
        "false_tracks": _ratio(false_frames, track_frames),
        "track_frames": track_frames,
        "id_switches": switches,
        "tracks_per_obstacle": round(float(np.mean([len(v) for v in tracks_of.values()])), 3) if tracks_of else None,
        "obstacles_tracked": len(tracks_of),
        "flow": {
            kind: {"scored": len(errs), "mean_abs_err_m_s": round(float(np.mean(errs)), 3) if errs else None}
            for kind, errs in flow_err.items()
        },
        "moving": {
            "walking_frames": walk_frames, "walking_flagged": _ratio(walk_flagged, walk_frames),
            "velocity_err_m_s": round(float(np.mean(speed_err)), 3) if speed_err else None,
            "standing_frames": still_frames, "standing_flagged": _ratio(still_flagged, still_frames),
        },
    }


def evaluate_drive(world: str, *, duration_s: float, seed: int, config: list[Path] | None = None) -> dict[str, Any]:
    """The tracker's figures along one drive on ``world`` (``config``: TOML files over the
    defaults, for the drive and the ``[track]`` parameters)."""
    spec, cfg, rows = drive_tracks(world, duration_s=duration_s, seed=seed, config=config)
    result = score_tracks(spec, rows, cfg)
    if not result["measurement"]["scored"]:
        raise UsageError(f"--world {world}: the drive gave no box matched to an obstacle before the goal")
    return {"world": spec.name, "seed": seed, "duration_s": duration_s, "hz": cfg.loop.objects_hz,
            "frames": len(rows), **result}


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    require_drive(args, "tracking")
    return evaluate_drive(args.world, duration_s=args.duration, seed=args.seed, config=args.config)


def _cm(figures: dict[str, Any]) -> str:
    if not figures["scored"]:
        return "none scored"
    return f"{figures['mean_err_x_cm']:.2f} / {figures['mean_err_y_cm']:.2f} cm ({figures['scored']})"


def format_result(result: dict[str, Any]) -> str:
    moving, flow = result["moving"], result["flow"]
    return "\n".join([
        f"tracking on a drive on {result['world']} (seed {result['seed']}, {result['frames']} frames at {result['hz']:g} Hz)",
        f"  measured floor points X / Y   {_cm(result['measurement'])}",
        f"  confirmed tracks X / Y        {_cm(result['track'])}",
        f"  recall {result['recall']}, false tracks {result['false_tracks']} of {result['track_frames']} track frames",
        f"  id switches {result['id_switches']}, tracks per obstacle {result['tracks_per_obstacle']} "
        f"({result['obstacles_tracked']} obstacles tracked)",
        f"  flow across the line of sight: error {flow['walking']['mean_abs_err_m_s']} m/s on "
        f"{flow['walking']['scored']} walking boxes, {flow['standing']['mean_abs_err_m_s']} m/s on "
        f"{flow['standing']['scored']} standing ones",
        f"  walkers: {moving['walking_frames']} frames, flagged moving {moving['walking_flagged']}, velocity error "
        f"{moving['velocity_err_m_s']} m/s; standing: {moving['standing_frames']} frames, flagged moving "
        f"{moving['standing_flagged']}",
    ])

"""``robot eval position``: paper 002's Table 3 on the test split: the mean error in X (forward)
and Y (left) in cm of the MLP (``models/position.onnx`` through onnxruntime) and of the
mathematical solution (the box's bottom-centre on the ground plane of the nominal camera).

Both are scored on the same boxes: the test split's object boxes not cut by the left, right or
bottom border, from frames not moved by a geometric augmentation (:mod:`robot.learn.position`).
Beside Table 3 it reports how the camera's height and pitch jitter (the dataset's per-frame
camera against the nominal one) affect each: the errors on the frames with the smallest and the
largest pitch deviation (halves split at the median), and the mathematical solution given the
true per-frame camera (``geometric_true_camera``), which separates what the jitter costs from
what the box-bottom-is-the-contact assumption costs. ``per_band`` gives both errors per band
of true forward distance (:data:`DISTANCE_BANDS_M`): one image row covers about d^2 / (h f) of
floor, so the error grows with the square of the range.

With ``--boxes detector`` the boxes are the detector's on the dataset's frames, each paired
with the object it finds (:func:`robot.learn.position.detected_objects`), as paper 002 feeds its
MLP. ``--world NAME`` scores the firmware's objects pipeline end to end along a simulated drive
instead (:func:`evaluate_drive`), against the simulator's obstacles.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError
from robot.geometry import GroundPlane, PinholeCamera


def geometric_for(source: dict[str, Any], args: argparse.Namespace) -> GroundPlane:
    """The nominal camera over the floor: the dataset's (robot-dataset/1), or for a CSV the
    configured robot's (``robot.app.ground_plane``; ``args.config`` if given)."""
    from robot.learn.position import CSV_FORMAT

    cam = source.get("camera") or {}
    if source.get("format") == CSV_FORMAT or not cam:
        from robot.app import ground_plane
        from robot.config import load_config

        return ground_plane(load_config(getattr(args, "config", None)))
    try:
        camera = PinholeCamera(int(cam["width"]), int(cam["height"]), float(cam["fx"]), float(cam["fy"]),
                               float(cam["cx"]), float(cam["cy"]))
        return GroundPlane(camera, float(cam["height_m"]), float(cam["pitch_deg"]), float(cam.get("x_m", 0.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"{source.get('path')}/dataset.json: `camera` needs width, height, fx, fy, cx, cy, height_m, "
                         f"pitch_deg (x_m optional); {type(exc).__name__}: {exc}") from None


def _to_camera(boxes: np.ndarray, size: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Boxes measured in images of ``size`` rescaled to the camera's image size."""
    scale = np.column_stack([camera.width_px / size[:, 0], camera.height_px / size[:, 1]])
    return boxes * np.tile(scale, 2)


def _errors(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    err = np.abs(pred - truth) * 100.0
    ok = np.isfinite(err).all(axis=1)
    return {
        "mean_err_x_cm": round(float(err[ok, 0].mean()), 3) if ok.any() else float("nan"),
        "mean_err_y_cm": round(float(err[ok, 1].mean()), 3) if ok.any() else float("nan"),
        "scored": int(ok.sum()),
    }


#: forward-distance bands (m) of ``per_band``: how the errors grow with the range
DISTANCE_BANDS_M: tuple[tuple[float, float], ...] = ((0.0, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 6.0))


def score(samples: Any, mlp: Any, ground: GroundPlane) -> dict[str, Any]:
    """Table 3 on ``samples`` (:class:`robot.learn.position.Samples`) for the onnxruntime MLP
    ``mlp`` (:class:`robot.inference.OnnxModel`) and the mathematical solution on ``ground``."""
    from robot.perception.position import geometric_position

    pred_mlp = mlp.run(samples.features())[0].astype(np.float64)
    boxes = _to_camera(samples.boxes, samples.size, ground.camera)
    pred_geo, _ = geometric_position(boxes, ground)
    result: dict[str, Any] = {
        "samples": len(samples),
        "mlp": _errors(pred_mlp, samples.floor),
        "geometric": _errors(pred_geo, samples.floor),
        "per_band": {
            f"{lo:g}-{hi:g}m": {"mlp": _errors(pred_mlp[m], samples.floor[m]), "geometric": _errors(pred_geo[m], samples.floor[m])}
            for lo, hi in DISTANCE_BANDS_M
            for m in [(samples.floor[:, 0] >= lo) & (samples.floor[:, 0] < hi)] if m.any()
        },
    }
    known = np.isfinite(samples.cam_height_m) & np.isfinite(samples.cam_pitch_deg)
    if known.any():
        true_geo = np.full_like(pred_geo, np.nan)
        for i in np.flatnonzero(known):
            g = GroundPlane(ground.camera, float(samples.cam_height_m[i]), float(samples.cam_pitch_deg[i]), ground.x_offset_m)
            true_geo[i] = geometric_position(boxes[i : i + 1], g)[0][0]
        result["geometric_true_camera"] = _errors(true_geo[known], samples.floor[known])
        dp = np.abs(samples.cam_pitch_deg - ground.pitch_deg)
        dh = np.abs(samples.cam_height_m - ground.height_m)
        cut = float(np.median(dp[known]))
        low, high = known & (dp <= cut), known & (dp > cut)
        result["jitter"] = {
            "pitch_dev_deg": {"mean": round(float(dp[known].mean()), 3), "max": round(float(dp[known].max()), 3),
                              "median": round(cut, 3)},
            "height_dev_cm": {"mean": round(float(dh[known].mean()) * 100, 3), "max": round(float(dh[known].max()) * 100, 3)},
            "small_pitch_dev": {"mlp": _errors(pred_mlp[low], samples.floor[low]),
                                "geometric": _errors(pred_geo[low], samples.floor[low])},
            "large_pitch_dev": {"mlp": _errors(pred_mlp[high], samples.floor[high]),
                                "geometric": _errors(pred_geo[high], samples.floor[high])},
        }
    return result


#: a box whose bottom-centre's plan-view ray passes further than this from every obstacle's
#: footprint is matched to none (a detection of something that is no obstacle)
MATCH_GATE_M = 0.15
#: what :func:`true_floor_point` says of a ray that meets several obstacles
AMBIGUOUS = "ambiguous"
#: how often the drive is sampled: the objects task's default rate (``[loop] objects_hz``)
DRIVE_HZ = 5.0


def true_floor_point(ray: tuple[float, float, float, float],
                     footprints: list[Any]) -> tuple[int, tuple[float, float]] | None | str:
    """The obstacle a box's bottom-centre looks at and the floor point its plan-view ``ray``
    (x0, y0, dx, dy, robot frame) enters it at, as the dataset defines ``floor_m``: the
    footprint the ray enters, else the one it passes within :data:`MATCH_GATE_M` (a chair
    between its legs); ``None`` when there is none, :data:`AMBIGUOUS` when there are several
    (one obstacle in front of another along the ray: which one the box shows, the ray does not
    say). ``footprints`` are robot-frame ``Shape2D``."""
    from robot.learn.render import ray_footprint_point

    ox, oy, dx, dy = ray
    hits: list[tuple[int, tuple[float, float]]] = []
    near: list[tuple[int, tuple[float, float]]] = []
    for i, shape in enumerate(footprints):
        px, py = ray_footprint_point(shape, ray)
        along, off = (px - ox) * dx + (py - oy) * dy, abs((px - ox) * dy - (py - oy) * dx)
        if along <= 0:
            continue
        if off < 1e-6:
            hits.append((i, (px, py)))
        elif off <= MATCH_GATE_M:
            near.append((i, (px, py)))
    found = hits or near
    if not found:
        return None
    return found[0] if len(found) == 1 else AMBIGUOUS


def evaluate_drive(path: Path, world: str, *, duration_s: float, seed: int) -> dict[str, Any]:
    """Table 3 end to end along a simulated drive: the objects task's pipeline (the shipped
    detector's boxes, the classifier, the MLP at ``path`` and the mathematical solution) on a
    frame every 1 / :data:`DRIVE_HZ` s until the goal, each box scored against the floor point
    of the obstacle it looks at (:func:`true_floor_point`, the simulator's obstacles where they
    stood when the frame was taken)."""
    from robot.app import ground_plane, object_finder
    from robot.config import load_config
    from robot.eval.place import drive_frames
    from robot.learn.render import footprint_robot_frame, nominal_camera
    from robot.sim import body_from_config

    cfg = load_config(None, overrides={"models.objects": "on"})
    finder = object_finder(cfg, ground_plane(cfg), position=path)
    assert finder is not None
    camera = nominal_camera(body_from_config(cfg))
    spec, frames = drive_frames(world, duration_s=duration_s, seed=seed, hz=DRIVE_HZ)
    by_name = {ob.name: ob for ob in spec.obstacles}
    mlp, geo, truth, agree = [], [], [], []
    boxes = unmatched = ambiguous = cut = 0
    for frame, state in frames:
        pose = (state.x, state.y, state.yaw)
        obstacles = [(by_name[o.name], (o.x, o.y)) for o in state.obstacles]
        footprints = [footprint_robot_frame(ob, pose, at) for ob, at in obstacles]
        for item in finder.find(frame).items:
            boxes += 1
            if item.floor_m is None or item.floor_geometric_m is None:
                cut += 1
                continue
            x0, _y0, x1, y1 = item.bbox
            ray = camera.floor_ray((x0 + x1) / 2, y1)
            match = None if ray is None else true_floor_point(ray, footprints)
            if match is None:
                unmatched += 1
                continue
            if match == AMBIGUOUS:
                ambiguous += 1
                continue
            index, point = match
            mlp.append(item.floor_m)
            geo.append(item.floor_geometric_m)
            truth.append(point)
            agree.append(item.label == obstacles[index][0].cls)
    if not truth:
        raise UsageError(f"--world {world}: the drive gave no box matched to an obstacle before the goal")
    t, m, g = (np.asarray(v, np.float64) for v in (truth, mlp, geo))
    return {
        "model": str(path), "data": f"drive on {spec.name}", "split": f"seed {seed}", "world": spec.name,
        "seed": seed, "duration_s": duration_s, "hz": DRIVE_HZ, "frames": len(frames), "boxes": boxes,
        "cut_by_border": cut, "unmatched": unmatched, "ambiguous": ambiguous, "samples": len(truth),
        "mlp": _errors(m, t), "geometric": _errors(g, t),
        "per_band": {
            f"{lo:g}-{hi:g}m": {"mlp": _errors(m[k], t[k]), "geometric": _errors(g[k], t[k])}
            for lo, hi in DISTANCE_BANDS_M
            for k in [(t[:, 0] >= lo) & (t[:, 0] < hi)] if k.any()
        },
        "class_agreement": round(float(np.mean(agree)), 4),
    }


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    from robot.inference import MODELS_DIR, OnnxModel
    from robot.learn.position import RANGE_X_M, RANGE_Y_M, box_detector, load_samples

    path = Path(args.model) if args.model is not None else MODELS_DIR / "position.onnx"
    if getattr(args, "world", None):
        return evaluate_drive(path, args.world, duration_s=args.duration, seed=args.seed)
    if args.data is None:
        raise UsageError("`robot eval position` needs --data DIR (a robot dataset), --data FILE.csv or --world NAME")
    mlp = OnnxModel(path, threads=1)
    rng = mlp.card.preprocess.get("output_range", {})
    ranges = (tuple(rng.get("x_m", RANGE_X_M)), tuple(rng.get("y_m", RANGE_Y_M)))
    splits, source = load_samples(args.data, seed=int(getattr(args, "seed", 0) or 0), ranges=ranges,
                                  detector=box_detector(args))
    test = splits["test"]
    if not len(test):
        raise UsageError(f"{args.data}: the test split has no object boxes not cut by the border")
    result = {"model": str(path), "data": str(args.data), "split": "test", "boxes": source.get("boxes", "dataset"),
              **score(test, mlp, geometric_for(source, args)), "dropped": test.dropped}
    return result


def format_result(result: dict[str, Any]) -> str:
    rows = [f"position on {result['data']} ({result['split']} split, {result['samples']} boxes; paper 002 Table 3)",
            f"  {'model':<24} {'X err cm':>9} {'Y err cm':>9}"]
    if "unmatched" in result:
        rows.insert(1, f"  {result['frames']} frames, {result['boxes']} detected boxes: {result['cut_by_border']} "
                       f"cut by the border, {result['unmatched']} on no obstacle, {result['ambiguous']} on several; "
                       f"the classifier gives the obstacle's class to {result['class_agreement']:.1%}")
    names = [("MLP", "mlp"), ("mathematical solution", "geometric"), ("  with the true camera", "geometric_true_camera")]
    for label, key in names:
        if key in result:
            rows.append(f"  {label:<24} {result[key]['mean_err_x_cm']:>9.2f} {result[key]['mean_err_y_cm']:>9.2f}")
    for band, figures in result.get("per_band", {}).items():
        mlp, geo = figures["mlp"], figures["geometric"]
        rows.append(f"  x {band:<8} ({mlp['scored']:>5} boxes)  MLP {mlp['mean_err_x_cm']:.2f}/{mlp['mean_err_y_cm']:.2f}"
                    f"  mathematical {geo['mean_err_x_cm']:.2f}/{geo['mean_err_y_cm']:.2f} cm")
    jitter = result.get("jitter")
    if jitter:
        rows.append(f"  camera jitter: pitch {jitter['pitch_dev_deg']['mean']:.2f} deg mean, height "
                    f"{jitter['height_dev_cm']['mean']:.2f} cm mean")
        for half in ("small_pitch_dev", "large_pitch_dev"):
            j = jitter[half]
            rows.append(f"    {half.replace('_', ' '):<20} MLP {j['mlp']['mean_err_x_cm']:.2f}/{j['mlp']['mean_err_y_cm']:.2f}"
                        f"  mathematical {j['geometric']['mean_err_x_cm']:.2f}/{j['geometric']['mean_err_y_cm']:.2f} cm")
    return "\n".join(rows)

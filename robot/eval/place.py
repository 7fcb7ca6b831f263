"""``robot eval place``: per-room accuracy of the place model (paper 000, Table I).

Runs the ONNX model through onnxruntime (what the robot runs) on the ``test`` split of a
rendered dataset (held-out worlds, lighting randomised; the figures are also given per light
level bin when the frames record it), or on a folder of real images with one folder per class:
the part ``robot train`` held out when the model was trained on that same folder (same hash,
the card's seed and fraction), otherwise every image. With ``--world NAME`` it scores the
frames of a simulated drive instead (:func:`evaluate_drive`): each alone, and through the
firmware's room filter.
"""

from __future__ import annotations

import argparse
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError
from robot.inference import MODELS_DIR, OnnxModel
from robot.state import Frame


def score(predicted: np.ndarray, truth: np.ndarray, classes: tuple[str, ...], lighting: list[str | None],
          views: list[str | None] | None = None) -> dict[str, Any]:
    """accuracy, per_class (accuracy of the frames of each class), counts, the confusion matrix
    (rows: true class, columns: predicted) and, when known, per_lighting and per_view
    (:func:`view_of`)."""
    n = len(classes)
    confusion = np.zeros((n, n), np.int64)
    np.add.at(confusion, (truth, predicted), 1)
    totals = confusion.sum(axis=1)
    result: dict[str, Any] = {
        "frames": int(len(truth)),
        "accuracy": round(float(np.mean(predicted == truth)), 5) if len(truth) else None,
        "per_class": {c: round(float(confusion[i, i] / totals[i]), 5) for i, c in enumerate(classes) if totals[i]},
        "counts": {c: int(totals[i]) for i, c in enumerate(classes)},
        "confusion": {"classes": list(classes), "rows_true_cols_predicted": confusion.tolist()},
    }
    for key, groups in (("per_lighting", lighting), ("per_view", views)):
        bins = sorted({b for b in groups or () if b is not None})
        if bins:
            marks = np.asarray([b if b is not None else "" for b in groups])
            result[key] = {
                b: {"accuracy": round(float(np.mean(predicted[marks == b] == truth[marks == b])), 5), "frames": int(np.sum(marks == b))}
                for b in bins
            }
    return result


#: a frame whose view leaves its room less than this far ahead is ``door`` or ``wall`` in ``per_view``
NEAR_M = 0.5


def view_of(spec: Any, room_name: str, pose: tuple[float, float, float], camera_x_m: float, *,
            floor_from_m: float = 0.0, near_m: float = NEAR_M) -> str:
    """What the camera faces along its axis: ``door`` when the axis leaves the robot's room
    through a door less than ``near_m`` ahead (the frame shows mostly the next room while the
    robot is in this one), ``doorway`` when that door is nearer than ``floor_from_m`` (the
    nearest floor the camera sees: none of this room's floor is in the frame), ``wall`` when
    the axis meets the room's wall less than ``near_m`` ahead, else ``open``.

    ``spec`` is the world's :class:`drivers.sim.world.WorldSpec`, ``pose`` the robot's (x, y,
    heading) and ``camera_x_m`` the camera's offset ahead of it."""
    x, y, heading = pose
    c, s = math.cos(heading), math.sin(heading)
    x, y = x + camera_x_m * c, y + camera_x_m * s
    x0, y0, x1, y1 = spec.room(room_name).footprint
    # where the axis crosses the footprint's edge: the nearest of the x and y edges it heads for
    ahead = min(
        (x1 - x) / c if c > 1e-9 else (x0 - x) / c if c < -1e-9 else math.inf,
        (y1 - y) / s if s > 1e-9 else (y0 - y) / s if s < -1e-9 else math.inf,
    )
    ahead = max(ahead, 0.0)  # a camera already past the footprint's edge (in a doorway)
    if ahead >= near_m:
        return "open"
    hx, hy = x + ahead * c, y + ahead * s
    for door in spec.doors:
        if room_name in door.between and math.hypot(hx - door.at[0], hy - door.at[1]) <= door.width_m / 2:
            return "doorway" if ahead < floor_from_m else "door"
    return "wall"


def nearest_floor_m(camera: dict[str, Any]) -> float:
    """How far ahead of the camera the bottom image row's centre meets the floor
    (:class:`robot.geometry.GroundPlane`), from a frame record's ``camera`` (intrinsics in
    pixels, ``height_m``, ``pitch_deg`` down); 0 when unknown or when that row sees no floor."""
    from robot.geometry import GroundPlane, PinholeCamera

    try:
        lens = PinholeCamera(int(camera["width"]), int(camera["height"]), float(camera["fx"]), float(camera["fy"]),
                             float(camera["cx"]), float(camera["cy"]))
        plane = GroundPlane(lens, float(camera["height_m"]), float(camera["pitch_deg"]))
    except (KeyError, TypeError, ValueError):
        return 0.0
    x, _y, below = plane.pixel_to_floor(np.asarray([lens.cx - 0.5]), np.asarray([lens.height_px - 1.0]))
    return float(x[0]) if below[0] else 0.0


def rendered_views(root: Path, split: str) -> list[str | None]:
    """:func:`view_of` of every frame of a rendered split, in :func:`rendered_frames` order;
    None for a frame whose world (a bundled or generated one) or room cannot be found."""
    from drivers.sim.generate import world_argument
    from drivers.sim.world import WorldError, load_world
    from robot.learn.folders import rendered_frames

    specs: dict[str, Any] = {}
    views: list[str | None] = []
    for _folder, record in rendered_frames(root, split):
        world, room, pose = record.get("world"), record.get("room"), record.get("pose")
        if world not in specs:
            try:
                specs[world] = load_world(world_argument(world) or world) if isinstance(world, str) else None
            except WorldError:
                specs[world] = None
        spec = specs[world]
        room_name = room.split("/", 1)[-1] if isinstance(room, str) else None
        if spec is None or room_name not in {r.name for r in spec.rooms} or not isinstance(pose, list) or len(pose) != 3:
            views.append(None)
            continue
        camera = record.get("camera") if isinstance(record.get("camera"), dict) else {}
        views.append(view_of(spec, room_name, tuple(pose), float(camera.get("x_m", 0.0)), floor_from_m=nearest_floor_m(camera)))
    return views


def score_images(model: OnnxModel, part: Any, classes: tuple[str, ...], views: list[str | None] | None = None) -> dict[str, Any]:
    """:func:`score` of ``model`` on a :class:`robot.learn.place.PlaceImages`."""
    from robot.perception.place import PlaceClassifier

    classifier = PlaceClassifier(model)
    if classifier.classes != tuple(classes):
        raise UsageError(f"{model.path}: its classes {list(classifier.classes)} are not the data's {list(classes)}")
    predicted = [
        np.argmax(classifier.probabilities(list(part.images[i : i + 256])), axis=1) for i in range(0, len(part), 256)
    ]
    predicted = np.concatenate(predicted) if predicted else np.zeros(0, np.int64)
    return score(predicted, part.labels, tuple(classes), part.lighting, views)


def drive_frames(world: str, *, duration_s: float, seed: int, hz: float,
                 config: list[Path] | None = None) -> tuple[Any, list[tuple[Frame, Any]]]:
    """Drive ``world`` as ``robot sim`` does and keep a camera frame every ``1 / hz`` s of frame
    time until the robot reaches the goal: (the world spec, [(frame, the simulator's
    :class:`~drivers.sim.engine.Truth` when it was taken: pose, room, obstacles)])."""
    from robot.sim import SimOptions, run_sim

    kept: list[tuple[Frame, Any]] = []
    state = {"next": 0.0, "done": False}

    def on_frame(frame: Frame, sim_world: Any) -> None:
        if state["done"] or frame.t + 1e-9 < state["next"]:
            return
        truth = sim_world.truth()
        goal = sim_world.spec.goal
        if math.hypot(truth.x - goal.at[0], truth.y - goal.at[1]) <= goal.radius_m:
            state["done"] = True
            return
        state["next"] = frame.t + 1.0 / hz
        kept.append((frame, truth))  # each delivery is a new Frame: keeping it is safe

    run = run_sim(SimOptions(world=world, duration_s=duration_s, seed=seed, config=config, progress=False, plots=False),
                  stream=io.StringIO(), on_frame=on_frame)
    return run.spec, kept


def evaluate_drive(model: OnnxModel, world: str, *, duration_s: float, seed: int,
                   config: list[Path] | None = None) -> dict[str, Any]:
    """The room estimate along a simulated drive, made as the firmware's place task makes it
    (:meth:`~robot.perception.place.PlaceClassifier.classify`, then the
    :class:`~robot.perception.place.RoomFilter`) at its ``[loop] place_hz`` and ``[models]
    place_dwell_s`` (of ``config``, files layered over the defaults, which the drive also runs
    with): the top-level figures are the filtered estimate (what the status's ``room`` says),
    ``per_frame`` each frame alone."""
    from robot.config import load_config
    from robot.perception.place import PlaceClassifier, RoomFilter

    classifier = PlaceClassifier(model)
    cfg = load_config(config)
    hz, dwell_s = cfg.loop.place_hz, cfg.models.place_dwell_s
    spec, frames = drive_frames(world, duration_s=duration_s, seed=seed, hz=hz, config=config)
    by_room = str(model.card.dataset.get("classes_from", "place")) == "room"
    kinds = {r.name: r.kind for r in spec.rooms}
    # the class each frame should get: its room (world/room) or the room's kind; None in a doorway
    rooms = [truth.room for _frame, truth in frames]
    labels = [None if room is None else f"{spec.name}/{room}" if by_room else kinds.get(room) for room in rooms]
    index = {c: i for i, c in enumerate(classifier.classes)}
    unknown = sorted({name for name in labels if name is not None and name not in index})
    if unknown:
        raise UsageError(f"{model.path}: the drive on {world!r} passes {unknown}, which are not among its classes "
                         f"{list(classifier.classes)}")
    room_filter = RoomFilter(classifier.classes, dwell_s)
    truth, raw, filtered = [], [], []
    for (frame, _truth), name in zip(frames, labels, strict=True):
        alone = classifier.classify(frame)
        estimate = room_filter.update(alone)
        if name is None:  # between two rooms: not scored
            continue
        truth.append(index[name])
        raw.append(index[alone.place])
        filtered.append(index[estimate.place])
    if not truth:
        raise UsageError(f"--world {world}: the drive gave no frame inside a room before the goal")
    t_, r_, f_ = (np.asarray(v, np.int64) for v in (truth, raw, filtered))
    none: list[str | None] = [None] * len(truth)
    return {
        "world": spec.name, "seed": seed, "duration_s": duration_s, "place_hz": hz, "dwell_s": dwell_s,
        "not_in_a_room": len(frames) - len(truth),
        **score(f_, t_, classifier.classes, none),
        "per_frame": score(r_, t_, classifier.classes, none),
    }


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    from robot.learn.folders import is_rendered_dataset, open_class_folder, scored_selection
    from robot.learn.place import folder_part, rendered_split
    from robot.perception.place import input_rows

    path = Path(args.model) if args.model else MODELS_DIR / "place.onnx"
    model = OnnxModel(path, threads=1)
    card = model.card
    if getattr(args, "world", None):
        return {"model": str(path), "data": f"drive on {args.world}", "split": f"seed {args.seed}",
                **evaluate_drive(model, args.world, duration_s=args.duration, seed=args.seed,
                                 config=getattr(args, "config", None))}
    data = args.data if args.data is not None else Path(card.dataset.get("path", ""))
    if args.data is None and not data.is_dir():
        raise UsageError(f"`robot eval place` needs --data DIR (the card's dataset {str(data)!r} is not here)")
    size = tuple(card.preprocess["size"])
    rows = input_rows(card.preprocess, str(path))
    if is_rendered_dataset(data):
        part = rendered_split(data, "test", card.classes, size, key=str(card.dataset.get("classes_from", "place")), rows=rows)
        split, views = "test", rendered_views(data, "test")
    else:
        folder = open_class_folder(data)
        indices, split, remap = scored_selection(folder, card, data, path)
        part = folder_part(folder, indices, size, rows)
        part.labels = remap[part.labels]
        views = None
    if not len(part):
        raise UsageError(f"--data {data}: no images to score")
    return {"model": str(path), "data": str(data), "split": split, **score_images(model, part, card.classes, views)}


def format_result(result: dict[str, Any]) -> str:
    lines = [
        f"place: {result['model']} on {result['data']} ({result['split']}, {result['frames']} frames)",
        f"  accuracy  {result['accuracy']:.4f}",
        "  per room (paper 000 Table I):",
    ]
    width = max([16, *map(len, result["per_class"])])
    for name, value in result["per_class"].items():
        lines.append(f"    {name:<{width}} {value:.4f}  ({result['counts'][name]} frames)")
    for name, row in result.get("per_lighting", {}).items():
        lines.append(f"  lighting {name:<8} {row['accuracy']:.4f}  ({row['frames']} frames)")
    for name, row in result.get("per_view", {}).items():
        lines.append(f"  view     {name:<8} {row['accuracy']:.4f}  ({row['frames']} frames)")
    if "per_frame" in result:
        lines[1] += f"  filtered (dwell {result['dwell_s']} s, {result['place_hz']} Hz)"
        lines.append(f"  each frame alone: accuracy {result['per_frame']['accuracy']:.4f}; "
                     + ", ".join(f"{k} {v:.4f}" for k, v in result["per_frame"]["per_class"].items()))
    return "\n".join(lines)

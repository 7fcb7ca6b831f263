"""The objects task: the shipped detector, classifier and position MLP on the simulated robot's
frames (``[models] objects = "on"``), against the simulator's ground truth."""

from __future__ import annotations

import bisect
import io
import json
from pathlib import Path

import pytest

from robot.errors import UsageError
from robot.inference import ModelError
from robot.perception.objects import ObjectFinder, Objects, SeenObject
from robot.sim import FaultWindow, SimOptions, run_sim
from tests.test_closed_loop import first_stop_after, wheels_at

#: the test room's crate: 0.3 m square, pinned ahead of the robot on the tape
CRATE_HALF_M = 0.15


def objects_config(tmp_path: Path, extra: str = "") -> Path:
    cfg = tmp_path / "objects.toml"
    cfg.write_text('[models]\nobjects = "on"\n[loop]\nobjects_hz = 5.0\n' + extra)
    return cfg


def drive(room: Path, cfg: Path, duration_s: float, events=(), faults=()):  # type: ignore[no-untyped-def]
    def ready(loop, fw, faults_):  # type: ignore[no-untyped-def]
        for t, fn in events:
            loop.call_at(t, fn, fw.motors.world)

    opts = SimOptions(world=str(room), duration_s=duration_s, seed=2, progress=False, plots=False, config=[cfg],
                      faults=[FaultWindow.parse(f) for f in faults])
    return run_sim(opts, stream=io.StringIO(), on_loop_ready=ready)


def test_the_objects_task_finds_the_crate_ahead_with_its_class_and_floor_point(room: Path, tmp_path: Path) -> None:
    """A crate pinned 1.2 m ahead, which the robot then drives up to: at 5 Hz the task boxes it,
    the classifier calls it a box, and the mathematical solution puts its near face where the
    simulator has it within 5 cm forward and across; the MLP within 10 cm while the face is 0.6 m
    or more away (nearer, where the crate fills the frame's height, it errs by up to 21 cm:
    docs/models.md); the optical flow gives it no speed across the line of sight (under
    0.06 m/s). Recorded on ``objects``, the latest on the board."""
    pinned: list[float] = []

    def place(world) -> None:  # type: ignore[no-untyped-def]
        x, y, _yaw = world.pose()
        pinned.extend([x + 1.2, y])
        world.pin_obstacle("crate", x + 1.2, y)

    run = drive(room, objects_config(tmp_path), 4.0, [(0.5, place)])
    found = run.recorder.get("objects")
    assert 19 <= len(found) <= 21  # 5 Hz over 4 s
    assert run.firmware.board.objects is found[-1][1]
    assert run.firmware.loop.tasks["objects"].stats.overruns == 0
    times = [s[0] for s in run.truth]
    checked = flows = 0
    for t, objects in found:
        assert isinstance(objects, Objects) and objects.t == t
        if t < 0.6:
            continue
        _, x, y, yaw, *_ = run.truth[bisect.bisect_right(times, t) - 1]
        assert abs(yaw) < 0.1  # on the straight tape: the robot frame is the world's, shifted
        crates = [o for o in objects.items if o.label == "box" and o.floor_m is not None]
        assert len(crates) == 1, objects.items
        near_x, across = pinned[0] - CRATE_HALF_M - x, pinned[1] - y
        (mx, my), (gx, gy) = crates[0].floor_m, crates[0].floor_geometric_m  # type: ignore[misc]
        assert abs(gx - near_x) < 0.05 and abs(gy - across) < 0.05, (t, crates[0], near_x, across)
        if near_x >= 0.6:
            assert abs(mx - near_x) < 0.10 and abs(my - across) < 0.05, (t, crates[0], near_x, across)
        assert crates[0].detector_label == "box" and crates[0].probability > 0.5
        if crates[0].flow_across_m_s is not None:  # the crate stands: no flow of its own
            assert abs(crates[0].flow_across_m_s) < 0.06, (t, crates[0])
            flows += 1
        checked += 1
    assert checked >= 15 and flows >= 12

    # the tracker: one confirmed track on the crate from its third frame, where it stands
    tracks = run.recorder.get("tracks")
    assert [t for t, _ in tracks] == [t for t, _ in found]
    assert run.firmware.board.tracks is tracks[-1][1]
    ids = set()
    for t, frame_tracks in tracks:
        if t < 1.2:  # pinned at 0.5 s, confirmed at the third frame that sees it
            continue
        _, x, y, _yaw, *_ = run.truth[bisect.bisect_right(times, t) - 1]
        (track,) = frame_tracks.confirmed
        ids.add(track.id)
        near_x, across = pinned[0] - CRATE_HALF_M - x, pinned[1] - y
        assert track.label == "box" and not track.moving, track
        assert abs(track.floor_m[0] - near_x) < 0.10 and abs(track.floor_m[1] - across) < 0.05, (t, track, near_x)
    assert len(ids) == 1


def test_the_tracker_follows_a_crate_crossing_ahead_with_its_own_velocity(room: Path, tmp_path: Path) -> None:
    """A crate slides across the tape 1.6 m ahead at 0.4 m/s while the robot drives at it: the
    firmware's tracker keeps one confirmed track on it, gives its velocity over the floor (the
    robot's own motion taken out) within 0.12 m/s in every frame that measures it from its
    fourth on, and flags it moving. The motors are untrimmed (the simulated right wheel runs
    4 % fast), so the dead reckoning's heading drifts; the turns measured on the floor's flow
    take the drift out. The optical flow of the crate's box gives its speed across the line of
    sight within 0.15 m/s in every frame it measures."""
    speed, start = 0.4, {}

    def mover(k: int):  # type: ignore[no-untyped-def]
        def move(world) -> None:  # type: ignore[no-untyped-def]
            if not start:
                x, y, _yaw = world.pose()
                start.update(x=x + 1.6 + CRATE_HALF_M, y=y - 0.8)
            world.pin_obstacle("crate", start["x"], start["y"] + speed * 0.05 * k)
        return move

    events = [(0.5 + 0.05 * k, mover(k)) for k in range(80)]  # 4 s across, 1.6 m
    run = drive(room, objects_config(tmp_path), 4.5, events)
    flows = [o.flow_across_m_s for t, objects in run.recorder.get("objects") for o in objects.items
             if o.label == "box" and o.flow_across_m_s is not None]
    assert len(flows) >= 8 and all(abs(f - speed) < 0.15 for f in flows), flows
    moving, ids = [], set()
    times = [s[0] for s in run.truth]
    for t, frame_tracks in run.recorder.get("tracks"):
        (track,) = [track for track in frame_tracks.confirmed if track.label == "box"] or [None]
        if track is None:
            continue
        ids.add(track.id)
        if track.hits < 4 or track.unseen_s > 0:
            continue
        _, _x, _y, yaw, *_ = run.truth[bisect.bisect_right(times, t) - 1]
        vx, vy = track.velocity_m_s  # robot axes; the robot's yaw is near 0 on the straight tape
        assert abs(yaw) < 0.1 and abs(vx) < 0.12 and abs(vy - speed) < 0.12, (t, track)
        moving.append(track.moving)
    assert len(moving) >= 6 and sum(moving) >= len(moving) - 1, moving
    assert len(ids) == 1


def test_the_robot_drives_on_when_the_objects_task_dies(room: Path, tmp_path: Path) -> None:
    """Nothing steers on the objects: a dead objects task leaves them stale and the robot
    follows the tape on (the motor trace never stops after the kill)."""
    run = drive(room, objects_config(tmp_path), 4.0, faults=["kill:objects@1.0"])
    assert not run.firmware.loop.tasks["objects"].alive
    last = max(t for t, _ in run.recorder.get("objects"))
    assert last < 1.0
    assert first_stop_after(run, 1.0) is None or first_stop_after(run, 1.0) >= 3.99
    assert wheels_at(run, 3.9) != (0.0, 0.0)


def test_a_missing_object_model_stops_start_up_naming_the_file(room: Path, tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    shipped = Path(__file__).resolve().parents[1] / "models"
    for name in ("segment", "detector", "position"):  # no classifier
        for suffix in (".onnx", ".json"):
            (models / f"{name}{suffix}").write_bytes((shipped / f"{name}{suffix}").read_bytes())
    cfg = tmp_path / "objects.toml"
    cfg.write_text(f'[models]\nobjects = "on"\ndir = "{models}"\n')
    with pytest.raises((ModelError, UsageError), match="models/classifier.onnx"):
        drive(room, cfg, 1.0)


def test_the_firmware_warms_the_three_sessions_and_the_status_lists_the_obstacles(room: Path, tmp_path: Path) -> None:
    """The service warms the detector's, classifier's and MLP's sessions before it is ready;
    its status lists the latest frame's obstacles (not the boxes the classifier calls
    background) by class and floor point, ``None`` for a box cut by the border."""
    from robot.service import _objects_status

    run = drive(room, objects_config(tmp_path), 0.5)
    finder: ObjectFinder = run.firmware.objects
    assert [m.path.stem for m in finder.models] == ["detector", "classifier", "position"]
    assert run.firmware.warm_up_models() > 0
    seen = Objects(1.0, (
        SeenObject((10, 20, 60, 90), "box", 0.8, "box", 0.99, (1.234, -0.456), (1.2, -0.45)),
        SeenObject((0, 20, 60, 90), "chair", 0.5, "chair", 0.9, None, None),
        SeenObject((100, 20, 160, 90), "bin", 0.4, "background", 0.7, (2.0, 0.1), (2.1, 0.1)),
    ))  # fmt: skip
    status = _objects_status(seen)
    assert status == [{"label": "box", "x_m": 1.23, "y_m": -0.46}, {"label": "chair", "x_m": None, "y_m": None}]
    assert json.loads(json.dumps(status)) == status
    assert _objects_status(None) is None

    from robot.perception.tracking import Track, Tracks
    from robot.service import _tracks_status

    tracks = Tracks(1.0, (
        Track(3, "person", (1.234, 0.5), (0.012, -0.61), 0.2, 7, 1.4, 0.0, True, True),
        Track(4, "box", (2.0, 0.1), (0.0, 0.0), 0.3, 1, 0.0, 0.0, False, False),
    ))  # fmt: skip
    assert _tracks_status(tracks) == [
        {"id": 3, "label": "person", "x_m": 1.23, "y_m": 0.5, "vx_m_s": 0.01, "vy_m_s": -0.61, "moving": True}
    ]
    assert _tracks_status(None) is None

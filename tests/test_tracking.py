"""The global-nearest-neighbour tracker (paper 001) on synthetic objects: what it must keep,
follow, drop and never confuse, with the robot moving under it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from robot.app import ground_plane
from robot.config import TrackConfig, load_config
from robot.perception.objects import Objects, SeenObject
from robot.perception.tracking import GnnTracker, Tracks

DT = 0.2  # the objects task's 5 Hz


GROUND = ground_plane(load_config(None))


@pytest.fixture
def tracker() -> GnnTracker:
    return GnnTracker(GROUND, TrackConfig())


def seen(point: tuple[float, float] | None, label: str = "box", geometric: tuple[float, float] | None = None) -> SeenObject:
    """A box whose MLP and mathematical floor points are ``point`` (or ``geometric``), drawn
    where the camera sees that point: 30 px wide, its bottom on the point."""
    at = geometric if geometric is not None else point
    pixel = GROUND.point_to_pixel(*at) if at is not None else None
    u, v = pixel if pixel is not None else (160.0, 150.0)
    return SeenObject((u - 15.0, v - 40.0, u + 15.0, v), label, 0.9, label, 0.9, point, at)


def to_robot(world: tuple[float, float], pose: tuple[float, float, float]) -> tuple[float, float]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = world[0] - pose[0], world[1] - pose[1]
    return (c * dx + s * dy, -s * dx + c * dy)


def test_a_standing_crate_keeps_one_track_where_it_stands_while_the_robot_drives_and_turns(tracker: GnnTracker) -> None:
    """The robot drives an arc past a crate; each frame's floor point is off by a seeded error
    of the camera's size (10 % of the range along the view). The track keeps one id, is
    confirmed at its third measurement, stays within a few centimetres of the crate (in the
    robot frame of each frame) with its error below the measurements', and is not moving."""
    rng = np.random.default_rng(0)
    crate = (2.5, 0.4)
    meas_err, track_err, ids = [], [], set()
    tracks = Tracks(0.0, ())
    for k in range(25):
        t = k * DT
        pose = (0.15 * t, 0.02 * t, 0.08 * t)
        x, y = to_robot(crate, pose)
        d = math.hypot(x, y)
        noisy = (x + rng.normal(0.0, 0.1 * d) * x / d, y + rng.normal(0.0, 0.1 * d) * y / d + rng.normal(0.0, 0.02))
        tracks = tracker.update(Objects(t, (seen(noisy),)), pose)
        assert len(tracks.items) == 1
        track = tracks.items[0]
        ids.add(track.id)
        assert track.confirmed == (k >= 2)
        if k >= 10:
            meas_err.append(math.dist(noisy, (x, y)))
            track_err.append(math.dist(track.floor_m, (x, y)))
            assert not track.moving
    assert ids == {1}
    assert np.mean(track_err) < 0.6 * np.mean(meas_err), (np.mean(track_err), np.mean(meas_err))
    assert tracks.items[0].label == "box" and tracks.items[0].hits == 25


def test_a_walker_gets_its_velocity_over_the_floor_not_the_robots(tracker: GnnTracker) -> None:
    """A person walks across at 0.6 m/s while the robot drives forward at 0.2 m/s: the track's
    velocity (robot axes) is the walker's own, within 0.1 m/s after two seconds, and it is
    flagged moving; the robot's motion does not leak into it."""
    for k in range(16):
        t = k * DT
        pose = (0.2 * t, 0.0, 0.0)
        walker = (2.0, -1.0 + 0.6 * t)
        tracks = tracker.update(Objects(t, (seen(to_robot(walker, pose), "person"),)), pose)
    (track,) = tracks.items
    assert track.label == "person" and track.moving
    assert math.dist(track.velocity_m_s, (0.0, 0.6)) < 0.1, track.velocity_m_s


def test_two_crossing_people_keep_their_ids_by_the_optimal_assignment(tracker: GnnTracker) -> None:
    """Two walkers pass each other 0.3 m apart at 0.3 m/s in opposite directions, seen from a standing
    robot: the assignment keeps each track on its walker (a greedy nearest neighbour would take
    the first track's nearest box for it and can leave the second the wrong one)."""
    ids_a, ids_b = set(), set()
    for k in range(20):
        t = k * DT
        a = (2.0, -0.6 + 0.3 * t)
        b = (2.3, 0.6 - 0.3 * t)
        tracks = tracker.update(Objects(t, (seen(a, "person"), seen(b, "person"))), (0.0, 0.0, 0.0))
        assert len(tracks.items) == 2
        for track in tracks.items:
            if math.dist(track.floor_m, a) < 0.1:
                ids_a.add(track.id)
            else:
                assert math.dist(track.floor_m, b) < 0.1
                ids_b.add(track.id)
    assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a != ids_b


def test_an_object_that_goes_in_view_is_dropped_after_max_missed_and_one_behind_coasts(tracker: GnnTracker) -> None:
    """A confirmed crate ahead that stops being seen is dropped at the third update it should
    have been in; a crate the robot has turned away from is not missed (it is out of view) and
    coasts until ``max_coast_s``."""
    pose = (0.0, 0.0, 0.0)
    for k in range(4):
        tracks = tracker.update(Objects(k * DT, (seen((1.5, 0.0)),)), pose)
    assert tracks.items[0].confirmed
    for k in range(4, 6):
        assert len(tracker.update(Objects(k * DT, ()), pose).items) == 1
    assert tracker.update(Objects(6 * DT, ()), pose).items == ()

    tracker.reset()
    for k in range(4):
        tracker.update(Objects(k * DT, (seen((1.5, 0.0)),)), pose)
    turned = (0.0, 0.0, math.pi)  # the crate is behind the camera now
    for k in range(1, 10):  # 1.8 s unseen: kept, and no miss counted
        tracks = tracker.update(Objects(3 * DT + k * DT, ()), turned)
        assert len(tracks.items) == 1 and tracks.items[0].unseen_s == pytest.approx(k * DT)
    assert tracker.update(Objects(3 * DT + 2.2, ()), turned).items == ()  # past max_coast_s


def test_a_single_spurious_box_never_becomes_a_confirmed_track(tracker: GnnTracker) -> None:
    pose = (0.0, 0.0, 0.0)
    for k in range(10):
        items = (seen((1.0, 0.0)),) + ((seen((2.5, -0.5), "bin"),) if k == 4 else ())
        tracks = tracker.update(Objects(k * DT, items), pose)
        assert all(track.floor_m[0] < 2.0 for track in tracks.confirmed)
    assert len(tracks.items) == 1


def test_background_boxes_and_boxes_without_a_floor_point_are_not_measurements(tracker: GnnTracker) -> None:
    items = (seen((1.0, 0.0), "background"), seen(None, "chair"))
    tracks = tracker.update(Objects(0.0, items), (0.0, 0.0, 0.0))
    assert tracks.items == () and tracks.measurements == 0


def test_the_point_is_the_geometrys_within_a_metre_and_the_mlps_beyond(tracker: GnnTracker) -> None:
    assert tracker.choose_point(seen((0.9, 0.1), geometric=(0.8, 0.1))) == (0.8, 0.1)
    assert tracker.choose_point(seen((2.0, 0.1), geometric=(2.2, 0.1))) == (2.0, 0.1)
    assert tracker.choose_point(SeenObject((100, 80, 140, 150), "box", 1, "box", 1, None, (0.5, 0.0))) == (0.5, 0.0)


def test_the_measurement_error_grows_along_the_line_of_sight(tracker: GnnTracker) -> None:
    near, far = tracker.measurement_covariance((0.5, 0.0)), tracker.measurement_covariance((3.0, 0.0))
    assert far[0, 0] > 20 * near[0, 0] and far[0, 0] > 10 * far[1, 1]
    diagonal = tracker.measurement_covariance((2.0, 2.0))
    assert diagonal[0, 1] > 0  # along the 45-degree line of sight: x and y errors go together


def test_updates_out_of_order_are_refused(tracker: GnnTracker) -> None:
    tracker.update(Objects(1.0, ()), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="t=0.5 precede the last update at t=1.0"):
        tracker.update(Objects(0.5, ()), (0.0, 0.0, 0.0))


def test_a_box_inside_a_larger_one_at_the_same_place_is_one_measurement(tracker: GnnTracker) -> None:
    """The detector may box a chair whole and one side of it apart: the side is no second
    obstacle. A box inside another whose floor point is far behind it (a person beyond the
    chair) is one, and a box within ``view_margin_px`` of the border is taken for cut."""
    whole = SeenObject((100, 60, 200, 150), "chair", 0.9, "chair", 0.9, (1.5, 0.1), (1.5, 0.1))
    side = SeenObject((150, 62, 198, 149), "chair", 0.6, "chair", 0.8, (1.52, 0.0), (1.52, 0.0))
    beyond = SeenObject((120, 70, 160, 110), "person", 0.7, "person", 0.9, (3.0, 0.2), (3.0, 0.2))
    edge = SeenObject((3, 60, 60, 150), "box", 0.9, "box", 0.9, (1.5, 0.7), (1.5, 0.7))
    taken = tracker.measurements(Objects(0.0, (side, edge, whole, beyond)))
    assert [item for item, _point in taken] == [whole, beyond]
    assert tracker.update(Objects(0.0, (side, edge, whole, beyond)), (0.0, 0.0, 0.0)).measurements == 2


def test_eval_tracking_scores_the_firmwares_tracks_along_a_drive(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``robot eval tracking --world``: the test room with its crate on the tape 1.7 m ahead
    (the robot stops short of it): one unbroken track, within a few centimetres of the crate's
    near face, never on nothing, never flagged moving."""
    from robot.cli import main
    from tests.worlds_fixture import ROOM

    world = tmp_path / "ahead.toml"
    world.write_text(ROOM.replace("at = [2.0, 2.6]", "at = [2.2, 1.5]"))
    assert main(["eval", "tracking", "--world", str(world), "--duration", "4", "--seed", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert 19 <= result["frames"] <= 21  # 5 Hz over 4 s
    assert result["track"]["scored"] >= 15 and result["track"]["mean_err_x_cm"] < 5.0
    assert result["track"]["mean_err_x_cm"] <= result["measurement"]["mean_err_x_cm"]
    assert result["false_tracks"] == 0.0 and result["id_switches"] == 0 and result["tracks_per_obstacle"] == 1.0
    assert result["moving"]["standing_frames"] >= 15 and result["moving"]["standing_flagged"] == 0.0
    assert main(["eval", "tracking", "--data", str(tmp_path)]) == 2
    assert "`robot eval tracking` needs --world NAME" in capsys.readouterr().err


def test_the_objects_and_tracks_round_trip_through_the_recording_with_their_schemas(tmp_path: Path) -> None:
    from robot.recording import McapRecorder
    from tests.test_recording import check_schema, official_messages, validate

    tracker = GnnTracker(GROUND, TrackConfig())
    with McapRecorder(tmp_path, blocking=True) as rec:
        for k in range(3):  # a person standing 1.5 m ahead of where the robot started
            found = Objects(1.0 + k * DT, (seen((1.5 - 0.1 * k, 0.1), "person"),))
            rec.write("objects", found.t, found)
            rec.write("tracks", found.t, tracker.update(found, (0.1 * k, 0.0, 0.0)))
    [path] = rec.files
    bodies: dict[str, list[dict]] = {}
    for schema, channel, message in official_messages(path):
        body, doc = json.loads(message.data), json.loads(schema.data)
        check_schema(doc)
        validate(body, doc)
        bodies.setdefault(channel.topic, []).append(body)
        assert schema.name == {"/objects": "robot.Objects", "/tracks": "robot.Tracks"}[channel.topic]
    last = bodies["/tracks"][-1]
    assert len(bodies["/objects"]) == len(bodies["/tracks"]) == 3
    assert last["pose"] == [0.2, 0.0, 0.0] and last["measurements"] == 1
    (track,) = last["items"]
    assert track["confirmed"] and track["label"] == "person" and track["hits"] == 3
    assert track["floor_m"] == pytest.approx([1.3, 0.1], abs=1e-6)


def test_speed_along_the_line_of_sight_is_moving_only_when_fast(tracker: GnnTracker) -> None:
    """A bin whose measured range recedes at 0.5 m/s while it stands (the detector's box bottom
    rising as the robot closes in) is not flagged moving: along the line of sight a single
    camera cannot tell that from walking. Across it, 0.5 m/s is."""
    for k in range(15):
        receding = tracker.update(Objects(k * DT, (seen((1.5 + 0.1 * k, 0.0), "bin"),)), (0.0, 0.0, 0.0))
    (track,) = receding.items
    assert track.velocity_m_s[0] == pytest.approx(0.5, abs=0.1) and not track.moving
    tracker.reset()
    for k in range(15):
        crossing = tracker.update(Objects(k * DT, (seen((2.0, -0.7 + 0.1 * k), "person"),)), (0.0, 0.0, 0.0))
    (track,) = crossing.items
    assert track.velocity_m_s[1] == pytest.approx(0.5, abs=0.1) and track.moving

"""The Monte Carlo localization: the ray-casting kernel, the map, each of the filter's steps on
synthetic data, and the firmware's localize task along simulated drives."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

import kernels
from drivers.sim.world import parse_world
from drivers.types import Range, RangeState
from kernels import reference
from robot.config import LocalizeConfig
from robot.perception.localize import FloorMap, MonteCarloLocalizer
from robot.perception.motion import PlanarMotion
from robot.perception.place import PlaceEstimate
from tests.worlds_fixture import ROOM

#: two rooms side by side, an office (x 0-3) and a lab (x 3-6), with a door between them
TWO_ROOMS = """
name = "two rooms"
[[rooms]]
name = "West"
kind = "office"
footprint = [0.0, 0.0, 3.0, 3.0]
[[rooms]]
name = "East"
kind = "lab"
footprint = [3.0, 0.0, 6.0, 3.0]
[[doors]]
between = ["West", "East"]
at = [3.0, 1.5]
width_m = 1.0
[path]
points = [[1.0, 1.5], [5.0, 1.5]]
[start]
at = [1.0, 1.5]
[goal]
at = [5.0, 1.5]
"""


def two_rooms() -> FloorMap:
    return FloorMap.from_world(parse_world(tomllib.loads(TWO_ROOMS), "two_rooms.toml"))


def room_map() -> FloorMap:
    return FloorMap.from_world(parse_world(tomllib.loads(ROOM), "room.toml"))


def test_the_kernel_casts_like_the_numpy_reference() -> None:
    segments = two_rooms().segments
    rng = np.random.default_rng(3)
    origins = rng.uniform(-0.5, 6.5, (2000, 2))
    headings = rng.uniform(-math.pi, math.pi, 2000)
    for cos_min, max_range in ((0.0, 100.0), (math.cos(math.radians(50)), 4.0)):
        fast = kernels.cast_rays(origins, headings, segments, cos_max_incidence=cos_min, max_range_m=max_range)
        slow = reference.cast_rays(origins, headings, segments, cos_max_incidence=cos_min, max_range_m=max_range)
        assert np.array_equal(np.isinf(fast), np.isinf(slow))
        assert 0.05 < np.isinf(fast).mean() < 0.95
        np.testing.assert_allclose(fast[np.isfinite(fast)], slow[np.isfinite(slow)], rtol=0, atol=1e-12)


def test_the_kernel_refuses_bad_inputs_naming_the_parameter() -> None:
    good = np.zeros((3, 2)), np.zeros(3), np.array([[1.0, -1.0, 1.0, 1.0]])
    with pytest.raises(kernels.KernelInputError, match="origins"):
        kernels.cast_rays(np.zeros((3, 3)), good[1], good[2], cos_max_incidence=0.5, max_range_m=4.0)
    with pytest.raises(kernels.KernelInputError, match="headings"):
        kernels.cast_rays(good[0], np.zeros(2), good[2], cos_max_incidence=0.5, max_range_m=4.0)
    with pytest.raises(kernels.KernelInputError, match="segments.*NaN"):
        kernels.cast_rays(good[0], good[1], np.full((1, 4), np.nan), cos_max_incidence=0.5, max_range_m=4.0)
    with pytest.raises(kernels.KernelInputError, match="cos_max_incidence"):
        kernels.cast_rays(*good, cos_max_incidence=1.5, max_range_m=4.0)


def test_the_map_gives_the_wall_faces_distance_and_loses_grazing_echoes() -> None:
    m = room_map()  # one room, 4.5 x 3 m, its walls 10 cm thick centred on the footprint
    east = m.cast(np.array([1.0]), np.array([1.5]), np.array([0.0]), cos_max_incidence=0.0)
    assert east[0] == pytest.approx(4.5 - 0.05 - 1.0)
    north = m.cast(np.array([1.0]), np.array([1.5]), np.array([math.pi / 2]), cos_max_incidence=0.0)
    assert north[0] == pytest.approx(3.0 - 0.05 - 1.5)
    # 60 degrees off the east wall's normal: lost at a 50-degree limit, heard at 70
    grazing = np.array([math.radians(60)])
    assert np.isinf(m.cast(np.array([3.5]), np.array([0.3]), grazing, cos_max_incidence=math.cos(math.radians(50))))
    assert np.isfinite(m.cast(np.array([3.5]), np.array([0.3]), grazing, cos_max_incidence=math.cos(math.radians(70))))
    # beyond the sonar's 4 m nothing answers
    assert np.isinf(m.cast(np.array([0.1]), np.array([1.5]), np.array([0.0]), cos_max_incidence=0.0, max_range_m=4.0))
    # the crate has a route (a walker's), so it is not on the map; standing, it is
    up = (np.array([2.0]), np.array([1.5]), np.array([math.pi / 2]))
    assert m.cast(*up, cos_max_incidence=0.0)[0] == pytest.approx(1.45)
    standing = parse_world(tomllib.loads(ROOM.replace("waypoints = [[2.5, 2.6]]\nspeed_m_s = 0.1\nstart_s = 100000.0\n", "")),
                           "standing.toml")
    assert FloorMap.from_world(standing).cast(*up, cos_max_incidence=0.0)[0] == pytest.approx(2.6 - 0.15 - 1.5)
    bare = FloorMap.from_world(standing, static_obstacles=False)
    assert bare.cast(*up, cos_max_incidence=0.0)[0] == pytest.approx(1.45)


def test_rooms_and_blocked_poses() -> None:
    m = two_rooms()
    x, y = np.array([1.0, 4.0, 3.0, 3.0, 7.0]), np.array([1.5, 1.5, 1.5, 0.5, 1.5])
    assert m.room_index(x, y).tolist() == [0, 1, 0, 0, -1]
    # the door's gap is free; the wall beside it, and outside every room, are not
    assert m.blocked(x, y, 0.05).tolist() == [False, False, False, True, True]


def sonar_from(m: FloorMap, pose: tuple[float, float, float], sonar_x: float = 0.09) -> Range:
    """The reading a perfect sonar would give at ``pose`` over the cone (axis only)."""
    x, y, yaw = pose
    loc = MonteCarloLocalizer(m, LocalizeConfig(particles=20, start_sigma_m=0.0, start_sigma_rad=0.0, drift_sigma_rad_m=0.0),
                              sonar_x_m=sonar_x)
    loc.reset(pose)
    expected = float(loc.expected_range()[0])
    if math.isinf(expected):
        return Range(0.0, RangeState.NO_ECHO)
    return Range(0.0, RangeState.VALID, range_m=expected, sigma_m=0.005)


def test_the_filter_finds_the_robot_and_its_drift_from_the_sonar_and_the_walls() -> None:
    """A robot drives a square in the room while its dead reckoning turns 0.2 rad a metre too
    little (an untrimmed motor pair), its start known to 30 cm: the dead reckoning ends 1.5 m
    off, the filter within 15 cm (5 cm over the second half), having learnt the drift."""
    m = room_map()
    cfg = LocalizeConfig(particles=1000, start_sigma_m=0.3, start_sigma_rad=0.2, distance_noise=0.15,
                         turn_per_m_sigma_rad=0.2, range_sigma_m=0.1)
    loc = MonteCarloLocalizer(m, cfg, sonar_x_m=0.09, seed=1)
    true_drift = 0.2  # the robot turns this much more per metre than its commands say
    pose = (1.0, 1.0, 0.0)
    odo = pose
    loc.reset((1.2, 1.2, 0.1))
    rng = np.random.default_rng(0)
    t = 0.0
    legs = [(2.4, 0.0), (0.0, math.pi / 2), (1.0, 0.0), (0.0, math.pi / 2), (2.4, 0.0), (0.0, math.pi / 2), (1.0, 0.0)]
    errors = []
    for dist, turn in legs:
        steps = max(1, int(round(abs(dist) / 0.05 + abs(turn) / 0.1)))
        for _ in range(steps):
            t += 0.2
            commanded = PlanarMotion.from_speeds(dist / steps, turn / steps, 1.0)
            # truth turns by the drift as well
            actual = PlanarMotion.from_speeds(dist / steps, turn / steps + true_drift * dist / steps, 1.0)
            c, s = math.cos(pose[2]), math.sin(pose[2])
            pose = (pose[0] + c * actual.dx_m - s * actual.dy_m, pose[1] + s * actual.dx_m + c * actual.dy_m,
                    pose[2] + actual.dtheta_rad)
            c, s = math.cos(odo[2]), math.sin(odo[2])
            odo = (odo[0] + c * commanded.dx_m - s * commanded.dy_m, odo[1] + s * commanded.dx_m + c * commanded.dy_m,
                   odo[2] + commanded.dtheta_rad)
            loc.predict(t, commanded)
            reading = sonar_from(m, pose)
            if reading.state is RangeState.VALID:
                reading = Range(t, RangeState.VALID, range_m=reading.range_m + rng.normal(0, 0.005), sigma_m=0.005)
            else:
                reading = Range(t, RangeState.NO_ECHO)
            loc.update_range(reading)
            est = loc.estimate()
            errors.append(math.hypot(est.x - pose[0], est.y - pose[1]))
    est = loc.estimate()
    assert math.hypot(odo[0] - pose[0], odo[1] - pose[1]) > 1.0
    assert errors[-1] < 0.15 and np.mean(errors[len(errors) // 2:]) < 0.07
    assert abs(math.remainder(est.yaw - pose[2], 2 * math.pi)) < 0.1
    assert est.drift_rad_m == pytest.approx(true_drift, abs=0.1)
    assert est.room == "Lab" and est.ranges == len(errors)


def test_the_room_cnn_tells_which_room_from_a_global_start() -> None:
    """Particles over both rooms; frames the CNN calls a lab put the weight in the east room,
    the lab, and frames it calls an office in the west one."""
    m = two_rooms()
    loc = MonteCarloLocalizer(m, LocalizeConfig(particles=2000, start="global", place_weight=0.5), sonar_x_m=0.09, seed=2)
    classes = ("hall", "lab", "office")
    lab = PlaceEstimate(0.0, "lab", 0.8, (0.05, 0.8, 0.15))
    for k in range(3):
        assert loc.update_place(lab, classes)
        loc.predict(0.5 * (k + 1), None)
    est = loc.estimate()
    assert est.room == "East" and est.room_probability > 0.85 and est.places == 3
    office = PlaceEstimate(0.0, "lab", 0.5, (0.1, 0.5, 0.4), frame_probabilities=(0.05, 0.05, 0.9))
    loc.reset()
    loc.update_place(office, classes)  # a filtered estimate: its frame's own probabilities count
    assert loc.estimate().room == "West"
    # a class list that does not match the probabilities is not taken
    assert not loc.update_place(lab, ("hall", "lab"))


def test_walls_cut_the_weight_of_particles_driven_through_them() -> None:
    m = two_rooms()
    loc = MonteCarloLocalizer(m, LocalizeConfig(particles=500, start_sigma_m=0.0, start_sigma_rad=0.0,
                                                drift_sigma_rad_m=0.0, blocked_weight=0.0), sonar_x_m=0.09)
    loc.reset((2.5, 0.4, 0.0))  # heading for the wall beside the door
    loc.predict(1.0, PlanarMotion(0.5, 0.0, 0.0))
    assert loc.w.sum() == pytest.approx(1.0)  # every particle is in the wall: the weights are forgotten, kept even
    loc.reset((2.5, 1.5, 0.0))  # through the door: nothing lost
    loc.predict(1.0, PlanarMotion(0.9, 0.0, 0.0))
    assert loc.estimate().room == "East" and loc.ess() == pytest.approx(1.0)


def test_the_beam_model() -> None:
    m = room_map()
    loc = MonteCarloLocalizer(m, LocalizeConfig(particles=5), sonar_x_m=0.09)
    # five particles' cones of three rays: the wall at 1 m on every ray, at 2 m, nothing, the
    # wall at 1 m again, and a chair's leg at 0.6 m on one ray before the wall at 1 m
    inf = np.inf
    expected = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [inf, inf, inf], [1.0, 1.0, 1.0], [0.6, 1.0, 1.0]])
    p = loc.range_likelihood(Range(0.0, RangeState.VALID, range_m=1.0, sigma_m=0.005), expected)
    assert p is not None and p[0] > 10 * p[1] and p[1] > 0 and p[2] > 0  # nearer than the map: possible
    assert p[0] == p[3]
    # the leg missed on this ping: the wall behind it still explains the reading, if less well
    assert p[1] < p[4] < p[0]
    none = loc.range_likelihood(Range(0.0, RangeState.NO_ECHO), expected)
    assert none is not None and none[2] > none[0]
    assert loc.range_likelihood(Range(0.0, RangeState.FAILED), expected) is None


def test_the_firmware_localizes_along_a_drive(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``robot eval localize --world``: the test room's drive with the localize task on; the
    belief stays within a few centimetres of the simulator's pose and names the room, and the
    task's estimates are on the recording's ``/localize`` topic."""
    from robot.cli import main

    world = tmp_path / "room.toml"
    world.write_text(ROOM)
    assert main(["eval", "localize", "--world", str(world), "--duration", "8", "--seed", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert 38 <= result["steps"] <= 41 and result["ranges_taken"] >= 30
    assert result["position_err_m"]["mean"] < 0.08 and result["position_err_m"]["max"] < 0.15
    assert result["room_accuracy"] == 1.0 and result["map"] == "test room"
    assert main(["eval", "localize", "--data", str(tmp_path)]) == 2
    assert "`robot eval localize` needs --world NAME" in capsys.readouterr().err


def test_the_localize_task_needs_a_map(tmp_path: Path) -> None:
    from robot.app import localizer
    from robot.config import load_config
    from robot.errors import ConfigError

    on = tmp_path / "on.toml"
    on.write_text("[localize]\nenabled = true\n")
    with pytest.raises(ConfigError, match=r"`\[localize\] map` must name the map"):
        localizer(load_config(on))
    on.write_text('[localize]\nenabled = true\nmap = "offfice"\n')
    with pytest.raises(ConfigError, match=r"`\[localize\] map`.*offfice.*did you mean 'office'"):
        localizer(load_config(on))
    on.write_text('[localize]\nenabled = true\nmap = "office"\n')
    loc = localizer(load_config(on))
    assert loc is not None and loc.map.name == "office" and loc.n == 250
    assert localizer(load_config()) is None


def test_the_tape_pins_the_robot_across_it_and_its_heading() -> None:
    """Particles spread 30 cm and 0.3 rad about the start on the test room's straight tape
    (y = 1.5, along x); the robot drives 1 m along it, the follower seeing the tape 0.5 m
    straight ahead. One point ahead ties y to the heading; driving on, a wrong heading takes
    the point off the tape, so the tape pins both, but not x (the tape runs along x)."""
    from robot.state import PathEstimate

    m = room_map()
    loc = MonteCarloLocalizer(m, LocalizeConfig(particles=2000, start_sigma_m=0.3, start_sigma_rad=0.3), sonar_x_m=0.09,
                              seed=4)
    loc.reset((1.0, 1.5, 0.0))
    before = loc.estimate()
    for k in range(20):
        loc.predict(0.2 * (k + 1), PlanarMotion(0.05, 0.0, 0.0))
        assert loc.update_path(PathEstimate(t=0.2 * (k + 1), found=True, target_x_m=0.5, target_y_m=0.0))
    y_spread = math.sqrt(float(loc.w @ (loc.y - 1.5) ** 2))
    yaw_spread = math.sqrt(float(loc.w @ loc.yaw ** 2))
    assert y_spread < 0.06 and yaw_spread < 0.12
    assert loc.estimate().paths == 20 and before.sigma_m > 0.25
    assert math.sqrt(float(loc.w @ (loc.x - 2.0) ** 2)) > 0.15  # along the tape it cannot tell
    # no tape in view, or a black frame: nothing taken
    assert not loc.update_path(PathEstimate(t=1.0, found=False))
    assert not loc.update_path(PathEstimate(t=1.0, found=False, frame_ok=False))


def test_a_belief_the_data_stop_fitting_draws_particles_afresh_and_recovers() -> None:
    """The sonar reads the east wall from where the belief is, then, the robot carried 0.6 m
    back (wheels slipping, a push), from there on: with recovery the filter redraws particles
    about its belief until some fit, and ends near the robot; without, it stays where it was.
    (Recovery follows a fall in how well the data fit: a belief wrong from the start, that the
    data never fitted, is not noticed.)"""
    m = room_map()
    before, after = sonar_from(m, (1.6, 1.5, 0.0)), sonar_from(m, (1.0, 1.5, 0.0))
    ends = {}
    for recover_max in (0.1, 0.0):
        cfg = LocalizeConfig(particles=500, start_sigma_m=0.02, start_sigma_rad=0.02, drift_sigma_rad_m=0.0,
                             recover_max=recover_max)
        loc = MonteCarloLocalizer(m, cfg, sonar_x_m=0.09, seed=5)
        loc.reset((1.6, 1.5, 0.0))
        for k in range(100):
            reading = before if k < 30 else after
            loc.update_range(Range(0.1 * k, RangeState.VALID, range_m=reading.range_m, sigma_m=0.005))
        est = loc.estimate()
        ends[recover_max] = (abs(est.x - 1.0), est.redrawn)
    assert ends[0.1][0] < 0.1 and ends[0.1][1] > 0
    assert ends[0.0][0] > 0.5 and ends[0.0][1] == 0


def test_a_robot_standing_still_takes_no_measurements() -> None:
    """The localize task's step: the first takes its reading; standing still, the next ones do
    not (the same wall read over and over would shrink the cloud to a point); once the robot
    has moved `update_min_m`, the next does again."""
    m = room_map()
    loc = MonteCarloLocalizer(m, LocalizeConfig(particles=300, start_sigma_m=0.2), sonar_x_m=0.09, seed=6)
    reading = sonar_from(m, m.start)
    still = PlanarMotion(0.0, 0.0, 0.0)
    first = loc.step(0.0, still, Range(0.0, RangeState.VALID, range_m=reading.range_m, sigma_m=0.005))
    for k in range(1, 30):
        est = loc.step(0.2 * k, still, Range(0.2 * k, RangeState.VALID, range_m=reading.range_m, sigma_m=0.005))
    assert first.ranges == est.ranges == 1 and est.sigma_m == pytest.approx(first.sigma_m)
    est = loc.step(6.2, PlanarMotion(0.03, 0.0, 0.0), Range(6.2, RangeState.VALID, range_m=reading.range_m - 0.03))
    assert est.ranges == 2


def test_a_chair_on_the_map_is_its_four_legs() -> None:
    """A 45 cm chair at (2, 1.5): the sonar passes between its legs to the east wall, and
    stops at a leg it meets."""
    world = ROOM.replace('class = "box"\nshape = "box"\nsize_m = [0.3, 0.3, 0.4]\nat = [2.0, 2.6]\nwaypoints = [[2.5, 2.6]]\n'
                         'speed_m_s = 0.1\nstart_s = 100000.0\n',
                         'class = "chair"\nshape = "box"\nsize_m = [0.45, 0.45, 0.85]\nat = [2.0, 1.2]\n')
    m = FloorMap.from_world(parse_world(tomllib.loads(world), "chair.toml"))
    east = np.array([0.0])
    between = m.cast(np.array([1.0]), np.array([1.2]), east, cos_max_incidence=0.0)[0]
    assert between == pytest.approx(4.5 - 0.05 - 1.0)
    leg_y = 1.2 + 0.225 - 0.018
    assert m.cast(np.array([1.0]), np.array([leg_y]), east, cos_max_incidence=0.0)[0] == pytest.approx(2.0 - 0.225 - 1.0)


def test_the_belief_round_trips_through_the_recording_with_its_schema(tmp_path: Path) -> None:
    from robot.recording import McapRecorder
    from tests.test_recording import check_schema, official_messages, validate

    loc = MonteCarloLocalizer(room_map(), LocalizeConfig(particles=100), sonar_x_m=0.09)
    with McapRecorder(tmp_path, blocking=True) as rec:
        for k in range(3):
            rec.write("localize", 0.2 * k, loc.step(0.2 * k, PlanarMotion(0.05, 0.0, 0.0)))
    [path] = rec.files
    bodies = []
    for schema, channel, message in official_messages(path):
        body, doc = json.loads(message.data), json.loads(schema.data)
        check_schema(doc)
        validate(body, doc)
        assert channel.topic == "/localize" and schema.name == "robot.PoseEstimate"
        bodies.append(body)
    assert len(bodies) == 3 and bodies[-1]["room"] == "Lab" and bodies[-1]["x"] == pytest.approx(0.5 + 3 * 0.05, abs=0.02)


def test_the_robot_drives_on_when_the_localize_task_dies(room: Path, tmp_path: Path) -> None:
    """Nothing steers on the pose: a dead localize task leaves it stale and the robot follows
    the tape on (the motor trace never stops after the kill); until then the summary scores it."""
    from robot.summary import summarize
    from tests.test_closed_loop import first_stop_after, wheels_at
    from tests.test_objects import drive

    cfg = tmp_path / "localize.toml"
    cfg.write_text("[localize]\nenabled = true\n")
    run = drive(room, cfg, 4.0, faults=["kill:localize@1.0"])
    assert not run.firmware.loop.tasks["localize"].alive
    assert max(t for t, _ in run.recorder.get("localize")) < 1.0
    assert first_stop_after(run, 1.0) is None or first_stop_after(run, 1.0) >= 3.99
    assert wheels_at(run, 3.9) != (0.0, 0.0)
    localize = summarize(run)["localize"]
    assert localize["steps"] == 5 and localize["position_err_m"]["mean"] < 0.05


def test_an_unmapped_crate_ahead_does_not_drag_the_belief(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The test room's crate pinned on the tape 1.7 m ahead (not on the map: it has a route):
    the robot drives up to it and stops. The sonar reads the crate, not the map's wall, and the
    tape says nothing along itself; the belief stays within a few centimetres. (Its first step
    used to reach back before the first command, where the odometry has no pose, and spread
    the cloud by `lost_sigma_m`: 24 cm off by the stop.)"""
    from robot.cli import main

    world = tmp_path / "ahead.toml"
    world.write_text(ROOM.replace("at = [2.0, 2.6]", "at = [2.2, 1.5]"))
    assert main(["eval", "localize", "--world", str(world), "--duration", "8", "--seed", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert not result["goal_reached"]  # it stops short of the crate
    assert result["position_err_m"]["mean"] < 0.06 and result["position_err_m"]["max"] < 0.1
    assert result["ranges_taken"] < result["steps"] / 2  # the camera explains most readings

"""The MuJoCo world: model building, motor model, camera, sonar, contacts and ground truth."""

from __future__ import annotations

import math
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from typing import Any

import mujoco
import numpy as np
import pytest

from drivers.errors import DriverClosed, DriverConfigError
from drivers.sim.body import RobotBody
from drivers.sim.engine import (
    LABELS,
    RenderError,
    SimWorld,
    choose_gl_backend,
    sonar_ray_directions,
    wheel_target_speed_m_s,
)
from drivers.sim.mjcf import TIMESTEP_S, build_mjcf
from drivers.sim.world import WALL_THICKNESS_M, WorldSpec, load_world, parse_world

#: inner face of the east wall of the test room (x = 6 minus half a wall)
EAST_FACE_X = 6.0 - WALL_THICKNESS_M / 2
BODY = RobotBody()
NO_ASYMMETRY = RobotBody(motor_asymmetry=0.0)


def room(obstacles: list[dict[str, Any]] | None = None, **extra: Any) -> WorldSpec:
    """A 6 m x 3 m room, tape along y = 1.5, the robot at (1, 1.5) facing +x."""
    data: dict[str, Any] = {
        "name": "room",
        "rooms": [{"name": "Lab", "footprint": [0.0, 0.0, 6.0, 3.0], "wall_texture": "plaster",
                   "floor_texture": "concrete"}],
        "path": {"points": [[1.0, 1.5], [5.5, 1.5]], "colour": [0.1, 0.35, 0.9]},
        "obstacles": obstacles or [],
        "start": {"at": [1.0, 1.5], "yaw_deg": 0.0},
        "goal": {"at": [5.5, 1.5]},
    }
    data.update(extra)
    return parse_world(data, "room.toml")


CRATE = {"name": "crate", "class": "box", "shape": "box", "size_m": [0.4, 0.4, 0.4], "at": [2.5, 1.5]}


@pytest.fixture
def make_world() -> Iterator[Any]:
    """Build SimWorlds; closes them."""
    made: list[SimWorld] = []

    def make(spec: WorldSpec | None = None, body: RobotBody = BODY, **kwargs: Any) -> SimWorld:
        kwargs.setdefault("wheel_noise", 0.0)
        world = SimWorld(spec if spec is not None else room(), body, **kwargs)
        made.append(world)
        return world

    yield make
    for world in made:
        world.close()


def drive(world: SimWorld, left: float, right: float, seconds: float) -> None:
    world.set_wheel_duty(left, right)
    world.advance_to(world.t + seconds)


# ---------------------------------------------------------------------------------------
# the model


def test_mjcf_builds_and_compiles_with_every_part() -> None:
    spec = load_world("clutter")
    built = build_mjcf(spec, BODY)
    root = ET.fromstring(built.xml)
    assert root.find("option").get("timestep") == f"{TIMESTEP_S:g}"
    quality = root.find("visual/quality")
    assert (quality.get("shadowsize"), quality.get("offsamples")) == ("0", "0")
    model = mujoco.MjModel.from_xml_string(built.xml)
    geoms = [model.geom(i) for i in range(model.ngeom)]
    names = [g.name for g in geoms]
    # every geom has a segmentation label; the tape is visual-only in its own group
    assert set(names) == set(built.geom_labels)
    tape = [g for g in geoms if g.name.startswith("tape/")]
    assert len(tape) == len(spec.path.points) - 1
    assert all(g.contype[0] == 0 and g.conaffinity[0] == 0 and g.group[0] == 2 for g in tape)
    # one box per wall piece, moving obstacles on mocap bodies
    assert sum(1 for n in names if n.startswith("wall/") and n.count("/") == 1) == len(spec.walls)
    assert model.nmocap == len(spec.moving_obstacles) == 3
    # the robot: free joint, two hinge wheels with filtered velocity servos, the camera
    camera = model.camera("robot_camera")
    assert camera.fovy[0] == pytest.approx(BODY.camera_vfov_deg)
    assert model.jnt_type[model.joint("robot").id] == mujoco.mjtJoint.mjJNT_FREE
    assert model.nu == 2
    assert all(model.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_FILTEREXACT for i in range(2))
    assert model.actuator_dynprm[0][0] == pytest.approx(BODY.motor_lag_s)


def test_choose_gl_backend() -> None:
    yes, no = (lambda: True), (lambda: False)
    assert choose_gl_backend({"MUJOCO_GL": "osmesa"}, egl_works=yes, osmesa_works=yes) == "osmesa"
    assert choose_gl_backend({}, egl_works=yes, osmesa_works=no) == "egl"
    assert choose_gl_backend({}, egl_works=no, osmesa_works=yes) == "osmesa"
    with pytest.raises(RenderError) as info:
        choose_gl_backend({}, egl_works=no, osmesa_works=no)
    assert "libegl1 libgl1-mesa-dri" in str(info.value) and "libosmesa6" in str(info.value)


def test_wheel_target_speed_model() -> None:
    assert wheel_target_speed_m_s(0.1, 0.6, 0.12) == 0.0
    assert wheel_target_speed_m_s(-0.12, 0.6, 0.12) == 0.0
    assert wheel_target_speed_m_s(1.0, 0.6, 0.12) == pytest.approx(0.6)
    assert wheel_target_speed_m_s(-1.0, 0.6, 0.12) == pytest.approx(-0.6)
    assert wheel_target_speed_m_s(0.56, 0.6, 0.12) == pytest.approx(0.3)


def test_sonar_rays_fill_the_cone() -> None:
    dirs = sonar_ray_directions(15.0)
    assert 9 <= len(dirs) <= 13
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    angles = np.degrees(np.arccos(dirs[:, 0]))
    assert angles.min() == pytest.approx(0.0) and angles.max() == pytest.approx(7.5)


# ---------------------------------------------------------------------------------------
# physics and the motor model


def test_full_duty_drives_forward_at_the_expected_speed(make_world: Any) -> None:
    world = make_world(body=NO_ASYMMETRY, render=False)
    drive(world, 1.0, 1.0, 1.5)
    v, w = world.velocity()
    assert v == pytest.approx(NO_ASYMMETRY.max_wheel_speed_m_s, rel=0.03)
    assert abs(w) < 0.01
    x, y, yaw = world.pose()
    # first-order lag: the distance falls short of v * t by about v * lag
    expected = 0.6 * (1.5 - NO_ASYMMETRY.motor_lag_s)
    assert x - 1.0 == pytest.approx(expected, rel=0.05)
    assert abs(y - 1.5) < 0.005 and abs(yaw) < 0.01
    assert world.distance_m == pytest.approx(x - 1.0, rel=0.01)


def test_duty_inside_the_dead_band_gives_no_motion(make_world: Any) -> None:
    world = make_world(render=False)
    drive(world, 0.1, -0.1, 1.0)
    x, y, _ = world.pose()
    assert math.hypot(x - 1.0, y - 1.5) < 1e-3
    drive(world, 0.3, 0.3, 1.0)
    assert world.pose()[0] - x > 0.05  # just above it, it moves


def test_speed_follows_the_target_with_the_motor_lag(make_world: Any) -> None:
    world = make_world(body=NO_ASYMMETRY, render=False)
    drive(world, 1.0, 1.0, NO_ASYMMETRY.motor_lag_s)
    v, _ = world.velocity()
    assert 0.5 < v / 0.6 < 0.75  # 1 - 1/e = 0.63 after one time constant


def test_asymmetry_curves_the_path(make_world: Any) -> None:
    world = make_world(render=False)
    drive(world, 0.8, 0.8, 2.0)
    _, _, yaw = world.pose()
    v_left = wheel_target_speed_m_s(0.8, 0.6, BODY.motor_dead_band)
    w_expected = v_left * BODY.motor_asymmetry / BODY.wheel_base_m
    assert yaw == pytest.approx(w_expected * (2.0 - BODY.motor_lag_s), rel=0.15)
    assert yaw > 0  # the right wheel is faster: the robot veers left
    mirrored = make_world(body=RobotBody(motor_asymmetry=-0.04), render=False)
    drive(mirrored, 0.8, 0.8, 2.0)
    assert mirrored.pose()[2] == pytest.approx(-yaw, rel=0.05)


def test_spin_in_place(make_world: Any) -> None:
    world = make_world(body=NO_ASYMMETRY, render=False)
    drive(world, -1.0, 1.0, 1.0)
    _, w = world.velocity()
    assert w == pytest.approx(2 * 0.6 / NO_ASYMMETRY.wheel_base_m, rel=0.1)
    x, y, _ = world.pose()
    assert math.hypot(x - 1.0, y - 1.5) < 0.02  # it turns on the spot (the axle wobbles by mm)


def test_advance_to_steps_forward_only(make_world: Any) -> None:
    world = make_world(render=False)
    world.advance_to(0.5)
    assert world.t == pytest.approx(0.5)
    world.advance_to(0.2)  # earlier: nothing happens
    assert world.t == pytest.approx(0.5)
    world.advance_to(0.5011)  # rounds to whole 2 ms steps
    assert world.t == pytest.approx(0.502)
    with pytest.raises(DriverConfigError, match="`t` must be a finite sim time"):
        world.advance_to(math.nan)


def test_set_wheel_duty_rejects_bad_values(make_world: Any) -> None:
    world = make_world(render=False)
    with pytest.raises(DriverConfigError, match=r"`left` must be a duty in \[-1, 1\]; got 1.5"):
        world.set_wheel_duty(1.5, 0.0)
    with pytest.raises(DriverConfigError, match="`right`"):
        world.set_wheel_duty(0.0, math.nan)


def test_seed_makes_the_wheel_ripple_repeat(make_world: Any) -> None:
    poses = []
    for seed in (3, 3, 4):
        world = make_world(render=False, seed=seed, wheel_noise=0.02)
        drive(world, 0.7, 0.7, 2.0)
        poses.append(world.pose())
    assert poses[0] == poses[1]
    assert abs(poses[0][2] - poses[2][2]) > 1e-4


# ---------------------------------------------------------------------------------------
# camera


def test_camera_sees_the_tape_ahead_on_the_floor(make_world: Any) -> None:
    world = make_world(load_world("office"))
    rgb = world.render_rgb()
    labels = world.render_labels()
    h, w = BODY.camera_height_px, BODY.camera_width_px
    assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
    assert labels.shape == (h, w) and labels.dtype == np.uint8
    lower = labels[h // 2:]
    tape = lower == LABELS["tape"]
    assert 0.03 < tape.mean() < 0.5
    columns = np.nonzero(tape.any(axis=0))[0]
    assert abs((columns.min() + columns.max()) / 2 - w / 2) < w * 0.1  # centred: the robot is on it
    assert (lower == LABELS["floor"]).mean() > 0.4
    assert (labels[: h // 4] == LABELS["wall"]).any()
    # the tape is the tape's colour (blue), the floor is not
    tape_rgb = rgb[h // 2:][tape].mean(axis=0)
    floor_rgb = rgb[h // 2:][lower == LABELS["floor"]].mean(axis=0)
    assert tape_rgb[2] > tape_rgb[0] + 60
    assert floor_rgb[2] < floor_rgb[0]


def test_camera_labels_obstacles_by_class(make_world: Any) -> None:
    world = make_world(room([CRATE]))
    labels = world.render_labels()
    assert (labels == LABELS["box"]).mean() > 0.01
    world.place_robot(1.0, 1.5, math.pi)  # looking away from the crate
    assert not (world.render_labels() == LABELS["box"]).any()


CHAIR = {"name": "chair", "class": "chair", "shape": "box", "size_m": [0.45, 0.45, 0.85], "at": [2.0, 1.5],
         "yaw_deg": 180.0}
PERSON = {"name": "walker", "class": "person", "shape": "cylinder", "radius_m": 0.2, "height_m": 1.7, "at": [2.0, 1.5]}


@pytest.mark.parametrize("obstacle", [CHAIR, PERSON], ids=["chair", "person"])
def test_chairs_and_people_are_drawn_as_parts_inside_their_collision_shape(make_world: Any, obstacle: dict[str, Any]) -> None:
    hull_only = make_world(room([obstacle | {"class": "box"}]))
    parts = make_world(room([obstacle]))
    label = LABELS[obstacle["class"]]
    # the camera sees the parts: fewer pixels than the hull, with a gap between the legs
    hull_px = int((hull_only.render_labels() == LABELS["box"]).sum())
    labels = parts.render_labels()
    part_px = int((labels == label).sum())
    assert 0.15 * hull_px < part_px < 0.8 * hull_px
    rows = np.flatnonzero((labels == label).any(axis=1))
    low = labels[rows.max() - 3]  # just above the feet: leg, floor or wall, leg
    cols = np.flatnonzero(low == label)
    assert (low[cols.min() : cols.max()] != label).sum() >= 3
    # the robot still collides with the whole shape: the clearance is the hull's
    assert parts.clearance_m() == pytest.approx(hull_only.clearance_m(), abs=1e-6)
    # every part carries the obstacle's name for the segmentation's instances
    names = [n for n, obj in parts.mjcf.geom_objects.items() if obj == obstacle["name"]]
    assert len(names) >= 5 and all(parts.mjcf.geom_labels[n] == label for n in names)


def test_lighting_changes_with_time(make_world: Any) -> None:
    world = make_world(room(lighting=[{"at_s": 0.1, "level": 0.4, "ramp_s": 0.1}]))
    bright = world.render_rgb().mean()
    world.advance_to(0.3)
    assert world.light_level == pytest.approx(0.4)
    dim = world.render_rgb().mean()
    assert dim < 0.6 * bright


def test_render_false_has_physics_but_no_camera(make_world: Any) -> None:
    world = make_world(render=False)
    with pytest.raises(RenderError, match="render=False"):
        world.render_rgb()
    with pytest.raises(RenderError):
        world.render_labels()
    drive(world, 1.0, 1.0, 0.5)
    assert world.pose()[0] > 1.1


# ---------------------------------------------------------------------------------------
# sonar


def test_sonar_sees_a_wall_at_the_right_distance(make_world: Any) -> None:
    world = make_world(render=False)
    world.place_robot(5.0, 1.5, 0.0)
    expected = EAST_FACE_X - (5.0 + BODY.sonar_x_m)
    assert world.sonar_cast() == pytest.approx(expected, abs=0.003)
    assert world.range_ahead_m() == pytest.approx(expected, abs=0.003)


def test_sonar_sees_an_obstacle(make_world: Any) -> None:
    world = make_world(room([CRATE]), render=False)
    expected = 2.5 - 0.2 - (1.0 + BODY.sonar_x_m)
    assert world.sonar_cast() == pytest.approx(expected, abs=0.003)


def test_sonar_is_blind_past_four_metres_and_to_the_floor(make_world: Any) -> None:
    world = make_world(render=False)
    world.place_robot(1.5, 1.5, 0.0)  # 4.36 m from the wall; the lower rays meet the floor at ~0.6 m
    assert world.sonar_cast() is None
    assert world.range_ahead_m() == pytest.approx(EAST_FACE_X - 1.59, abs=0.003)
    assert world.range_ahead_m(4.0) == math.inf


def test_sonar_loses_grazing_echoes(make_world: Any) -> None:
    world = make_world(render=False)
    world.place_robot(5.3, 0.5, math.radians(65))  # the east wall at 57-73 degrees incidence
    assert world.sonar_cast() is None
    assert world.range_ahead_m() < 1.5
    world.place_robot(5.3, 0.5, math.radians(30))  # 22-38 degrees: it answers
    reading = world.sonar_cast()
    assert reading is not None and 0.55 < reading < 0.8


def test_sonar_reports_nothing_inside_two_centimetres(make_world: Any) -> None:
    world = make_world(render=False)
    world.place_robot(EAST_FACE_X - BODY.sonar_x_m - 0.012, 1.5, 0.0)
    assert world.range_ahead_m() == pytest.approx(0.012, abs=0.002)
    assert world.sonar_cast() is None


# ---------------------------------------------------------------------------------------
# contacts and clearance


def test_a_collision_is_counted_once_per_episode(make_world: Any) -> None:
    world = make_world(room([CRATE]), render=False)
    world.place_robot(1.6, 1.5, 0.0)
    drive(world, 1.0, 1.0, 2.5)  # hits the crate and keeps pushing for seconds
    assert len(world.collisions) == 1
    hit = world.collisions[0]
    assert hit.other == "crate"
    assert hit.x == pytest.approx(2.3 - BODY.chassis_length_m / 2, abs=0.03)
    assert hit.speed_m_s > 0.3  # it drove into the crate
    assert world.min_clearance_m <= 0.005
    assert world.clearance_m() < 0.005
    drive(world, -1.0, -1.0, 1.0)  # back off...
    assert world.clearance_m() > 0.2
    drive(world, 1.0, 1.0, 2.0)  # ...and hit it again: a second episode
    assert [c.other for c in world.collisions] == ["crate", "crate"]


def test_hitting_a_wall(make_world: Any) -> None:
    world = make_world(render=False)
    world.place_robot(5.3, 1.5, 0.0)
    drive(world, 1.0, 1.0, 1.5)
    assert [c.other for c in world.collisions] == ["wall"]


def test_the_floor_is_not_a_collision(make_world: Any) -> None:
    world = make_world(render=False)
    drive(world, 0.6, 0.6, 2.0)
    assert world.collisions == []
    assert world.min_clearance_m > 0.5


def test_clearance_is_the_distance_to_the_nearest_surface(make_world: Any) -> None:
    world = make_world(render=False)
    world.place_robot(5.0, 1.5, 0.0)
    assert world.clearance_m() == pytest.approx(EAST_FACE_X - (5.0 + BODY.chassis_length_m / 2), abs=0.002)
    world.place_robot(3.0, 0.5, 0.0)  # beside the south wall: the wheel's outer face is nearest
    wheel_outer_y = 0.5 - BODY.wheel_base_m / 2 - 0.01
    assert world.clearance_m() == pytest.approx(wheel_outer_y - WALL_THICKNESS_M / 2, abs=0.002)


def test_a_moving_obstacle_walks_its_route_and_can_hit_the_robot(make_world: Any) -> None:
    walker = {"name": "walker", "class": "person", "shape": "cylinder", "radius_m": 0.2, "height_m": 1.7,
              "at": [3.0, 0.4], "waypoints": [[3.0, 2.6]], "speed_m_s": 0.5, "mode": "pingpong"}
    world = make_world(room([walker]), render=False)
    world.place_robot(3.0, 1.5, 0.0)  # standing in the walker's way
    world.advance_to(1.0)
    spec_walker = world.spec.obstacles[0]
    mocap = world.data.mocap_pos[0]
    assert (mocap[0], mocap[1]) == pytest.approx(spec_walker.position_at(1.0), abs=1e-9)
    world.advance_to(3.0)
    assert [c.other for c in world.collisions] == ["walker"]
    assert abs(world.collisions[0].speed_m_s) < 0.05  # it was hit standing still
    truth = world.truth()
    (state,) = truth.obstacles
    assert state.moving and state.cls == "person" and state.dims == (0.2, 1.7)
    assert (state.x, state.y) == pytest.approx(spec_walker.position_at(truth.t))


def _walk_past_a_standing_robot(make_world: Any, **keys: Any) -> tuple[Any, list[tuple[float, float, float, float]]]:
    """A person whose route crosses where the robot stands (3.0, 1.5), facing +x; 10 s in
    0.05 s steps: (t, x, y, clearance) of each step."""
    walker = {"name": "walker", "class": "person", "shape": "cylinder", "radius_m": 0.2, "height_m": 1.7,
              "at": [3.0, 0.4], "waypoints": [[3.0, 2.6]], "speed_m_s": 0.5, "mode": "pingpong", "yield_m": 0.05,
              **keys}
    world = make_world(room([walker]), render=False)
    world.place_robot(3.0, 1.5, 0.0)
    trace = []
    for k in range(1, 201):
        world.advance_to(0.05 * k)
        x, y = (float(v) for v in world.data.mocap_pos[0, :2])
        trace.append((world.t, x, y, world.clearance_m()))
    return world, trace


def test_a_yielding_walker_holds_still_then_walks_round_a_robot_in_its_way(make_world: Any) -> None:
    world, trace = _walk_past_a_standing_robot(make_world, patience_s=2.0)
    assert world.collisions == []
    assert min(c for *_, c in trace) >= 0.045  # never nearer than yield_m (the footprint has 2 cm to spare)
    held = [(t, x, y) for t, x, y, _ in trace if y < 1.5]
    still = [t for (t, x, y), (_t1, x1, y1) in zip(held, held[1:], strict=False) if (x, y) == (x1, y1)]
    assert 1.9 <= len(still) * 0.05 <= 2.3  # it held still for its patience, then went on
    assert max(y for _t, _x, y, _c in trace) > 2.0  # and got past the robot to the far side
    steps = [math.dist(a[1:3], b[1:3]) for a, b in zip(trace, trace[1:], strict=False)]
    assert max(steps) <= 1.5 * 0.5 * 0.05 + 1e-6  # walking, not jumping, round the robot


def test_a_walker_walking_round_is_no_faster_when_the_robot_drives_at_it(make_world: Any) -> None:
    walker = {"name": "walker", "class": "person", "shape": "cylinder", "radius_m": 0.2, "height_m": 1.7,
              "at": [3.0, 0.4], "waypoints": [[3.0, 2.6]], "speed_m_s": 0.5, "mode": "pingpong", "yield_m": 0.05,
              "patience_s": 0.5}
    world = make_world(room([walker]), render=False)
    world.place_robot(3.0, 1.5, -math.pi / 2)  # facing the walker as it comes
    world.advance_to(2.5)  # held from about 1.6 s, walking round from about 2.1 s
    world.set_wheel_duty(1.0, 1.0)
    last = tuple(float(v) for v in world.data.mocap_pos[0, :2])
    for k in range(1, 41):
        world.advance_to(2.5 + 0.05 * k)
        now = tuple(float(v) for v in world.data.mocap_pos[0, :2])
        assert math.dist(now, last) <= 1.5 * 0.5 * 0.05 + 1e-6
        last = now


def test_a_walker_without_patience_waits_for_ever(make_world: Any) -> None:
    world, trace = _walk_past_a_standing_robot(make_world, patience_s=0.0)
    assert world.collisions == []
    assert max(y for _t, _x, y, _c in trace) < 1.5
    assert trace[-1][1:3] == trace[-40][1:3]  # standing still beside the robot


def test_truth_and_path_error(make_world: Any) -> None:
    world = make_world(room([CRATE]), render=False)
    world.place_robot(2.0, 1.7, 0.3)
    truth = world.truth()
    assert (truth.x, truth.y, truth.yaw) == pytest.approx((2.0, 1.7, 0.3), abs=1e-6)
    assert truth.room == "Lab"
    assert truth.obstacles[0].name == "crate" and not truth.obstacles[0].moving
    assert truth.obstacles[0].dims == (0.4, 0.4, 0.4)
    assert world.path_error_m() == pytest.approx(0.2, abs=1e-6)


# ---------------------------------------------------------------------------------------
# lifecycle and speed


def test_close_is_safe_twice_and_use_after_close_raises() -> None:
    with SimWorld(room(), render=False) as world:
        world.advance_to(0.1)
    assert world.closed
    world.close()
    with pytest.raises(DriverClosed):
        world.advance_to(1.0)
    with pytest.raises(DriverClosed):
        world.pose()


def test_a_constructor_that_fails_half_way_closes(monkeypatch: pytest.MonkeyPatch) -> None:
    closed: list[bool] = []
    original_close = SimWorld.close

    def failing_renderer(self: SimWorld) -> None:
        raise RenderError("no GL in this test")

    def spy_close(self: SimWorld) -> None:
        closed.append(self._model is not None)  # the model had been built
        original_close(self)

    monkeypatch.setattr(SimWorld, "_open_renderer", failing_renderer)
    monkeypatch.setattr(SimWorld, "close", spy_close)
    with pytest.raises(RenderError, match="no GL"):
        SimWorld(room())
    assert closed == [True]


def test_constructor_rejects_bad_arguments() -> None:
    with pytest.raises(DriverConfigError, match="`spec` must be a WorldSpec"):
        SimWorld("office")  # type: ignore[arg-type]
    with pytest.raises(DriverConfigError, match="`wheel_noise`"):
        SimWorld(room(), wheel_noise=-1.0, render=False)


def test_loop_clock_mapping(make_world: Any) -> None:
    world = make_world(render=False)
    assert world.sim_time_at(0.5) == 0.5  # default: loop time is sim time
    anchored = make_world(render=False, loop_offset_s=None)
    assert anchored.sim_time_at(1000.0) == 0.0  # tied at the first call
    assert anchored.sim_time_at(1000.25) == pytest.approx(0.25)
    wrong = make_world(render=False)
    with pytest.raises(DriverConfigError, match="`loop_offset_s` must be None"):
        wrong.sim_time_at(5000.0)


def test_speed_of_a_busy_simulated_second(make_world: Any) -> None:
    """10 s of the firmware's sensing pattern (duty 20 Hz, camera 30 Hz, sonar 16 Hz,
    clearance 20 Hz) within the 60 s <= 8 s budget, with a margin for a busy machine."""
    world = make_world(load_world("office"))
    world.render_rgb()
    events = sorted(
        [(k / 20, 0) for k in range(200)] + [(k / 30, 1) for k in range(300)]
        + [(k / 16, 2) for k in range(160)] + [(k / 20 + 0.001, 3) for k in range(200)]
    )
    wall0 = time.perf_counter()
    for t, kind in events:
        world.advance_to(t)
        if kind == 0:
            world.set_wheel_duty(0.5, 0.5)
        elif kind == 1:
            world.render_rgb()
        elif kind == 2:
            world.sonar_cast()
        else:
            world.clearance_m()
    wall_s = time.perf_counter() - wall0
    assert wall_s <= 2 * 8.0 * 10 / 60, f"10 s of sim took {wall_s:.2f} s"


@pytest.mark.parametrize("name", ["office", "corridor", "clutter"])
def test_bundled_worlds_give_the_sonar_an_echo_all_along_the_tape(name: str) -> None:
    """The HC-SR04 reaches 4 m, and a missing echo is never "clear": every leg of a bundled
    world's tape must face something within range, or the robot would rightly stop there."""
    spec = load_world(name)
    points = np.array(spec.path.points)
    seg = np.diff(points, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    with SimWorld(spec, RobotBody(), seed=0, render=False) as world:
        silent = longest = 0.0
        for s in np.arange(0.0, cum[-1], 0.05):
            i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(lengths) - 1)
            p = points[i] + (s - cum[i]) / lengths[i] * seg[i]
            world.place_robot(float(p[0]), float(p[1]), math.atan2(seg[i][1], seg[i][0]))
            silent = silent + 0.05 if world.sonar_cast() is None else 0.0
            longest = max(longest, silent)
    assert longest <= 0.2, f"{name}: {longest:.2f} m of tape without an echo"

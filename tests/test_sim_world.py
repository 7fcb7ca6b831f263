"""World files: parsing, every validation rule, geometry helpers and the bundled worlds."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.sim.world import (
    DEFAULT_PATIENCE_S,
    START_CLEARANCE_M,
    TEXTURES,
    WALL_THICKNESS_M,
    LightChange,
    Obstacle,
    WorldError,
    WorldNotFound,
    bundled_worlds,
    distance_to_polyline,
    light_level,
    load_world,
    obstacle_shape,
    parse_world,
    point_segment_distance,
    shape_distance,
    wall_shape,
)

# ---------------------------------------------------------------------------------------
# a small valid world that each rejection test breaks in one place


def base_world() -> dict[str, Any]:
    return {
        "name": "test",
        "description": "two rooms",
        "rooms": [
            {"name": "A", "footprint": [0.0, 0.0, 4.0, 3.0], "wall_texture": "plaster", "floor_texture": "wood"},
            {"name": "B", "footprint": [4.0, 0.0, 8.0, 3.0], "wall_texture": "paint_blue", "floor_texture": "tiles"},
        ],
        "doors": [{"between": ["A", "B"], "at": [4.0, 1.5], "width_m": 1.0}],
        "path": {"points": [[1.0, 1.5], [7.0, 1.5]], "width_m": 0.05, "colour": [0.1, 0.3, 0.9]},
        "obstacles": [
            {"name": "crate", "class": "box", "shape": "box", "size_m": [0.4, 0.4, 0.4], "at": [2.0, 0.5]},
            {"name": "bin", "class": "bin", "shape": "cylinder", "radius_m": 0.15, "height_m": 0.5, "at": [6.0, 2.5]},
            {"name": "walker", "class": "person", "shape": "cylinder", "radius_m": 0.2, "height_m": 1.7,
             "at": [5.0, 0.5], "waypoints": [[5.0, 2.5]], "speed_m_s": 0.5, "mode": "pingpong"},
        ],
        "lighting": [{"at_s": 10.0, "level": 0.5, "ramp_s": 2.0}],
        "start": {"at": [1.0, 1.5], "yaw_deg": 0.0},
        "goal": {"at": [7.0, 1.5], "radius_m": 0.3},
    }


def rejected(mutate: Callable[[dict[str, Any]], None]) -> WorldError:
    data = base_world()
    mutate(data)
    with pytest.raises(WorldError) as info:
        parse_world(data, "w.toml")
    return info.value


def test_the_base_world_is_valid() -> None:
    spec = parse_world(base_world(), "w.toml")
    assert spec.name == "test"
    assert [r.name for r in spec.rooms] == ["A", "B"]
    assert spec.path_length_m == pytest.approx(6.0)
    assert spec.obstacles[2].moving and not spec.obstacles[0].moving
    assert spec.room_at(1.0, 1.0) == "A"
    assert spec.room_at(6.0, 1.0) == "B"
    assert spec.room_at(9.0, 1.0) is None
    assert spec.file == "w.toml"


def test_defaults_fill_optional_keys() -> None:
    data = base_world()
    del data["rooms"][0]["wall_texture"]
    del data["doors"][0]["width_m"]
    del data["path"]["width_m"]
    del data["goal"]["radius_m"]
    spec = parse_world(data)
    assert spec.rooms[0].wall_texture == "plaster"
    assert spec.rooms[0].wall_height_m == 1.5
    assert spec.doors[0].width_m == 0.9
    assert spec.path.width_m == 0.05
    assert spec.goal.radius_m == 0.3
    assert spec.obstacles[0].colour == (0.66, 0.50, 0.32)  # the class's default colour
    assert spec.obstacles[0].height_m == 0.4


# ---------------------------------------------------------------------------------------
# every rejection names the file, the dotted key, the value and what is allowed


def test_unknown_key_is_rejected_with_a_did_you_mean() -> None:
    err = rejected(lambda d: d["rooms"][0].update(wal_height_m=1.0))
    assert err.file == "w.toml"
    assert err.key == "rooms[0].wal_height_m"
    assert err.hint == "wall_height_m"
    assert "w.toml" in str(err) and "did you mean 'wall_height_m'?" in str(err)
    assert "'floor_texture'" in err.allowed  # lists what is allowed
    assert "\n" not in str(err)


def test_unknown_top_level_key() -> None:
    err = rejected(lambda d: d.update(obstacle=[]))
    assert err.key == "obstacle"
    assert err.hint == "obstacles"


def test_key_of_the_other_shape_is_unknown() -> None:
    err = rejected(lambda d: d["obstacles"][0].update(radius_m=0.2))
    assert err.key == "obstacles[0].radius_m"
    assert "size_m" in err.allowed


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d.pop("start"), "start"),
        (lambda d: d.pop("rooms"), "rooms"),
        (lambda d: d["rooms"][1].pop("footprint"), "rooms[1].footprint"),
        (lambda d: d["goal"].pop("at"), "goal.at"),
        (lambda d: d["obstacles"][1].pop("height_m"), "obstacles[1].height_m"),
        (lambda d: d["obstacles"][2].pop("speed_m_s"), "obstacles[2].speed_m_s"),
        (lambda d: d["doors"][0].pop("between"), "doors[0].between"),
    ],
)
def test_missing_keys(mutate: Callable[[dict[str, Any]], None], key: str) -> None:
    err = rejected(mutate)
    assert err.key == key
    assert f"missing key `{key}`" in str(err)


@pytest.mark.parametrize(
    ("mutate", "key", "value"),
    [
        (lambda d: d["rooms"][0].update(wall_height_m="high"), "rooms[0].wall_height_m", "high"),
        (lambda d: d["rooms"][0].update(wall_height_m=True), "rooms[0].wall_height_m", True),
        (lambda d: d.update(name=3), "name", 3),
        (lambda d: d["rooms"][0].update(footprint=[0, 0, 4]), "rooms[0].footprint", [0, 0, 4]),
        (lambda d: d["path"].update(points=[[1.0, 1.5]]), "path.points", [[1.0, 1.5]]),
        (lambda d: d["path"].update(points=[[1.0, 1.5], [2.0]]), "path.points[1]", [2.0]),
        (lambda d: d.update(rooms={"name": "A"}), "rooms", {"name": "A"}),
        (lambda d: d["obstacles"][0].update(size_m="big"), "obstacles[0].size_m", "big"),
        (lambda d: d["doors"][0].update(between="A"), "doors[0].between", "A"),
    ],
)
def test_wrong_types(mutate: Callable[[dict[str, Any]], None], key: str, value: object) -> None:
    err = rejected(mutate)
    assert err.key == key
    assert err.value == value
    assert repr(value) in str(err)


@pytest.mark.parametrize(
    ("mutate", "key", "allowed"),
    [
        (lambda d: d["path"].update(width_m=math.nan), "path.width_m", "[0.01, 0.5]"),
        (lambda d: d["path"].update(width_m=2.0), "path.width_m", "[0.01, 0.5]"),
        (lambda d: d["obstacles"][2].update(radius_m=-1), "obstacles[2].radius_m", "(0, 5]"),
        (lambda d: d["rooms"][0].update(footprint=[0, 0, math.inf, 3]), "rooms[0].footprint[2]", "[-1000, 1000]"),
        (lambda d: d["path"].update(colour=[0.1, 1.5, 0.2]), "path.colour[1]", "[0, 1]"),
        (lambda d: d["lighting"][0].update(level=3.0), "lighting[0].level", "[0, 2]"),
        (lambda d: d["obstacles"][2].update(speed_m_s=0.0), "obstacles[2].speed_m_s", "(0, 3]"),
        (lambda d: d["obstacles"][2].update(patience_s=-1.0), "obstacles[2].patience_s", "[0, 3600]"),
        (lambda d: d["start"].update(yaw_deg=720.0), "start.yaw_deg", "[-360, 360]"),
        (lambda d: d["doors"][0].update(width_m=0.1), "doors[0].width_m", "[0.3, 5]"),
    ],
)
def test_out_of_range_and_non_finite_numbers(mutate: Callable[[dict[str, Any]], None], key: str, allowed: str) -> None:
    err = rejected(mutate)
    assert err.key == key
    assert allowed in err.allowed
    assert f"`{key}` must be a finite number in {allowed}" in str(err)


def test_numbers_from_toml_nan_and_inf(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    text = (Path(__file__).parent.parent / "drivers/sim/worlds/corridor.toml").read_text()
    path.write_text(text.replace("width_m = 0.05", "width_m = nan"))
    with pytest.raises(WorldError) as info:
        load_world(path)
    assert info.value.key == "path.width_m"
    assert "bad.toml" in str(info.value) and "nan" in str(info.value)


def test_unknown_texture_preset_with_a_hint() -> None:
    err = rejected(lambda d: d["rooms"][1].update(floor_texture="tile"))
    assert err.key == "rooms[1].floor_texture"
    assert err.hint == "tiles"
    for name in TEXTURES:
        assert repr(name) in err.allowed


def test_unknown_shape_and_mode() -> None:
    err = rejected(lambda d: d["obstacles"][1].update(shape="cylnder"))
    assert (err.key, err.hint) == ("obstacles[1].shape", "cylinder")
    err = rejected(lambda d: d["obstacles"][2].update(mode="ping-pong"))
    assert (err.key, err.hint) == ("obstacles[2].mode", "pingpong")


def test_motion_keys_without_waypoints() -> None:
    err = rejected(lambda d: d["obstacles"][0].update(speed_m_s=0.5))
    assert err.key == "obstacles[0].speed_m_s"
    assert "waypoints" in err.allowed


def test_duplicate_names() -> None:
    assert rejected(lambda d: d["rooms"][1].update(name="A")).key == "rooms[1].name"
    assert rejected(lambda d: d["obstacles"][1].update(name="crate")).key == "obstacles[1].name"


def test_overlapping_rooms() -> None:
    err = rejected(lambda d: d["rooms"][1].update(footprint=[3.0, 0.0, 8.0, 3.0]))
    assert err.key == "rooms[1].footprint"
    assert "'A'" in err.allowed


def test_door_not_on_the_shared_wall() -> None:
    err = rejected(lambda d: d["doors"][0].update(at=[3.5, 1.5]))
    assert err.key == "doors[0].at"
    assert err.value == [3.5, 1.5]
    assert "x = 4" in err.allowed and "'A' and 'B'" in err.allowed


def test_door_too_close_to_the_end_of_the_shared_wall() -> None:
    err = rejected(lambda d: d["doors"][0].update(at=[4.0, 2.8]))
    assert err.key == "doors[0].at"
    assert "y in [0.55, 2.45]" in err.allowed


def test_door_between_rooms_that_share_no_wall() -> None:
    def far_room(d: dict[str, Any]) -> None:
        d["rooms"].append({"name": "C", "footprint": [0.0, 5.0, 2.0, 7.0]})
        d["doors"][0]["between"] = ["A", "C"]

    err = rejected(far_room)
    assert err.key == "doors[0].between"
    assert "share a wall" in err.allowed


def test_door_names_an_unknown_room_with_a_hint() -> None:
    err = rejected(lambda d: d["doors"][0].update(between=["A", "b"]))
    assert err.key == "doors[0].between[1]"
    assert err.hint == "B"


def test_path_point_outside_every_room() -> None:
    err = rejected(lambda d: d["path"]["points"].append([9.0, 1.5]))
    assert err.key == "path.points[2]"
    assert err.value == [9.0, 1.5]
    assert "inside one of the rooms" in err.allowed


def test_path_crossing_a_wall_instead_of_a_door() -> None:
    err = rejected(lambda d: d["path"].update(points=[[1.0, 0.5], [7.0, 0.5]]))
    assert err.key == "path.points[1]"
    assert "x = 4" in err.allowed and "door" in err.allowed


def test_static_obstacle_overlapping_another() -> None:
    err = rejected(lambda d: d["obstacles"][1].update(at=[2.2, 0.6], radius_m=0.2))
    assert err.key == "obstacles[1].at"
    assert "'crate'" in err.allowed


def test_static_obstacle_overlapping_a_wall() -> None:
    err = rejected(lambda d: d["obstacles"][0].update(at=[2.0, 0.2]))
    assert err.key == "obstacles[0].at"
    assert "wall along y = 0" in err.allowed


def test_static_obstacle_overlapping_the_start_pose() -> None:
    err = rejected(lambda d: d["obstacles"][0].update(at=[1.3, 1.6]))
    assert err.key == "obstacles[0].at"
    assert "start pose" in err.allowed and f"{START_CLEARANCE_M:g} m" in err.allowed


def test_obstacle_outside_every_room() -> None:
    err = rejected(lambda d: d["obstacles"][0].update(at=[2.0, 5.0]))
    assert err.key == "obstacles[0].at"
    assert "inside one of the rooms" in err.allowed
    err = rejected(lambda d: d["obstacles"][2].update(waypoints=[[5.0, 4.0]]))
    assert err.key == "obstacles[2].waypoints[0]"


def test_moving_obstacle_that_would_walk_through_a_static_one_or_a_wall() -> None:
    err = rejected(lambda d: d["obstacles"][2].update(waypoints=[[6.0, 2.3]]))
    assert err.key == "obstacles[2].waypoints[0]"
    assert "'bin'" in err.allowed
    err = rejected(lambda d: d["obstacles"][2].update(at=[3.0, 0.5], waypoints=[[5.0, 0.5]]))
    assert err.key == "obstacles[2].waypoints[0]"
    assert "wall along x = 4" in err.allowed


def test_start_and_goal_outside_every_room() -> None:
    err = rejected(lambda d: d["start"].update(at=[-1.0, 1.0]))
    assert (err.key, err.value) == ("start.at", [-1.0, 1.0])
    err = rejected(lambda d: d["goal"].update(at=[4.0, 9.0]))
    assert err.key == "goal.at"


def test_start_too_close_to_a_wall() -> None:
    err = rejected(lambda d: d["start"].update(at=[0.1, 1.5]))
    assert err.key == "start.at"
    assert "from every wall" in err.allowed


def test_lighting_changes_out_of_order() -> None:
    err = rejected(lambda d: d["lighting"].append({"at_s": 11.0, "level": 1.0}))
    assert err.key == "lighting[1].at_s"
    assert ">= 12 s" in err.allowed


def test_unknown_world_name_with_a_hint() -> None:
    with pytest.raises(WorldNotFound) as info:
        load_world("ofice")
    err = info.value
    assert isinstance(err, FileNotFoundError) and isinstance(err, WorldError)
    assert err.hint == "office"
    assert "'office'" in err.allowed and "'corridor'" in err.allowed
    assert "did you mean 'office'?" in str(err)


def test_missing_world_file(tmp_path: Path) -> None:
    with pytest.raises(WorldNotFound) as info:
        load_world(tmp_path / "nope.toml")
    assert "nope.toml" in str(info.value)


def test_toml_syntax_error_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text('name = "x"\n[[rooms]\n')
    with pytest.raises(WorldError) as info:
        load_world(path)
    assert info.value.key == "<toml>"
    assert str(path) in str(info.value) and "valid TOML" in str(info.value)


def test_load_a_world_from_a_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(
        'name = "mine"\n'
        '[[rooms]]\nname = "Only"\nfootprint = [0, 0, 3, 3]\n'
        '[path]\npoints = [[0.5, 1.5], [2.5, 1.5]]\n'
        '[start]\nat = [0.5, 1.5]\n'
        '[goal]\nat = [2.5, 1.5]\n'
    )
    spec = load_world(str(path))
    assert spec.name == "mine" and spec.file == str(path)
    assert len(spec.walls) == 4


# ---------------------------------------------------------------------------------------
# geometry


def test_distance_to_polyline_by_hand() -> None:
    points = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)]
    assert distance_to_polyline(1.0, 0.5, points) == pytest.approx(0.5)
    assert distance_to_polyline(3.0, 1.0, points) == pytest.approx(1.0)
    assert distance_to_polyline(-3.0, 4.0, points) == pytest.approx(5.0)
    assert distance_to_polyline(2.0, 2.0, points) == 0.0
    assert distance_to_polyline(1.0, 1.0, [(0.0, 0.0)]) == pytest.approx(math.sqrt(2))
    with pytest.raises(ValueError, match="`points` must hold at least one point"):
        distance_to_polyline(0.0, 0.0, [])


coords = st.floats(-20, 20, allow_nan=False, allow_infinity=False)


@given(st.lists(st.tuples(coords, coords), min_size=1, max_size=6), coords, coords)
def test_distance_to_polyline_properties(points: list[tuple[float, float]], x: float, y: float) -> None:
    d = distance_to_polyline(x, y, points)
    assert d >= 0
    # never farther than the nearest vertex, and zero on every vertex
    assert d <= min(math.dist((x, y), p) for p in points) + 1e-9
    assert distance_to_polyline(*points[0], points) == pytest.approx(0.0, abs=1e-9)
    # equal to the smallest segment distance
    if len(points) > 1:
        expected = min(point_segment_distance((x, y), a, b) for a, b in zip(points, points[1:], strict=False))
        assert d == pytest.approx(expected)


@pytest.mark.parametrize("key", ["yield_m", "patience_s", "pause_s"])
def test_walking_keys_need_waypoints(key: str) -> None:
    err = rejected(lambda d: d["obstacles"][0].update({key: 1.0}))
    assert err.key == f"obstacles[0].{key}"
    assert "absent unless `waypoints` is given" in str(err)


def test_a_walker_has_patience_by_default() -> None:
    data = base_world()
    data["obstacles"][2]["yield_m"] = 0.05
    assert parse_world(data).obstacles[2].patience_s == DEFAULT_PATIENCE_S
    data["obstacles"][2]["patience_s"] = 0.0
    assert parse_world(data).obstacles[2].patience_s == 0.0


def test_light_level_schedule() -> None:
    changes = (LightChange(20.0, 0.4, 2.0), LightChange(40.0, 1.0, 2.0))
    assert light_level(changes, 0.0) == 1.0
    assert light_level(changes, 21.0) == pytest.approx(0.7)
    assert light_level(changes, 22.0) == pytest.approx(0.4)
    assert light_level(changes, 39.9) == pytest.approx(0.4)
    assert light_level(changes, 41.0) == pytest.approx(0.7)
    assert light_level(changes, 100.0) == pytest.approx(1.0)
    assert light_level((LightChange(5.0, 0.2),), 5.0) == pytest.approx(0.2)  # a step


def test_moving_obstacle_schedule_pingpong_with_pause_and_start() -> None:
    ob = Obstacle(name="p", cls="person", shape="cylinder", at=(0.0, 0.0), radius_m=0.2, height_m=1.7,
                  waypoints=((2.0, 0.0),), speed_m_s=1.0, mode="pingpong", pause_s=1.0, start_s=3.0)
    assert ob.position_at(0.0) == (0.0, 0.0)
    assert ob.position_at(3.0) == (0.0, 0.0)
    assert ob.position_at(4.0) == pytest.approx((1.0, 0.0))
    assert ob.position_at(5.5) == pytest.approx((2.0, 0.0))  # pausing at the far end
    assert ob.position_at(7.0) == pytest.approx((1.0, 0.0))  # on the way back
    assert ob.position_at(9.0 + 6.0) == pytest.approx(ob.position_at(9.0))  # 6 s cycle


def test_moving_obstacle_schedule_loop() -> None:
    ob = Obstacle(name="p", cls="person", shape="cylinder", at=(0.0, 0.0), radius_m=0.2, height_m=1.7,
                  waypoints=((1.0, 0.0), (1.0, 1.0)), speed_m_s=0.5)
    assert ob.position_at(1.0) == pytest.approx((0.5, 0.0))
    assert ob.position_at(3.0) == pytest.approx((1.0, 0.5))
    # back to the start along the closing leg (length sqrt(2))
    cycle = (2.0 + math.sqrt(2)) / 0.5
    assert ob.position_at(cycle) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert ob.position_at(cycle + 1.0) == pytest.approx((0.5, 0.0))


def test_walls_shared_wall_built_once_and_door_cut_out() -> None:
    spec = parse_world(base_world())
    line = [w for w in spec.walls if w.axis == "y" and w.c == 4.0]
    # the shared wall x = 4 is two pieces (below and above the door), each with both rooms
    assert len(line) == 2
    assert all(w.rooms == ("A", "B") for w in line)
    assert line[0].hi == pytest.approx(1.0) and line[1].lo == pytest.approx(2.0)
    # no two wall pieces overlap along the same line
    for a in spec.walls:
        for b in spec.walls:
            if a is not b and (a.axis, a.c) == (b.axis, b.c):
                assert a.hi <= b.lo + 1e-9 or b.hi <= a.lo + 1e-9
    # outer corners are closed: the bottom wall reaches half a thickness past x = 0
    bottom = [w for w in spec.walls if w.axis == "x" and w.c == 0.0]
    assert min(w.lo for w in bottom) == pytest.approx(-WALL_THICKNESS_M / 2)
    assert len(spec.walls) == 2 + 2 + 2 + 2  # bottom and top per room, two outer sides, two shared pieces


# ---------------------------------------------------------------------------------------
# the bundled worlds


def test_bundled_worlds_are_listed_and_load() -> None:
    names = bundled_worlds()
    assert {"office", "corridor", "clutter"} <= set(names)
    for name in names:
        spec = load_world(name)
        assert spec.name == name
        assert spec.file == f"drivers/sim/worlds/{name}.toml"


@pytest.mark.parametrize("name", ["office", "corridor", "clutter"])
def test_bundled_world_start_on_the_tape_facing_along_it(name: str) -> None:
    spec = load_world(name)
    p0, p1 = spec.path.points[0], spec.path.points[1]
    assert spec.start.at == pytest.approx(p0)
    heading = math.degrees(math.atan2(p1[1] - p0[1], p1[0] - p0[0]))
    assert spec.start.yaw_deg == pytest.approx(heading, abs=1e-6)
    assert spec.goal.at == pytest.approx(spec.path.points[-1])


@pytest.mark.parametrize("name", ["office", "corridor", "clutter"])
def test_bundled_world_rooms_have_distinct_textures(name: str) -> None:
    spec = load_world(name)
    walls = [r.wall_texture for r in spec.rooms]
    floors = [r.floor_texture for r in spec.rooms]
    assert len(set(walls)) == len(walls) and len(set(floors)) == len(floors)


def _heading_changes(points: tuple[tuple[float, float], ...]) -> list[tuple[int, float]]:
    out = []
    for i in range(1, len(points) - 1):
        a, b, c = points[i - 1], points[i], points[i + 1]
        h1 = math.atan2(b[1] - a[1], b[0] - a[0])
        h2 = math.atan2(c[1] - b[1], c[0] - b[0])
        turn = (h2 - h1 + math.pi) % (2 * math.pi) - math.pi
        if abs(turn) > 1e-6:
            out.append((i, turn))
    return out


def test_office_layout_follows_the_paper() -> None:
    spec = load_world("office")
    assert [r.name for r in spec.rooms] == ["Room 1", "Room 2", "Hall", "Room 3"]
    assert 12.0 <= spec.path_length_m <= 15.0
    assert all(d.width_m >= 0.9 for d in spec.doors)
    assert len(spec.doors) >= 3
    # the tape passes through all four areas, in order, and ends in Room 3 at the goal
    rooms_along = []
    for p in spec.path.points:
        room = spec.room_at(*p)
        if not rooms_along or rooms_along[-1] != room:
            rooms_along.append(room)
    assert rooms_along == ["Room 1", "Room 2", "Hall", "Room 3"]
    assert spec.room_at(*spec.goal.at) == "Room 3"
    assert {o.cls for o in spec.obstacles} >= {"box", "bin", "chair"}


def test_office_corners_are_rounded_with_radius_at_least_half_a_metre() -> None:
    points = load_world("office").path.points
    for i, turn in _heading_changes(points):
        seg = (math.dist(points[i - 1], points[i]) + math.dist(points[i], points[i + 1])) / 2
        assert abs(turn) <= math.radians(20) + 1e-9, f"corner at point {i} turns {math.degrees(turn):.0f} deg at once"
        assert seg / abs(turn) >= 0.5 - 1e-6, f"corner at point {i} has radius {seg / abs(turn):.2f} m"


def _ray_distance(origin: tuple[float, float], heading: float, shape: Any) -> float:
    """Distance along a 2-D ray to a disc or a polygon outline (inf if it misses)."""
    ox, oy = origin
    dx, dy = math.cos(heading), math.sin(heading)
    if len(shape.points) == 1:
        cx, cy = shape.points[0]
        fx, fy = ox - cx, oy - cy
        b = fx * dx + fy * dy
        disc = b * b - (fx * fx + fy * fy - shape.radius_m**2)
        if disc < 0:
            return math.inf
        roots = [t for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)) if t >= 0]
        return min(roots, default=math.inf)
    best = math.inf
    pts = shape.points
    for (px, py), (qx, qy) in zip(pts, pts[1:] + pts[:1], strict=True):
        ex, ey = qx - px, qy - py
        denom = dx * ey - dy * ex
        if abs(denom) < 1e-12:
            continue
        t = ((px - ox) * ey - (py - oy) * ex) / denom
        u = ((px - ox) * dy - (py - oy) * dx) / denom
        if t >= 0 and 0 <= u <= 1:
            best = min(best, t)
    return best


def _ray_hits(origin: tuple[float, float], heading: float, shapes: list[tuple[str, Any]], max_m: float) -> str | None:
    """The name of the first shape a 2-D ray hits within ``max_m``."""
    hits = [(_ray_distance(origin, heading, shape), name) for name, shape in shapes]
    d, name = min(hits)
    return name if d <= max_m else None


def test_office_corners_have_room_ahead() -> None:
    spec = load_world("office")
    walls = [("wall", wall_shape(w)) for w in spec.walls]
    points = spec.path.points
    for i, _turn in _heading_changes(points):
        a, b = points[i - 1], points[i]
        heading = math.atan2(b[1] - a[1], b[0] - a[0])
        assert _ray_hits(b, heading, walls, 0.7) is None, f"a wall is within 0.7 m ahead of corner point {i}"


def test_office_obstacles_stand_beside_the_tape() -> None:
    from drivers.sim.world import Shape2D

    spec = load_world("office")
    points = spec.path.points
    tape = [Shape2D((a, b)) for a, b in zip(points, points[1:], strict=False)]
    for ob in spec.obstacles:
        gap = min(shape_distance(obstacle_shape(ob), seg) for seg in tape)
        assert gap >= 0.6, f"{ob.name} is {gap:.2f} m from the tape centreline"


def test_corridor_legs_are_corridors_with_obstacles_against_the_walls() -> None:
    spec = load_world("corridor")
    assert len(spec.rooms) >= 3
    for room in spec.rooms:
        assert 1.5 <= min(room.size_m) <= 2.0, f"{room.name} is not corridor-wide: {room.size_m}"
    assert spec.path_length_m >= 11.0
    # the tape runs down the middle: as far from the walls on both sides
    for p in spec.path.points:
        room = next(r for r in spec.rooms if spec.room_at(*p) == r.name)
        x0, y0, x1, y1 = room.footprint
        narrow_x = (x1 - x0) < (y1 - y0)
        if narrow_x and y0 + 1.45 < p[1] < y1 - 1.45:
            assert p[0] == pytest.approx((x0 + x1) / 2, abs=0.01)
        elif not narrow_x and x0 + 1.45 < p[0] < x1 - 1.45:
            assert p[1] == pytest.approx((y0 + y1) / 2, abs=0.01)
    for ob in spec.obstacles:
        near_wall = min(shape_distance(obstacle_shape(ob), wall_shape(w)) for w in spec.walls)
        assert near_wall <= 0.05, f"{ob.name} stands {near_wall:.2f} m from the nearest wall"


def test_clutter_has_people_crossing_the_tape_and_a_lighting_drop() -> None:
    from drivers.sim.world import Shape2D

    spec = load_world("clutter")
    people = [o for o in spec.obstacles if o.moving]
    assert 2 <= len(people) <= 3
    points = spec.path.points
    tape = [Shape2D((a, b)) for a, b in zip(points, points[1:], strict=False)]
    for person in people:
        assert person.cls == "person" and person.shape == "cylinder"
        assert 0.3 <= (person.speed_m_s or 0) <= 0.6
        route = Shape2D(person.route[:2])
        assert min(shape_distance(route, seg) for seg in tape) <= 0, f"{person.name} does not cross the tape"
        # it crosses ahead of the robot, not behind the start
        assert distance_to_polyline(*spec.start.at, person.route[:2]) >= 1.0
        # its turning points leave a robot waiting on the tape out of its way
        for end in person.route:
            assert distance_to_polyline(*end, points) >= 0.89, f"{person.name} turns {end} near the tape"
    assert spec.light_level(0.0) == 1.0
    assert spec.light_level(23.0) == pytest.approx(0.4)
    assert spec.light_level(45.0) == pytest.approx(1.0)
    assert any(not o.moving for o in spec.obstacles)


def test_parse_does_not_change_its_input() -> None:
    data = base_world()
    before = copy.deepcopy(data)
    parse_world(data)
    assert data == before


def test_the_example_in_the_docs_is_a_valid_world() -> None:
    import tomllib

    doc = (Path(__file__).parent.parent / "docs" / "worlds.md").read_text()
    example = doc.split("## An example", 1)[1].split("```toml", 1)[1].split("```", 1)[0]
    spec = parse_world(tomllib.loads(example), "example.toml")
    assert spec.name == "two rooms"
    assert spec.obstacles[1].moving and spec.light_level(20.0) == pytest.approx(0.5)

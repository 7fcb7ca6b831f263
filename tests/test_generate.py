"""Procedurally generated worlds (drivers/sim/generate.py): valid, reproducible, varied, and
usable wherever a world name is (load_world, robot world generate, robot dataset --worlds)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.generate import (
    FILLET_M,
    expand_generated,
    fillet,
    generate_world_data,
    generated_world,
    longest_echo_gap,
    world_toml,
)
from drivers.sim.world import (
    ROOM_KINDS,
    Shape2D,
    WorldError,
    load_world,
    obstacle_shape,
    parse_world,
    shape_distance,
)

SEEDS = range(24)


@pytest.fixture(scope="module")
def worlds() -> dict[int, dict]:
    return {s: generate_world_data(s) for s in SEEDS}


def test_every_seed_gives_a_world_that_passes_the_loaders_checks(worlds: dict[int, dict]) -> None:
    for seed, data in worlds.items():
        spec = parse_world(data, file=f"generated:{seed}")
        assert spec.name == f"generated_{seed}"
        assert len(spec.rooms) >= 2 and len(spec.doors) >= 1
        assert all(r.kind in ROOM_KINDS for r in spec.rooms)
        # the robot starts on the tape's first point, facing along it; the goal is its last point
        (x0, y0), (x1, y1) = spec.path.points[:2]
        assert spec.start.at == spec.path.points[0] and spec.goal.at == spec.path.points[-1]
        assert math.radians(spec.start.yaw_deg) == pytest.approx(math.atan2(y1 - y0, x1 - x0), abs=1e-2)
        assert spec.path_length_m > 2.0
        # obstacles stand clear of the tape (the route stays drivable) and of each other
        tape = [Shape2D((a, b), 0.0) for a, b in zip(spec.path.points, spec.path.points[1:], strict=False)]
        shapes = [obstacle_shape(o) for o in spec.obstacles]
        assert shapes, f"generated:{seed} has no obstacles"
        for shape in shapes:
            assert min(shape_distance(shape, t) for t in tape) > 0.45
        for i, a in enumerate(shapes):
            assert all(shape_distance(a, b) > 0.2 for b in shapes[i + 1:])


def test_the_same_seed_gives_the_same_world_and_other_seeds_other_layouts(worlds: dict[int, dict]) -> None:
    assert generate_world_data(5) == worlds[5]
    layouts = {tuple(tuple(r["footprint"]) for r in d["rooms"]) for d in worlds.values()}
    assert len(layouts) == len(worlds)


def test_the_family_holds_every_room_kind_and_both_plans(worlds: dict[int, dict]) -> None:
    kinds = {r["kind"] for d in worlds.values() for r in d["rooms"]}
    assert kinds == set(ROOM_KINDS)
    classes = {o["class"] for d in worlds.values() for o in d["obstacles"]}
    assert {"box", "bin", "chair", "person"} <= classes
    corridor_plans = sum(any(r["kind"] == "corridor" for r in d["rooms"]) for d in worlds.values())
    assert 0 < corridor_plans < len(worlds)


def test_the_toml_text_loads_back_to_the_same_world(worlds: dict[int, dict], tmp_path: Path) -> None:
    data = worlds[3]
    assert tomllib.loads(world_toml(data)) == data
    path = tmp_path / "g3.toml"
    path.write_text(world_toml(data))
    from_file, by_name = load_world(path), load_world("generated:3")
    assert (from_file.rooms, from_file.doors, from_file.path, from_file.obstacles) == (
        by_name.rooms, by_name.doors, by_name.path, by_name.obstacles)


def test_bad_generated_names_name_the_value_and_what_is_allowed() -> None:
    with pytest.raises(WorldError, match="generated:x") as err:
        load_world("generated:x")
    assert "generated:N" in str(err.value)
    assert expand_generated("generated:2-4") == ["generated:2", "generated:3", "generated:4"]
    assert expand_generated("generated:4") is None
    with pytest.raises(WorldError, match="A <= B"):
        expand_generated("generated:4-2")
    with pytest.raises(WorldError):
        generated_world("office")


def test_a_generated_worlds_spec_name_leads_back_to_the_name_that_loads_it() -> None:
    from drivers.sim.generate import world_argument

    spec = load_world("generated:3")
    assert spec.name == "generated_3" and world_argument(spec.name) == "generated:3"
    assert world_argument("office") is None and world_argument("generated:3") is None


def test_fillet_rounds_a_corner_with_an_arc_tangent_to_both_legs() -> None:
    pts = fillet([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    assert pts[0] == [0.0, 0.0] and pts[-1] == [2.0, 2.0]
    arc = np.array(pts[1:-1])
    centre = np.array([2.0 - FILLET_M, FILLET_M])
    assert np.allclose(np.linalg.norm(arc - centre, axis=1), FILLET_M, atol=2e-3)
    assert arc[0] == pytest.approx([2.0 - FILLET_M, 0.0], abs=1e-3)
    assert arc[-1] == pytest.approx([2.0, FILLET_M], abs=1e-3)
    # short legs get a smaller radius (at most 0.45 of either leg)
    tight = np.array(fillet([[0.0, 0.0], [0.4, 0.0], [0.4, 2.0]])[1:-1])
    assert tight[0][0] == pytest.approx(0.4 - 0.18, abs=1e-3)


def _two_room_world(length: float) -> dict:
    return {
        "name": "long", "rooms": [
            {"name": "A", "kind": "corridor", "footprint": [0.0, 0.0, length, 1.6]},
            {"name": "B", "kind": "office", "footprint": [0.0, 1.6, 3.0, 4.6]}],
        "doors": [{"between": ["A", "B"], "at": [1.5, 1.6]}],
        "path": {"points": [[0.6, 0.8], [length - 0.6, 0.8]]},
        "start": {"at": [0.6, 0.8]}, "goal": {"at": [length - 0.6, 0.8]},
    }


def test_echo_gap_measures_the_tape_that_faces_nothing_within_sonar_range() -> None:
    assert longest_echo_gap(parse_world(_two_room_world(4.0))) == 0.0
    gap = longest_echo_gap(parse_world(_two_room_world(10.0)))
    # the end wall's near face is at 9.95 m: from 0.6 m to 9.95 - 3.9 m the sonar hears nothing
    assert gap == pytest.approx(9.95 - 3.9 - 0.6, abs=0.06)
    # a static obstacle ahead gives an echo
    data = _two_room_world(10.0)
    data["obstacles"] = [{"name": "pillar", "class": "pillar", "shape": "box", "size_m": [0.3, 0.3, 2.0], "at": [4.0, 0.8]}]
    assert longest_echo_gap(parse_world(data)) < gap


def test_dataset_worlds_flag_expands_bundled_and_generated_ranges() -> None:
    from drivers.sim.world import bundled_worlds
    from robot.commands.dataset import world_names
    from robot.errors import UsageError

    assert world_names("office,generated:0-2") == ["office", "generated:0", "generated:1", "generated:2"]
    assert world_names("bundled") == bundled_worlds()
    with pytest.raises(UsageError, match="generated:5-1"):
        world_names("generated:5-1")


def test_a_dataset_renders_from_generated_worlds(tmp_path: Path) -> None:
    from robot.learn.dataset import make_plan, open_dataset, write_dataset

    plan = make_plan(["generated:1", "generated:2", "office"], [0], 3, ["office"], [], 0.0)
    write_dataset(tmp_path / "d", plan)
    ds = open_dataset(tmp_path / "d")
    assert ds.splits["train"] == ["generated_1", "generated_2"]
    frames = list(ds.frames("train"))
    assert len(frames) == 6
    assert {f.place for f in frames} <= set(ROOM_KINDS)
    labels = frames[0].labels()
    assert labels.shape == (240, 320) and (labels == 1).any()      # floor in view


def test_robot_world_generate_writes_a_loadable_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from robot.cli import main

    out = tmp_path / "w.toml"
    assert main(["world", "generate", "--seed", "7", "--out", str(out), "--plot", str(tmp_path / "w.png")]) == 0
    assert load_world(out).name == "generated_7"
    assert (tmp_path / "w.png").stat().st_size > 1000
    assert main(["world", "generate", "--seed", "7"]) == 0
    assert tomllib.loads(capsys.readouterr().out)["name"] == "generated_7"


def test_the_family_does_not_change_silently() -> None:
    """Datasets name their worlds as generated:N: a change to the generator changes those
    datasets. Change this hash only with the generator, and say so in docs/datasets.md."""
    import hashlib

    text = "".join(world_toml(generate_world_data(s)) for s in range(4))
    assert hashlib.sha256(text.encode()).hexdigest() == "81d947220b2200cf9866248dad9bb4771817b11ddfd65f315a4c1ed0c22ced22"

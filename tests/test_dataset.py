"""robot dataset: the robot-dataset/1 format, labels against geometry, splits, determinism, errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.body import RobotBody
from drivers.sim.mjcf import LABELS
from drivers.sim.world import ROOM_KIND_PALETTES, ROOM_KINDS, TEXTURES, bundled_worlds, load_world
from robot.errors import UsageError
from robot.geometry import GroundPlane, PinholeCamera
from robot.learn.dataset import META_KEYS, RECORD_KEYS, index_hash, make_plan, open_dataset
from robot.learn.render import (
    OBSTACLE_CLASSES,
    Camera,
    EpisodeRenderer,
    augment_frame,
    episode_rng,
    nominal_camera,
    ray_footprint_point,
    variant_spec,
)
from tests.dataset_fixture import write_tiny_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data") / "tiny", frames_per_world=5)


def _ground(camera: dict) -> GroundPlane:
    pin = PinholeCamera(camera["width"], camera["height"], camera["fx"], camera["fy"], camera["cx"], camera["cy"])
    return GroundPlane(pin, camera["height_m"], camera["pitch_deg"], camera["x_m"])


def _to_robot(pose: tuple[float, float, float], x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    px, py, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return c * (x - px) + s * (y - py), -s * (x - px) + c * (y - py)


# ---------------------------------------------------------------------------------------
# the format


def test_dataset_json_and_records(tiny: Path) -> None:
    ds = open_dataset(tiny)
    meta = json.loads((tiny / "dataset.json").read_text())
    assert set(META_KEYS) <= set(meta)
    assert meta["format"] == "robot-dataset/1"
    assert meta["labels"] == LABELS
    assert meta["places"] == list(ROOM_KINDS)
    assert meta["obstacle_classes"] == list(OBSTACLE_CLASSES)
    cam = meta["camera"]
    assert (cam["width"], cam["height"]) == (320, 240)
    assert cam["fy"] == pytest.approx(120 / math.tan(math.radians(48.8) / 2), rel=1e-6)
    assert meta["hash"] == index_hash(tiny)
    assert meta["counts"] == {"train": 5, "val": 5, "test": 5}
    frames = list(ds.frames())
    assert len(frames) == 15 == ds.count()
    label_ids = set(LABELS.values())
    for f in frames:
        assert set(RECORD_KEYS) <= set(f.raw)
        assert f.place in ROOM_KINDS
        assert f.room.startswith(f.world + "/")
        rgb, labels = f.rgb(), f.labels()
        assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
        assert labels.shape == (240, 320) and labels.dtype == np.uint8
        assert set(np.unique(labels).tolist()) <= label_ids
        for ob in f.objects:
            assert ob["class"] in OBSTACLE_CLASSES
            assert 0.0 < ob["visible"] <= 1.0
    # every split on disk holds the frames of its worlds only
    assert {f.split for f in frames} == {"train", "val", "test"}


def test_labels_hold_floor_tape_and_walls(tiny: Path) -> None:
    labels = np.stack([f.labels() for f in open_dataset(tiny).frames()])
    counts = np.bincount(labels.ravel(), minlength=10)
    for name in ("floor", "tape", "wall"):
        assert counts[LABELS[name]] > 0, name
    assert counts[[LABELS[c] for c in OBSTACLE_CLASSES]].sum() > 0


def test_boxes_are_tight_around_their_class_pixels(tiny: Path) -> None:
    checked = 0
    for f in open_dataset(tiny).frames():
        labels = f.labels()
        for ob in f.objects:
            x0, y0, x1, y1 = ob["bbox"]
            assert 0 <= x0 < x1 <= 320 and 0 <= y0 < y1 <= 240
            mine = labels[y0:y1, x0:x1] == LABELS[ob["class"]]
            # the box is the visible part: its class's pixels reach all four edges
            assert mine[0].any() and mine[-1].any() and mine[:, 0].any() and mine[:, -1].any()
            assert mine.sum() >= ob["pixels"]
            checked += 1
    assert checked > 0


def test_floor_point_agrees_with_the_ground_plane(tiny: Path) -> None:
    """contact_px back-projected through the frame's camera lands on floor_m, and for boxes
    whose bottom is in view it sits on the box's bottom edge, under its centre."""
    checked = 0
    bottoms = []
    for f in open_dataset(tiny).frames():
        if f.geometric:
            continue
        ground = _ground(f.camera)
        for ob in f.objects:
            u, v = ob["contact_px"]
            x, y, below = ground.pixel_to_floor(np.array([u - 0.5]), np.array([v - 0.5]))
            assert below[0]
            assert math.hypot(x[0] - ob["floor_m"][0], y[0] - ob["floor_m"][1]) < 0.02
            if not ob["truncated"] and ob["visible"] > 0.0:
                x0, _, x1, y1 = ob["bbox"]
                assert u == pytest.approx((x0 + x1) / 2, abs=0.5)
                bottoms.append(v - y1)
            checked += 1
    assert checked > 0
    # occlusion can lift a box's bottom edge; most sit within 2 px of the contact point
    assert bottoms and np.median(np.abs(bottoms)) < 2.0


def test_rendered_tape_is_where_the_world_puts_it() -> None:
    """The camera model of the records matches MuJoCo's rendering: tape centreline points
    projected through the frame's camera land on tape pixels."""
    spec = load_world("office")
    hits = []
    with EpisodeRenderer(spec, RobotBody(), 5, augment_fraction=0.0) as ep:
        pts = np.array(ep.spec.path.points)
        dense = np.concatenate([a + (b - a) * np.linspace(0, 1, 25)[:, None] for a, b in zip(pts, pts[1:], strict=False)])
        for _ in range(12):
            frame = ep.render()
            cam = Camera(**frame.record["camera"])
            rx, ry = _to_robot(tuple(frame.record["pose"]), dense[:, 0], dense[:, 1])
            u, v, depth = cam.project(rx, ry, np.zeros_like(rx))
            ok = (depth > 0.1) & (depth < 1.2) & (u >= 2) & (u < 318) & (v >= 2) & (v < 238)
            if ok.any():
                hits.append(frame.labels[v[ok].astype(int), u[ok].astype(int)] == LABELS["tape"])
    assert hits
    assert np.concatenate(hits).mean() > 0.97


def test_ray_footprint_point() -> None:
    from drivers.sim.world import Shape2D, rect_shape

    ray = (0.0, 0.0, 1.0, 0.0)
    assert ray_footprint_point(rect_shape(2.0, 0.0, 0.25, 0.5), ray) == pytest.approx((1.75, 0.0))
    assert ray_footprint_point(Shape2D(((3.0, 0.0),), 0.5), ray) == pytest.approx((2.5, 0.0))
    # a disc beside the ray: its point nearest the ray
    assert ray_footprint_point(Shape2D(((2.0, 1.0),), 0.5), ray) == pytest.approx((2.0, 0.5))


# ---------------------------------------------------------------------------------------
# randomisation and augmentation


def test_variant_draws_room_looks_from_the_kind_palette() -> None:
    spec = load_world("office")
    variant = variant_spec(spec, episode_rng("office", 3))
    assert len(variant.obstacles) > len(spec.obstacles)
    for room, original in zip(variant.rooms, spec.rooms, strict=True):
        palette = ROOM_KIND_PALETTES[original.kind]  # type: ignore[index]
        assert room.wall_texture.split("@")[0] in palette.walls
        assert room.floor_texture.split("@")[0] in palette.floors
        assert palette.wall_height_m[0] <= room.wall_height_m <= palette.wall_height_m[1]
    assert all(not o.moving for o in variant.obstacles)
    # the floor palettes of different kinds do not overlap, and every preset exists
    floors = [f for p in ROOM_KIND_PALETTES.values() for f in p.floors]
    assert len(floors) == len(set(floors))
    assert all(t in TEXTURES for p in ROOM_KIND_PALETTES.values() for t in (*p.walls, *p.floors))


def test_fixed_looks_keep_the_building_and_change_the_visit() -> None:
    spec = load_world("office")
    a = variant_spec(spec, episode_rng("office", 1), keep_looks=True)
    b = variant_spec(spec, episode_rng("office", 2), keep_looks=True)
    # the rooms and the file's own obstacles look as the world file says, on every visit
    assert a.rooms == b.rooms == spec.rooms
    for variant in (a, b):
        own = {o.name: o for o in variant.obstacles}
        assert all(own[o.name].colour == o.colour for o in spec.obstacles)
    # the clutter does not: other extra obstacles on another visit
    extras = [sorted((o.name, o.at) for o in v.obstacles if o.name.startswith("extra")) for v in (a, b)]
    assert extras[0] and extras[1] and extras[0] != extras[1]


def test_every_bundled_world_has_kinds_and_at_least_eight_worlds() -> None:
    names = bundled_worlds()
    assert len(names) >= 8
    kinds = set()
    for name in names:
        spec = load_world(name)
        assert all(r.kind in ROOM_KINDS for r in spec.rooms), name
        kinds |= {r.kind for r in spec.rooms}
    assert kinds == set(ROOM_KINDS)


def test_geometric_augmentation_moves_boxes_with_the_image() -> None:
    rng = np.random.default_rng(0)
    labels = np.full((240, 320), LABELS["floor"], np.uint8)
    instances = np.zeros((240, 320), np.uint8)
    labels[100:140, 150:190] = LABELS["box"]
    instances[100:140, 150:190] = 1
    rgb = np.zeros((240, 320, 3), np.uint8)
    objects = [{"class": "box", "bbox": [150, 100, 190, 140], "contact_px": [170.0, 140.0], "floor_m": [1.0, 0.0],
                "visible": 1.0, "truncated": False, "pixels": 1600}]
    for _ in range(40):
        _, out_labels, out_objects, record = augment_frame(rgb, labels, instances, objects, rng, 1.0)
        if not record["geometric"]:
            assert out_objects == objects
            continue
        (ob,) = out_objects
        x0, y0, x1, y1 = ob["bbox"]
        box = out_labels[y0:y1, x0:x1] == LABELS["box"]
        assert box[0].any() and box[-1].any() and box[:, 0].any() and box[:, -1].any()
        assert (out_labels == LABELS["box"]).sum() == pytest.approx(1600, rel=0.05)
        # the contact point moved with the box's bottom edge
        assert ob["contact_px"][1] == pytest.approx(y1, abs=3.0)
        assert x0 - 3 <= ob["contact_px"][0] <= x1 + 3
        assert ob["floor_m"] == [1.0, 0.0]
        return
    raise AssertionError("40 draws at fraction 1.0 gave no rotation or translation")


def test_augment_records_say_what_was_applied(tiny: Path) -> None:
    for f in open_dataset(tiny).frames():
        a = f.augment
        assert set(a) == {"gamma", "log", "blur_sigma_px", "rotate_deg", "translate_px", "geometric"}
        assert a["geometric"] == (a["rotate_deg"] != 0.0 or a["translate_px"] != [0.0, 0.0])
        assert a["gamma"] is None or 0.6 <= a["gamma"] <= 1.6
        assert 0.0 <= f.raw["sensor"]["noise_sigma"] <= 4.0
        assert 0.35 <= f.lighting["level"] <= 1.5
        assert abs(f.camera["pitch_deg"] - 20.0) <= 2.0 and abs(f.camera["height_m"] - 0.12) <= 0.01


# ---------------------------------------------------------------------------------------
# splits and determinism


def test_splits_never_share_worlds(tiny: Path) -> None:
    ds = open_dataset(tiny)
    splits = ds.splits
    assert splits == {"train": ["office"], "val": ["corridor"], "test": ["clutter"]}
    for f in ds.frames():
        assert f.world in splits[f.split]
    worlds = bundled_worlds()
    plan = make_plan(worlds, [0, 1], 10, None, None)
    sets = [set(plan.splits[s]) for s in ("train", "val", "test")]
    assert sets[0] & sets[1] == sets[0] & sets[2] == sets[1] & sets[2] == set()
    assert set().union(*sets) == set(worlds)
    assert plan.splits["test"] == ["office_c", "atrium"]
    kinds = {s: {r.kind for w in plan.splits[s] for r in load_world(w).rooms} for s in ("train", "test")}
    assert kinds["train"] == kinds["test"] == set(ROOM_KINDS)


def test_val_seeds_hold_out_randomisations_of_the_training_worlds(tmp_path: Path) -> None:
    from robot.learn.dataset import write_dataset

    plan = make_plan(["office", "corridor", "clutter"], [0, 1], 4, ["clutter"], [], 0.0, val_seeds=[1])
    assert plan.split_of("office", 0) == "train" and plan.split_of("office", 1) == "val"
    assert plan.split_of("corridor", 1) == "val" and plan.split_of("clutter", 1) == "test"
    write_dataset(tmp_path / "d", plan)
    ds = open_dataset(tmp_path / "d")
    assert [p.name for p in ds.episodes("train")] == ["corridor-s0", "office-s0"]
    assert [p.name for p in ds.episodes("val")] == ["corridor-s1", "office-s1"]
    assert [p.name for p in ds.episodes("test")] == ["clutter-s0", "clutter-s1"]
    assert ds.meta["generator"]["val_seeds"] == [1]
    # the test world stays out of training and validation whatever the seed
    assert {f.world for f in ds.frames("train")} | {f.world for f in ds.frames("val")} == {"office", "corridor"}


def test_test_seeds_hold_out_later_visits_of_the_training_buildings(tmp_path: Path) -> None:
    from robot.learn.dataset import write_dataset

    plan = make_plan(["office"], [0, 1, 2], 3, [], [], 0.0, val_seeds=[1], test_seeds=[2], looks="fixed")
    assert [plan.split_of("office", s) for s in (0, 1, 2)] == ["train", "val", "test"]
    write_dataset(tmp_path / "d", plan)
    ds = open_dataset(tmp_path / "d")
    assert {s: [p.name for p in ds.episodes(s)] for s in ("train", "val", "test")} == {
        "train": ["office-s0"], "val": ["office-s1"], "test": ["office-s2"]}
    assert ds.meta["generator"]["test_seeds"] == [2] and ds.meta["generator"]["looks"] == "fixed"
    # every room of the building is a room of the file, whatever the split
    rooms = {f"office/{r.name}" for r in load_world("office").rooms}
    assert {f.room for f in ds.frames()} <= rooms


def test_same_seed_same_frames_other_seed_other_frames() -> None:
    spec = load_world("corridor")

    def take(seed: int) -> list:
        with EpisodeRenderer(spec, RobotBody(), seed) as ep:
            return [ep.render() for _ in range(3)]

    a, b, c = take(4), take(4), take(5)
    for fa, fb in zip(a, b, strict=True):
        assert fa.record == fb.record
        assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.labels, fb.labels)
    assert [f.record["pose"] for f in a] != [f.record["pose"] for f in c]


def test_episodes_in_one_gl_surface_render_what_each_renders_alone() -> None:
    """``robot dataset`` keeps one GL context for all its episodes: the frames are the very
    same pixels as with a context per episode, and closing an episode leaves the surface open."""
    from drivers.sim.engine import RenderError, open_gl_surface

    body = RobotBody()
    episodes = [(load_world("corridor"), 4), (load_world("office"), 1)]

    def take(surface=None) -> list:
        frames = []
        for spec, seed in episodes:
            with EpisodeRenderer(spec, body, seed, surface=surface) as ep:
                frames += [ep.render() for _ in range(2)]
        return frames

    alone = take()
    with open_gl_surface(body.camera_width_px, body.camera_height_px) as surface:
        shared = take(surface)
        assert not surface.closed
    assert surface.closed
    for fa, fb in zip(alone, shared, strict=True):
        assert fa.record == fb.record
        assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.labels, fb.labels)
    with pytest.raises(RenderError, match="closed"):
        surface.make_current()


def test_nominal_camera_is_what_mujoco_renders() -> None:
    """Square pixels from the model's vertical field of view, principal point centred."""
    from drivers.sim.engine import SimWorld
    from drivers.sim.mjcf import CAMERA

    body = RobotBody()
    cam = nominal_camera(body)
    with SimWorld(load_world("office"), body, render=False) as sim:
        fovy = float(sim.model.camera(CAMERA).fovy[0])
    assert (cam.cx, cam.cy, cam.width, cam.height) == (160.0, 120.0, 320, 240)
    assert cam.fx == cam.fy == pytest.approx(120 / math.tan(math.radians(fovy) / 2))
    assert (cam.height_m, cam.pitch_deg, cam.x_m) == (body.camera_height_m, body.camera_pitch_deg, body.camera_x_m)


# ---------------------------------------------------------------------------------------
# errors


def _main(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> int:
    import robot.commands
    from robot.cli import main

    if "dataset" not in robot.commands.MODULES:
        monkeypatch.setattr(robot.commands, "MODULES", (*robot.commands.MODULES, "dataset"))
    return main(argv)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--worlds", "office,nowhere"], "`--worlds`: nowhere: "),
        (["--worlds", "office,office"], "names a world twice"),
        (["--seeds", "a,b"], "`--seeds` must be"),
        (["--seeds", "3-1"], "`--seeds` must be"),
        (["--frames-per-world", "0"], "`--frames-per-world` must be in [1, 1000000]; got 0"),
        (["--split-test", "office,attic"], "`--split-test`: 'attic' is not one of the --worlds"),
        (["--worlds", "office,corridor", "--split-test", "office", "--split-val", "office"], "share office"),
        (["--worlds", "office", "--split-test", "office"], "leave no world to train on"),
        (["--augment", "1.5"], "`--augment` must be a fraction in [0, 1]; got 1.5"),
        (["--worlds", "office,,corridor"], "without empty entries"),
        (["--seeds", "0,1", "--val-seeds", "2"], "`--val-seeds`: 2 is not one of the --seeds (0,1)"),
        (["--seeds", "0,1", "--val-seeds", "0-1"], "`--val-seeds`/`--test-seeds` take every seed"),
        (["--val-seeds", "x"], "`--val-seeds` must be"),
        (["--seeds", "0-2", "--val-seeds", "1", "--test-seeds", "1"], "`--val-seeds` and `--test-seeds` share 1"),
        (["--seeds", "0-2", "--val-seeds", "1", "--test-seeds", "0,2"], "take every seed"),
        (["--seeds", "0,1", "--test-seeds", "5"], "`--test-seeds`: 5 is not one of the --seeds (0,1)"),
        (["--looks", "random"], "argument --looks: invalid choice: 'random'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv: list[str], needle: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert _main(["dataset", "--out", str(tmp_path / "d"), *argv], monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("robot: error: ")
    assert needle in err
    assert not (tmp_path / "d").exists()


def test_out_folder_that_is_not_empty(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    assert _main(["dataset", "--out", str(tmp_path), "--worlds", "office,corridor"], monkeypatch) == 2
    assert "is not empty" in capsys.readouterr().err
    assert _main(["dataset", "--out", str(tmp_path), "--worlds", "office,corridor", "--overwrite"], monkeypatch) == 2
    assert "not a dataset" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_a_world_without_room_kinds_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    from drivers.sim.world import WORLDS_DIR

    source = (WORLDS_DIR / "office.toml").read_text()
    world = tmp_path / "plain.toml"
    world.write_text("\n".join(line for line in source.splitlines() if not line.startswith("kind = ")))
    out = tmp_path / "out"
    assert _main(["dataset", "--out", str(out), "--worlds", f"{world},corridor", "--split-test", "corridor",
                  "--split-val", "", "--frames-per-world", "1"], monkeypatch) == 2
    err = capsys.readouterr().err
    assert "`rooms[0].kind` is missing for room 'Room 1'" in err and err.count("\n") == 1


def test_a_folder_that_is_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="no such dataset folder"):
        open_dataset(tmp_path / "missing")
    with pytest.raises(UsageError, match="has no dataset.json"):
        open_dataset(tmp_path)
    (tmp_path / "dataset.json").write_text("{not json")
    with pytest.raises(UsageError, match="not valid JSON"):
        open_dataset(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps({"format": "coco"}))
    with pytest.raises(UsageError, match="`format` must be 'robot-dataset/1'; got 'coco'") as info:
        open_dataset(tmp_path)
    assert "\n" not in str(info.value)


def test_command_writes_a_dataset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d"
    argv = ["dataset", "--out", str(out), "--worlds", "office,corridor", "--split-test", "corridor", "--split-val", "",
            "--frames-per-world", "2", "--seeds", "7", "--json"]
    assert _main(argv, monkeypatch) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 4 and summary["counts"] == {"train": 2, "val": 0, "test": 2}
    ds = open_dataset(out)
    assert ds.splits == {"train": ["office"], "val": [], "test": ["corridor"]}
    assert sorted(p.name for p in (out / "train").iterdir()) == ["office-s7"]
    # --overwrite replaces a dataset, and the same arguments render the same index
    first = ds.meta["hash"]
    assert _main([*argv, "--overwrite"], monkeypatch) == 0
    assert open_dataset(out).meta["hash"] == first


def test_an_obstacle_drawn_in_parts_is_one_object() -> None:
    """Chairs (legs, seat, backrest) and people (legs, body, head) are several geoms: each
    frame has one record per obstacle, its box and pixel count over all of its parts."""
    spec = load_world("atrium")
    multi = 0
    with EpisodeRenderer(spec, RobotBody(), 3, augment_fraction=0.0) as ep:
        for _ in range(40):
            frame = ep.render()
            names = [ob["name"] for ob in frame.record["objects"]]
            assert len(names) == len(set(names)), names
            for cls in ("chair", "person"):
                mine = [ob for ob in frame.record["objects"] if ob["class"] == cls]
                if len(mine) != 1:
                    continue
                (ob,) = mine
                x0, y0, x1, y1 = ob["bbox"]
                # the only object of its class: every pixel of that class is its own
                assert ob["pixels"] == int((frame.labels == LABELS[cls]).sum())
                assert (frame.labels[y0:y1, x0:x1] == LABELS[cls]).sum() == ob["pixels"]
                multi += 1
    assert multi >= 3

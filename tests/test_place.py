"""robot train place / robot eval place / the runtime place classifier, on tiny synthetic data.

The fixture dataset (robot-dataset/1, written here) is easy on purpose: each room kind has its
own wall colour, frames vary in light level and noise. The tests check the plumbing (export,
parity, card, eval, class folders, the runtime wrapper) and that training learns something;
not the accuracy targets, which are measured on rendered worlds (docs/models.md).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from robot.errors import UsageError
from robot.inference import ModelError, OnnxModel, read_card
from robot.perception.place import PlaceEstimate, RoomFilter
from robot.state import Frame
from tests.session_double import CountingSession

PLACES = ("corridor", "office")
OBSTACLES = ("box", "bin")
LABELS = {"background": 0, "floor": 1, "tape": 2, "wall": 3, "robot": 4, "box": 5, "bin": 6}
WALL = {"corridor": (60, 90, 200), "office": (200, 120, 50)}
SIZE = (80, 60)


def write_fixture_dataset(root: Path, frames: dict[str, int] | None = None, seed: int = 0,
                          worlds: dict[str, list[str]] | None = None) -> Path:
    """A robot-dataset/1 folder: walls coloured by room kind, a floor, red boxes and blue bins.
    ``worlds``: each split's worlds (default: four worlds, one test world never trained on)."""
    frames = frames or {"train": 24, "val": 8, "test": 12}
    rng = np.random.default_rng(seed)
    worlds = worlds or {"train": ["w_a", "w_b"], "val": ["w_c"], "test": ["w_d"]}
    index_texts = []
    for split, count in frames.items():
        for world in worlds[split]:
            folder = root / split / f"{world}-s0"
            (folder / "rgb").mkdir(parents=True)
            (folder / "labels").mkdir()
            lines = []
            for k in range(count // len(worlds[split])):
                place = PLACES[k % 2]
                w, h = SIZE
                labels = np.full((h, w), LABELS["wall"], np.uint8)
                labels[h // 2 :] = LABELS["floor"]
                rgb = np.zeros((h, w, 3), np.float32)
                rgb[: h // 2] = WALL[place]
                rgb[h // 2 :] = (120, 120, 120)
                objects = []
                for _ in range(int(rng.integers(1, 3))):
                    cls = OBSTACLES[int(rng.integers(0, 2))]
                    side = int(rng.integers(10, 20))
                    x0, y0 = int(rng.integers(0, w - side)), int(rng.integers(h // 3, h - side))
                    x1, y1 = x0 + side, y0 + side
                    if cls == "box":
                        rgb[y0:y1, x0:x1] = (220, 40, 40)
                        labels[y0:y1, x0:x1] = LABELS["box"]
                    else:
                        mask = np.zeros((h, w), np.uint8)
                        cv2.circle(mask, ((x0 + x1) // 2, (y0 + y1) // 2), side // 2, 1, -1)
                        rgb[mask > 0] = (40, 60, 230)
                        labels[mask > 0] = LABELS["bin"]
                    objects.append({"class": cls, "bbox": [x0, y0, x1, y1], "contact_px": [(x0 + x1) / 2, y1],
                                    "floor_m": [1.0, 0.0], "visible": 1.0})  # fmt: skip
                level = float(rng.choice([0.5, 1.0, 1.5]))
                image = np.clip(rgb * level + rng.normal(0, 8, rgb.shape), 0, 255).astype(np.uint8)
                name = f"{k:06d}"
                cv2.imwrite(str(folder / "rgb" / f"{name}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
                cv2.imwrite(str(folder / "labels" / f"{name}.png"), labels)
                lines.append(json.dumps({
                    "frame": name, "t": k / 10, "world": world, "room": f"{world}/{place}", "place": place,
                    "pose": [0.0, 0.0, 0.0], "camera": {"height_m": 0.12, "pitch_deg": 20.0},
                    "lighting": {"level": level}, "augment": {}, "objects": objects,
                }))  # fmt: skip
            text = "\n".join(lines) + "\n"
            (folder / "index.jsonl").write_text(text)
            index_texts.append(text)
    meta = {
        "format": "robot-dataset/1",
        "camera": {"width": SIZE[0], "height": SIZE[1]},
        "labels": LABELS,
        "obstacle_classes": list(OBSTACLES),
        "places": list(PLACES),
        "splits": worlds,
        "generator": {"fixture": True},
        "hash": str(abs(hash("".join(index_texts)))),
    }
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


def write_class_folders(root: Path, per_class: int = 10, seed: int = 1) -> Path:
    """One folder per class of JPEGs: bluish and orange pictures of two sizes."""
    rng = np.random.default_rng(seed)
    for place in PLACES:
        (root / place).mkdir(parents=True)
        for k in range(per_class):
            h, w = (64, 64) if k % 2 else (48, 80)
            image = np.clip(np.asarray(WALL[place], np.float32) * rng.uniform(0.6, 1.4) + rng.normal(0, 10, (h, w, 3)), 0, 255)
            cv2.imwrite(str(root / place / f"{k:03d}.jpg"), cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_RGB2BGR))
    (root / "notes.txt").write_text("not an image: ignored\n")
    return root


def train_args(model: str, data: Path, out: Path, *extra: str) -> argparse.Namespace:
    """The arguments `robot train MODEL` would pass."""
    import importlib

    from robot.commands import train as train_cmd

    parser = argparse.ArgumentParser()
    train_cmd._common(parser, model)
    importlib.import_module(f"robot.learn.{model}").add_arguments(parser)
    args = parser.parse_args(["--data", str(data), "--out", str(out), "--threads", "1", *extra])
    args.model = model
    return args


def eval_args(data: Path | None, model: Path) -> argparse.Namespace:
    return argparse.Namespace(data=data, model=model, json=True)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    from robot.learn import place

    root = tmp_path_factory.mktemp("place")
    data = write_fixture_dataset(root / "data")
    out = root / "place.onnx"
    metrics = place.train(train_args("place", data, out, "--epochs", "6", "--batch-size", "8"))
    return data, out, metrics


def test_training_writes_a_checked_model_and_its_card(trained: tuple[Path, Path, dict]) -> None:
    data, out, metrics = trained
    card = read_card(out)
    assert card.task == "place" and card.classes == PLACES
    # the defaults: the committed model's input and normalisation
    assert card.inputs[0].shape == ("batch", 3, 36, 48) and card.outputs[0].shape == ("batch", 2)
    assert card.preprocess["size"] == [48, 36] and card.preprocess["channels"] == "rgb"
    assert card.preprocess["normalise"] == "image"
    assert card.training["onnx_parity_max_abs"] <= 1e-4
    assert card.training["optimizer"] == "Adam" and card.training["lr"] == 5e-4
    assert card.dataset["format"] == "robot-dataset/1" and card.dataset["frames"] == {"train": 24, "val": 8, "test": 12}
    assert card.latency_ms["threads_1"]["median"] > 0 and card.latency_ms["pi4_factor"] == 10.0
    assert card.parameters > 1_000_000
    assert card.metrics == metrics and metrics["split"] == "test" and metrics["frames"] == 12
    history = card.training["history"]
    assert history[-1]["loss"] < history[0]["loss"]
    # easy data: far above chance (0.5) on the held-out world
    assert metrics["accuracy"] >= 0.9
    assert set(metrics["per_class"]) == set(PLACES)
    assert set(metrics["per_lighting"]) <= {"dim", "nominal", "bright"}
    assert sum(r["frames"] for r in metrics["per_lighting"].values()) == 12


def test_eval_reproduces_the_cards_test_figures(trained: tuple[Path, Path, dict]) -> None:
    from robot.eval import place

    data, out, metrics = trained
    result = place.evaluate(eval_args(data, out))
    assert result["split"] == "test"
    for key in ("accuracy", "per_class", "per_lighting", "confusion", "frames"):
        assert result[key] == metrics[key]
    matrix = np.asarray(result["confusion"]["rows_true_cols_predicted"])
    assert matrix.sum() == 12 and np.trace(matrix) / 12 == pytest.approx(result["accuracy"])
    text = place.format_result(result)
    assert "corridor" in text and "accuracy" in text and "lighting" in text
    json.dumps(result)


def test_eval_without_data_uses_the_cards_dataset(trained: tuple[Path, Path, dict]) -> None:
    from robot.eval import place

    data, out, metrics = trained
    assert place.evaluate(eval_args(None, out))["accuracy"] == metrics["accuracy"]


def test_runtime_classifier_runs_frames_in_bgr_like_the_trainer(trained: tuple[Path, Path, dict]) -> None:
    from robot.learn.folders import read_rgb
    from robot.perception.place import PlaceClassifier

    data, out, _ = trained
    classifier = PlaceClassifier(OnnxModel(out))
    rgb = read_rgb(next((data / "test").glob("*/rgb/*.png")))
    frame = Frame(t=3.5, seq=7, bgr=np.ascontiguousarray(rgb[:, :, ::-1]), gray=cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    estimate = classifier.classify(frame)
    expected = classifier.probabilities([rgb])[0]
    assert estimate.t == 3.5 and estimate.place == PLACES[int(np.argmax(expected))]
    assert estimate.probabilities == pytest.approx(tuple(expected), abs=1e-6)
    assert sum(estimate.probabilities) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(AttributeError):
        estimate.place = "office"  # type: ignore[misc]


def test_a_band_model_trains_evaluates_and_runs_on_its_rows_only(tmp_path: Path) -> None:
    from robot.eval import place as place_eval
    from robot.learn import place
    from robot.perception.place import PlaceClassifier

    # the fixture's walls (the upper half) tell the kinds apart; a model of the upper quarter
    # only, which is one colour: normalised by the training set's statistics, since an image's
    # own would take that colour out
    data = write_fixture_dataset(tmp_path / "data")
    out = tmp_path / "band.onnx"
    metrics = place.train(train_args("place", data, out, "--rows", "0:0.25", "--size", "32x16", "--epochs", "6",
                                     "--batch-size", "8", "--normalise", "dataset"))
    card = read_card(out)
    assert card.preprocess["rows"] == [0.0, 0.25] and card.inputs[0].shape == ("batch", 3, 16, 32)
    assert metrics["accuracy"] >= 0.9
    result = place_eval.evaluate(eval_args(data, out))
    assert result["accuracy"] == metrics["accuracy"] and result["confusion"] == metrics["confusion"]
    # at run time the frame is cut the same way: the other three quarters do not count
    classifier = PlaceClassifier(OnnxModel(out))
    h, w = SIZE[1], SIZE[0]
    for upper, lower in (("corridor", "office"), ("office", "corridor")):
        rgb = np.zeros((h, w, 3), np.uint8)
        rgb[: h // 4], rgb[h // 4 :] = WALL[upper], WALL[lower]
        frame = Frame(t=1.0, seq=1, bgr=np.ascontiguousarray(rgb[:, :, ::-1]), gray=cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        assert classifier.classify(frame).place == upper


def test_place_input_cuts_the_cards_rows_before_shrinking() -> None:
    from robot.perception.place import place_input

    image = np.zeros((240, 320, 3), np.uint8)
    image[:120] = (200, 0, 0)
    image[120:] = (0, 0, 200)
    pre = {"size": [64, 24], "scale": 1 / 255, "mean": [0, 0, 0], "std": [1, 1, 1], "rows": [0.5, 1.0]}
    x = place_input(image, pre)
    assert x.shape == (1, 3, 24, 64)
    assert np.allclose(x[0, 0], 0) and np.allclose(x[0, 2], 200 / 255)
    whole = place_input(image, {**pre, "rows": [0.0, 1.0]})
    assert whole[0, 0, :10].mean() == pytest.approx(200 / 255) and whole[0, 2, -10:].mean() == pytest.approx(200 / 255)
    assert np.array_equal(place_input(image, {k: v for k, v in pre.items() if k != "rows"}), whole)


def test_a_card_with_bad_rows_is_refused_naming_the_file(trained: tuple[Path, Path, dict], tmp_path: Path) -> None:
    from robot.perception.place import PlaceClassifier

    _, out, _ = trained
    copy = tmp_path / "rows.onnx"
    copy.write_bytes(out.read_bytes())
    card = json.loads(out.with_suffix(".json").read_text())
    card["preprocess"]["rows"] = [0.6, 0.4]
    copy.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"rows\.onnx: preprocess\.rows must be \[top, bottom\].*got \[0\.6, 0\.4\]"):
        PlaceClassifier(OnnxModel(copy))


def test_a_model_of_another_task_is_refused(trained: tuple[Path, Path, dict], tmp_path: Path) -> None:
    from robot.perception.place import PlaceClassifier

    _, out, _ = trained
    copy = tmp_path / "other.onnx"
    copy.write_bytes(out.read_bytes())
    card = json.loads(out.with_suffix(".json").read_text())
    card["task"] = "segment"
    copy.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match="not a place model"):
        PlaceClassifier(OnnxModel(copy))


def test_class_folders_train_on_part_and_eval_scores_the_held_out_part(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from robot.eval import place as place_eval
    from robot.learn import folders, place

    data = write_class_folders(tmp_path / "rooms")
    out = tmp_path / "real" / "place.onnx"
    # no --epochs: 16 training images at batch 8 are 2 steps an epoch, so 20 steps take 10 epochs
    monkeypatch.setattr(folders, "MIN_STEPS", 20)
    metrics = place.train(train_args("place", data, out, "--batch-size", "8", "--holdout", "0.2", "--size", "32x32",
                                     "--geometric"))
    card = read_card(out)
    assert card.training["epochs"] == 10 and len(card.training["history"]) == 10
    assert "rotation" in card.training["augment"] and "flip" in card.training["augment"]
    assert card.dataset["format"] == "class-folders" and card.dataset["images"] == {"corridor": 10, "office": 10}
    assert card.dataset["frames"] == {"train": 16, "held-out": 4}
    assert card.inputs[0].shape == ("batch", 3, 32, 32)
    assert metrics["split"] == "held-out" and metrics["frames"] == 4
    result = place_eval.evaluate(eval_args(data, out))
    assert result["split"] == "held-out" and result["accuracy"] == metrics["accuracy"]
    # another folder of the same classes: every image is scored
    other = write_class_folders(tmp_path / "more", per_class=3, seed=5)
    every = place_eval.evaluate(eval_args(other, out))
    assert every["split"] == "all" and every["frames"] == 6


def test_random_affine_is_seeded_and_moves_the_image_by_its_shift_and_zoom() -> None:
    import torch

    from robot.learn.common import random_affine

    x = torch.rand(6, 3, 36, 48)
    assert torch.allclose(random_affine(torch, x, torch.Generator().manual_seed(0), degrees=0, shift=0, zoom=0), x,
                          atol=1e-5)
    a, b = (random_affine(torch, x, torch.Generator().manual_seed(4)) for _ in range(2))
    assert torch.equal(a, b) and not torch.allclose(a, x, atol=0.05)
    # a bright column at x = 24 of 48 (0.5 px right of the centre): a shift of up to 8 % of the
    # width is up to 3.84 px of the source, magnified by the zoom (up to 1.15) to 4.42 px, and
    # the zoom moves the column 0.075 px more
    bar = torch.zeros(64, 1, 36, 48)
    bar[..., 24] = 1.0
    moved = random_affine(torch, bar, torch.Generator().manual_seed(1), degrees=0).mean(dim=(1, 2))
    columns = (moved * torch.arange(48.0)).sum(dim=1) / moved.sum(dim=1)
    assert (columns - 24.0).abs().max() <= 4.42 + 0.075 + 0.05 and (columns - 24.0).abs().max() > 2.0
    # a rotation is one in pixels: a square stays a square (same area) on a 4:3 image
    square = torch.zeros(1, 1, 36, 48)
    square[..., 14:22, 20:28] = 1.0
    turned = random_affine(torch, square, torch.Generator().manual_seed(1), degrees=90, shift=0, zoom=0)
    assert abs(float(turned.sum()) - 64.0) < 8.0


def test_stratified_split_is_seeded_disjoint_and_per_class() -> None:
    from robot.learn.folders import stratified_split

    labels = np.repeat([0, 1, 2], [10, 5, 1])
    kept, held = stratified_split(labels, 0.2, seed=3)
    assert set(kept).isdisjoint(held) and len(kept) + len(held) == 16
    assert [int(np.sum(labels[held] == c)) for c in (0, 1, 2)] == [2, 1, 0]
    again = stratified_split(labels, 0.2, seed=3)
    assert np.array_equal(again[1], held)
    assert not np.array_equal(stratified_split(labels, 0.2, seed=4)[1], held)
    with pytest.raises(UsageError, match="--holdout"):
        stratified_split(labels, 1.0, seed=0)


def test_bad_data_folders_are_usage_errors(tmp_path: Path) -> None:
    from robot.learn.place import load_place_data

    (tmp_path / "empty").mkdir()
    with pytest.raises(UsageError, match="one folder per class"):
        load_place_data(tmp_path / "empty", (32, 24), holdout=0.2, seed=0)
    data = write_fixture_dataset(tmp_path / "data", {"train": 4, "val": 2, "test": 2})
    meta = json.loads((data / "dataset.json").read_text())
    meta["places"] = ["corridor", "kitchen"]
    (data / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(UsageError, match=r"place 'office' is not one of \['corridor', 'kitchen'\]"):
        load_place_data(data, (32, 24), holdout=0.2, seed=0)
    meta["format"] = "something/2"
    (data / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(UsageError, match="dataset.json: `format` must be 'robot-dataset/1'"):
        load_place_data(data, (32, 24), holdout=0.2, seed=0)


def test_room_classes_tell_one_buildings_rooms_apart(tmp_path: Path) -> None:
    """--classes room: the classes are the rooms (world/room) of the training frames, the card
    says so, and eval labels the test frames the same way."""
    from robot.eval.place import evaluate
    from robot.learn import place

    building = {"train": ["w_a"], "val": ["w_a"], "test": ["w_a"]}
    data = write_fixture_dataset(tmp_path / "data", worlds=building)
    out = tmp_path / "rooms.onnx"
    metrics = place.train(train_args("place", data, out, "--classes", "room", "--epochs", "6", "--batch-size", "8"))
    card = read_card(out)
    assert card.classes == ("w_a/corridor", "w_a/office")
    assert card.dataset["classes_from"] == "room"
    assert metrics["accuracy"] >= 0.9
    assert set(metrics["per_class"]) == {"w_a/corridor", "w_a/office"}
    again = evaluate(eval_args(data, out))
    assert again["accuracy"] == metrics["accuracy"] and again["per_class"] == metrics["per_class"]
    # a test room the training frames never showed is named, not guessed
    other = write_fixture_dataset(tmp_path / "other", worlds={"train": ["w_a"], "val": ["w_a"], "test": ["w_z"]})
    with pytest.raises(UsageError, match=r"room 'w_z/corridor' is not one of \['w_a/corridor', 'w_a/office'\]"):
        place.load_place_data(other, (32, 24), holdout=0.2, seed=0, key="room")
    folders = write_class_folders(tmp_path / "folders")
    with pytest.raises(UsageError, match="`--classes room` is for rendered datasets"):
        place.load_place_data(folders, (32, 24), holdout=0.2, seed=0, key="room")


def test_size_and_rows_flags_are_checked() -> None:
    from robot.learn.place import _rows, _size

    assert _size("64x48") == (64, 48)
    for bad in ("64", "8x8", "axb"):
        with pytest.raises(argparse.ArgumentTypeError, match="--size"):
            _size(bad)
    assert _rows("0.5:1") == (0.5, 1.0)
    for bad in ("0.5", "a:b", "0.6:0.4", "0:1.2", "-0.1:1"):
        with pytest.raises(argparse.ArgumentTypeError, match="--rows"):
            _rows(bad)


def test_reads_what_robot_dataset_writes(tmp_path: Path) -> None:
    from robot.learn.place import load_place_data
    from tests.dataset_fixture import write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "rendered", frames_per_world=3)
    loaded = load_place_data(data, (32, 24), holdout=0.2, seed=0)
    meta = json.loads((data / "dataset.json").read_text())
    assert loaded.classes == tuple(meta["places"]) and loaded.report == "test"
    assert {k: len(v) for k, v in loaded.splits.items()} == {"train": 3, "val": 3, "test": 3}
    assert loaded.splits["test"].images.shape == (3, 24, 32, 3)
    assert all(b in {"dim", "nominal", "bright"} for b in loaded.splits["test"].lighting)
    assert loaded.dataset["hash"] == meta["hash"]


def test_view_tells_a_door_a_wall_and_open_room_ahead() -> None:
    from drivers.sim.world import load_world
    from robot.eval.place import nearest_floor_m, view_of

    atrium = load_world("atrium")  # Atrium is x 0-6, y 0-6; doors at (6.0, 3.6) east and (1.5, 6.0) north
    assert view_of(atrium, "Atrium", (5.6, 3.6, 0.0), 0.07) == "door"  # 0.33 m to the east door
    assert view_of(atrium, "Atrium", (5.6, 1.0, 0.0), 0.07) == "wall"  # the same distance, plain wall
    assert view_of(atrium, "Atrium", (3.0, 3.0, 0.0), 0.07) == "open"
    assert view_of(atrium, "Atrium", (1.5, 5.8, math.pi / 2), 0.07) == "door"  # north, into the lab
    assert view_of(atrium, "Atrium", (1.5, 5.8, -math.pi / 2), 0.07) == "open"  # turned away from it
    # the camera (7 cm ahead) already in the doorway: nothing of the room ahead
    assert view_of(atrium, "Atrium", (5.97, 3.6, 0.0), 0.07) == "door"
    assert view_of(atrium, "Atrium", (5.6, 3.6, 0.0), 0.07, near_m=0.2) == "open"
    # the door nearer than the nearest floor the camera sees: a doorway, none of the room in view
    assert view_of(atrium, "Atrium", (5.85, 3.6, 0.0), 0.07, floor_from_m=0.12) == "doorway"
    assert view_of(atrium, "Atrium", (5.75, 3.6, 0.0), 0.07, floor_from_m=0.12) == "door"
    # the dataset's camera, 12 cm up, pitched 20 degrees, 48.8 degrees vertical field: 12.3 cm
    camera = {"width": 320, "height": 240, "fx": 264.538532, "fy": 264.538532, "cx": 160.0, "cy": 120.0,
              "height_m": 0.12, "pitch_deg": 20.0}
    assert nearest_floor_m(camera) == pytest.approx(0.12 / math.tan(math.radians(20 + 24.4)), abs=1e-3)
    assert nearest_floor_m({}) == 0.0


def test_eval_scores_per_view_on_rendered_frames(tmp_path: Path) -> None:
    from robot.eval import place
    from tests.dataset_fixture import write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "rendered", frames_per_world=3)
    views = place.rendered_views(data, "test")
    assert len(views) == 3 and set(views) <= {"doorway", "door", "wall", "open"}
    truth = np.zeros(3, np.int64)
    result = place.score(np.asarray([0, 1, 0]), truth, ("a", "b"), [None] * 3, views)
    assert sum(r["frames"] for r in result["per_view"].values()) == 3
    assert "per_view" not in place.score(np.zeros(3, np.int64), truth, ("a", "b"), [None] * 3)


def test_per_image_normalisation_removes_the_light_level() -> None:
    from robot.perception.place import place_input

    rng = np.random.default_rng(0)
    image = rng.integers(20, 120, (48, 64, 3)).astype(np.uint8)
    brighter = (image.astype(np.float32) * 2).astype(np.uint8)
    pre = {"size": [32, 24], "scale": 1 / 255, "mean": [0, 0, 0], "std": [1, 1, 1], "normalise": "image"}
    x = place_input(image, pre)
    assert x.shape == (1, 3, 24, 32)
    assert np.allclose(x.mean(axis=(2, 3)), 0, atol=1e-4) and np.allclose(x.std(axis=(2, 3)), 1, atol=1e-4)
    assert np.allclose(place_input(brighter, pre), x, atol=0.05)  # up to the uint8 rounding of the resize
    plain = place_input(image, {**pre, "normalise": "dataset", "mean": [0.5] * 3, "std": [0.25] * 3})
    shrunk = cv2.resize(image, (32, 24), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)[None].astype(np.float32)
    assert np.allclose(plain, (shrunk / 255 - 0.5) / 0.25, atol=1e-5)


def test_the_firmware_runs_the_room_classifier_at_its_rate_and_reports_the_room(
    trained: tuple[Path, Path, dict], tmp_path: Path
) -> None:
    """``[models] place = "on"``: a place task on the newest frame at ``[loop] place_hz``, its
    estimates recorded on the ``place`` channel; a missing model stops start-up naming it."""
    import io

    from robot.sim import SimOptions, run_sim

    _, model, _ = trained
    cfg = tmp_path / "robot.toml"
    cfg.write_text(f'[models]\ndir = "{model.parent}"\nplace = "on"\npath_follower = "colour"\n[loop]\nplace_hz = 4.0\n'
                   '[detect]\nappearance = "off"\n')
    run = run_sim(SimOptions(world="office", duration_s=3.0, seed=1, progress=False, plots=False, config=[cfg]),
                  stream=io.StringIO())
    estimates = run.recorder.get("place")
    assert 10 <= len(estimates) <= 13  # 4 Hz over 3 s
    classes = json.loads(model.with_suffix(".json").read_text())["classes"]
    assert all(e.place in classes and abs(sum(e.probabilities) - 1) < 1e-4 for _, e in estimates)
    # the published estimate is the filtered belief; the frame's own probabilities ride along
    assert all(len(e.frame_probabilities) == len(classes) for _, e in estimates)
    assert all(e.place == classes[int(np.argmax(e.probabilities))] for _, e in estimates)
    assert run.firmware.board.place is estimates[-1][1]
    assert run.firmware.loop.tasks["place"].stats.overruns == 0
    # the service warms the place session with the rest before it is ready
    place = run.firmware.place.model
    place.session = counting = CountingSession(place.session)  # type: ignore[assignment]
    assert run.firmware.warm_up_models() > 0
    assert counting.shapes == [{place.input.name: (1, *place.input.shape[1:])}] * 3

    missing = tmp_path / "missing.toml"
    missing.write_text(f'[models]\ndir = "{tmp_path / "nowhere"}"\nplace = "on"\npath_follower = "colour"\n'
                       '[detect]\nappearance = "off"\n')
    with pytest.raises((ModelError, UsageError), match="nowhere/place.onnx"):
        run_sim(SimOptions(world="office", duration_s=1.0, seed=1, progress=False, plots=False, config=[missing]),
                stream=io.StringIO())


def test_the_service_status_reports_the_room_the_classifier_sees(trained: tuple[Path, Path, dict], tmp_path: Path) -> None:
    import time

    from tests.test_service import ThreadService, request, service_config

    _, model, _ = trained
    cfg = service_config(tmp_path).replace("models", dir=str(model.parent), place="on", path_follower="colour")
    cfg = cfg.replace("detect", appearance="off")  # the folder holds the place model only
    classes = json.loads(model.with_suffix(".json").read_text())["classes"]
    with ThreadService(cfg):
        time.sleep(1.5)
        status = request(cfg.service.socket_path, {"op": "status"})[0]["status"]
        assert status["room"] in classes
        assert status["tasks"]["place"]["hz"] == pytest.approx(cfg.loop.place_hz, abs=1.0)


def _frame(t: float, p: list[float]) -> PlaceEstimate:
    return PlaceEstimate(t, "", 0.0, tuple(p))


def test_room_filter_rides_out_single_wrong_frames_and_follows_a_real_change() -> None:
    rooms = ("Corridor", "Lab", "Office")
    f = RoomFilter(rooms, dwell_s=10.0)
    lab, office = [0.1, 0.8, 0.1], [0.05, 0.15, 0.8]
    out = [f.update(_frame(0.5 * k, lab)) for k in range(10)]
    assert all(e.place == "Lab" for e in out)
    # one confident wrong frame does not move the estimate
    assert f.update(_frame(5.0, [0.02, 0.03, 0.95])).place == "Lab"
    # a real change of room wins within a few frames at 2 Hz
    changed = [f.update(_frame(5.5 + 0.5 * k, office)).place for k in range(4)]
    assert changed[-1] == "Office" and "Office" in changed[:3]
    e = f.update(_frame(8.0, office))
    assert e.frame_probabilities == tuple(office) and abs(sum(e.probabilities) - 1) < 1e-9
    assert e.probability > 0.8


def test_room_filter_forgets_over_a_long_gap_and_zero_dwell_passes_frames_through() -> None:
    rooms = ("Corridor", "Lab")
    f = RoomFilter(rooms, dwell_s=5.0)
    for k in range(20):
        f.update(_frame(0.5 * k, [0.9, 0.1]))
    # after many dwell times without frames the next frame decides alone
    late = f.update(_frame(100.0, [0.3, 0.7]))
    assert late.place == "Lab" and late.probability == pytest.approx(0.7, abs=1e-3)
    raw = RoomFilter(rooms, dwell_s=0.0)
    raw.update(_frame(0.0, [0.9, 0.1]))
    assert raw.update(_frame(0.5, [0.4, 0.6])).probabilities == pytest.approx((0.4, 0.6))
    with pytest.raises(ValueError, match="expected 2 probabilities"):
        raw.update(_frame(1.0, [0.2, 0.3, 0.5]))
    with pytest.raises(ValueError, match="dwell_s must be >= 0"):
        RoomFilter(rooms, dwell_s=-1.0)


def test_eval_on_a_drive_scores_the_frames_against_the_simulators_room(trained: tuple[Path, Path, dict]) -> None:
    """``robot eval place --world``: frames at place_hz until the goal, labelled with the room
    the simulator has the robot in (its kind for a kinds model), each alone and filtered."""
    from robot.eval.place import evaluate_drive

    _, model, _ = trained
    result = evaluate_drive(OnnxModel(model, threads=1), "office", duration_s=4.0, seed=1)
    assert result["world"] == "office" and result["place_hz"] == 2.0 and result["dwell_s"] == 10.0
    # 2 Hz over 4 s; the drive starts in an office-kind room and stays in it that long
    assert result["frames"] + result["not_in_a_room"] in (8, 9)
    assert result["counts"] == {"corridor": 0, "office": result["frames"]}
    per_frame = result["per_frame"]
    assert per_frame["frames"] == result["frames"]
    for r in (result, per_frame):
        assert 0.0 <= r["accuracy"] <= 1.0
        assert sum(map(sum, r["confusion"]["rows_true_cols_predicted"])) == result["frames"]


def test_eval_on_a_drive_takes_the_rate_and_dwell_from_config(trained: tuple[Path, Path, dict], tmp_path: Path) -> None:
    """``--config`` sets the drive's ``place_hz`` and ``place_dwell_s``; with the filter off
    the filtered figures are the frames' own."""
    from robot.eval.place import evaluate_drive

    _, model, _ = trained
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[loop]\nplace_hz = 4.0\n[models]\nplace_dwell_s = 0.0\n")
    result = evaluate_drive(OnnxModel(model, threads=1), "office", duration_s=4.0, seed=1, config=[cfg])
    assert result["place_hz"] == 4.0 and result["dwell_s"] == 0.0
    assert result["frames"] + result["not_in_a_room"] in (16, 17)
    assert result["confusion"] == result["per_frame"]["confusion"]


def test_eval_config_is_refused_where_it_does_nothing(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from robot.cli import main

    cfg = tmp_path / "robot.toml"
    cfg.write_text("")
    assert main(["eval", "classifier", "--config", str(cfg)]) == 2
    assert "`--config` applies to `robot eval place`, `tracking` and `localize` with `--world NAME` only" in capsys.readouterr().err
    assert main(["eval", "place", "--config", str(cfg)]) == 2
    assert "without --world" in capsys.readouterr().err


def test_without_epochs_a_small_training_set_gets_enough_optimiser_steps() -> None:
    from robot.learn import classifier, place
    from robot.learn.folders import MIN_STEPS, default_epochs

    assert default_epochs(59500, 64, place.DEFAULT_EPOCHS) == 8  # place's recipe: 930 steps an epoch
    assert default_epochs(480, 64, place.DEFAULT_EPOCHS) == 80  # a folder of 480 photos: 8 steps an epoch
    assert default_epochs(241442, 128, classifier.DEFAULT_EPOCHS) == 20  # the classifier's recipe
    assert default_epochs(400, 128, classifier.DEFAULT_EPOCHS) == 160  # 400 crops: 4 steps an epoch
    assert default_epochs(20, 64, 8) == MIN_STEPS  # one step an epoch
    assert default_epochs(20, 64, 8, given=3) == 3  # --epochs is taken as given
    for images in (1, 7, 64, 65, 500, 5000, 100000):
        epochs = default_epochs(images, 64, 8)
        assert epochs >= 8 and epochs * -(-images // 64) >= MIN_STEPS

"""Position from boxes: the mathematical solution on a pinhole camera, paper 002's MLP trained,
exported and scored through onnxruntime, the CSV path and the errors."""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from robot.errors import UsageError
from robot.geometry import GroundPlane, PinholeCamera
from robot.inference import read_card
from robot.perception.position import PositionModel, box_features, cut_by_border, geometric_position

W, H = 320, 240
CAMERA = {"width": W, "height": H, "fx": 277.0, "fy": 272.0, "cx": 160.0, "cy": 120.0,
          "height_m": 0.12, "pitch_deg": 20.0, "x_m": 0.07}


def project(x: float, y: float, height_m: float, pitch_deg: float, x_m: float = 0.07) -> tuple[float, float]:
    """Continuous image point of the floor point (x, y) for the camera of CAMERA's intrinsics."""
    s, c = math.sin(math.radians(pitch_deg)), math.cos(math.radians(pitch_deg))
    p = np.array([x - x_m, y, -height_m])
    zc = p @ np.array([c, 0.0, -s])
    xc = p @ np.array([0.0, -1.0, 0.0])
    yc = p @ np.array([-s, 0.0, -c])
    return CAMERA["fx"] * xc / zc + CAMERA["cx"], CAMERA["fy"] * yc / zc + CAMERA["cy"]


def synthetic_box(x: float, y: float, size_m: float, height_m: float, pitch_deg: float) -> list[float]:
    """The box of an upright square of side ``size_m`` standing at (x, y): bottom-centre on the contact."""
    u, v = project(x, y, height_m, pitch_deg)
    depth = x - CAMERA["x_m"]
    bw, bh = CAMERA["fx"] * size_m / depth, CAMERA["fy"] * size_m / depth
    return [u - bw / 2, max(0.0, v - bh), u + bw / 2, v]


def write_dataset(root: Path, *, frames: int = 120, jitter: float = 1.0, far_m: float = 1.5, seed: int = 0) -> Path:
    """A robot-dataset/1 folder with only what position reads (index.jsonl, dataset.json)."""
    rng = np.random.default_rng(seed)
    splits = {"train": ["w_a"], "val": ["w_b"], "test": ["w_c"]}
    for split, worlds in splits.items():
        folder = root / split / f"{worlds[0]}-s0"
        folder.mkdir(parents=True)
        with open(folder / "index.jsonl", "w") as f:
            n = frames if split == "train" else frames // 3
            for i in range(n):
                h = 0.12 + rng.normal(0, 0.003) * jitter
                p = 20.0 + rng.normal(0, 0.5) * jitter
                objects = []
                for _ in range(3):
                    x, y, size = rng.uniform(0.4, far_m), rng.uniform(-0.4, 0.4), rng.uniform(0.1, 0.4)
                    box = synthetic_box(x, y, size, h, p)
                    objects.append({"class": "box", "bbox": box, "contact_px": [0, 0], "floor_m": [x, y], "visible": 1.0})
                augment = {"gamma": 1.1, "geometric": False} if i % 7 else {"rotate_deg": 3.0, "geometric": True}
                record = {"frame": f"{i:06d}", "t": i / 30, "world": worlds[0], "room": f"{worlds[0]}/a", "place": "office",
                          "pose": [0, 0, 0], "camera": {**CAMERA, "height_m": h, "pitch_deg": p}, "lighting": {},
                          "augment": augment, "objects": objects}
                f.write(json.dumps(record) + "\n")
    meta = {"format": "robot-dataset/1", "camera": CAMERA, "labels": {}, "obstacle_classes": ["box"], "places": [],
            "splits": splits, "generator": {}, "hash": "test"}
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


def train_args(data: Path, out: Path, **extra: object) -> argparse.Namespace:
    from robot.learn import position

    parser = argparse.ArgumentParser()
    position.add_arguments(parser)
    args = parser.parse_args([])
    for k, v in {"data": data, "out": out, "seed": 0, "threads": 1, "json": False, "epochs": 60, "batch": 64,
                 **extra}.items():
        setattr(args, k, v)
    return args


def nominal_ground() -> GroundPlane:
    cam = PinholeCamera(W, H, CAMERA["fx"], CAMERA["fy"], CAMERA["cx"], CAMERA["cy"])
    return GroundPlane(cam, CAMERA["height_m"], CAMERA["pitch_deg"], CAMERA["x_m"])


def test_geometric_solution_is_exact_on_a_pinhole_camera_over_a_flat_floor() -> None:
    truth = np.array([[0.5, 0.0], [1.2, 0.3], [2.0, -0.4], [0.8, 0.15]])
    boxes = np.array([synthetic_box(x, y, 0.2, 0.12, 20.0) for x, y in truth])
    found, valid = geometric_position(boxes, nominal_ground())
    assert valid.all()
    np.testing.assert_allclose(found, truth, atol=1e-9)


def test_boxes_cut_by_the_side_or_bottom_edge_are_refused_top_cut_kept() -> None:
    boxes = np.array([[0, 50, 40, 120], [100, 50, 320, 120], [100, 50, 140, 240], [100, 0, 140, 200], [100, 50, 140, 200]])
    assert cut_by_border(boxes, W, H).tolist() == [True, True, True, False, False]
    found, valid = geometric_position(boxes, nominal_ground())
    assert valid.tolist() == [False, False, False, True, True]
    assert np.isnan(found[:3]).all() and np.isfinite(found[3:]).all()
    # a contact above the horizon (v = 10 lies above it at 20 deg pitch) has no floor point
    assert not geometric_position(np.array([[100, 0, 140, 10]]), nominal_ground())[1][0]


def test_features_are_the_papers_top_left_width_height_over_the_image() -> None:
    np.testing.assert_allclose(box_features(np.array([[32, 24, 96, 120]]), W, H), [[0.1, 0.1, 0.2, 0.4]], rtol=1e-6)


def test_geometrically_augmented_frames_and_cut_boxes_are_left_out(tmp_path: Path) -> None:
    from robot.learn.position import load_samples

    data = write_dataset(tmp_path / "d", frames=14)
    splits, source = load_samples(data)
    # frame 0 and 7 carry a rotation: 2 frames x 3 objects left out of 14 x 3
    assert splits["train"].dropped["geometric_augment"] == 6
    assert len(splits["train"]) + sum(v for k, v in splits["train"].dropped.items() if k != "geometric_augment") == 36
    assert source["hash"] == "test" and source["camera"]["fx"] == CAMERA["fx"]


def test_mlp_trains_exports_and_beats_the_mean_on_an_easy_set(tmp_path: Path) -> None:
    from robot.eval.position import evaluate, format_result
    from robot.learn.position import load_samples, train

    data = write_dataset(tmp_path / "d", frames=150)
    out = tmp_path / "position.onnx"
    metrics = train(train_args(data, out, range_x=[0.0, 2.0], range_y=[-1.0, 1.0]))
    card = read_card(out)
    assert card.inputs[0].shape == ("batch", 4) and card.outputs[0].shape == ("batch", 2)
    assert card.training["onnx_parity_max_abs"] <= 1e-4
    assert card.parameters == 4 * 128 + 128 + 128 * 64 + 64 + 64 * 2 + 2
    assert card.preprocess["output_range"] == {"x_m": [0.0, 2.0], "y_m": [-1.0, 1.0]}
    assert card.metrics == metrics
    # the trivial baseline: predict the training mean everywhere
    splits, _ = load_samples(data)
    mean = splits["train"].floor.mean(axis=0)
    baseline = np.abs(splits["test"].floor - mean).mean(axis=0) * 100
    assert metrics["mlp"]["mean_err_x_cm"] < baseline[0] / 3
    assert metrics["mlp"]["mean_err_y_cm"] < baseline[1] / 2
    # the geometric solution of the nominal camera only suffers from the jitter here
    assert 0 < metrics["geometric"]["mean_err_x_cm"] < 15
    assert metrics["geometric_true_camera"]["mean_err_x_cm"] < 1e-6

    args = argparse.Namespace(data=data, model=out, json=True)
    result = evaluate(args)
    assert result["mlp"] == metrics["mlp"] and result["geometric"] == metrics["geometric"]
    assert set(result["jitter"]) >= {"pitch_dev_deg", "small_pitch_dev", "large_pitch_dev"}
    # the distance bands partition the scored boxes; the geometry's error grows with the range
    bands = result["per_band"]
    assert set(bands) <= {"0-1m", "1-2m", "2-3m", "3-6m"} and "0-1m" in bands
    assert sum(b["mlp"]["scored"] for b in bands.values()) == result["mlp"]["scored"]
    text = format_result(result)
    assert "MLP" in text and "mathematical solution" in text and "x 0-1m" in text

    runtime = PositionModel.load(out)
    found, valid = runtime(np.array([synthetic_box(1.0, 0.1, 0.2, 0.12, 20.0), [0, 10, 20, 50]]), W, H)
    assert valid.tolist() == [True, False] and np.isnan(found[1]).all()
    assert abs(found[0, 0] - 1.0) < 0.3 and abs(found[0, 1] - 0.1) < 0.2


def test_csv_of_boxes_and_floor_points_trains_with_the_configured_camera(tmp_path: Path) -> None:
    from robot.app import ground_plane
    from robot.config import load_config
    from robot.eval.position import evaluate
    from robot.learn.position import train

    ground = ground_plane(load_config(None))
    rng = np.random.default_rng(1)
    path = tmp_path / "boxes.csv"
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["x0", "y0", "x1", "y1", "image_w", "image_h", "floor_x_m", "floor_y_m"])
        for _ in range(300):
            u, v = rng.uniform(40, 280), rng.uniform(150, 230)
            (x,), (y,), _ = ground.pixel_to_floor(np.array([u - 0.5]), np.array([v - 0.5]))
            writer.writerow([u - 10, v - 30, u + 10, v, 320, 240, round(float(x), 5), round(float(y), 5)])
    out = tmp_path / "p.onnx"
    metrics = train(train_args(path, out, epochs=40))
    assert read_card(out).dataset["format"] == "csv"
    # the rows were made by the configured camera: the mathematical solution is exact
    assert metrics["geometric"]["mean_err_x_cm"] < 0.01 and metrics["geometric"]["mean_err_y_cm"] < 0.01
    assert "jitter" not in metrics
    assert evaluate(argparse.Namespace(data=path, model=out, json=True))["samples"] == metrics["samples"]


def test_bad_inputs_name_the_file_and_what_is_allowed(tmp_path: Path) -> None:
    from robot.learn.position import load_samples, train

    with pytest.raises(UsageError, match=r"not a dataset: it has no dataset.json"):
        load_samples(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps({"format": "other/2"}))
    with pytest.raises(UsageError, match=r"`format` must be 'robot-dataset/1'; got 'other/2'"):
        load_samples(tmp_path)
    bad = tmp_path / "b.csv"
    bad.write_text("x0,y0,x1,y1,image_w\n1,2,3,4,5\n")
    with pytest.raises(UsageError, match=r"b.csv: missing column\(s\) image_h, floor_x_m, floor_y_m"):
        load_samples(bad)
    bad.write_text("x0,y0,x1,y1,image_w,image_h,floor_x_m,floor_y_m\n1,2,3,four,320,240,1,0\n")
    with pytest.raises(UsageError, match=r"b.csv:2: could not convert"):
        load_samples(bad)
    data = write_dataset(tmp_path / "d", frames=6)
    with pytest.raises(UsageError, match=r"--range-x: HI must be above LO; got 2.0 1.0"):
        train(train_args(data, tmp_path / "x.onnx", range_x=[2.0, 1.0]))


def test_a_box_s_ray_is_matched_to_the_one_obstacle_it_looks_at() -> None:
    """The floor point a detected box is scored against (``robot eval position --world``): where
    the ray of its bottom-centre enters the footprint it meets, a near miss within the gate, no
    obstacle, or several along the ray (ambiguous: left unscored)."""
    from drivers.sim.world import Shape2D, rect_shape
    from robot.eval.position import MATCH_GATE_M, true_floor_point

    crate = rect_shape(1.15, 0.0, 0.15, 0.15)
    person = Shape2D(((2.0, 0.6),), 0.2)
    ahead = (0.07, 0.0, 1.0, 0.0)
    assert true_floor_point(ahead, [person, crate]) == (1, (1.0, 0.0))
    # a ray that passes just beside the crate: its nearest point, within the gate
    beside = (0.07, 0.15 + MATCH_GATE_M / 2, 1.0, 0.0)
    index, (x, y) = true_floor_point(beside, [crate])  # type: ignore[misc]
    assert index == 0 and 1.0 <= x <= 1.3 and y == pytest.approx(0.15)
    assert true_floor_point((0.07, 0.15 + 2 * MATCH_GATE_M, 1.0, 0.0), [crate]) is None
    assert true_floor_point((0.07, 0.0, -1.0, 0.0), [crate]) is None  # behind the camera
    d = math.hypot(2.0 - 0.07, 0.6)
    towards_person = (0.07, 0.0, (2.0 - 0.07) / d, 0.6 / d)
    assert true_floor_point(towards_person, [person])[0] == 0  # type: ignore[index]
    assert true_floor_point(ahead, [crate, rect_shape(2.0, 0.0, 0.2, 0.2)]) == "ambiguous"


def test_eval_position_along_a_drive_scores_the_detector_s_boxes_against_the_simulator(tmp_path: Path) -> None:
    """``robot eval position --world``: the objects pipeline end to end (the shipped detector,
    classifier and MLP) on a drive past a crate beside the tape; every box it scores is the
    crate, classified as a box, the mathematical solution within 10 cm of the simulator's point."""
    from robot.eval.position import evaluate, format_result
    from tests.worlds_fixture import ROOM

    world = tmp_path / "room.toml"
    world.write_text(ROOM.replace("at = [2.0, 2.6]", "at = [2.6, 1.95]"))
    args = argparse.Namespace(world=str(world), duration=8.0, seed=1, model=None, data=None)
    result = evaluate(args)
    assert result["frames"] >= 30 and result["samples"] >= 10
    assert result["unmatched"] == 0 and result["ambiguous"] == 0
    assert result["class_agreement"] == 1.0
    assert result["geometric"]["mean_err_x_cm"] < 10 and result["geometric"]["mean_err_y_cm"] < 5
    assert result["mlp"]["scored"] == result["samples"] and math.isfinite(result["mlp"]["mean_err_x_cm"])
    assert "on no obstacle" in format_result(result)


def test_boxes_from_the_detector_pair_each_with_the_object_it_finds(tmp_path: Path) -> None:
    """``--boxes detector``: a rendered dataset's boxes are the shipped detector's on its frames,
    each paired (IoU >= 0.5) with the object it finds and that object's floor point; what it
    misses and what it finds on no object are counted; the card's source names the detector."""
    from robot.eval.detector import box_iou
    from robot.learn.dataset import open_dataset
    from robot.learn.position import DETECTOR_MATCH_IOU, box_detector, load_samples
    from tests.dataset_fixture import write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "d", frames_per_world=6, augment=0.0)
    own, _ = load_samples(data)
    args = argparse.Namespace(boxes="detector", detector=None)
    detected, source = load_samples(data, detector=box_detector(args))
    assert source["boxes"]["from"].endswith("detector.onnx") and source["boxes"]["match_iou"] == DETECTOR_MATCH_IOU
    test = detected["test"]
    assert len(test) >= 3
    assert {"not_detected", "detections_on_no_object"} <= set(test.dropped)
    objects = [o for rec in open_dataset(data).frames("test") for o in rec.objects]
    truth = np.asarray([o["bbox"] for o in objects], np.float64)
    floors = np.asarray([o["floor_m"] for o in objects], np.float64)
    for box, floor in zip(test.boxes, test.floor, strict=True):
        best = int(np.argmax(box_iou(box, truth)[0]))
        assert box_iou(box, truth)[0, best] >= DETECTOR_MATCH_IOU
        assert np.allclose(floor, floors[best])
    assert not np.array_equal(np.sort(test.boxes, axis=0), np.sort(own["test"].boxes, axis=0))  # not the dataset's
    assert box_detector(argparse.Namespace(boxes="dataset", detector=None)) is None
    with pytest.raises(UsageError, match="--detector needs --boxes detector"):
        box_detector(argparse.Namespace(boxes="dataset", detector=tmp_path / "d.onnx"))
    csv_file = tmp_path / "b.csv"
    csv_file.write_text("x0,y0,x1,y1,image_w,image_h,floor_x_m,floor_y_m\n1,2,30,40,320,240,1,0\n")
    with pytest.raises(UsageError, match="a CSV has no images"):
        load_samples(csv_file, detector=box_detector(args))

"""The learned detector: COCO-style AP on hand-computed cases, decode and NMS, and training,
export and scoring on a tiny rendered-like dataset."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from robot.errors import UsageError
from robot.eval.detector import (
    average_precision,
    box_iou,
    match,
    mean_average_precision,
    precision_recall,
)
from robot.inference import ModelError, read_card
from robot.perception.detector import decode, preprocess

CLASSES = ["box", "bin"]
COLOURS = {"box": (40, 40, 220), "bin": (220, 80, 30)}  # BGR


def gt(boxes: list[list[float]], classes: list[int], ignore: list[bool] | None = None) -> tuple[np.ndarray, ...]:
    return (np.asarray(boxes, np.float64).reshape(-1, 4), np.asarray(classes, np.int64),
            np.asarray(ignore if ignore is not None else [False] * len(classes), bool))


def det(boxes: list[list[float]], classes: list[int], scores: list[float]) -> tuple[np.ndarray, ...]:
    return (np.asarray(boxes, np.float64).reshape(-1, 4), np.asarray(classes, np.int64), np.asarray(scores, np.float64))


def test_iou_of_known_boxes() -> None:
    iou = box_iou(np.array([[0, 0, 10, 10]]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 6.2]]))
    np.testing.assert_allclose(iou[0], [1.0, 50 / 150, 0.0, 0.62])


def test_ap_101_points_by_hand() -> None:
    # TP, FP, TP against 2 objects: precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1; the envelope is 1 up to
    # recall 0.5 (51 of the 101 points) and 2/3 above (50 points)
    assert average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2) == pytest.approx((51 + 50 * 2 / 3) / 101)
    # order comes from the scores, not the input order
    assert average_precision(np.array([0.7, 0.9, 0.8]), np.array([True, True, False]), 2) == pytest.approx((51 + 50 * 2 / 3) / 101)
    # half the objects never found: precision 1 up to recall 0.5, nothing beyond
    assert average_precision(np.array([0.5]), np.array([True]), 2) == pytest.approx(51 / 101)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert np.isnan(average_precision(np.array([0.5]), np.array([False]), 0))


def test_matching_is_greedy_by_score_and_ignores_ignored_objects() -> None:
    gts = np.array([[0, 0, 10, 10], [50, 50, 60, 60]])
    dets = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60]])
    tp, skip = match(dets, np.array([0.9, 0.8, 0.7]), gts, np.array([False, True]), 0.5)
    # the duplicate is a false positive; the one on the ignored object counts neither way
    assert tp.tolist() == [True, False, False] and skip.tolist() == [False, False, True]


def test_map_over_classes_and_iou_thresholds() -> None:
    gts = [gt([[0, 0, 10, 10], [20, 20, 40, 40]], [0, 1])]
    # class 0 found exactly, class 1 with IoU 0.62: a hit at 0.5, 0.55 and 0.6 only
    dets = [det([[0, 0, 10, 10], [20, 20, 40, 32.4]], [0, 1], [0.9, 0.8])]
    result = mean_average_precision(dets, gts, 3)
    assert result["map50"] == pytest.approx(1.0)
    assert result["ap50_95"][0] == pytest.approx(1.0) and result["ap50_95"][1] == pytest.approx(0.3)
    assert np.isnan(result["ap50"][2])  # class 2 absent from the split: not averaged
    assert result["map50_95"] == pytest.approx(0.65)
    # a second image where class 0 is missed and a false positive of class 1 scores above its hit
    gts.append(gt([[0, 0, 10, 10], [60, 60, 70, 70]], [0, 1], [False, False]))
    dets.append(det([[100, 100, 110, 110], [60, 60, 70, 70]], [1, 1], [0.95, 0.5]))
    result = mean_average_precision(dets, gts, 2)
    # class 0: 1 of 2 found -> 51/101; class 1: FP (0.95), TP (0.8), TP (0.5) -> precision 0, 1/2, 2/3
    assert result["ap50"][0] == pytest.approx(51 / 101)
    assert result["ap50"][1] == pytest.approx(101 * (2 / 3) / 101)
    precision, recall = precision_recall(dets, gts, 0.6)
    assert (precision, recall) == (pytest.approx(2 / 3), pytest.approx(2 / 4))


def test_decode_thresholds_and_suppresses_per_class() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 10], [50, 50, 60, 60]], np.float32)
    scores = np.array([[0.9, 0.1], [0.8, 0.1], [0.1, 0.7], [0.2, 0.1]], np.float32)
    b, c, s = decode(boxes, scores, score_threshold=0.3, iou_threshold=0.5)
    # the overlapping box of the same class goes, the same place in another class stays, the weak one goes
    assert c.tolist() == [0, 1] and s.tolist() == pytest.approx([0.9, 0.7])
    np.testing.assert_allclose(b, boxes[[0, 2]])
    assert len(decode(boxes, scores, score_threshold=0.95)[0]) == 0


def test_preprocess_makes_rgb_nchw_in_unit_range() -> None:
    bgr = np.zeros((240, 320, 3), np.uint8)
    bgr[..., 0] = 255  # blue
    x = preprocess(bgr, (192, 144))
    assert x.shape == (1, 3, 144, 192) and x.dtype == np.float32
    assert x[0, 2].min() == 1.0 and x[0, 0].max() == 0.0
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8 BGR"):
        preprocess(bgr[..., 0], (192, 144))


def write_dataset(root: Path, frames: int = 16, seed: int = 0) -> Path:
    """robot-dataset/1 with images of flat coloured rectangles on a noisy floor."""
    rng = np.random.default_rng(seed)
    splits = {"train": ["w_a"], "val": ["w_b"], "test": ["w_c"]}
    for split, (world,) in splits.items():
        folder = root / split / f"{world}-s0"
        (folder / "rgb").mkdir(parents=True)
        with open(folder / "index.jsonl", "w") as f:
            for i in range(frames if split == "train" else frames // 2):
                img = np.clip(rng.normal(120, 12, (240, 320, 3)), 0, 255).astype(np.uint8)
                objects = []
                for k in range(2):
                    name = CLASSES[(i + k) % 2]
                    w, h = rng.uniform(30, 90), rng.uniform(30, 90)
                    x0, y0 = rng.uniform(5 + 160 * k, 150 + 160 * k - w), rng.uniform(5, 230 - h)
                    box = [round(x0), round(y0), round(x0 + w), round(y0 + h)]
                    cv2.rectangle(img, (box[0], box[1]), (box[2] - 1, box[3] - 1), COLOURS[name], -1)
                    objects.append({"class": name, "bbox": box, "contact_px": [0, 0], "floor_m": [1, 0], "visible": 1.0})
                objects.append({"class": "box", "bbox": [300, 10, 303, 14], "contact_px": [0, 0], "floor_m": [3, 0],
                                "visible": 1.0})  # too small to score: ignored
                cv2.imwrite(str(folder / "rgb" / f"{i:06d}.png"), img)
                f.write(json.dumps({"frame": f"{i:06d}", "t": i / 30, "world": world, "room": f"{world}/a", "place": "lab",
                                    "pose": [0, 0, 0], "camera": {}, "lighting": {}, "augment": {"geometric": False},
                                    "objects": objects}) + "\n")
    meta = {"format": "robot-dataset/1", "camera": {"width": 320, "height": 240}, "labels": {}, "obstacle_classes": CLASSES,
            "places": ["lab"], "splits": splits, "generator": {}, "hash": "fixture"}
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


def train_args(data: Path, out: Path, **extra: object) -> argparse.Namespace:
    from robot.learn import detector

    parser = argparse.ArgumentParser()
    detector.add_arguments(parser)
    args = parser.parse_args([])
    # the tests' own small recipe, not the shipped one (the parser's defaults)
    small = {"epochs": 12, "batch": 8, "size": "192x144", "strides": "8", "progressive": "none"}
    for k, v in {"data": data, "out": out, "seed": 0, "threads": 1, "json": False, **small, **extra}.items():
        setattr(args, k, v)
    return args


def test_assignment_gives_each_box_its_centre_cell_and_the_smaller_box_the_overlap() -> None:
    from robot.learn.detector import INPUT_SIZE, STRIDE, assign, build_detector

    centres = build_detector(2).centres.numpy()
    assert len(centres) == (INPUT_SIZE[0] // STRIDE) * (INPUT_SIZE[1] // STRIDE)
    boxes = np.array([[0, 0, 100, 100], [40, 40, 60, 60], [150, 100, 153, 103]], np.float32)
    index, label = assign(centres, boxes, np.array([0, 1, 0]), INPUT_SIZE)
    cell = lambda x, y: int(y // STRIDE) * (INPUT_SIZE[0] // STRIDE) + int(x // STRIDE)  # noqa: E731
    assert index[cell(50, 50)] == 1 and label[cell(50, 50)] == 1  # inside both: the smaller
    assert index[cell(151.5, 101.5)] == 2  # a box smaller than a cell still has its cell
    assert index[cell(10, 10)] == -1  # inside the big box but far from its centre: background
    assert (index >= 0).sum() >= 3


def test_the_stride_4_branch_takes_the_small_boxes_and_leaves_the_large_ones_at_stride_8() -> None:
    from robot.learn.detector import (
        SMALL_BOX_PX,
        assign,
        build_detector,
        cell_strides,
        grid_centres,
    )

    size = (192, 144)
    centres = build_detector(2, size, (8, 4)).centres.numpy()
    assert np.array_equal(centres, grid_centres(size, (8, 4)))
    strides = cell_strides(size, (8, 4))
    assert len(centres) == 24 * 18 + 48 * 36 and (strides[: 24 * 18] == 8).all() and (strides[24 * 18 :] == 4).all()
    assert np.array_equal(centres[: 24 * 18], grid_centres(size))  # the stride-8 cells first, as without the branch
    big = [0, 0, 100, 100]
    small = [40, 40, 40 + SMALL_BOX_PX - 2, 50]
    tiny = [150, 100, 153, 103]
    index, label = assign(centres, np.array([big, small, tiny], np.float32), np.array([0, 1, 0]), size, (8, 4))
    assert set(strides[index == 0]) == {8} and set(strides[index == 1]) == {4} and set(strides[index == 2]) == {4}
    fine = lambda x, y: 24 * 18 + int(y // 4) * 48 + int(x // 4)  # noqa: E731
    assert index[fine(151.5, 101.5)] == 2  # the tiny box still has its cell, at stride 4
    assert (index == 1).sum() > 1 and label[index == 1].tolist() == [1] * int((index == 1).sum())


def test_strides_are_checked_by_name() -> None:
    from robot.learn.detector import parse_strides

    assert parse_strides("8") == (8,) and parse_strides("8,4") == (8, 4)
    for bad in ("4", "8,4,2", "x", "4,8"):
        with pytest.raises(UsageError, match=r"`--strides` must be 8 or 8,4; got"):
            parse_strides(bad)


def test_the_stride_4_branch_trains_exports_and_loads(tmp_path: Path) -> None:
    from robot.learn.detector import train
    from robot.perception.detector import Detector

    data = write_dataset(tmp_path / "d", frames=2)
    out = tmp_path / "fine.onnx"
    train(train_args(data, out, size="128x96", epochs=2, strides="8,4"))
    card = read_card(out)
    assert card.outputs[0].shape == ("batch", 16 * 12 + 32 * 24, 4) and card.preprocess["strides"] == [8, 4]
    assert card.training["onnx_parity_max_abs"] <= 1e-4
    frame = cv2.imread(str(next((data / "test").glob("*/rgb/000000.png"))))
    boxes, _classes, _scores = Detector.load(out).detect_arrays(frame, score_threshold=0.0)
    assert len(boxes) and boxes[:, 2].max() <= 320 * 1.5


def test_detector_trains_exports_and_scores_through_onnxruntime(tmp_path: Path) -> None:
    from robot.eval.detector import evaluate, format_result
    from robot.learn.detector import train
    from robot.perception.detector import Detector

    data = write_dataset(tmp_path / "d")
    out = tmp_path / "detector.onnx"
    metrics = train(train_args(data, out))
    card = read_card(out)
    assert card.inputs[0].shape == ("batch", 3, 144, 192)
    assert [o.name for o in card.outputs] == ["boxes", "scores"] and card.outputs[1].shape == ("batch", 432, 2)
    assert card.classes == tuple(CLASSES) and card.training["onnx_parity_max_abs"] <= 1e-4
    assert card.training["onnx_parity_units"] == "boxes / 192 px, scores"
    assert card.training["loss_history"][-1] < card.training["loss_history"][0]
    assert card.latency_ms["threads_1"]["median"] > 0
    result = evaluate(argparse.Namespace(data=data, model=out, json=True))
    assert result["frames"] == 8 and result["objects"] == 16 and result["ignored"] == 8
    for key in ("map50", "map50_95", "precision", "recall"):
        assert 0.0 <= result[key] <= 1.0
    assert result["map50"] == metrics["map50"] and result["map50_95"] <= result["map50"]
    assert result["fps"] > 0 and result["fps_pi4_estimate"] == pytest.approx(result["fps"] / 10, abs=0.1)
    assert "mAP@0.5" in format_result(result)

    detector = Detector.load(out)
    frame = cv2.imread(str(next((data / "test").glob("*/rgb/000000.png"))))
    found = detector(frame)
    assert all(d.label in CLASSES and 0 <= d.score <= 1 for d in found)
    assert all(0 <= d.bbox[0] < d.bbox[2] and d.bbox[2] <= 320 * 1.5 for d in found)


def test_bad_data_and_wrong_models_are_refused_by_name(tmp_path: Path) -> None:
    from robot.eval.detector import evaluate
    from robot.learn.detector import train
    from robot.perception.detector import Detector

    data = write_dataset(tmp_path / "d", frames=2)
    meta = json.loads((data / "dataset.json").read_text())
    (data / "dataset.json").write_text(json.dumps({**meta, "obstacle_classes": ["box"]}))
    with pytest.raises(UsageError, match=r"object class 'bin' is not one of the dataset's obstacle_classes \['box'\]"):
        train(train_args(data, tmp_path / "x.onnx"))
    with pytest.raises(UsageError, match="needs --data DIR"):
        evaluate(argparse.Namespace(data=None, model=None, json=False))
    with pytest.raises(ModelError, match="model file not found"):
        Detector.load(tmp_path / "none.onnx")


def test_size_sets_the_input_and_the_grid(tmp_path: Path) -> None:
    """``--size``: the network, its cells and the card follow it; the runtime reads the size
    from the card and scales the boxes back to the frame."""
    from robot.learn.detector import STRIDE, parse_size, train
    from robot.perception.detector import Detector

    data = write_dataset(tmp_path / "d", frames=2)
    out = tmp_path / "small.onnx"
    train(train_args(data, out, size="128x96", epochs=1))
    card = read_card(out)
    assert card.inputs[0].shape == ("batch", 3, 96, 128) and card.preprocess["size"] == [128, 96]
    assert card.outputs[0].shape == ("batch", (128 // STRIDE) * (96 // STRIDE), 4)
    detector = Detector.load(out)
    assert detector.size == (128, 96)
    frame = cv2.imread(str(next((data / "test").glob("*/rgb/000000.png"))))
    boxes, _classes, _scores = detector.detect_arrays(frame, score_threshold=0.0)
    assert len(boxes) and boxes[:, 2].max() > 128  # in frame pixels, not the input's
    for bad in ("200x150", "32x32", "big"):
        with pytest.raises(UsageError, match="`--size`"):
            parse_size(bad)


def test_progressive_resizing_plans_the_early_epochs_smaller_and_refuses_bad_plans() -> None:
    from robot.learn.detector import parse_progressive

    assert parse_progressive("none", (320, 240), 3) == [(320, 240)] * 3
    # not given: the shipped recipe's first epoch at 192x144, where that is smaller and leaves epochs
    assert parse_progressive(None, (320, 240), 3) == [(192, 144)] + [(320, 240)] * 2
    assert parse_progressive(None, (192, 144), 3) == [(192, 144)] * 3
    assert parse_progressive(None, (320, 240), 1) == [(320, 240)]
    assert parse_progressive("192x144:2,256x192:1", (320, 240), 5) == [(192, 144)] * 2 + [(256, 192)] + [(320, 240)] * 2
    for bad, message in (("192x144", "expected WxH:EPOCHS"), ("192x144:0", "expected WxH:EPOCHS"),
                         ("400x304:1", "larger than --size 320x240"), ("192x144:5", "leave none of the 5"),
                         ("200x150:1", "`--size`")):
        with pytest.raises(UsageError, match=message):
            parse_progressive(bad, (320, 240), 5)


def test_progressive_training_ends_at_the_final_size_and_records_the_plan(tmp_path: Path) -> None:
    """The early epochs at a smaller input: the exported network and its card have the final
    size, the card lists each epoch's size, and the loss still falls."""
    from robot.learn.detector import STRIDE, train

    data = write_dataset(tmp_path / "d", frames=4)
    out = tmp_path / "progressive.onnx"
    train(train_args(data, out, size="192x144", progressive="128x96:3", epochs=8))
    card = read_card(out)
    assert card.inputs[0].shape == ("batch", 3, 144, 192)
    assert card.outputs[0].shape == ("batch", (192 // STRIDE) * (144 // STRIDE), 4)
    assert card.training["input_sizes"] == ["128x96"] * 3 + ["192x144"] * 5
    assert card.training["loss_history"][-1] < card.training["loss_history"][0]


def test_export_size_exports_the_trained_weights_at_another_input(tmp_path: Path) -> None:
    from robot.learn.detector import train
    from robot.perception.detector import Detector

    data = write_dataset(tmp_path / "d", frames=4)
    out = tmp_path / "small.onnx"
    train(train_args(data, out, size="128x96", epochs=1, strides="8,4", export_size="96x64"))
    card = read_card(out)
    assert card.inputs[0].shape == ("batch", 3, 64, 96) and card.preprocess["size"] == [96, 64]
    assert card.outputs[0].shape == ("batch", 12 * 8 + 24 * 16, 4)
    assert card.training["input_sizes"] == ["128x96"] and card.training["export_size"] == "96x64"
    assert card.training["onnx_parity_units"] == "boxes / 96 px, scores"
    frame = cv2.imread(str(next((data / "test").glob("*/rgb/000000.png"))))
    boxes, _classes, _scores = Detector.load(out).detect_arrays(frame, score_threshold=0.0)
    assert len(boxes)


def test_from_onnx_exports_trained_weights_again_and_records_the_training_command(tmp_path: Path) -> None:
    from robot.cli import main
    from robot.commands.train import with_flag
    from robot.inference import OnnxModel
    from robot.learn.detector import preprocess, train

    assert with_flag(["train", "x", "--export-size", "1x1", "--a"], "--export-size", "2x2") == ["train", "x", "--a",
                                                                                                  "--export-size", "2x2"]
    assert with_flag(["train", "x", "--export-size=1x1"], "--export-size", None) == ["train", "x"]
    data = write_dataset(tmp_path / "d", frames=4)
    recipe = ["--size", "128x96", "--epochs", "1", "--strides", "8,4", "--progressive", "none", "--batch", "8",
              "--threads", "1"]
    first = tmp_path / "m" / "detector.onnx"
    assert main(["train", "detector", "--data", str(data), *recipe, "--out", str(first), "--json"]) == 0
    trained = read_card(first).training["command"]
    assert trained == ["train", "detector", "--data", str(data), *recipe]
    small = tmp_path / "small.onnx"
    assert main(["train", "detector", "--data", str(data), "--size", "128x96", "--strides", "8,4", "--from-onnx",
                 str(first), "--export-size", "96x64", "--out", str(small), "--json"]) == 0
    old, new = read_card(first), read_card(small)
    # `robot train all` trains the weights again, then exports them at the re-export's size
    assert new.training["command"] == [*trained, "--export-size", "96x64"] and new.preprocess["size"] == [96, 64]
    assert new.training["loss_history"] == old.training["loss_history"] and new.dataset == old.dataset
    assert new.training["exported_again"]["from"] == str(first) and len(new.training["exported_again"]["sha256"]) == 64
    # and back from the re-exported file at the trained size: the first file's outputs and scores
    again = tmp_path / "again.onnx"
    metrics = train(train_args(data, again, size="128x96", strides="8,4", from_onnx=small))
    assert metrics["map50"] == pytest.approx(old.metrics["map50"], abs=1e-6)
    frame = cv2.imread(str(next((data / "test").glob("*/rgb/000000.png"))))
    x = preprocess(frame, (128, 96))
    for a, b in zip(OnnxModel(first, threads=1).run(x), OnnxModel(again, threads=1).run(x), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)
    with pytest.raises(UsageError, match="--from-onnx"):
        train(train_args(data, tmp_path / "x.onnx", from_onnx=tmp_path / "none.onnx"))

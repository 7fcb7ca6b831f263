"""The U-Net path segmentation: IoU (eq 28), data sources, training with export and card,
``robot eval segment`` against the colour baseline, and the runtime follower's geometry."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.types import Frame
from robot.app import ground_plane
from robot.config import Config
from robot.errors import UsageError
from robot.eval.segment import evaluate, format_result, iou
from robot.inference import ModelCard, ModelError, OnnxModel, TensorSpec, read_card, write_card
from robot.learn import segment as learn
from robot.perception.path import ColourPathFollower
from robot.perception.segment import SegmentPathFollower
from tests.dataset_fixture import write_tiny_dataset

TAPE_BGR = (200, 60, 20)  # blue tape, inside the default [path] HSV box
LABELS = {"background": 0, "floor": 1, "tape": 2, "wall": 3, "box": 5}


def render(cfg: Config, offset: float, bend: float = 0.0, *, floor_grey: int = 110):
    """A floor with a 5 cm tape at lateral offset ``offset + bend * x^2``, a wall above the
    horizon and a box; BGR frame and its label ids (ids of LABELS)."""
    fx, fy = ground_plane(cfg).floor_maps()
    floor = np.isfinite(fx)
    x = np.nan_to_num(fx)
    bgr = np.full((240, 320, 3), floor_grey, np.uint8)
    labels = np.full((240, 320), LABELS["floor"], np.uint8)
    bgr[~floor] = (180, 180, 180)
    labels[~floor] = LABELS["wall"]
    tape = floor & (np.abs(fy - (offset + bend * x * x)) < 0.025) & (x < 2.5)
    bgr[tape] = TAPE_BGR
    labels[tape] = LABELS["tape"]
    box = floor & (np.abs(fy + 0.3) < 0.08) & (np.abs(x - 0.9) < 0.08)
    bgr[box] = (40, 120, 200)
    labels[box] = LABELS["box"]
    return bgr, labels


def frame_of(bgr: np.ndarray, t: float = 1.0) -> Frame:
    return Frame(t=t, seq=1, bgr=bgr, gray=cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


def write_robot_dataset(root: Path) -> Path:
    """A tiny robot-dataset/1 folder: worlds w0/w1 train, w2 val, w3 test."""
    cfg = Config()
    cam = ground_plane(cfg).camera
    splits = {"train": ["w0", "w1"], "val": ["w2"], "test": ["w3"]}
    rng = np.random.default_rng(5)
    for split, worlds in splits.items():
        for world in worlds:
            folder = root / split / f"{world}-s0"
            (folder / "rgb").mkdir(parents=True)
            (folder / "labels").mkdir()
            lines = []
            for k in range(4):
                name = f"{k:06d}"
                bgr, labels = render(cfg, rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1),
                                     floor_grey=int(rng.integers(80, 140)))
                cv2.imwrite(str(folder / "rgb" / f"{name}.png"), bgr)
                cv2.imwrite(str(folder / "labels" / f"{name}.png"), labels)
                lines.append(json.dumps({
                    "frame": name, "t": 0.1 * k, "world": world, "room": f"{world}/main", "place": "office",
                    "pose": [0.0, 0.0, 0.0], "camera": {}, "lighting": {}, "augment": {}, "objects": [],
                }))
            (folder / "index.jsonl").write_text("\n".join(lines) + "\n")
    meta = {
        "format": "robot-dataset/1",
        "camera": {"width": 320, "height": 240, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                   "height_m": cfg.robot.camera_height_m, "pitch_deg": cfg.robot.camera_pitch_deg,
                   "x_m": cfg.robot.camera_x_m},
        "labels": LABELS, "obstacle_classes": ["box"], "places": ["office"], "splits": splits, "generator": {},
        "hash": "fixture",
    }
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


def train_args(data: Path, out: Path, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    learn.add_arguments(parser)
    return parser.parse_args(["--data", str(data), "--out", str(out), "--json", *extra])


TINY = ("--size", "64x48", "--widths", "4,8,8", "--epochs", "2", "--batch-size", "4")


# -- eq 28 ----------------------------------------------------------------------------------------
def test_iou_is_intersection_over_union_of_the_masks() -> None:
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[0, :4] = True  # 4 pixels
    b[0, 2:] = True  # 2 of them...
    b[1, :2] = True  # ...and 2 more
    assert iou(a, b) == pytest.approx(2 / 6)
    assert iou(a, a) == 1.0
    assert iou(a, ~a) == 0.0
    assert iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0
    valid = np.ones((4, 4), bool)
    valid[1] = False  # leave out the row b adds
    assert iou(a, b, valid) == pytest.approx(2 / 4)
    with pytest.raises(ValueError, match="masks differ in shape"):
        iou(a, b[:2])


# -- options and data sources ---------------------------------------------------------------------
def test_label_map_and_size_options() -> None:
    assert learn.parse_label_map(["3=road"]) == {3: "road"}
    assert learn.parse_label_map(["1=floor,2=path", "11=ignore"]) == {1: "floor", 2: "path", 11: "ignore"}
    assert learn.parse_label_map(None) is None
    for bad in ("road", "3road", "300=road", "x=road", "3=2bad"):
        with pytest.raises(UsageError, match="`--label-map`: expected ID=CLASS"):
            learn.parse_label_map([bad])
    with pytest.raises(UsageError, match="label id 3 mapped twice"):
        learn.parse_label_map(["3=road", "3=kerb"])
    assert learn.parse_size("128x96") == (128, 96)
    with pytest.raises(UsageError, match="`--size`: width and height must be multiples of 8"):
        learn.parse_size("130x96")
    with pytest.raises(UsageError, match="must be multiples of 16"):
        learn.parse_widths("8,16,32,64", (120, 96))


def write_folder(root: Path, n: int = 10, *, road: int = 7) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    rng = np.random.default_rng(1)
    for k in range(n):
        img = rng.integers(0, 255, (36, 48, 3), dtype=np.uint8)
        lab = np.full((36, 48), 2, np.uint8)
        lab[18:] = road
        img[18:] = (60, 60, 60)
        lab[0, 0] = 11
        cv2.imwrite(str(root / "images" / f"f{k:02d}.jpg"), img)
        cv2.imwrite(str(root / "labels" / f"f{k:02d}.png"), lab)
    return root


def test_folder_split_is_seeded_and_classes_follow_the_label_map(tmp_path: Path) -> None:
    root = write_folder(tmp_path / "real")
    data = learn.open_segment_data(root, label_map={7: "road", 11: "ignore"}, seed=3)
    assert data.classes == ("other", "road") and data.path_class == "road"
    assert len(data.splits["test"]) == 3 and len(data.splits["train"]) == 7
    again = learn.open_segment_data(root, label_map={7: "road", 11: "ignore"}, seed=3)
    assert [p.name for p in again.splits["test"]] == [p.name for p in data.splits["test"]]
    rgb, cls = learn.read_pair(data.splits["test"][0], data.lut)
    assert rgb.shape == (36, 48, 3) and cls[0, 0] == learn.IGNORE and cls[20, 5] == 1 and cls[5, 5] == 0
    with pytest.raises(UsageError, match="needs it, e.g. --label-map 3=road"):
        learn.open_segment_data(root)
    with pytest.raises(UsageError, match="`--path-class`: 'kerb' is not one of the mapped classes"):
        learn.open_segment_data(root, label_map={7: "road"}, path_class="kerb")
    with pytest.raises(UsageError, match="none of the folder pairs"):
        learn.open_segment_data(tmp_path, label_map={7: "road"})
    cv2.imwrite(str(root / "labels" / "f00.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(UsageError, match=r"f00.png: 10x10 but its image f00.jpg is 48x36"):
        learn.read_pair(learn.Pair(root / "images" / "f00.jpg", root / "labels" / "f00.png", "f00"), data.lut)


def test_robot_dataset_maps_tape_to_path_and_keeps_its_splits(tmp_path: Path) -> None:
    root = write_tiny_dataset(tmp_path / "ds", frames_per_world=2)  # the real renderer
    data = learn.open_segment_data(root)
    assert data.classes == learn.ROBOT_CLASSES == ("other", "floor", "path", "wall", "obstacle")
    assert data.path_index == 2
    assert {k: len(v) for k, v in data.splits.items()} == {"train": 2, "val": 2, "test": 2}
    assert all(p.name.startswith("test/clutter-s0/") for p in data.splits["test"])
    rgb, cls = learn.read_pair(data.splits["train"][0], data.lut)
    ids = cv2.imread(str(data.splits["train"][0].label), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (240, 320, 3) and np.array_equal(cls == 2, ids == 2) and np.array_equal(cls == 1, ids == 1)
    assert np.array_equal(cls == 3, ids == 3)  # walls
    assert np.array_equal(cls == 4, ids >= 5)  # every obstacle class: "obstacle"
    assert np.all(cls[(ids == 0) | (ids == 4)] == 0)  # background, the robot: "other"
    assert list(data.lut[:10]) == [0, 1, 2, 3, 0, 4, 4, 4, 4, 4]  # the label ids of drivers.sim.mjcf.LABELS
    (tmp_path / "ds" / "dataset.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(UsageError, match="`format` must be 'robot-dataset/1'; got 'something-else'"):
        learn.open_segment_data(tmp_path / "ds")


# -- training, export, card, evaluation -----------------------------------------------------------
def test_train_exports_checked_onnx_with_card_and_eval_reproduces_its_figures(tmp_path: Path) -> None:
    data = write_robot_dataset(tmp_path / "ds")
    out = tmp_path / "seg.onnx"
    metrics = learn.train(train_args(data, out, *TINY))
    card = read_card(out)
    assert card.task == "segmentation" and card.classes == ("other", "floor", "path", "wall", "obstacle")
    assert card.inputs[0].shape == ("batch", 3, 48, 64) and card.outputs[0].shape == ("batch", 5, 48, 64)
    assert card.preprocess["path_class"] == "path" and card.preprocess["size"] == [64, 48]
    assert card.training["onnx_parity_max_abs"] <= 1e-4 and len(card.training["history"]) == 2
    assert card.latency_ms["threads_1"]["median"] > 0 and card.dataset["frames"]["test"] == 4
    assert 0.0 <= metrics["iou"] <= 1.0 and metrics["frames"] == 4
    # on clean blue tape the colour threshold is right wherever it looks
    assert metrics["roi"]["baseline_iou"] > 0.9
    assert metrics["baseline_iou"] < metrics["roi"]["baseline_iou"]  # it does not look above roi_top or far away
    result = evaluate(argparse.Namespace(data=data, model=out, json=True))
    assert result["iou"] == metrics["iou"] and result["baseline_iou"] == metrics["baseline_iou"]
    assert result["dataset_hash_matches"] and result["follower_ms"]["median"] > 0
    text = format_result(result)
    assert "path IoU (path, eq 28)" in text and "colour baseline" in text


def test_train_on_a_folder_and_eval_scores_the_same_held_out_images(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from robot.learn import folders

    root = write_folder(tmp_path / "real")
    out = tmp_path / "real.onnx"
    # no --epochs: the folder's training images at batch 4 make too few steps in the recipe's 10 epochs
    monkeypatch.setattr(folders, "MIN_STEPS", 100)
    metrics = learn.train(
        train_args(root, out, "--label-map", "7=road", "--label-map", "11=ignore", "--size", "48x32", "--widths",
                   "4,8", "--batch-size", "4")
    )
    card = read_card(out)
    steps = -(-card.training["train_frames"] // 4)
    assert card.training["epochs"] == max(10, -(-100 // steps)) > 10 and len(card.training["history"]) == card.training["epochs"]
    assert card.classes == ("other", "road") and card.dataset["format"] == "image-folders"
    assert len(card.dataset["test"]) == 3 and metrics["baseline_iou"] is None and "roi" not in metrics
    result = evaluate(argparse.Namespace(data=root, model=out, json=True))
    assert result["frames"] == 3 and result["iou"] == metrics["iou"]
    with pytest.raises(UsageError, match="needs --data DIR"):
        evaluate(argparse.Namespace(data=None, model=out, json=True))


# -- the runtime follower -------------------------------------------------------------------------
def blue_model(path: Path, size: tuple[int, int] = (160, 120), *, task: str = "segmentation") -> OnnxModel:
    """A real ONNX graph (one 1x1 convolution) that calls blue-not-red pixels path, the rest floor:
    stands in for a trained network with a known answer."""
    import onnx
    from onnx import TensorProto, helper

    w, h = size
    weight = np.zeros((3, 3, 1, 1), np.float32)
    weight[2, 2, 0, 0], weight[2, 0, 0, 0] = 2.0, -2.0  # path logit 2 (B - R) - 1 in normalised units
    bias = np.array([-5.0, 0.0, -1.0], np.float32)
    graph = helper.make_graph(
        [helper.make_node("Conv", ["image", "W", "B"], ["logits"])], "blue",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, h, w])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", 3, h, w])],
        initializer=[helper.make_tensor("W", TensorProto.FLOAT, weight.shape, weight.ravel()),
                     helper.make_tensor("B", TensorProto.FLOAT, bias.shape, bias)],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 10
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    card = ModelCard(
        name="segment", task=task, inputs=(TensorSpec("image", ("batch", 3, h, w)),),
        outputs=(TensorSpec("logits", ("batch", 3, h, w)),),
        preprocess={"size": [w, h], "channels": "rgb", "layout": "NCHW", "mean": list(learn.MEAN),
                    "std": list(learn.STD), "path_class": "path"},
        classes=("other", "floor", "path"),
    )
    write_card(path, card)
    return OnnxModel(path, threads=1)


@pytest.fixture
def followers(tmp_path: Path):
    cfg = Config()
    ground = ground_plane(cfg)
    kw = {"lookahead_m": 0.35, "black_luma": 8}
    model = blue_model(tmp_path / "blue.onnx")
    return cfg, SegmentPathFollower(cfg.path, ground, model, **kw), ColourPathFollower(cfg.path, ground, **kw)


@pytest.mark.parametrize(("offset", "bend"), [(0.0, 0.0), (-0.08, 0.0), (0.08, 0.0), (0.0, 0.3)])
def test_follower_on_the_network_mask_steers_like_the_geometry_says(followers, offset, bend) -> None:
    cfg, seg, colour = followers
    bgr, labels = render(cfg, offset, bend)
    est = seg.estimate(frame_of(bgr, t=4.5))
    ref = colour.estimate(frame_of(bgr, t=4.5))
    assert est.found and est.frame_ok and est.t == 4.5
    assert est.target_x_m == pytest.approx(ref.target_x_m, abs=0.01)
    assert est.target_y_m == pytest.approx(ref.target_y_m, abs=0.01)
    assert est.target_y_m == pytest.approx(offset + bend * est.target_x_m**2, abs=0.015)
    assert est.curvature_1_m == pytest.approx(2 * est.target_y_m / (est.target_x_m**2 + est.target_y_m**2), rel=1e-6)
    assert iou(seg.path_mask(frame_of(bgr)), labels == LABELS["tape"]) > 0.85


def test_follower_reports_no_tape_dark_frames_and_wrong_sizes(followers) -> None:
    cfg, seg, _colour = followers
    bgr, _ = render(cfg, 5.0)  # tape far off to the side: out of view
    est = seg.estimate(frame_of(bgr))
    assert not est.found and est.frame_ok
    black = np.zeros((240, 320, 3), np.uint8)
    est = seg.estimate(frame_of(black))
    assert not est.found and not est.frame_ok
    with pytest.raises(ValueError, match="expects 320x240 frames; got"):
        seg.estimate(frame_of(np.zeros((120, 160, 3), np.uint8)))


def test_follower_refuses_a_model_that_is_not_a_path_segmenter(tmp_path: Path) -> None:
    cfg = Config()
    model = blue_model(tmp_path / "cls.onnx", task="classify")
    with pytest.raises(ModelError, match=r"cls.onnx: the card's task is 'classify'; a path follower needs a 'segmentation'"):
        SegmentPathFollower(cfg.path, ground_plane(cfg), model, lookahead_m=0.35, black_luma=8)
    model = blue_model(tmp_path / "seg.onnx")
    card = read_card(model.path)
    write_card(model.path, ModelCard(**{**card.__dict__, "preprocess": {**card.preprocess, "path_class": "tape"}}))
    with pytest.raises(ModelError, match=r"preprocess.path_class 'tape' is not one of the card's classes"):
        SegmentPathFollower(cfg.path, ground_plane(cfg), OnnxModel(model.path), lookahead_m=0.35, black_luma=8)


def test_the_detector_shares_the_followers_network_and_needs_its_obstacle_class(tmp_path: Path) -> None:
    from robot.app import path_follower, segmenter

    model = blue_model(tmp_path / "segment.onnx")  # classes other, floor, path
    cfg = Config().replace("models", dir=str(tmp_path))
    follower = path_follower(cfg, ground_plane(cfg))
    with pytest.raises(ModelError, match=(
        r"segment.onnx: `\[detect\] appearance = \"segment\"` needs a segmentation model with an 'obstacle' "
        r"class; its classes are \['other', 'floor', 'path'\]"
    )):
        segmenter(cfg, follower)
    net, index = segmenter(cfg.replace("detect", appearance="off"), follower)
    assert net is follower.segmenter and index is None  # the follower's network, no cue
    card = read_card(model.path)
    write_card(model.path, ModelCard(**{**card.__dict__, "classes": ("other", "obstacle", "path")}))
    colour = path_follower(cfg.replace("models", path_follower="colour"), ground_plane(cfg))
    net, index = segmenter(cfg.replace("models", path_follower="colour"), colour)
    assert net is not None and index == 1  # loaded for the detector alone
    frame = frame_of(render(cfg, 0.0)[0], t=2.5)
    seg = net.segment(frame)
    assert (seg.t, seg.seq, seg.size) == (2.5, frame.seq, (320, 240))
    assert seg.mask(1).shape == (240, 320) and seg.mask(1).dtype == bool


def test_the_exported_graph_is_the_trained_unet_rewritten_and_loads_back(tmp_path: Path) -> None:
    import torch

    from robot.learn.common import load_onnx_weights

    torch.manual_seed(1)
    model = learn.build_unet(5, (4, 8, 8)).eval()
    with torch.no_grad():
        model.head.bias.uniform_(-1, 1)  # a bias that differs within each 2x2 cell
    x = torch.rand(2, 3, 48, 64)
    rewritten = learn.export_form(model)
    np.testing.assert_allclose(rewritten(x).detach().numpy(), model(x).detach().numpy(), atol=1e-5)
    from robot.learn.common import export_onnx

    export_onnx(rewritten, (x,), tmp_path / "s.onnx", input_names=["image"], output_names=["logits"], reference=model)
    import onnx

    ops = {n.op_type for n in onnx.load(str(tmp_path / "s.onnx")).graph.node}
    assert "DepthToSpace" not in ops and "Transpose" not in ops  # no pixel (un)shuffle left in the graph
    back = learn.build_unet(5, (4, 8, 8))
    load_onnx_weights(back, tmp_path / "s.onnx", convert=learn.from_export_form)
    for (name, a), b in zip(model.state_dict().items(), back.state_dict().values(), strict=True):
        if "running" not in name and "num_batches" not in name and not name.startswith("down.0.1"):
            np.testing.assert_allclose(b.numpy(), a.numpy(), atol=1e-6, err_msg=name)
    np.testing.assert_allclose(back(x).detach().numpy(), model(x).detach().numpy(), atol=1e-5)


def test_from_onnx_exports_a_trained_model_again_keeping_its_training_record(tmp_path: Path) -> None:
    data = write_robot_dataset(tmp_path / "ds")
    first = tmp_path / "seg.onnx"
    learn.train(train_args(data, first, *TINY))
    again = tmp_path / "again.onnx"
    metrics = learn.train(train_args(data, again, *TINY, "--from-onnx", str(first)))
    old, new = read_card(first), read_card(again)
    assert new.training["history"] == old.training["history"] and new.dataset == old.dataset
    assert new.training["exported_again"]["from"] == str(first) and len(new.training["exported_again"]["sha256"]) == 64
    assert new.training["onnx_parity_max_abs"] <= 1e-4 and metrics["iou"] == pytest.approx(old.metrics["iou"], abs=1e-3)
    x = np.random.default_rng(0).random((1, 3, 48, 64), np.float32)
    a, b = (OnnxModel(p, threads=1).run(x)[0] for p in (first, again))
    np.testing.assert_allclose(a, b, atol=1e-4)
    with pytest.raises(UsageError, match="--from-onnx"):
        learn.train(train_args(data, tmp_path / "x.onnx", *TINY, "--from-onnx", str(tmp_path / "missing.onnx")))

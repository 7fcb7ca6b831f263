"""robot train classifier / robot eval classifier / the runtime obstacle classifier, on tiny
synthetic data (red boxes and blue bins on a floor; tests/test_place.py writes the dataset)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from robot.errors import UsageError
from robot.inference import OnnxModel, read_card
from robot.perception.classify import BACKGROUND, crop_box
from robot.state import Frame
from tests.test_place import eval_args, train_args, write_fixture_dataset

CLASSES = ("box", "bin", BACKGROUND)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    from robot.learn import classifier

    root = tmp_path_factory.mktemp("classifier")
    data = write_fixture_dataset(root / "data", {"train": 40, "val": 10, "test": 20}, seed=2)
    out = root / "classifier.onnx"
    metrics = classifier.train(train_args("classifier", data, out, "--epochs", "25", "--batch-size", "32", "--background", "2", "--size", "32"))
    return data, out, metrics


def test_training_writes_a_checked_model_and_its_card(trained: tuple[Path, Path, dict]) -> None:
    data, out, metrics = trained
    card = read_card(out)
    assert card.task == "classifier" and card.classes == CLASSES
    assert card.inputs[0].shape == ("batch", 3, 32, 32) and card.outputs[0].shape == ("batch", 3)
    assert card.preprocess["margin"] == 0.15 and card.preprocess["channels"] == "rgb"
    assert card.training["onnx_parity_max_abs"] <= 1e-4
    # LeNet-5: 3*6*25+6 + 6*16*25+16 + 400*120+120 + 120*84+84 + 84*3+3
    assert card.parameters == 456 + 2416 + 48120 + 10164 + 255
    crops = card.dataset["crops"]
    # two crops (exact and jittered box) per train object, one per test object, two backgrounds per frame
    assert crops["train"]["background"] == 80 and crops["test"]["background"] == 40
    assert crops["train"]["box"] + crops["train"]["bin"] == 2 * sum(
        len(json.loads(line)["objects"]) for f in (data / "train").glob("*/index.jsonl") for line in f.read_text().splitlines()
    )
    history = card.training["history"]
    assert history[-1]["loss"] < history[0]["loss"]
    assert metrics["split"] == "test" and card.metrics == metrics
    # easy data: far above chance (1/3) on the held-out world
    assert metrics["accuracy"] >= 0.9 and metrics["precision"] >= 0.85 and metrics["recall"] >= 0.85
    assert set(metrics["per_class"]) == set(CLASSES)
    table = metrics["obstacle_vs_background"]
    assert table["tp"] + table["fn"] == crops["test"]["box"] + crops["test"]["bin"]
    assert table["fp"] + table["tn"] == crops["test"]["background"]


def test_eval_reproduces_the_cards_test_figures(trained: tuple[Path, Path, dict]) -> None:
    from robot.eval import classifier

    data, out, metrics = trained
    result = classifier.evaluate(eval_args(data, out))
    for key in ("precision", "recall", "per_class", "confusion", "obstacle_vs_background", "crops"):
        assert result[key] == metrics[key]
    text = classifier.format_result(result)
    assert "confusion" in text and "Table III" in text and "background" in text
    json.dumps(result)


def test_score_counts_precision_and_recall_per_class() -> None:
    from robot.eval.classifier import score

    truth = np.array([0, 0, 0, 1, 1, 2, 2, 2])
    predicted = np.array([0, 0, 1, 1, 1, 2, 2, 0])
    result = score(predicted, truth, CLASSES)
    assert result["confusion"]["rows_true_cols_predicted"] == [[2, 1, 0], [0, 2, 0], [1, 0, 2]]
    assert result["per_class"]["box"] == {"precision": pytest.approx(2 / 3, abs=1e-5), "recall": pytest.approx(2 / 3, abs=1e-5), "support": 3}
    assert result["per_class"]["bin"]["precision"] == pytest.approx(2 / 3, abs=1e-5)
    assert result["per_class"]["bin"]["recall"] == 1.0
    assert result["per_class"][BACKGROUND] == {"precision": 1.0, "recall": pytest.approx(2 / 3, abs=1e-5), "support": 3}
    assert result["precision"] == pytest.approx((2 / 3 + 2 / 3 + 1) / 3, abs=1e-4)
    assert result["recall"] == pytest.approx((2 / 3 + 1 + 2 / 3) / 3, abs=1e-4)
    # obstacle (box or bin) against background: 5 true obstacles, all called obstacles; one background called a box
    assert result["obstacle_vs_background"] == {"tp": 5, "fp": 1, "fn": 0, "tn": 2, "precision": pytest.approx(5 / 6, abs=1e-5), "recall": 1.0}


def test_runtime_classifier_crops_frames_like_the_trainer(trained: tuple[Path, Path, dict]) -> None:
    from robot.learn.folders import read_rgb
    from robot.perception.classify import ObstacleClassifier

    data, out, _ = trained
    classifier = ObstacleClassifier(OnnxModel(out))
    folder = next((data / "test").glob("*-s0"))
    record = json.loads((folder / "index.jsonl").read_text().splitlines()[0])
    rgb = read_rgb(folder / "rgb" / f"{record['frame']}.png")
    frame = Frame(t=1.25, seq=3, bgr=np.ascontiguousarray(rgb[:, :, ::-1]), gray=cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    boxes = [o["bbox"] for o in record["objects"]]
    results = classifier.classify(frame, boxes)
    assert len(results) == len(boxes) and all(r.t == 1.25 for r in results)
    expected = classifier.probabilities([crop_box(rgb, b, margin=0.15, size=32) for b in boxes])
    for result, row in zip(results, expected, strict=True):
        assert result.probabilities == pytest.approx(tuple(row), abs=1e-6)
        assert result.label == CLASSES[int(np.argmax(row))] and result.is_obstacle == (result.label != BACKGROUND)
    assert [r.label for r in results] == [o["class"] for o in record["objects"]]
    assert classifier.classify(frame, []) == ()


def test_mirror_average_scores_a_crop_and_its_mirror_image_alike(trained: tuple[Path, Path, dict]) -> None:
    from dataclasses import replace

    from robot.learn.folders import read_rgb
    from robot.perception.classify import ObstacleClassifier, classifier_input

    data, out, _ = trained
    model = OnnxModel(out)
    classifier = ObstacleClassifier(model)
    assert model.card.preprocess["mirror_average"] is True and classifier.mirror_average
    folder = next((data / "test").glob("*-s0"))
    record = json.loads((folder / "index.jsonl").read_text().splitlines()[0])
    rgb = read_rgb(folder / "rgb" / f"{record['frame']}.png")
    crops = classifier.crops(rgb, [o["bbox"] for o in record["objects"]] + [[3, 4, 40, 30]])
    mirrored = [np.ascontiguousarray(c[:, ::-1]) for c in crops]
    p = classifier.probabilities(crops)
    np.testing.assert_allclose(p, classifier.probabilities(mirrored), atol=1e-6)
    plain = model.run(classifier_input(crops, model.card.preprocess))[0]
    flipped = model.run(classifier_input(mirrored, model.card.preprocess))[0]
    np.testing.assert_allclose(p, (plain + flipped) / 2, atol=1e-6)
    assert not np.allclose(plain, flipped, atol=1e-4)  # the network itself is not symmetric
    # a card without it: one plain run
    off = replace(model.card, preprocess={**model.card.preprocess, "mirror_average": False})
    single = ObstacleClassifier(OnnxModel(out, card=off))
    np.testing.assert_allclose(single.probabilities(crops), plain, atol=1e-6)


def test_crop_box_is_square_around_the_box_and_repeats_borders() -> None:
    image = np.zeros((40, 60, 3), np.uint8)
    image[10:20, 30:50] = 255  # a 20x10 box
    crop = crop_box(image, (30, 10, 50, 20), margin=0.0, size=20)
    # square of side 20 centred on the box: the box fills the middle 10 rows
    assert crop.shape == (20, 20, 3)
    assert crop[5:15].min() == 255 and crop[:4].max() == 0 and crop[16:].max() == 0
    corner = np.zeros((30, 30, 3), np.uint8)
    corner[:, :, 1] = 200
    edge = crop_box(corner, (0, 0, 10, 10), margin=0.5, size=16)
    assert edge[:, :, 1].min() == 200  # outside the image: the border pixels repeated
    with pytest.raises(ValueError, match="empty box"):
        crop_box(image, (5, 5, 5, 9), margin=0.1, size=32)


def test_class_folders_of_crops(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from robot.eval import classifier as classifier_eval
    from robot.learn import classifier, folders

    rng = np.random.default_rng(0)
    for name, colour in (("cup", (230, 30, 30)), ("shoe", (30, 30, 230))):
        (tmp_path / "crops" / name).mkdir(parents=True)
        for k in range(8):
            h, w = (20 + k, 30)
            image = np.clip(np.asarray(colour, np.float32) + rng.normal(0, 10, (h, w, 3)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(tmp_path / "crops" / name / f"{k}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    out = tmp_path / "mine.onnx"
    # no --epochs: 12 crops at batch 4 are 3 steps an epoch, so 66 steps take 22 epochs (the recipe's 20 would do 60)
    monkeypatch.setattr(folders, "MIN_STEPS", 66)
    metrics = classifier.train(train_args("classifier", tmp_path / "crops", out, "--batch-size", "4", "--holdout", "0.25",
                                          "--size", "40"))
    card = read_card(out)
    assert card.training["epochs"] == 22
    assert card.classes == ("cup", "shoe") and card.dataset["crops"] == {"train": 12, "held-out": 4}
    # LeNet-5's layers on 40x40 crops: 36 -> 18 -> 14 -> 7, so 16 x 7 x 7 into the first dense layer
    assert card.inputs[0].shape == ("batch", 3, 40, 40) and card.preprocess["size"] == [40, 40]
    assert card.parameters == 456 + 2416 + (16 * 7 * 7 * 120 + 120) + 10164 + (84 * 2 + 2)
    assert metrics["split"] == "held-out" and metrics["crops"] == 4 and "obstacle_vs_background" not in metrics
    result = classifier_eval.evaluate(eval_args(tmp_path / "crops", out))
    assert result["split"] == "held-out" and result["confusion"] == metrics["confusion"]


def test_bad_settings_are_usage_errors(tmp_path: Path) -> None:
    from robot.learn import classifier

    data = write_fixture_dataset(tmp_path / "data", {"train": 4, "val": 2, "test": 2})
    with pytest.raises(UsageError, match="--margin"):
        classifier.train(train_args("classifier", data, tmp_path / "m.onnx", "--margin", "2"))
    with pytest.raises(UsageError, match="--size >= 16; got .*, 8$"):
        classifier.train(train_args("classifier", data, tmp_path / "m.onnx", "--size", "8"))
    with pytest.raises(UsageError, match="gives no crops"):
        classifier.train(train_args("classifier", data, tmp_path / "m.onnx", "--min-box", "100", "--background", "0"))
    meta = json.loads((data / "dataset.json").read_text())
    meta["obstacle_classes"] = ["box"]
    (data / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(UsageError, match=r"class 'bin' is not one of \['box', 'background'\]"):
        classifier.train(train_args("classifier", data, tmp_path / "m.onnx"))


def test_crops_what_robot_dataset_writes(tmp_path: Path) -> None:
    from robot.learn.classifier import rendered_crops
    from robot.learn.folders import read_meta
    from tests.dataset_fixture import write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "rendered", frames_per_world=3)
    meta = read_meta(data)
    classes = (*meta["obstacle_classes"], BACKGROUND)
    crops = rendered_crops(data, "test", meta, classes, size=32, margin=0.15, min_box=8, min_pixels=60, min_visible=0.0,
                           background=1, jitter=False, seed=0)  # fmt: skip
    records = [json.loads(line) for f in (data / "test").glob("*/index.jsonl") for line in f.read_text().splitlines()]
    usable = [o for r in records for o in r["objects"] if o["pixels"] >= 60 and min(o["bbox"][2] - o["bbox"][0], o["bbox"][3] - o["bbox"][1]) >= 8]
    assert crops.images.shape[1:] == (32, 32, 3) and crops.images.dtype == np.uint8
    assert int(np.sum(crops.labels != classes.index(BACKGROUND))) == len(usable)
    assert 0 < int(np.sum(crops.labels == classes.index(BACKGROUND))) <= len(records)


def test_train_all_reruns_the_command_each_card_records(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``robot train MODEL`` records its arguments in the card; ``robot train all`` runs them
    again into another folder and gets the same model (seeded, deterministic)."""
    import json

    from robot.cli import main

    data = write_fixture_dataset(tmp_path / "data", {"train": 12, "val": 4, "test": 6}, seed=3)
    committed = tmp_path / "models"
    committed.mkdir()
    argv = ["train", "classifier", "--data", str(data), "--epochs", "3", "--threads", "1",
            "--out", str(committed / "classifier.onnx"), "--json"]
    assert main(argv) == 0
    card = json.loads((committed / "classifier.json").read_text())
    assert card["training"]["command"] == ["train", "classifier", "--data", str(data), "--epochs", "3", "--threads", "1"]
    capsys.readouterr()

    again = tmp_path / "again"
    assert main(["train", "all", "--cards", str(committed), "--models-dir", str(again), "--dry-run"]) == 0
    assert capsys.readouterr().out.strip() == (
        f"robot train classifier --data {data} --epochs 3 --threads 1 --out {again / 'classifier.onnx'}")
    assert not again.exists()
    assert main(["train", "all", "--cards", str(committed), "--models-dir", str(again), "--json"]) == 0
    regenerated = json.loads((again / "classifier.json").read_text())
    assert regenerated["metrics"] == card["metrics"]
    assert regenerated["training"]["history"] == card["training"]["history"]
    assert regenerated["training"]["command"] == card["training"]["command"]

    # a card without its command cannot be regenerated: one line naming it
    del card["training"]["command"]
    (committed / "classifier.json").write_text(json.dumps(card))
    capsys.readouterr()
    assert main(["train", "all", "--cards", str(committed), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{committed / 'classifier.json'}: `training.command` must be" in err


def test_train_refuses_stdout_redirected_onto_its_own_card(tmp_path: Path) -> None:
    """``robot train ... --out m.onnx --json > m.json`` would write the metrics over the card."""
    import subprocess
    import sys

    card = tmp_path / "m.json"
    with card.open("w") as stdout:
        done = subprocess.run(
            [sys.executable, "-m", "robot", "train", "classifier", "--data", str(tmp_path / "nowhere"),
             "--out", str(tmp_path / "m.onnx"), "--json"], stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=60)
    assert done.returncode == 2
    assert f"stdout is redirected to {card}, the model card this training writes" in done.stderr
    assert card.read_text() == ""

"""``robot train all`` and the datasets it needs: the card records the ``robot dataset``
command of a rendered dataset, ``--render`` renders a missing one frame for frame, and a
dataset whose hash is not the card's is refused before anything is trained."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from robot.cli import build_parser, main
from robot.commands.train import flag_value, rerooted, with_flag
from robot.learn.dataset import index_hash, open_dataset, render_command


def tiny(seed: int = 0) -> list[str]:
    """A tiny rendered dataset: one seed of three bundled worlds, four frames each (about 2 s)."""
    return ["dataset", "--worlds", "office,corridor,clutter", "--seeds", str(seed), "--frames-per-world", "4",
            "--split-test", "clutter", "--split-val", "corridor"]


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_flag_helpers_read_both_spellings_and_the_last_value_as_argparse_does(tmp_path: Path) -> None:
    command = ["train", "segment", "--data", "/a/sim-v4", "--epochs", "3", "--data=/b/sim-v6"]
    assert flag_value(command, "--data") == "/b/sim-v6"  # argparse keeps the last
    assert flag_value(command, "--epochs") == "3"
    assert flag_value(command, "--size") is None
    assert flag_value(["train", "place", "--data"], "--data") is None  # no value after it
    assert rerooted(command, tmp_path) == ["train", "segment", "--data", str(tmp_path / "sim-v4"), "--epochs", "3",
                                           f"--data={tmp_path / 'sim-v6'}"]
    assert with_flag(command, "--epochs", "5") == ["train", "segment", "--data", "/a/sim-v4", "--data=/b/sim-v6",
                                                   "--epochs", "5"]
    assert with_flag(command, "--data", None) == ["train", "segment", "--epochs", "3"]


def test_render_command_spells_the_plan_in_the_flags_robot_dataset_reads() -> None:
    """Generated worlds fold into ranges, seeds into ranges, empty splits stay empty, and
    parsing the command gives back the worlds, seeds and splits of the dataset.json."""
    from robot.commands.dataset import _seeds, world_names

    meta = {
        "splits": {"train": ["office", "generated_0", "generated_1", "generated_2", "generated_5"], "val": [],
                   "test": ["office_c", "atrium"]},
        "generator": {"command": "robot dataset", "worlds": ["atrium", "office", "office_c", "generated:0", "generated:1",
                                                             "generated:2", "generated:5"],
                      "seeds": [0, 1, 2, 3, 7], "val_seeds": [7], "test_seeds": [], "looks": "kind",
                      "frames_per_world": 200, "augment": 0.4, "height_jitter_m": 0.002, "pitch_jitter_deg": 0.25},
    }  # fmt: skip
    command = render_command(meta)
    assert command is not None
    args = build_parser().parse_args([*command, "--out", "unused"])
    assert args.worlds == "atrium,office,office_c,generated:0-2,generated:5"
    assert world_names(args.worlds) == meta["generator"]["worlds"]
    assert args.seeds == "0-3,7" and _seeds(args.seeds) == [0, 1, 2, 3, 7]
    assert args.val_seeds == "7" and args.test_seeds == ""
    assert args.split_test == "office_c,atrium" and args.split_val == ""
    assert (args.frames_per_world, args.augment, args.height_jitter_m, args.pitch_jitter_deg) == (200, 0.4, 0.002, 0.25)
    # a folder not written by `robot dataset` has no command
    assert render_command({"splits": meta["splits"], "generator": {"command": "my own renderer"}}) is None
    assert render_command({"splits": meta["splits"]}) is None


def test_render_command_renders_the_same_dataset_again(tmp_path: Path) -> None:
    """The command read back from dataset.json renders the very same files: records, hash and PNGs."""
    first = tmp_path / "first"
    assert main([*tiny(), "--out", str(first)]) == 0
    command = render_command(open_dataset(first).meta)
    assert command is not None
    again = tmp_path / "again"
    assert main([*command, "--out", str(again)]) == 0
    assert index_hash(again) == index_hash(first) == open_dataset(again).meta["hash"]
    assert _files(again) == _files(first)


@pytest.fixture(scope="module")
def committed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """A classifier trained on a rendered dataset, in a folder of committed models."""
    root = tmp_path_factory.mktemp("train_all")
    data = root / "data" / "tiny"
    assert main([*tiny(), "--out", str(data)]) == 0
    models = root / "models"
    models.mkdir()
    assert main(["train", "classifier", "--data", str(data), "--size", "32", "--epochs", "2", "--threads", "1",
                 "--out", str(models / "classifier.onnx")]) == 0
    return data, models, json.loads((models / "classifier.json").read_text())


def test_the_card_records_how_to_render_its_dataset(committed: tuple[Path, Path, dict]) -> None:
    data, _, card = committed
    assert card["dataset"]["command"] == render_command(open_dataset(data).meta)
    assert card["dataset"]["hash"] == open_dataset(data).meta["hash"]


def test_train_all_renders_a_missing_dataset_and_trains_the_same_model(
    committed: tuple[Path, Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, models, card = committed
    root = tmp_path / "elsewhere"
    render = " ".join(shlex.quote(a) for a in card["dataset"]["command"])
    again = tmp_path / "again"
    base = ["train", "all", "--cards", str(models), "--models-dir", str(again), "--data-root", str(root)]
    capsys.readouterr()

    # not there, no --render: the run stops before training, naming the folder and the command that renders it
    assert main(base) == 2
    err = capsys.readouterr().err
    assert f"{root / 'tiny'} ({models / 'classifier.json'} was trained on it): no such dataset; render it with" in err
    assert f"robot {render} --out {root / 'tiny'}" in err and err.count("\n") == 1
    assert not again.exists()

    # the dry run says so too, and with --render it prints the render before the training
    assert main([*base, "--dry-run"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines() == [f"robot train classifier --data {root / 'tiny'} --size 32 --epochs 2 --threads 1 "
                                f"--out {again / 'classifier.onnx'}"]
    assert err.startswith(f"# {root / 'tiny'} ({models / 'classifier.json'} was trained on it): no such dataset")
    assert main([*base, "--dry-run", "--render"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0] == f"robot {render} --out {root / 'tiny'}" and len(out.splitlines()) == 2
    assert err == "" and not root.exists()

    # a render that stopped half-way (split folders, no dataset.json) is rendered again over itself
    (root / "tiny" / "train" / "office-s0").mkdir(parents=True)
    assert main([*base, "--dry-run", "--render"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0] == f"robot {render} --out {root / 'tiny'} --overwrite" and err == ""
    assert main(base) == 2
    assert f"{root / 'tiny'} ({models / 'classifier.json'} was trained on it): an unfinished render (no dataset.json)" in capsys.readouterr().err

    # --render: the very dataset (its hash is the card's) and the very model
    assert main([*base, "--render", "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["classifier"] == card["metrics"]  # the render's summary goes to stderr
    assert f"to {root / 'tiny'}" in err
    assert open_dataset(root / "tiny").meta["hash"] == card["dataset"]["hash"]
    assert _files(root / "tiny") == _files(data)
    regenerated = json.loads((again / "classifier.json").read_text())
    assert regenerated["metrics"] == card["metrics"]
    assert regenerated["training"]["history"] == card["training"]["history"]
    assert regenerated["dataset"]["command"] == card["dataset"]["command"]


def test_train_all_refuses_a_dataset_that_is_not_the_cards(
    committed: tuple[Path, Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Another dataset under the card's folder name: refused before any training (the hashes
    named), also by the dry run; ``--any-data`` trains on it."""
    _, models, card = committed
    other = tmp_path / "root" / "tiny"
    assert main([*tiny(seed=1), "--out", str(other)]) == 0
    found = open_dataset(other).meta["hash"]
    assert found != card["dataset"]["hash"]
    again = tmp_path / "again"
    base = ["train", "all", "--cards", str(models), "--models-dir", str(again), "--data-root", str(other.parent)]
    capsys.readouterr()
    assert main(base) == 2
    err = capsys.readouterr().err
    assert f"{other}: the dataset's hash is {found}, not the {card['dataset']['hash']} that {models / 'classifier.json'}" in err
    assert "--any-data" in err and not again.exists()
    assert main([*base, "--dry-run"]) == 0
    assert capsys.readouterr().err.startswith(f"# {other}: the dataset's hash is {found}")
    assert main([*base, "--any-data"]) == 0
    regenerated = json.loads((again / "classifier.json").read_text())
    assert regenerated["dataset"]["hash"] == found


def test_train_all_checks_the_hash_of_real_data_folders_and_csv_files_too(tmp_path: Path) -> None:
    """A class folder, a folder of images and label PNGs and a CSV of boxes are hashed the way
    their trainer hashed them for the card: unchanged passes, one file more is refused naming
    both hashes, ``--any-data`` lets it through."""
    import cv2
    import numpy as np

    from robot.commands.train import DataNeed, check_data, current_hash
    from robot.errors import UsageError
    from robot.learn.common import files_hash
    from robot.learn.folders import open_class_folder
    from robot.learn.segment import open_segment_data
    from tests.test_place import write_class_folders

    rooms = write_class_folders(tmp_path / "rooms", per_class=3)
    pairs = tmp_path / "camvid"
    for sub in ("images", "labels"):
        (pairs / sub).mkdir(parents=True)
    for k in range(3):
        cv2.imwrite(str(pairs / "images" / f"{k}.png"), np.full((24, 32, 3), 40 * k, np.uint8))
        cv2.imwrite(str(pairs / "labels" / f"{k}.png"), np.full((24, 32), 3, np.uint8))
    boxes = tmp_path / "boxes.csv"
    boxes.write_text("x0,y0,x1,y1,image_w,image_h,floor_x_m,floor_y_m\n10,20,30,40,320,240,1.5,0.2\n")
    segment_card = {"format": "image-folders", "label_map": {"3": "road"}, "image_dir": "images", "label_dir": "labels"}
    cases = [
        (rooms, {"format": "class-folders", "hash": open_class_folder(rooms).hash()}),
        (pairs, {**segment_card, "hash": open_segment_data(pairs, label_map={3: "road"}).hash}),
        (boxes, {"format": "csv", "hash": files_hash([boxes])}),
    ]
    for path, dataset in cases:
        need = DataNeed(path, tmp_path / "m.json", dataset["hash"], None, dataset=dataset)
        assert current_hash(need) == dataset["hash"]
        check_data(need, any_data=False)
    # one file more in each
    cv2.imwrite(str(rooms / "office" / "new.jpg"), np.zeros((8, 8, 3), np.uint8))
    for sub in ("images", "labels"):
        cv2.imwrite(str(pairs / sub / "new.png"), np.zeros((24, 32, 3 if sub == "images" else 1), np.uint8))
    boxes.write_text(boxes.read_text() + "50,60,70,80,320,240,2.5,-0.1\n")
    for path, dataset in cases:
        need = DataNeed(path, tmp_path / "m.json", dataset["hash"], None, dataset=dataset)
        found = current_hash(need)
        assert found is not None and found != dataset["hash"]
        with pytest.raises(UsageError, match=f"the dataset's hash is {found}, not the {dataset['hash']} that "
                                             f"{tmp_path / 'm.json'}.*--any-data"):
            check_data(need, any_data=False)
        check_data(need, any_data=True)
    # a card that names no format it knows: nothing to compare
    assert current_hash(DataNeed(rooms, tmp_path / "m.json", "x", None, dataset={"format": "mine"})) is None
    # a card trained on a rendered dataset, and a class folder under its name: the trainer would
    # take it for real images
    rendered = DataNeed(rooms, tmp_path / "m.json", "x", ["dataset", "--seeds", "0"], dataset={"format": "robot-dataset/1"})
    with pytest.raises(UsageError, match=f"{rooms}: not a rendered dataset .no dataset.json., and .*m.json was trained "
                                         "on one .robot-dataset/1.; render the card's own with `robot dataset --seeds 0"):
        check_data(rendered, any_data=False)
    check_data(rendered, any_data=True)

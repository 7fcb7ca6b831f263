"""The ONNX runtime wrapper and the export every ``robot train`` uses: parity, cards, bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from robot.errors import UsageError
from robot.inference import ModelCard, ModelError, OnnxModel, read_card
from robot.learn.common import count_parameters, export_onnx, finish_card, seed_everything
from tests.session_double import CountingSession


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    seed_everything(0, threads=1)
    model = torch.nn.Sequential(
        torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.ReLU(), torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten(),
        torch.nn.Linear(8, 4),
    )
    path = tmp_path_factory.mktemp("m") / "tiny.onnx"
    worst = export_onnx(model, (torch.randn(2, 3, 32, 32),), path, input_names=["image"], output_names=["logits"])
    assert worst <= 1e-4
    finish_card(
        path, name="tiny", task="classify", preprocess={"size": [32, 32]}, classes=["a", "b", "c", "d"],
        dataset={"hash": "x"}, training={"epochs": 0}, parameters=count_parameters(model), metrics={}, parity_max_abs=worst,
        threads=(1,),
    )
    return path


def test_export_writes_a_card_with_the_graph_shapes_parity_and_latency(tiny: Path) -> None:
    card = read_card(tiny)
    assert card.inputs[0].name == "image" and card.inputs[0].shape == ("batch", 3, 32, 32)
    assert card.outputs[0].shape == ("batch", 4)
    assert card.training["onnx_parity_max_abs"] <= 1e-4
    assert card.parameters == 3 * 8 * 9 + 8 + 8 * 4 + 4
    lat = card.latency_ms["threads_1"]
    assert lat["median"] > 0 and lat["pi4_estimate_median"] == pytest.approx(lat["median"] * 10, rel=1e-3)
    assert (card.latency_ms["rounds"], card.latency_ms["runs_per_round"]) == (5, 10)


def test_the_card_latency_is_measured_in_a_process_without_pytorch(tiny: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As the robot runs the model: ``python -m robot.latency`` in a fresh interpreter, whose
    figures the card takes; a failing measurement names the file."""
    import functools
    import sys

    import robot.learn.common
    from robot.latency import measure_in_subprocess

    assert "torch" in sys.modules  # this process trained the tiny model
    measured = measure_in_subprocess(tiny, threads=(1, 2), rounds=2, per_round=3, pause_s=0.0)
    assert measured["torch_loaded"] is False
    assert set(measured) == {"threads_1", "threads_2", "torch_loaded"}
    assert all(measured[k]["p99"] >= measured[k]["median"] > 0 for k in ("threads_1", "threads_2"))

    monkeypatch.setattr(robot.learn.common, "LATENCY_IN_SUBPROCESS", True)
    card = read_card(tiny)
    again = tiny.parent / "again.onnx"
    again.write_bytes(tiny.read_bytes())
    finish_again = functools.partial(
        finish_card, again, name="tiny", task="classify", preprocess={"size": [32, 32]}, classes=list(card.classes),
        dataset={"hash": "x"}, training={"epochs": 0}, parameters=card.parameters, metrics={}, parity_max_abs=0.0,
        threads=(1,))
    finish_again()
    written = read_card(again).latency_ms
    assert written["process"] == "separate, without PyTorch" and written["threads_1"]["median"] > 0

    broken = tiny.parent / "broken.onnx"
    broken.write_bytes(b"not a model")
    (tiny.parent / "broken.json").write_text((tiny.parent / "tiny.json").read_text())
    with pytest.raises(RuntimeError, match=r"broken.onnx: measuring its latency in a separate process failed \(exit 1\)"):
        measure_in_subprocess(broken, threads=(1,), rounds=1, per_round=1, pause_s=0.0)

    # a measurement that fails leaves no half-written card beside the model
    def failing(path: Path, **_: object) -> dict:
        raise RuntimeError(f"{path}: measuring its latency in a separate process failed (exit 1): test")

    monkeypatch.setattr("robot.latency.measure_in_subprocess", failing)
    (tiny.parent / "again.json").unlink()
    with pytest.raises(RuntimeError, match="again.onnx: measuring its latency"):
        finish_again()
    assert not (tiny.parent / "again.json").exists()


def test_latency_rounds_take_turns_pause_between_rounds_and_keep_a_slow_round_out_of_the_median(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """How a card's latency is taken: every timing once per round, rounds ``pause_s`` apart, the
    median of the rounds' medians (a slow spell in one round leaves it) and the p99 of all runs."""
    import robot.inference
    from robot.inference import latency_rounds

    calls: list[tuple[str, int, int]] = []
    sleeps: list[float] = []

    def fake_samples(model: str, repeats: int, warmup: int = 5, batch: int = 1) -> np.ndarray:
        calls.append((model, warmup, batch))
        spell = 5.0 if len(calls) in (5, 6) else 1.0  # the third round is slow
        return np.full(repeats, spell * batch)

    monkeypatch.setattr(robot.inference, "latency_samples", fake_samples)
    monkeypatch.setattr("time.sleep", sleeps.append)
    got = latency_rounds({1: ("one", 1), 3: ("three", 2)}, rounds=5, per_round=10, pause_s=0.5)
    assert calls == [("one", 5, 1), ("three", 5, 2)] + [("one", 1, 1), ("three", 1, 2)] * 4
    assert sleeps == [0.5] * 4
    assert got == {1: {"median": 1.0, "p99": 5.0}, 3: {"median": 2.0, "p99": 10.0}}
    with pytest.raises(ValueError, match="rounds and per_round must be integers >= 1; got 0 and 10"):
        latency_rounds({}, rounds=0, per_round=10)


def test_export_refuses_outputs_that_differ_and_compares_pixel_outputs_in_their_units(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import onnxruntime as ort
    import torch

    seed_everything(0, threads=1)
    model = torch.nn.Sequential(torch.nn.Linear(4, 2))
    x = (torch.randn(3, 4),)
    run = ort.InferenceSession.run

    def off_by(delta: float):  # onnxruntime's outputs moved by delta from PyTorch's
        return lambda self, names, feed, *a: [o + np.float32(delta) for o in run(self, names, feed, *a)]

    monkeypatch.setattr(ort.InferenceSession, "run", off_by(5e-4))
    with pytest.raises(UsageError, match=r"m\.onnx.*more than 0\.0001: boxes 5\.\d+e-04"):
        export_onnx(model, x, tmp_path / "m.onnx", input_names=["x"], output_names=["boxes"])
    # the same difference on an output in pixels of a 320-px input is 1.6e-6 of it
    worst = export_onnx(model, x, tmp_path / "m.onnx", input_names=["x"], output_names=["boxes"], scales=(320.0,))
    assert worst == pytest.approx(5e-4 / 320, rel=0.05)
    monkeypatch.setattr(ort.InferenceSession, "run", off_by(0.05))
    with pytest.raises(UsageError, match=r"boxes 1\.\d+e-04 \(in units of 320\)"):
        export_onnx(model, x, tmp_path / "m.onnx", input_names=["x"], output_names=["boxes"], scales=(320.0,))
    with pytest.raises(UsageError, match=r"scales \(1\.0, 2\.0\) must hold one positive number per output \(1\)"):
        export_onnx(model, x, tmp_path / "m.onnx", input_names=["x"], output_names=["boxes"], scales=(1.0, 2.0))


def test_model_runs_any_batch_and_rejects_wrong_inputs(tiny: Path) -> None:
    model = OnnxModel(tiny, threads=1)
    assert model.run(np.zeros((5, 3, 32, 32), np.float32))[0].shape == (5, 4)
    with pytest.raises(ValueError, match=r"input 'image' must have shape \['batch', 3, 32, 32\]; got \[1, 3, 31, 32\]"):
        model.run(np.zeros((1, 3, 31, 32), np.float32))
    with pytest.raises(ValueError, match="must be a float32 array; got float64"):
        model.run(np.zeros((1, 3, 32, 32)))


def test_warm_up_runs_the_session_on_the_cards_shapes(tiny: Path) -> None:
    model = OnnxModel(tiny, threads=1)
    model.session = counting = CountingSession(model.session)  # type: ignore[assignment]
    assert model.warm_up() > 0
    assert counting.shapes == [{"image": (1, 3, 32, 32)}] * 3
    model.warm_up(runs=2)
    assert len(counting.shapes) == 5


def test_the_firmware_warms_each_session_it_runs() -> None:
    import io

    from robot.sim import SimOptions, run_sim

    run = run_sim(SimOptions(world="office", duration_s=0.3, seed=1, progress=False, plots=False), stream=io.StringIO())
    fw = run.firmware
    assert fw.segmenter is not None and fw.place is None  # the defaults: the U-Net, no place model
    fw.segmenter.model.session = counting = CountingSession(fw.segmenter.model.session)  # type: ignore[assignment]
    assert fw.warm_up_models() > 0
    spec = fw.segmenter.model.input
    assert counting.shapes == [{spec.name: (1, *spec.shape[1:])}] * 3


def test_missing_corrupt_or_mismatched_models_stop_with_the_file_and_shapes(tiny: Path, tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="model file not found"):
        OnnxModel(tmp_path / "none.onnx")
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(tiny.read_bytes())
    with pytest.raises(ModelError, match="lonely.json: model card missing"):
        OnnxModel(lonely)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(tiny.read_bytes()[:200])
    (tmp_path / "corrupt.json").write_text(tiny.with_suffix(".json").read_text())
    with pytest.raises(ModelError, match="corrupt.onnx: onnxruntime cannot load it"):
        OnnxModel(corrupt)
    wrong = tmp_path / "wrong.onnx"
    wrong.write_bytes(tiny.read_bytes())
    card = json.loads(tiny.with_suffix(".json").read_text())
    card["inputs"][0]["shape"] = ["batch", 3, 64, 64]
    (tmp_path / "wrong.json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"wrong.onnx: input 'image' expected shape \['batch', 3, 64, 64\] \(from its card\), found 'image' with shape \['batch', 3, 32, 32\]"):
        OnnxModel(wrong)
    (tmp_path / "bad.onnx").write_bytes(tiny.read_bytes())
    (tmp_path / "bad.json").write_text('{"name": 1}')
    with pytest.raises(ModelError, match="bad.json: not a model card"):
        OnnxModel(tmp_path / "bad.onnx")


def test_the_runtime_never_imports_torch() -> None:
    import subprocess
    import sys

    code = (
        "import sys, robot.app, robot.service, robot.inference, robot.cli; robot.cli.build_parser(); "
        "sys.exit('torch' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


@pytest.mark.parametrize(("dataset", "expected"), [
    ({"format": "csv"}, "csv"),
    ({"format": "class-folders", "layout": "robot-dataset/1"}, "class-folders"),
    ({"layout": "class-folders"}, "class-folders"),          # place / classifier cards before `format`
    ({"kind": "folder"}, "image-folders"),                   # segment cards before `format`
    ({"kind": "robot-dataset"}, "robot-dataset/1"),
    ({}, None),
])
def test_the_cards_dataset_format_reads_the_key_and_its_older_names(dataset: dict, expected: str | None) -> None:
    card = ModelCard(name="m", task="classify", inputs=(), outputs=(), dataset=dataset)
    assert card.dataset_format == expected


def test_every_committed_card_names_its_dataset_format() -> None:
    from robot.inference import MODELS_DIR

    cards = sorted(MODELS_DIR.glob("*.json"))
    assert cards
    for path in cards:
        assert "format" in read_card(path.with_suffix(".onnx")).dataset, path

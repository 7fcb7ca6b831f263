"""``robot check``: each row on fakes (gpiozero's MockFactory, a pty, a hand-made ONNX model).

The rows run against this machine where they can (the Numba cache beside the source, the
disk, the groups); the hardware rows get the fakes the config selects, a MockFactory, or a
listing function standing in for ``Picamera2.global_camera_info``.
"""

from __future__ import annotations

import argparse
import grp
import json
import os
import shutil
import sys
from pathlib import Path

import numba
import pytest
from gpiozero import Device, DigitalOutputDevice
from gpiozero.pins.mock import MockFactory
from numba.core.dispatcher import Dispatcher

from drivers.fake_controller import FakeMotorController
from robot import check
from robot.cli import _Parser
from robot.commands import check as check_command
from robot.config import load_config

MY_GROUP = grp.getgrgid(os.getegid()).gr_name


def write_config(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def service_section(tmp_path: Path, **extra: object) -> str:
    """A ``[service]`` table whose folders and group exist for whoever runs the tests."""
    values = {
        "runs_dir": str(tmp_path / "runs"),
        "socket_path": str(tmp_path / "run" / "robot.sock"),
        "lock_path": str(tmp_path / "run" / "hardware.lock"),
        "socket_group": MY_GROUP,
        **extra,
    }
    lines = ["[service]"] + [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture
def sim_config(tmp_path: Path) -> Path:
    return write_config(
        tmp_path / "sim.toml",
        '[drivers]\ncamera = "sim"\nsonar = "sim"\nmotors = "sim"\n' + service_section(tmp_path),
    )


def rows_by_name(rows: list[check.Row]) -> dict[str, check.Row]:
    return {row.name: row for row in rows}


def parse(argv: list[str]) -> argparse.Namespace:
    parser = _Parser(prog="robot")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    check_command.register(sub)
    return parser.parse_args(argv)


# -- the whole table ----------------------------------------------------------------------------


def test_sim_config_passes_every_row(sim_config: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = check_command.run(parse(["check", "--config", str(sim_config)]))
    out = capsys.readouterr().out
    assert status == 0, out
    assert out.strip().endswith("all checks passed")
    rows = rows_by_name(check.run_checks([sim_config]))
    assert list(rows) == list(check.ROWS)
    assert rows["camera"].detail == "fake selected (drivers.camera = 'sim')"
    assert "no GPIO in use" in rows["gpio"].detail
    assert rows["uart"].status == check.SKIP
    assert rows["models"].detail == "1 loaded with the shapes their cards declare: segment.onnx"
    assert all(row.status in (check.OK, check.SKIP) for row in rows.values())
    for name in check.ROWS:  # every row is printed
        assert f"  {name} " in out


def test_json_output_names_the_failed_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path / "bad.toml", '[drivers]\ncamera = "sim"\nsonar = "sim"\nmotors = "sim"\n'
                          + service_section(tmp_path, socket_group="no-such-group-for-robot"))
    status = check_command.run(parse(["check", "--config", str(config), "--json"]))
    doc = json.loads(capsys.readouterr().out)
    assert status == 1
    assert doc["ok"] is False
    assert doc["failed"] == ["socket"]
    assert [row["name"] for row in doc["rows"]] == list(check.ROWS)
    socket_row = doc["rows"][-1]
    assert socket_row["status"] == "fail"
    assert "'no-such-group-for-robot': no such group" in socket_row["detail"]


def test_layered_configs_are_all_named(sim_config: Path, tmp_path: Path) -> None:
    calibration = write_config(tmp_path / "calibration.toml", "[robot]\ntrim_left = 0.95\n")
    row, cfg = check.check_config([sim_config, calibration])
    assert row.status == check.OK
    assert row.detail.startswith(f"{sim_config}, {calibration};")
    assert cfg is not None and cfg.robot.trim_left == 0.95


# -- config -------------------------------------------------------------------------------------


def test_bad_config_fails_naming_the_row_the_file_and_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path / "robot.toml", '[loop]\nwatchdog_hz = "fast"\n')
    status = check_command.run(parse(["check", "--config", str(config)]))
    out = capsys.readouterr().out
    assert status == 1
    assert out.strip().splitlines()[-1] == "failed: config"
    rows = rows_by_name(check.run_checks([config]))
    assert rows["config"].status == check.FAIL
    assert str(config) in rows["config"].detail and "loop.watchdog_hz" in rows["config"].detail
    assert {row.status for name, row in rows.items() if name != "config"} == {check.SKIP}
    assert rows["camera"].detail == "config invalid"


def test_missing_calibration_file_fails_the_config_row(sim_config: Path, tmp_path: Path) -> None:
    missing = tmp_path / "calibration.toml"
    rows = check.run_checks([sim_config, missing])
    assert check.failed(rows) == ["config"]
    assert rows[0].detail == f"{missing}: config file not found"


def test_watchdog_rate_too_slow_for_the_unit_fails() -> None:
    slow = load_config(None, overrides={"loop.watchdog_hz": 0.5})
    row = check.check_watchdog(slow)
    assert row.status == check.FAIL
    assert "`loop.watchdog_hz` = 0.5" in row.detail and "watchdog_hz >= 1" in row.detail
    assert check.check_watchdog(load_config(None, overrides={"loop.watchdog_hz": 1.0})).status == check.OK


# -- the Numba cache ----------------------------------------------------------------------------


def test_the_localization_map_is_loaded_when_it_runs(tmp_path: Path) -> None:
    from robot.config import load_config

    config = tmp_path / "map.toml"
    assert check.check_map(load_config()).status == check.SKIP
    config.write_text("[localize]\nenabled = true\n")
    row = check.check_map(load_config(config))
    assert row.status == check.FAIL and "`[localize] map` must name the map" in row.detail
    config.write_text('[localize]\nenabled = true\nmap = "no-such-world"\n')
    row = check.check_map(load_config(config))
    assert row.status == check.FAIL and "`[localize] map`" in row.detail and "no-such-world" in row.detail
    config.write_text('[localize]\nenabled = true\nmap = "office"\n')
    row = check.check_map(load_config(config))
    assert row.status == check.OK and row.detail.startswith("office (office): 4 rooms, ") and "12.6 m of tape, 250 particles" in row.detail


def test_unwritable_numba_cache_dir_fails(sim_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")  # a file where the cache folder should be: unwritable even for root
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(blocker / "numba"))
    rows = rows_by_name(check.run_checks([sim_config]))
    assert check.failed(list(rows.values())) == ["numba cache"]
    detail = rows["numba cache"].detail
    assert "NUMBA_CACHE_DIR points to" in detail and str(blocker / "numba") in detail


def test_numba_cache_row_counts_the_cached_kernels(tmp_path: Path) -> None:
    row = check.check_numba_cache()
    assert row.status == check.OK
    kernels = check._cached_kernels()
    names = {name for name, _, _, _ in kernels}
    dispatchers = {
        f"{module.__name__}.{obj.py_func.__qualname__}": obj
        for module in (sys.modules[m] for m in list(sys.modules) if m.startswith("kernels."))
        for obj in vars(module).values()
        if isinstance(obj, Dispatcher) and obj.py_func.__module__ == module.__name__
    }
    # exactly the kernels compiled with cache=True; helpers with cache=False are left out
    assert names == {name for name, d in dispatchers.items() if d.stats.cache_path is not None}
    assert {"kernels.detect._detect", "kernels.transforms._dct", "kernels.background._refine"} <= names
    assert f"of {len(kernels)} kernels" in row.detail or f"all {len(kernels)} kernels" in row.detail
    for _, index, source, _ in kernels:
        assert index.name.endswith(f".py{sys.version_info[0]}{sys.version_info[1]}.nbi")
        assert source.name.endswith(".py") and source.exists()


def test_an_empty_numba_cache_is_reported_cold_for_every_kernel(tmp_path: Path, sim_config: Path) -> None:
    import subprocess

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache")}
    done = subprocess.run(
        [sys.executable, "-m", "robot", "check", "--config", str(sim_config)],
        capture_output=True, text=True, timeout=120, env=env,
    )
    row = next(line for line in done.stdout.splitlines() if line.strip().startswith("numba cache"))
    count = len(check._cached_kernels())
    assert f"cold: {count} of {count} kernels not cached" in row, row


# -- camera -------------------------------------------------------------------------------------


def test_picamera2_missing_fails_with_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "picamera2", None)  # `import picamera2` raises ImportError
    row = check.check_camera(load_config(None))
    assert row.status == check.FAIL
    assert row.detail.startswith("picamera2 is not importable (")
    assert "sudo apt install python3-picamera2" in row.detail and "--system-site-packages" in row.detail


def test_picamera2_listing_a_camera_passes_and_an_empty_list_fails() -> None:
    cfg = load_config(None)
    listed = [{"Model": "imx219", "Location": 2, "Rotation": 180, "Id": "/base/soc/i2c0mux/i2c@1/imx219@10", "Num": 0}]
    row = check.check_camera(cfg, camera_info=lambda: listed)
    assert row == check.Row("camera", check.OK, "1 camera(s): imx219 (num 0)")
    empty = check.check_camera(cfg, camera_info=list)
    assert empty.status == check.FAIL and "lists no camera" in empty.detail


def test_video_camera_needs_an_existing_file(tmp_path: Path) -> None:
    video = tmp_path / "drive.mp4"
    cfg = load_config(None, overrides={"drivers.camera": "video", "drivers.video_path": str(video)})
    missing = check.check_camera(cfg)
    assert missing.status == check.FAIL and "no such file" in missing.detail
    video.write_bytes(b"\x00")
    assert check.check_camera(cfg) == check.Row("camera", check.OK, f"fake selected (video {video})")
    empty = check.check_camera(load_config(None, overrides={"drivers.camera": "video"}))
    assert empty.status == check.FAIL and "`drivers.video_path`" in empty.detail


# -- GPIO and UART ------------------------------------------------------------------------------


def test_gpio_pins_on_a_mock_board_pass(mock_factory: MockFactory) -> None:
    row = check.check_gpio(load_config(None), pin_factory=mock_factory)
    assert row.status == check.OK
    assert row.detail == "MockFactory on 3B: GPIO 23, 24, 17, 18, 22, 27"
    # nothing was claimed (the service may hold these pins while an operator runs the check)
    for pin in (23, 24, 17, 18, 22, 27):
        DigitalOutputDevice(pin, pin_factory=mock_factory).close()


def test_gpio_without_a_pin_factory_fails_naming_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Device, "pin_factory", None)
    monkeypatch.setenv("GPIOZERO_PIN_FACTORY", "lgpio")
    monkeypatch.setitem(sys.modules, "lgpio", None)  # as on any machine without python3-lgpio
    row = check.check_gpio(load_config(None))
    assert Device.pin_factory is None
    assert row.status == check.FAIL
    assert "GPIOZERO_PIN_FACTORY='lgpio'" in row.detail and "python3-lgpio" in row.detail


def test_uart_opens_the_controllers_port_and_fails_on_a_missing_one() -> None:
    with FakeMotorController() as controller:
        cfg = load_config(None, overrides={"drivers.motors": "serial", "drivers.serial_url": controller.port})
        assert check.check_uart(cfg) == check.Row("uart", check.OK, f"{controller.port} opens at 115200 baud")
        assert controller.received == {}  # nothing was sent
    missing = load_config(None, overrides={"drivers.motors": "serial", "drivers.serial_url": "/dev/ttyNOPE"})
    row = check.check_uart(missing)
    assert row.status == check.FAIL and "`drivers.serial_url` '/dev/ttyNOPE' does not open" in row.detail
    assert check.check_uart(load_config(None)).status == check.SKIP


def test_serial_motors_need_no_gpio_but_the_sonar_does(mock_factory: MockFactory) -> None:
    cfg = load_config(None, overrides={"drivers.motors": "serial"})
    row = check.check_gpio(cfg, pin_factory=mock_factory)
    assert row.detail.endswith("GPIO 23, 24")


# -- disk and socket ----------------------------------------------------------------------------


def test_disk_space_below_the_floor_fails(sim_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = shutil.disk_usage

    def nearly_full(path):  # type: ignore[no-untyped-def]
        usage = real(path)
        return type(usage)(usage.total, usage.total - 150 * 1024 * 1024, 150 * 1024 * 1024)

    monkeypatch.setattr(shutil, "disk_usage", nearly_full)
    rows = check.run_checks([sim_config])
    assert check.failed(rows) == ["disk"]
    disk = rows_by_name(rows)["disk"]
    assert "150 MB free, below `service.min_free_mb` = 200" in disk.detail


def test_runs_dir_that_is_a_file_fails(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    runs.write_text("")
    row = check.check_disk(load_config(None, overrides={"service.runs_dir": str(runs)}))
    assert row.status == check.FAIL and "is not a folder" in row.detail
    fresh = check.check_disk(load_config(None, overrides={"service.runs_dir": str(tmp_path / "a" / "b")}))
    assert fresh.status == check.OK and "(created on first run)" in fresh.detail


def test_socket_path_too_long_for_a_unix_socket_fails(tmp_path: Path) -> None:
    long_path = str(tmp_path / ("s" * 120) / "robot.sock")
    cfg = load_config(None, overrides={"service.socket_path": long_path, "service.socket_group": MY_GROUP,
                                       "service.lock_path": str(tmp_path / "hardware.lock")})
    row = check.check_socket(cfg)
    assert row.status == check.FAIL and "a Unix socket path holds at most 107" in row.detail


# -- models -------------------------------------------------------------------------------------
# The project ships no model yet; an Identity model written by hand (ONNX is protobuf) stands in.


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, value: int | str | bytes) -> bytes:
    if isinstance(value, int):
        return _varint(number << 3) + _varint(value)
    data = value.encode() if isinstance(value, str) else value
    return _varint(number << 3 | 2) + _varint(len(data)) + data


def _value_info(name: str, shape: list[int | str]) -> bytes:
    # ValueInfoProto{name, type: TypeProto{tensor_type: {elem_type FLOAT, shape: {dim...}}}}
    dims = b"".join(_field(1, _field(1, d) if isinstance(d, int) else _field(2, d)) for d in shape)
    return _field(1, name) + _field(2, _field(1, _field(1, 1) + _field(2, dims)))


def identity_onnx(shape: list[int | str]) -> bytes:
    """ModelProto{ir_version 8, opset 13, graph: y = Identity(x)} with x and y of ``shape``."""
    node = _field(1, "x") + _field(2, "y") + _field(4, "Identity")
    graph = _field(1, node) + _field(2, "g") + _field(11, _value_info("x", shape)) + _field(12, _value_info("y", shape))
    return _field(1, 8) + _field(8, _field(1, "") + _field(2, 13)) + _field(7, graph)


def write_model(folder: Path, shape: list[int | str], card_shape: list[int | str] | None) -> Path:
    path = folder / "identity.onnx"
    path.write_bytes(identity_onnx(shape))
    if card_shape is not None:
        card = {
            "name": "identity", "task": "identity",
            "inputs": [{"name": "x", "shape": card_shape}], "outputs": [{"name": "y", "shape": card_shape}],
        }  # fmt: skip
        path.with_suffix(".json").write_text(json.dumps(card))
    return path


def test_model_with_the_shapes_of_its_card_passes(tmp_path: Path) -> None:
    model = write_model(tmp_path, [1, 3, "n"], [1, 3, "n"])
    assert check.check_models([model]) == check.Row(
        "models", check.OK, "1 loaded with the shapes their cards declare: identity.onnx"
    )


def test_model_with_other_shapes_than_its_card_fails(tmp_path: Path) -> None:
    model = write_model(tmp_path, [1, 3, 64, 64], [1, 3, 32, 32])
    row = check.check_models([model])
    assert row.status == check.FAIL
    assert f"{model}: input 'x' expected shape [1, 3, 32, 32] (from its card), found 'x' with shape [1, 3, 64, 64]" in row.detail


def test_model_without_a_card_or_file_fails(tmp_path: Path) -> None:
    model = write_model(tmp_path, [4], None)
    row = check.check_models([model, tmp_path / "gone.onnx"])
    assert row.status == check.FAIL
    assert f"{model.with_suffix('.json')}: model card missing" in row.detail
    assert f"{tmp_path / 'gone.onnx'}: model file not found" in row.detail


def test_broken_model_file_fails(tmp_path: Path) -> None:
    model = tmp_path / "broken.onnx"
    model.write_bytes(b"not protobuf")
    model.with_suffix(".json").write_text('{"name": "broken", "task": "identity", "inputs": [], "outputs": []}')
    row = check.check_models([model])
    assert row.status == check.FAIL and "onnxruntime cannot load it" in row.detail


def test_the_firmware_s_models_are_checked_and_the_colour_follower_needs_none() -> None:
    from robot.inference import MODELS_DIR

    assert check.model_paths(load_config(None)) == [MODELS_DIR / "segment.onnx"]
    # the colour follower still leaves the U-Net to the detector's appearance cue
    colour = {"models.path_follower": "colour"}
    assert check.model_paths(load_config(None, overrides=colour)) == [MODELS_DIR / "segment.onnx"]
    assert check.model_paths(load_config(None, overrides={**colour, "detect.appearance": "off"})) == []
    row = check.check_models(check.model_paths(load_config(None)), appearance=True)
    assert row == check.Row("models", check.OK, "1 loaded with the shapes their cards declare: segment.onnx")
    objects = load_config(None, overrides={"models.objects": "on"})
    names = [p.name for p in check.model_paths(objects)]
    assert names == ["segment.onnx", "detector.onnx", "classifier.onnx", "position.onnx"]
    assert check.check_models(check.model_paths(objects), appearance=True).status == check.OK


def write_segment_model(folder: Path, card: dict) -> Path:
    """An identity graph (batch, 3, 96, 128) -> same, as ``segment.onnx`` with ``card`` over a
    three-class segmentation card (other, floor, path)."""
    model = write_model(folder, ["batch", 3, 96, 128], ["batch", 3, 96, 128])
    segment = model.rename(folder / "segment.onnx")
    base = json.loads(model.with_suffix(".json").read_text())
    preprocess = {"size": [128, 96], "channels": "rgb", "layout": "NCHW", "path_class": "path"}
    segment.with_suffix(".json").write_text(json.dumps({
        **base, "task": "segmentation", "classes": ["other", "floor", "path"], "preprocess": preprocess, **card,
    }))  # fmt: skip
    return segment


def test_the_segment_model_is_checked_as_the_follower_checks_it(tmp_path: Path) -> None:
    segment = write_segment_model(tmp_path, {"task": "identity"})
    row = check.check_models([segment])
    assert row.status == check.FAIL
    assert f"{segment}: the card's task is 'identity'; a path follower needs a 'segmentation' model" in row.detail


def test_the_appearance_cue_needs_a_segment_model_with_an_obstacle_class(tmp_path: Path) -> None:
    segment = write_segment_model(tmp_path, {})
    assert check.check_models([segment]).status == check.OK  # a path follower is all it has to be
    row = check.check_models([segment], appearance=True)
    assert row.status == check.FAIL
    assert f"{segment}: `[detect] appearance = \"segment\"` needs a segmentation model with an 'obstacle' class" in row.detail


# -- the table ----------------------------------------------------------------------------------


def test_table_ends_with_the_failed_rows() -> None:
    rows = [check.Row("config", check.OK, "x"), check.Row("camera", check.FAIL, "y"), check.Row("gpio", check.FAIL, "z")]
    table = check.format_table(rows)
    assert table.splitlines() == [
        "  check   status  detail",
        "  config  ok      x",
        "  camera  fail    y",
        "  gpio    fail    z",
        "failed: camera, gpio",
    ]


def test_check_takes_repeated_configs_and_json() -> None:
    args = parse(["check", "--config", "a.toml", "--config", "b.toml", "--json"])
    assert args.config == [Path("a.toml"), Path("b.toml")] and args.json and args.func is check_command.run

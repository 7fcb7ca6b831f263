"""``robot calibrate``: camera intrinsics from rendered chessboards, the intrinsics file the
geometry reads (scaled to the stream), the sonar fit on gpiozero mock pins, the motors' dead
band and trims on the simulated twin, the calibration TOML, and the bad-input paths."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from gpiozero.pins.mock import MockTriggerPin

from drivers.errors import DriverConfigError
from drivers.sim.fakes import SimFaults, SimMotors
from drivers.sonar import HCSR04, echo_range_m, round_trip_s
from drivers.types import RangeState
from robot import calibrate as cal
from robot.app import ground_plane
from robot.clock import new_virtual_loop
from robot.config import Config, RobotConfig, load_config
from robot.errors import ConfigError, UsageError
from robot.geometry import GroundPlane, PinholeCamera
from robot.hardware import HardwareBusy, hardware_lock
from robot.perception.motion import floor_to_image
from tests.contract.support import sim_world

# -- helpers ------------------------------------------------------------------------------------


@pytest.fixture
def cli(monkeypatch):
    """``robot ...`` through the real CLI, with this command registered."""
    import robot.commands
    from robot.cli import main

    if "calibrate" not in robot.commands.MODULES:
        monkeypatch.setattr(robot.commands, "MODULES", (*robot.commands.MODULES, "calibrate"))
    return main


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("robot: error: ")
    assert "\n" not in err
    return err


class ScriptedOperator:
    """Answers from a script: ``confirm`` and ``number`` answers in order; ``on_wait`` runs
    when the procedure asks the operator to get something ready."""

    def __init__(self, confirms=(), numbers=(), on_wait=None):
        self.confirms = list(confirms)
        self.numbers = list(numbers)
        self.on_wait = on_wait
        self.said: list[str] = []
        self.waits: list[str] = []

    def say(self, message):
        self.said.append(message)

    def wait(self, message):
        self.waits.append(message)
        if self.on_wait is not None:
            self.on_wait(message)

    def confirm(self, question):
        return self.confirms.pop(0)

    def number(self, question, lo, hi):
        value = self.numbers.pop(0)
        assert lo <= value <= hi
        return value


# -- the calibration file -------------------------------------------------------------------------


def test_calibration_file_update_keeps_other_keys_and_loads(tmp_path):
    out = tmp_path / "calibration.toml"
    out.write_text('[robot]\ntrim_left = 0.97\nintrinsics_file = "/x/cam.json"\n\n[safety]\nstop_distance_m = 0.3\n')
    cal.update_calibration_file(out, {"sonar_scale": 1.02, "sonar_offset_m": -0.011, "trim_left": 1.0})
    cfg = load_config([out])
    assert cfg.robot.sonar_scale == 1.02 and cfg.robot.sonar_offset_m == -0.011
    assert cfg.robot.trim_left == 1.0  # updated
    assert cfg.robot.intrinsics_file == "/x/cam.json"  # kept
    assert cfg.safety.stop_distance_m == 0.3  # another table kept
    out.chmod(0o660)
    cal.update_calibration_file(out, {"trim_right": 0.99})
    assert out.stat().st_mode & 0o777 == 0o660  # the file keeps its mode (and owner, as root)
    # layered after the robot's own config, the calibration wins for the keys it names
    base = tmp_path / "robot.toml"
    base.write_text("[robot]\nsonar_scale = 0.9\nwheel_base_m = 0.2\n")
    layered = load_config([base, out])
    assert layered.robot.sonar_scale == 1.02 and layered.robot.wheel_base_m == 0.2


def test_calibration_file_refuses_a_value_that_would_not_load_and_keeps_the_file(tmp_path):
    out = tmp_path / "calibration.toml"
    cal.update_calibration_file(out, {"trim_right": 0.95})
    before = out.read_text()
    with pytest.raises(ConfigError, match=r"calibration.toml: the updated calibration would not load: .*trim_right.*\[0.5, 1.5\]"):
        cal.update_calibration_file(out, {"trim_right": 3.0})
    assert out.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.toml"]  # no temporary left


def test_dump_toml_round_trips_what_the_config_holds():
    import tomllib

    data = {"robot": {"a": 1, "b": 0.25, "c": "x \"y\"", "d": [1, 2], "e": True, "f": 1e-7}, "path": {"hsv_low": [1, 2, 3]}}
    assert tomllib.loads(cal.dump_toml(data)) == data
    with pytest.raises(ValueError, match=r"robot\.gain: nan is not a finite number"):
        cal.dump_toml({"robot": {"gain": float("nan")}})


# -- camera: rendered chessboards -------------------------------------------------------------------

W, H = 640, 480
K_TRUE = np.array([[520.0, 0.0, 318.4], [0.0, 515.0, 243.7], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
BOARD = (9, 6)
SQUARE_MM = 25.0


def render_views(folder: Path, n: int = 10, seed: int = 1) -> None:
    """Chessboard images of a camera with ``K_TRUE`` and ``DIST_TRUE``, rendered by casting
    each (3x3 super-sampled) pixel's ray through the lens model onto the board plane."""
    folder.mkdir(parents=True, exist_ok=True)
    ss = 3
    off = (np.arange(ss) + 0.5) / ss - 0.5
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    dx, dy = np.meshgrid(off, off)
    pixels = np.stack([u[None] + dx.ravel()[:, None, None], v[None] + dy.ravel()[:, None, None]], -1)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)
    normalised = cv2.undistortPointsIter(pixels.reshape(-1, 1, 2), K_TRUE, DIST_TRUE, None, None, criteria).reshape(-1, 2)
    rays = np.column_stack([normalised, np.ones(len(normalised))])
    rng = np.random.default_rng(seed)
    centre = np.array([(BOARD[0] - 1) * SQUARE_MM / 2, (BOARD[1] - 1) * SQUARE_MM / 2, 0.0])
    for i in range(n):
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        rot, _ = cv2.Rodrigues(rvec)
        t = np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(330, 450)]) - rot @ centre
        # board frame: X = R^T (s * ray - t) on the plane z = 0
        rb = rays @ rot
        tb = rot.T @ t
        s = tb[2] / rb[:, 2]
        bx = (s * rb[:, 0] - tb[0]) / SQUARE_MM
        by = (s * rb[:, 1] - tb[1]) / SQUARE_MM
        ahead = s > 0
        squares = ahead & (bx >= -1) & (bx < BOARD[0]) & (by >= -1) & (by < BOARD[1])
        black = squares & ((np.floor(bx) + np.floor(by)) % 2 == 0)
        paper = ahead & (bx >= -2) & (bx < BOARD[0] + 1) & (by >= -2) & (by < BOARD[1] + 1)
        value = np.where(black, 20.0, np.where(paper, 235.0, 90.0))
        image = value.reshape(ss * ss, H, W).mean(axis=0)
        cv2.imwrite(str(folder / f"view{i:02d}.png"), np.clip(image, 0, 255).astype(np.uint8))


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("views")
    render_views(folder)
    return folder


def test_camera_calibration_recovers_the_rendered_intrinsics(views):
    result = cal.calibrate_camera(views, board=BOARD, square_mm=SQUARE_MM)
    assert result.views_used == 10 and not result.rejected
    assert result.image_size == (W, H)
    assert result.fx == pytest.approx(520.0, rel=1e-3)
    assert result.fy == pytest.approx(515.0, rel=1e-3)
    assert result.cx == pytest.approx(318.4, abs=0.5)
    assert result.cy == pytest.approx(243.7, abs=0.5)
    assert result.rms < 0.15
    assert all(v.rms_px is not None and v.rms_px < 0.3 for v in result.views)
    # the distortion found (a different mix of coefficients) bends the image the same way
    # where the boards were: compare where both models put the same rays
    rays = np.array([[x, y, 1.0] for x in np.linspace(-0.45, 0.45, 7) for y in np.linspace(-0.35, 0.35, 5)])
    k_found = np.array([[result.fx, 0, result.cx], [0, result.fy, result.cy], [0, 0, 1]])
    zero = np.zeros(3)
    truth, _ = cv2.projectPoints(rays, zero, zero, K_TRUE, DIST_TRUE)
    found, _ = cv2.projectPoints(rays, zero, zero, k_found, np.array(result.dist))
    assert np.abs(found - truth).max() < 0.5


def test_calibrate_camera_cli_writes_the_intrinsics_the_geometry_reads(views, tmp_path, cli, capsys):
    out = tmp_path / "calibration.toml"
    out.write_text("[robot]\ntrim_left = 0.98\n")
    assert cli(["calibrate", "camera", "--images", str(views), "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert {"fx", "fy", "cx", "cy", "rms", "views_used"} <= set(result)
    assert result["views_used"] == 10 and result["fx"] == pytest.approx(520.0, rel=1e-3)
    intrinsics = Path(result["intrinsics_file"])
    assert intrinsics == tmp_path / "camera_intrinsics.json"
    data = json.loads(intrinsics.read_text())
    for key in ("image_size", "fx", "fy", "cx", "cy", "dist", "rms", "views_used", "board", "square_mm", "created"):
        assert key in data
    assert data["image_size"] == [640, 480] and data["board"] == [9, 6] and data["square_mm"] == 25.0
    cfg = load_config([out])
    assert cfg.robot.intrinsics_file == str(intrinsics)
    assert cfg.robot.trim_left == 0.98
    # the firmware's geometry: the 640x480 calibration scaled to the 320x240 stream
    camera = ground_plane(cfg).camera
    assert (camera.width_px, camera.height_px) == (320, 240)
    assert camera.fx == pytest.approx(data["fx"] / 2) and camera.fy == pytest.approx(data["fy"] / 2)
    assert camera.cx == pytest.approx((data["cx"] + 0.5) / 2) and camera.cy == pytest.approx((data["cy"] + 0.5) / 2)
    assert camera.dist == tuple(data["dist"])
    assert result["at_stream"]["fx"] == pytest.approx(camera.fx)
    assert result["at_stream"]["cx"] == pytest.approx(camera.cx - 0.5)


def test_camera_rejects_images_of_another_size_and_without_a_board_and_glob_selects(views, tmp_path):
    folder = tmp_path / "mixed"
    shutil.copytree(views, folder)
    small = cv2.resize(cv2.imread(str(views / "view00.png")), (320, 240), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(folder / "small.png"), small)
    cv2.imwrite(str(folder / "blank.jpg"), np.full((H, W), 128, np.uint8))
    (folder / "notes.txt").write_text("not an image")
    (folder / "broken.png").write_bytes(b"not a png")
    result = cal.calibrate_camera(folder)
    reasons = {v.file: v.reason for v in result.rejected}
    assert reasons == {
        "blank.jpg": "no 9x6 board found",
        "broken.png": "unreadable",
        "small.png": "size 320x240, not the 640x480 of the other views",
    }
    assert result.views_used == 10
    picked = cal.calibrate_camera(folder, pattern="view0[0-4].png")
    assert [v.file for v in picked.views] == [f"view0{i}.png" for i in range(5)]


def test_camera_folder_with_no_board_is_a_one_line_error_exit_2(tmp_path, cli, capsys):
    folder = tmp_path / "empty-room"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"room{i}.png"), np.random.default_rng(i).integers(0, 255, (H, W), np.uint8))
    out = tmp_path / "calibration.toml"
    assert cli(["calibrate", "camera", "--images", str(folder), "--out", str(out)]) == 2
    err = one_line_error(capsys)
    assert str(folder) in err and "9x6" in err and "3 images" in err
    assert not out.exists() and not (tmp_path / "camera_intrinsics.json").exists()


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda d: None, r"no image files"),
        (lambda d: (d / "a.png").write_bytes(b"x"), r"none of the 1 image files .* could be read"),
        (lambda d: (d / "a.txt").write_text("x"), r"no image files"),
    ],
)
def test_camera_folder_errors(tmp_path, setup, message):
    folder = tmp_path / "imgs"
    folder.mkdir()
    setup(folder)
    with pytest.raises(UsageError, match=message):
        cal.calibrate_camera(folder)
    with pytest.raises(UsageError, match=r"not a folder"):
        cal.calibrate_camera(tmp_path / "nope")


def test_camera_too_few_views_and_bad_board(views, tmp_path, cli, capsys):
    folder = tmp_path / "two"
    folder.mkdir()
    for name in ("view00.png", "view01.png"):
        shutil.copy(views / name, folder / name)
    with pytest.raises(UsageError, match=r"found in only 2 image\(s\) \(view00.png, view01.png\); at least 3"):
        cal.calibrate_camera(folder)
    assert cli(["calibrate", "camera", "--images", str(views), "--board", "9-6", "--dry-run"]) == 2
    assert "`--board` must be COLSxROWS" in one_line_error(capsys)
    with pytest.raises(UsageError, match=r"no chessboard with 7x5 inner corners"):
        cal.calibrate_camera(views, board=(7, 5))


# -- the intrinsics file in the geometry --------------------------------------------------------------


def write_intrinsics(path: Path, size=(640, 480), fx=520.0, fy=515.0, cx=318.4, cy=243.7, dist=(-0.12, 0.05, 0, 0, 0)):
    path.write_text(json.dumps({"image_size": list(size), "fx": fx, "fy": fy, "cx": cx, "cy": cy, "dist": list(dist)}))
    return path


def test_intrinsics_scaled_to_the_stream_see_the_floor_where_the_full_image_does(tmp_path):
    path = write_intrinsics(tmp_path / "cam.json")
    full = GroundPlane(PinholeCamera.from_file(path, 640, 480), 0.12, 20.0, 0.07)
    lores = GroundPlane(PinholeCamera.from_file(path, 320, 240), 0.12, 20.0, 0.07)
    # a lores pixel (OpenCV coordinates) covers full-res pixels 2u..2u+1: the same point of
    # the image is at 2u + 0.5 there
    u = np.array([40.0, 160.0, 300.0, 10.0])
    v = np.array([200.0, 150.0, 230.0, 120.0])
    x_lo, y_lo, below_lo = lores.pixel_to_floor(u, v)
    x_hi, y_hi, below_hi = full.pixel_to_floor(2 * u + 0.5, 2 * v + 0.5)
    assert below_lo.all() and below_hi.all()
    np.testing.assert_allclose(x_lo, x_hi, rtol=1e-6)
    np.testing.assert_allclose(y_lo, y_hi, atol=1e-6)


def test_pixel_to_floor_undoes_the_lens_distortion(tmp_path):
    camera = PinholeCamera.from_file(write_intrinsics(tmp_path / "cam.json"), 320, 240)
    ground = GroundPlane(camera, 0.12, 20.0, 0.07)
    floor = np.array([[0.3, 0.0], [0.5, 0.15], [0.9, -0.3], [1.5, 0.4], [0.35, -0.12]])
    # the floor-to-image transform without the lens, then the lens (OpenCV's model)
    h = floor_to_image(GroundPlane(dataclasses.replace(camera, dist=()), 0.12, 20.0, 0.07))
    k = camera.camera_matrix()
    ideal = (h @ np.column_stack([floor, np.ones(len(floor))]).T).T
    ideal = ideal[:, :2] / ideal[:, 2:]
    normalised = np.column_stack([(ideal[:, 0] - k[0, 2]) / k[0, 0], (ideal[:, 1] - k[1, 2]) / k[1, 1], np.ones(len(ideal))])
    pixels, _ = cv2.projectPoints(normalised, np.zeros(3), np.zeros(3), k, np.array(camera.dist))
    pixels = pixels.reshape(-1, 2)
    assert np.abs(pixels - ideal).max() > 1.0  # the lens moves these points visibly
    x, y, below = ground.pixel_to_floor(pixels[:, 0], pixels[:, 1])
    assert below.all()
    np.testing.assert_allclose(np.column_stack([x, y]), floor, atol=1e-6)
    # the per-pixel maps the path follower uses are finite below the horizon
    fx, _ = ground.floor_maps()
    assert np.isfinite(fx[-1]).all()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, r"intrinsics file not found"),
        ("{", r"not a JSON intrinsics file"),
        ('{"image_size": [640], "fx": 1}', r"`image_size` must be \[width, height\]"),
        ('{"image_size": [640, 480], "fx": -5, "fy": 1, "cx": 1, "cy": 1}', r"`fx` must be a number in"),
        ('{"image_size": [640, 480], "fx": 500, "fy": 500, "cx": 900, "cy": 1}', r"`cx` must be a number in \[-0.5, 639.5\]"),
        ('{"image_size": [640, 480], "fx": 500, "fy": 500, "cx": 320, "cy": 240, "dist": [1, 2, 3]}', r"`dist` must be a list of 4, 5, 8, 12, 14"),
        ('{"image_size": [1920, 1080], "fx": 500, "fy": 500, "cx": 960, "cy": 540}', r"calibrated at 1920x1080 \(aspect 1.778\) but the camera streams 320x240 \(aspect 1.333\)"),
    ],
)
def test_bad_intrinsics_file_names_the_key_and_the_file(tmp_path, content, message):
    path = tmp_path / "cam.json"
    if content is not None:
        path.write_text(content)
    cfg = Config().replace("robot", intrinsics_file=str(path))
    with pytest.raises(ConfigError, match=message) as info:
        ground_plane(cfg)
    text = str(info.value)
    assert text.startswith(f"`[robot] intrinsics_file`: {path}:")
    assert "\n" not in text


def test_a_full_sensor_calibration_scales_to_the_lores_stream(tmp_path):
    # the IMX219's full 3280x2464 array (aspect 1.331) onto the 320x240 stream (1.333)
    path = write_intrinsics(tmp_path / "cam.json", size=(3280, 2464), fx=2714.0, fy=2714.0, cx=1639.5, cy=1231.5, dist=())
    camera = PinholeCamera.from_file(path, 320, 240)
    assert camera.fx == pytest.approx(2714.0 * 320 / 3280) and camera.fy == pytest.approx(2714.0 * 240 / 2464)
    assert (camera.cx, camera.cy) == pytest.approx((160.0, 120.0))
    assert not camera.distorted


# -- sonar ----------------------------------------------------------------------------------------


def test_sonar_fit_recovers_scale_and_offset():
    true = [0.3, 0.5, 0.8, 1.2, 2.0]
    points = [(t, (t + 0.021) / 1.037) for t in true]
    fit = cal.fit_sonar(points)
    assert fit.scale == pytest.approx(1.037, abs=1e-9) and fit.offset_m == pytest.approx(-0.021, abs=1e-9)
    assert fit.rms_m < 1e-9
    noisy = [(t, r + e) for (t, r), e in zip(points, [0.004, -0.003, 0.002, -0.004, 0.001], strict=True)]
    fit = cal.fit_sonar(noisy)
    assert fit.rms_m > 0
    # residuals are truth minus the fitted line
    for (t, r), res in zip(noisy, fit.residuals_m, strict=True):
        assert res == pytest.approx(t - (fit.scale * r + fit.offset_m))
    assert sum(fit.residuals_m) == pytest.approx(0.0, abs=1e-12)  # least squares with an offset


def test_sonar_fit_refuses_one_distance_and_absurd_scales():
    with pytest.raises(UsageError, match=r"2 or more distinct distances; got 3 reading\(s\) at 0.5 m"):
        cal.fit_sonar([(0.5, 0.49), (0.5, 0.51), (0.5005, 0.5)])
    with pytest.raises(UsageError, match=r"fitted scale 2 is outside \[0.5, 1.5\] \(`\[robot\] sonar_scale`\)"):
        cal.fit_sonar([(0.4, 0.2), (1.0, 0.5)])
    with pytest.raises(UsageError, match=r"fitted offset_m 0.8 is outside \[-0.5, 0.5\]"):
        cal.fit_sonar([(1.0, 0.2), (1.5, 0.7)])


def test_sonar_readings_csv(tmp_path):
    path = tmp_path / "sonar.csv"
    path.write_text("# target at the face\ntrue_m,raw_m\n0.3,0.31\n\n0.6, 0.615\n1.0,1.02\n")
    assert cal.read_sonar_readings(path) == [(0.3, 0.31), (0.6, 0.615), (1.0, 1.02)]
    path.write_text("true_m,raw_m\n0.3,0.31\n0.6,abc\n")
    with pytest.raises(UsageError, match=r"sonar.csv:3: a row is true_m,raw_m"):
        cal.read_sonar_readings(path)
    path.write_text("0.3,9.0\n")
    with pytest.raises(UsageError, match=r"sonar.csv:1: `raw_m` must be in \[0.02, 4\] m"):
        cal.read_sonar_readings(path)
    with pytest.raises(UsageError, match=r"file not found"):
        cal.read_sonar_readings(tmp_path / "none.csv")


TRIGGER, ECHO = "GPIO23", "GPIO24"


def echo_widths_s(echo_pin) -> list[float]:
    """The high times of a mock pin, from its own state history."""
    return [now.timestamp for before, now in zip(echo_pin.states, echo_pin.states[1:], strict=False) if before.state and not now.state]


def test_hcsr04_applies_its_calibration_to_the_pulse_it_timed(mock_factory):
    echo = mock_factory.pin(ECHO)
    trigger = mock_factory.pin(TRIGGER, pin_class=MockTriggerPin, echo_pin=echo)
    trigger.echo_time = 0.003

    async def pings(sensor):
        return [await sensor.measure() for _ in range(3)]

    with HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, echo_timeout_s=0.1, scale=1.04, offset_m=-0.02) as sensor:
        readings = asyncio.run(pings(sensor))
    assert [r.state for r in readings] == [RangeState.VALID] * 3
    expected = [1.04 * echo_range_m(w) - 0.02 for w in echo_widths_s(echo)]
    assert [r.range_m for r in readings] == pytest.approx(expected, abs=1e-9)
    for bad in ({"scale": 2.0}, {"scale": float("nan")}, {"offset_m": 0.7}, {"offset_m": True}):
        with pytest.raises(DriverConfigError, match=r"`(scale|offset_m)` must be a number in"):
            HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, **bad)


def test_guided_sonar_on_mock_pins_pairs_each_distance_with_its_median(mock_factory):
    echo = mock_factory.pin(ECHO)
    trigger = mock_factory.pin(TRIGGER, pin_class=MockTriggerPin, echo_pin=echo)
    scale, offset = 1.06, -0.03  # the sensor reads long: raw = (true - offset) / scale
    distances = [0.3, 0.6, 1.0, 1.5]
    pings = 5
    placed = iter(distances)

    def place(_message):
        trigger.echo_time = round_trip_s((next(placed) - offset) / scale)

    operator = ScriptedOperator(on_wait=place)
    sensor = HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, echo_timeout_s=0.1)
    try:
        with asyncio.Runner() as runner:
            points = cal.guided_sonar_readings(sensor, distances, pings, operator, runner)
    finally:
        sensor.close()
    assert len(operator.waits) == 4 and "0.600 m from its face" in operator.waits[1]
    widths = echo_widths_s(echo)
    assert len(widths) == pings * len(distances)
    medians = [statistics.median(echo_range_m(w) for w in widths[i * pings : (i + 1) * pings]) for i in range(4)]
    assert [t for t, _ in points] == distances
    assert [r for _, r in points] == pytest.approx(medians, abs=1e-9)
    # the mock's sleeps overshoot by a fraction of a millisecond (a few cm): near the plant
    fit = cal.fit_sonar(points)
    assert fit.scale == pytest.approx(scale, abs=0.05)
    assert fit.offset_m == pytest.approx(offset, abs=0.06)


def test_guided_sonar_without_echoes_names_the_distance(mock_factory):
    operator = ScriptedOperator()
    # a plain mock trigger pin: nothing answers the pings
    sensor = HCSR04(TRIGGER, ECHO, pin_factory=mock_factory, echo_timeout_s=0.03)
    try:
        with asyncio.Runner() as runner, pytest.raises(UsageError, match=r"`--at 0.5`: only 0 of 3 pings returned an echo"):
            cal.guided_sonar_readings(sensor, [0.5, 1.0], 3, operator, runner)
    finally:
        sensor.close()


def test_calibrate_sonar_cli_from_readings_writes_the_keys(tmp_path, cli, capsys):
    readings = tmp_path / "sonar.csv"
    readings.write_text("true_m,raw_m\n" + "".join(f"{t},{(t + 0.02) / 0.98}\n" for t in (0.3, 0.6, 1.0)))
    out = tmp_path / "calibration.toml"
    assert cli(["calibrate", "sonar", "--readings", str(readings), "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["sonar_scale"] == pytest.approx(0.98) and result["sonar_offset_m"] == pytest.approx(-0.02)
    cfg = load_config([out])
    assert cfg.robot.sonar_scale == pytest.approx(0.98) and cfg.robot.sonar_offset_m == pytest.approx(-0.02)
    assert cli(["calibrate", "sonar", "--readings", str(readings), "--out", str(tmp_path / "dry.toml"), "--dry-run"]) == 0
    assert "distance = 0.9800 * raw" in capsys.readouterr().out
    assert not (tmp_path / "dry.toml").exists()


def lock_config(tmp_path: Path, **drivers) -> Path:
    path = tmp_path / "robot.toml"
    lines = [f'[service]\nlock_path = "{tmp_path / "hardware.lock"}"\n[drivers]']
    lines += [f'{k} = "{v}"' for k, v in drivers.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_guided_calibrations_refuse_while_the_service_holds_the_hardware(tmp_path, cli, capsys):
    config = lock_config(tmp_path, sonar="hcsr04", motors="gpio")
    with hardware_lock(tmp_path / "hardware.lock", purpose="robot run"):
        for argv in (["sonar", "--at", "0.5", "--at", "1.0"], ["motors"]):
            assert cli(["calibrate", *argv, "--config", str(config), "--out", str(tmp_path / "c.toml")]) == 2
            assert re.search(r"hardware is in use by robot run \(pid \d+", one_line_error(capsys))
            with pytest.raises(HardwareBusy):
                cli(["--debug", "calibrate", *argv, "--config", str(config), "--out", str(tmp_path / "c.toml")])
    assert not (tmp_path / "c.toml").exists()


def test_guided_calibrations_refuse_the_simulated_twins(tmp_path, cli, capsys):
    config = lock_config(tmp_path, sonar="sim", motors="sim")
    out = str(tmp_path / "c.toml")
    assert cli(["calibrate", "sonar", "--at", "0.5", "--at", "0.5", "--config", str(config), "--out", out]) == 2
    assert "`--at` needs 2 or more distinct distances" in one_line_error(capsys)
    assert cli(["calibrate", "sonar", "--at", "0.5", "--at", "1", "--config", str(config), "--out", out]) == 2
    assert "`[drivers] sonar = 'sim'`" in one_line_error(capsys)
    assert cli(["calibrate", "motors", "--config", str(config), "--out", out]) == 2
    assert "`[drivers] motors = 'sim'`" in one_line_error(capsys)


# -- motors: the arithmetic -------------------------------------------------------------------------


@pytest.mark.parametrize("ratio", [0.93, 0.99, 1.0, 1.015, 1.08])
def test_speed_ratio_from_the_drift_of_a_differential_drive(ratio):
    # integrate the unicycle for wheels at v_left = 0.2, v_right = 0.2 * ratio
    base = 0.15
    vl, vr = 0.2, 0.2 * ratio
    x = y = th = 0.0
    dt = 1e-4
    for _ in range(int(4.0 / dt)):
        v, w = (vl + vr) / 2, (vr - vl) / base
        x += v * math.cos(th + w * dt / 2) * dt
        y += v * math.sin(th + w * dt / 2) * dt
        th += w * dt
    drive = cal.StraightDrive(1.0, 1.0, distance_m=x, drift_m=y)
    assert cal.speed_ratio(drive, base) == pytest.approx(ratio, rel=1e-6)
    assert cal.speed_ratio(cal.StraightDrive(1.0, 1.0, left_m=0.8, right_m=0.8 * ratio), base) == pytest.approx(ratio)


@pytest.mark.parametrize(("ratio", "trims"), [(1.04, (1.0, 1.0)), (0.95, (1.0, 1.0)), (1.03, (0.97, 1.0)), (0.98, (1.0, 0.96))])
def test_trims_make_the_wheels_equally_fast(ratio, trims):
    tl, tr = trims
    # gains of each wheel: speed = gain * trim * command, measured ratio with the old trims
    gain_left, gain_right = 1.0, ratio * tl / tr
    new_l, new_r = cal.trims_for_ratio(ratio, tl, tr)
    assert gain_right * new_r / (gain_left * new_l) == pytest.approx(1.0, abs=2e-4)
    assert max(new_l, new_r) == 1.0


def test_motor_arithmetic_refuses_faults():
    with pytest.raises(UsageError, match=r"differ by more than 1:2"):
        cal.speed_ratio(cal.StraightDrive(1.0, 1.0, left_m=1.0, right_m=2.5), 0.15)
    with pytest.raises(UsageError, match=r"differ by more than 1:2"):
        # a quarter circle of 0.2 m radius: the inner wheel at a third of the outer's speed
        cal.speed_ratio(cal.StraightDrive(1.0, 1.0, distance_m=0.2, drift_m=-0.2), 0.15)
    with pytest.raises(UsageError, match=r"`distance_m` > 0"):
        cal.speed_ratio(cal.StraightDrive(1.0, 1.0, distance_m=0.0, drift_m=0.0), 0.15)
    with pytest.raises(UsageError, match=r"the right trim 0.476 is outside \[0.5, 1.5\]"):
        cal.trims_for_ratio(1.05, 1.0, 0.5)


def test_dead_band_from_steps():
    steps = cal.DeadBandSteps(left=((0.06, False), (0.08, False), (0.10, True)), right=((0.06, False), (0.08, True), (0.10, True)))
    found = cal.dead_band_from_steps(steps)
    assert (found.left, found.right, found.dead_band) == (0.10, 0.08, 0.10)
    with pytest.raises(UsageError, match=r"the right wheel turned at duty 0.06 but not at 0.08"):
        cal.dead_band_from_steps(cal.DeadBandSteps(left=((0.1, True),), right=((0.06, True), (0.08, False))))
    with pytest.raises(UsageError, match=r"the left wheel never turned up to duty 0.5"):
        cal.dead_band_from_steps(cal.DeadBandSteps(left=((0.4, False), (0.5, False)), right=((0.1, True),)))


def test_calibrate_motors_cli_from_readings(tmp_path, cli, capsys):
    readings = tmp_path / "motors.toml"
    readings.write_text(
        "[dead_band]\nleft_duty = [0.08, 0.10, 0.12]\nleft_turned = [false, false, true]\n"
        "right_duty = [0.08, 0.10]\nright_turned = [false, true]\n\n"
        "[straight]\nleft_m = 1.0\nright_m = 1.03\n"
    )
    out = tmp_path / "calibration.toml"
    out.write_text("[robot]\nsonar_scale = 1.01\ntrim_left = 1.0\ntrim_right = 1.0\n")
    assert cli(["calibrate", "motors", "--readings", str(readings), "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["keys"] == {"motor_dead_band": 0.12, "trim_left": 1.0, "trim_right": pytest.approx(1 / 1.03, abs=1e-4)}
    cfg = load_config([out])
    assert cfg.robot.motor_dead_band == 0.12 and cfg.robot.trim_right == pytest.approx(0.9709)
    assert cfg.robot.sonar_scale == 1.01
    # a second straight drive, made with the new trims, that still pulls slightly right: the
    # trims in effect come from the calibration file
    readings.write_text("[straight]\ndistance_m = 1.0\ndrift_m = 0.02\n")
    assert cli(["calibrate", "motors", "--readings", str(readings), "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    ratio = result["speed_ratio_right_left"]
    assert ratio > 1.0
    assert result["keys"] == {"trim_left": 1.0, "trim_right": pytest.approx(0.9709 / ratio, abs=1e-4)}
    assert load_config([out]).robot.motor_dead_band == 0.12  # kept
    readings.write_text("[straight]\ndistance_m = 1.0\n")
    assert cli(["calibrate", "motors", "--readings", str(readings), "--out", str(out)]) == 2
    assert "`distance_m` > 0 and `drift_m`" in one_line_error(capsys)
    readings.write_text("[dead_band]\nleft_duty = [0.1]\n")
    assert cli(["calibrate", "motors", "--readings", str(readings), "--out", str(out)]) == 2
    assert "`dead_band.left_duty`" in one_line_error(capsys)


# -- motors: the guided drive on the simulated twin ----------------------------------------------------


class SimOperator:
    """Watches the simulated robot the way the operator watches the real one: did it move
    since the last question, and where did it end relative to the marked start."""

    def __init__(self, world, *, interrupt_on_confirm: int | None = None):
        self.world = world
        self.last = world.pose()
        self.start = world.pose()
        self.confirms = 0
        self.interrupt_on_confirm = interrupt_on_confirm

    def say(self, message):
        pass

    def wait(self, message):
        self.start = self.last = self.world.pose()

    def confirm(self, question):
        self.confirms += 1
        if self.confirms == self.interrupt_on_confirm:
            raise KeyboardInterrupt
        now = self.world.pose()
        moved = math.hypot(now[0] - self.last[0], now[1] - self.last[1]) > 1e-3 or abs(now[2] - self.last[2]) > 0.005
        self.last = now
        return moved

    def number(self, question, lo, hi):
        x0, y0, h0 = self.start
        x, y, _ = self.world.pose()
        ahead = (x - x0) * math.cos(h0) + (y - y0) * math.sin(h0)
        side = -(x - x0) * math.sin(h0) + (y - y0) * math.cos(h0)
        return ahead if "distance" in question else side


@pytest.fixture
def sim():
    loop = new_virtual_loop()
    # 4 m of floor ahead of the robot
    world = sim_world(4.0)
    motors = SimMotors(world, clock=loop.time)
    try:
        with asyncio.Runner(loop_factory=lambda: loop) as runner:
            yield world, motors, runner, loop
    finally:
        motors.close()
        world.close()


def test_guided_motor_calibration_on_the_sim_finds_its_dead_band_and_trims(sim):
    world, motors, runner, _loop = sim
    body = world.body
    drive = cal.MotorDrive(step=0.01, start=0.05)
    result = cal.guided_motor_calibration(motors, runner, SimOperator(world), RobotConfig(), drive)
    # the sim's motors do not turn at or below their dead band
    assert body.motor_dead_band < result.dead_band.left <= body.motor_dead_band + 0.01
    assert body.motor_dead_band < result.dead_band.right <= body.motor_dead_band + 0.01
    # its right wheel runs `motor_asymmetry` faster
    assert result.ratio == pytest.approx(1 + body.motor_asymmetry, abs=0.01)
    trim_left, trim_right = result.trims
    assert trim_left == 1.0 and trim_right == pytest.approx(1 / (1 + body.motor_asymmetry), abs=0.01)
    assert world.wheel_duty == (0.0, 0.0)
    # a second drive with the calibration applied goes straight
    calibrated = dataclasses.replace(RobotConfig(), motor_dead_band=result.dead_band.dead_band, trim_left=trim_left, trim_right=trim_right)
    again = cal.guided_motor_calibration(motors, runner, SimOperator(world), calibrated, drive, dead_band=False)
    first, second = result.readings.straight, again.readings.straight
    assert abs(second.drift_m) < abs(first.drift_m) / 4
    assert abs(again.ratio - 1.0) < 0.01
    assert world.wheel_duty == (0.0, 0.0)


def test_an_interrupted_question_leaves_the_motors_stopped(sim):
    world, motors, runner, _loop = sim
    with pytest.raises(KeyboardInterrupt):
        cal.guided_motor_calibration(motors, runner, SimOperator(world, interrupt_on_confirm=3), RobotConfig(), cal.MotorDrive())
    assert world.wheel_duty == (0.0, 0.0)
    assert motors.trace[-1].left == motors.trace[-1].right == 0.0


def test_ctrl_c_during_a_drive_stops_the_motors_at_once(sim):
    world, motors, runner, loop = sim
    # asyncio.Runner turns SIGINT into cancelling the drive only over Python's default handler:
    # make sure no handler left by anything else in this process is in the way
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _ctrl_c_drive(world, motors, runner, loop)
    finally:
        signal.signal(signal.SIGINT, previous)


def _ctrl_c_drive(world, motors, runner, loop):
    drive = cal.MotorDrive(drive_s=8.0)
    # Ctrl-C 1 s into the straight drive (asyncio.Runner turns it into cancelling the drive)
    operator = ScriptedOperator(on_wait=lambda _m: loop.call_later(1.0, signal.raise_signal, signal.SIGINT))
    with pytest.raises(KeyboardInterrupt):
        cal.guided_motor_calibration(motors, runner, operator, RobotConfig(), drive, dead_band=False)
    assert world.wheel_duty == (0.0, 0.0)
    driving = [c for c in motors.trace if not c.is_stop]
    assert driving and driving[-1].t < 1.0 + cal.COMMAND_PERIOD_S
    stop = motors.trace[-1]
    assert stop.is_stop and stop.t == pytest.approx(1.0, abs=0.01)


def test_a_lost_motor_link_ends_the_drive_with_the_motors_stopped():
    loop = new_virtual_loop()
    world = sim_world(4.0)
    faults = SimFaults()
    motors = SimMotors(world, faults, clock=loop.time)
    try:
        with asyncio.Runner(loop_factory=lambda: loop) as runner:
            loop.call_later(0.5, setattr, faults, "motor_disconnect", True)
            with pytest.raises(Exception, match="link lost") as info:
                runner.run(cal.hold_wheels(motors, 0.3, 0.3, 3.0))
            assert isinstance(info.value, ConnectionError)
            assert motors.trace[-1].is_stop
            faults.motor_disconnect = False
            motors.stop()
            assert world.wheel_duty == (0.0, 0.0)
    finally:
        motors.close()
        world.close()


def test_sigterm_and_sighup_end_a_motor_calibration_like_ctrl_c():
    from robot.commands.calibrate import _hangup_and_term_interrupt

    for sig in (signal.SIGTERM, signal.SIGHUP):
        before = signal.getsignal(sig)
        with pytest.raises(KeyboardInterrupt, match=sig.name), _hangup_and_term_interrupt():
            os.kill(os.getpid(), sig)
            time.sleep(5)  # the handler raises at once
        assert signal.getsignal(sig) == before


def test_motor_drive_bounds():
    with pytest.raises(UsageError, match=r"`--pulse-s` must be a number in \[0.1, 2\]"):
        cal.MotorDrive(pulse_s=5.0)
    with pytest.raises(UsageError, match=r"`--speed` must be a number in \[0.05, 0.5\]"):
        cal.MotorDrive(speed_m_s=2.0)
    assert cal.MotorDrive(start=0.1, step=0.05, max_duty=0.3).duties() == [0.1, 0.15, 0.2, 0.25, 0.3]


def test_console_operator_retries_and_a_closed_stdin_is_a_usage_error():
    import io

    out = io.StringIO()
    op = cal.ConsoleOperator(io.StringIO("maybe\nY\nabc\n7\n0.25\n"), out)
    assert op.confirm("turned?") is True
    assert op.number("distance", 0.0, 1.0) == 0.25
    assert "answer y or n" in out.getvalue() and "'abc' is not a number" in out.getvalue() and "7 is outside" in out.getvalue()
    with pytest.raises(UsageError, match=r"standard input closed.*--readings FILE"):
        cal.ConsoleOperator(io.StringIO(""), out).wait("place the target")


def test_the_command_line_keeps_in_step_with_the_procedures_and_checks_before_driving(tmp_path, cli, capsys):
    from drivers.types import SONAR_MAX_RANGE_M, SONAR_MIN_RANGE_M
    from robot.commands import calibrate as command

    drive = cal.MotorDrive()
    assert {field: default for field, default, _ in command.DRIVE_OPTIONS.values()} == {
        field: getattr(drive, field) for field, _, _ in command.DRIVE_OPTIONS.values()
    }
    assert (command.SONAR_MIN_RANGE_M, command.SONAR_MAX_RANGE_M) == (SONAR_MIN_RANGE_M, SONAR_MAX_RANGE_M)
    # bounds are checked before the lock is taken or a pin is touched
    config = lock_config(tmp_path, motors="gpio")
    assert cli(["calibrate", "motors", "--pulse-s", "5", "--config", str(config)]) == 2
    assert "`--pulse-s` must be a number in [0.1, 2]; got 5.0" in one_line_error(capsys)
    assert not (tmp_path / "hardware.lock").exists()
    assert cli(["calibrate", "sonar", "--at", "9", "--config", str(config)]) == 2
    assert "`--at` must be in [0.02, 4]" in one_line_error(capsys)

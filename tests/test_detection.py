"""The detection stage: geometry, fusion, motion, the detector on synthetic scenes, CDnet input."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.types import Range, RangeState
from robot.app import ground_plane
from robot.cli import main
from robot.config import Config, DetectConfig
from robot.eval.cdnet import DatasetError, Score, evaluate_cdnet, load_cdnet
from robot.perception.motion import Odometry, PlanarMotion, floor_homography, floor_to_image
from robot.perception.obstacles import ChangeDetector, ObstacleDetector
from robot.perception.ranging import camera_distance_literal, fuse_range, obstacle_on_floor

CFG = Config()
GROUND = ground_plane(CFG)


def floor_pixel(x_m: float, y_m: float) -> tuple[float, float]:
    u, v, w = floor_to_image(GROUND) @ np.array([x_m, y_m, 1.0])
    return u / w, v / w


# -- geometry -------------------------------------------------------------------------------


def test_floor_to_image_inverts_pixel_to_floor():
    for x, y in [(0.3, 0.0), (0.5, 0.1), (1.2, -0.3), (2.0, 0.4)]:
        u, v = floor_pixel(x, y)
        fx, fy, below = GROUND.pixel_to_floor(np.array([u]), np.array([v]))
        assert below[0]
        assert fx[0] == pytest.approx(x, abs=1e-6) and fy[0] == pytest.approx(y, abs=1e-6)


@pytest.mark.parametrize("x_m", [0.3, 0.6, 1.0, 1.8])
def test_obstacle_distance_and_width_from_its_ground_contact(x_m):
    half = 0.1
    u0, v = floor_pixel(x_m, half)
    u1, _ = floor_pixel(x_m, -half)
    uc, _ = floor_pixel(x_m, 0.0)
    # the contact pixel row's lower edge: obstacle_on_floor takes continuous coordinates
    found = obstacle_on_floor(GROUND, uc + 0.5, v + 0.5, u0 + 0.5, u1 + 0.5, sonar_x_m=0.09)
    assert found is not None
    assert found.x_m == pytest.approx(x_m, rel=1e-6)
    assert found.distance_m == pytest.approx(x_m - 0.09, rel=1e-6)
    assert found.width_m == pytest.approx(2 * half, rel=1e-4)
    assert 0.0 < found.sigma_m < 0.05 * x_m**2 + 0.01  # grows with distance squared


def test_contact_above_the_horizon_has_no_floor_point():
    assert obstacle_on_floor(GROUND, 160.0, 5.0, 150.0, 170.0, sonar_x_m=0.09) is None


def test_literal_camera_distance_is_in_pixels_as_printed():
    # O bottom centre, Q the contact point: the printed formula gives |sin(b)| * |OQ| pixels
    h = camera_distance_literal((160.0, 240.0), (1.0, 0.0), (160.0, 200.0))
    assert h == pytest.approx(abs(math.sin((160.0) / math.hypot(160, 200))) * 40.0)


# -- fusion (eq 14) -------------------------------------------------------------------------


def test_fusion_weights_agreeing_readings_by_their_variance():
    sonar = Range(1.0, RangeState.VALID, 1.00, sigma_m=0.01)
    fused = fuse_range(sonar, 1.02, 0.02, 0.99, max_camera_age_s=0.1)
    assert fused.sources == ("sonar", "camera")
    assert 1.00 < fused.range_m < 1.01  # the sonar is the more precise
    assert fused.sigma_m < 0.01


def test_fusion_takes_the_nearer_when_they_disagree():
    sonar = Range(1.0, RangeState.VALID, 1.5, sigma_m=0.01)
    assert fuse_range(sonar, 0.4, 0.02, 0.99, max_camera_age_s=0.1).range_m == 0.4
    assert fuse_range(sonar, 3.0, 0.02, 0.99, max_camera_age_s=0.1).range_m == 1.5


def test_fusion_never_makes_a_failed_or_stale_sonar_healthy_and_ignores_old_camera_values():
    failed = Range(1.0, RangeState.FAILED)
    assert fuse_range(failed, 0.5, 0.02, 1.0, max_camera_age_s=0.1).state is RangeState.FAILED
    quiet = Range(1.0, RangeState.NO_ECHO)
    assert fuse_range(quiet, 0.5, 0.02, 0.95, max_camera_age_s=0.1).range_m == 0.5
    assert fuse_range(quiet, 0.5, 0.02, 0.5, max_camera_age_s=0.1).state is RangeState.NO_ECHO


# -- motion ---------------------------------------------------------------------------------


def test_floor_homography_carries_floor_points_with_the_motion():
    motion = PlanarMotion.from_speeds(0.25, 0.5, 0.2)
    h = floor_homography(GROUND, motion)
    # a floor point fixed in the world, seen from the current pose, was where in the previous frame?
    x_cur, y_cur = 0.6, 0.1
    c, s = math.cos(motion.dtheta_rad), math.sin(motion.dtheta_rad)
    x_prev = motion.dx_m + c * x_cur - s * y_cur
    y_prev = motion.dy_m + s * x_cur + c * y_cur
    u, v = floor_pixel(x_cur, y_cur)
    up, vp, w = h @ np.array([u, v, 1.0])
    assert (up / w, vp / w) == pytest.approx(floor_pixel(x_prev, y_prev), abs=1e-6)


def test_odometry_integrates_lagged_commands():
    odo = Odometry(lag_s=0.0)
    odo.advance(0.0, 0.2, 0.0)
    odo.advance(1.0, 0.2, 0.0)
    odo.advance(2.0, 0.0, 0.0)
    motion = odo.motion_between(0.0, 2.0)
    assert motion is not None and motion.dx_m == pytest.approx(0.4, abs=1e-9)
    lagged = Odometry(lag_s=0.5)
    lagged.advance(0.0, 0.2, 0.0)
    lagged.advance(1.0, 0.2, 0.0)
    assert lagged.motion_between(0.0, 1.0).dx_m < 0.2 * 0.7  # still catching up
    assert odo.moving_between(0.5, 1.5, speed_m_s=0.01)
    assert not odo.moving_between(2.5, 3.0, speed_m_s=0.01)
    assert lagged.speed_at(1.0)[0] == pytest.approx(0.2 * (1 - math.exp(-2)))


# -- the detector ---------------------------------------------------------------------------


def textured_floor(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(60, 160, (240, 320)).astype(np.float32), (0, 0), 2.0)
    return np.ascontiguousarray(base)


def noisy(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.ascontiguousarray((img + rng.normal(0, 2.0, img.shape)).astype(np.float32))


def test_still_robot_finds_an_obstacle_that_appears_and_measures_its_distance():
    cfg = DetectConfig(background_frames=10)
    detector = ObstacleDetector(cfg, GROUND, sonar_x_m=0.09, half_width_m=0.09)
    rng = np.random.default_rng(1)
    floor = textured_floor()
    for k in range(10):
        assert detector.process(k / 30, noisy(floor, rng), None).mode in ("warming", "static")
    x_m = 0.6
    u0, v_base = floor_pixel(x_m, 0.12)
    u1, _ = floor_pixel(x_m, -0.12)
    scene = floor.copy()
    scene[int(v_base) - 40 : int(v_base) + 1, int(u0) : int(u1)] = 230.0  # a bright box on the floor
    results = [detector.process((10 + k) / 30, noisy(scene, rng), None) for k in range(3)]
    last = results[-1]
    assert last.mode == "static" and len(last.items) == 1
    floor_point = last.items[0].floor
    assert floor_point is not None
    assert floor_point.distance_m == pytest.approx(x_m - 0.09, abs=0.03)
    assert floor_point.width_m == pytest.approx(0.24, abs=0.04)
    assert last.ahead_m == pytest.approx(x_m - 0.09, abs=0.03)
    assert last.ahead_frames >= 2
    assert not results[0].items  # one frame is not enough: a group must persist


def test_still_robot_sees_nothing_in_noise_and_a_moving_robot_nothing_on_a_flat_floor():
    cfg = DetectConfig(background_frames=10)
    detector = ObstacleDetector(cfg, GROUND, sonar_x_m=0.09, half_width_m=0.09)
    rng = np.random.default_rng(2)
    floor = textured_floor(3)
    for k in range(20):
        out = detector.process(k / 30, noisy(floor, rng), None)
    assert out.mode == "static" and not out.items and not out.changed.any()
    # the same floor seen from a robot moving 1 cm a frame: warp by the floor homography
    detector.reset()
    motion = PlanarMotion(0.01, 0.0, 0.0)
    h = floor_homography(GROUND, motion)
    frame = floor
    changed_blocks = 0
    for k in range(10):
        out = detector.process(k / 30, noisy(frame, rng), motion)
        changed_blocks += int(out.changed.sum())
        # the next frame: what the floor looks like after moving on (inverse warp)
        frame = np.ascontiguousarray(cv2.warpPerspective(
            frame, h, (320, 240), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        ))
    assert changed_blocks <= 10  # a few border blocks at most, no flood


def box_on_floor(x_m: float, half_width_m: float, height_px: int) -> tuple[slice, slice]:
    """Rows and columns of an upright box whose front face stands on the floor x_m ahead."""
    u0, v_base = floor_pixel(x_m, half_width_m)
    u1, _ = floor_pixel(x_m, -half_width_m)
    return slice(int(v_base) - height_px, int(v_base) + 1), slice(int(u0), int(u1))


def test_a_moving_robot_sees_a_uniform_obstacle_whole_with_the_appearance_cue():
    """Against the aligned previous frame a uniform box's face does not change; the appearance
    cue (an obstacle-class mask) gives it whole, with its distance from its lowest row."""
    cfg = DetectConfig()
    rng = np.random.default_rng(6)
    floor = textured_floor(7)
    rows, cols = box_on_floor(0.7, 0.1, 40)
    scene = floor.copy()
    scene[rows, cols] = 200.0  # the same scene every frame: its face shifts by less than a pixel
    cue = np.zeros((240, 320), bool)
    cue[rows, cols] = True
    motion = PlanarMotion(0.005, 0.0, 0.0)
    plain = ObstacleDetector(cfg, GROUND, sonar_x_m=0.09, half_width_m=0.09)
    fused = ObstacleDetector(cfg, GROUND, sonar_x_m=0.09, half_width_m=0.09)
    for k in range(4):
        alone = plain.process(k / 30, noisy(scene, rng), motion)
        both = fused.process(k / 30, noisy(scene, rng), motion, cue)
    assert both.mode == alone.mode == "moving"
    box_pixels = np.count_nonzero(cue[fused.first_row * 8 :])
    assert box_pixels > 2000
    assert np.count_nonzero(alone.mask) < 0.2 * box_pixels  # its outline at most
    assert np.count_nonzero(both.mask & cue) >= 0.9 * box_pixels
    assert not (both.change_mask & ~both.mask).any()  # the change part is part of the output
    assert len(both.items) == 1 and both.items[0].floor is not None
    assert both.items[0].floor.distance_m == pytest.approx(0.7 - 0.09, abs=0.03)
    # moving, what only the cue found is not ahead for safety: no parallax backs it (a painted
    # box on the floor would look the same) ...
    assert not both.items[0].by_change and both.ahead_m is None
    # ... unless the cue is trusted alone
    trusting = ObstacleDetector(DetectConfig(corroborate_moving=False), GROUND, sonar_x_m=0.09, half_width_m=0.09)
    for k in range(4):
        alone = trusting.process(k / 30, noisy(scene, rng), motion, cue)
    assert alone.ahead_m == pytest.approx(0.7 - 0.09, abs=0.03)


def test_the_appearance_cue_counts_below_the_horizon_only_persists_and_sees_while_warming():
    cfg = DetectConfig(background_frames=10)
    detector = ObstacleDetector(cfg, GROUND, sonar_x_m=0.09, half_width_m=0.09)
    rng = np.random.default_rng(8)
    floor = textured_floor(9)
    above = np.zeros((240, 320), bool)
    above[: detector.first_row * 8, 100:200] = True  # wall or sky: never an obstacle
    assert not detector.process(0.0, noisy(floor, rng), None, above).changed.any()
    rows, cols = box_on_floor(0.5, 0.08, 30)
    cue = np.zeros((240, 320), bool)
    cue[rows, cols] = True
    first = detector.process(1 / 30, noisy(floor, rng), None, cue)
    assert first.mode == "warming" and first.changed.any() and not first.items  # one frame is not enough
    second = detector.process(2 / 30, noisy(floor, rng), None, cue)
    assert second.mode == "warming" and len(second.items) == 1  # the background is not ready, the cue sees
    assert second.ahead_m == pytest.approx(0.5 - 0.09, abs=0.03)  # standing still, the cue alone counts
    assert not second.change_mask.any()
    sparse = np.zeros((240, 320), bool)
    sparse[rows, cols] = rng.uniform(size=cue[rows, cols].shape) < 0.3  # under half of each block
    assert not detector.process(3 / 30, noisy(floor, rng), None, sparse).changed.any()


def test_a_bad_appearance_mask_is_refused():
    detector = ObstacleDetector(DetectConfig(), GROUND, sonar_x_m=0.09, half_width_m=0.09)
    floor = textured_floor()
    with pytest.raises(ValueError, match=r"appearance mask must be \(240, 320\) bool; got \(240, 320\) uint8"):
        detector.process(0.0, floor, None, np.zeros((240, 320), np.uint8))
    with pytest.raises(ValueError, match=r"appearance mask must be \(240, 320\) bool; got \(120, 160\) bool"):
        detector.process(0.0, floor, None, np.zeros((120, 160), bool))


def test_ghost_of_an_object_that_left_is_absorbed():
    cfg = DetectConfig(background_frames=10, absorb_frames=15)
    detector = ChangeDetector(cfg, (240, 320))
    rng = np.random.default_rng(4)
    floor = textured_floor(5)
    with_box = floor.copy()
    with_box[100:160, 120:200] = 230.0
    for _ in range(10):
        detector.static(noisy(with_box, rng))  # the box is in the background
    counts = [int(detector.static(noisy(floor, rng))[0].sum()) for _ in range(25)]
    assert counts[0] > 0  # its ghost shows first
    assert counts[-1] == 0  # and is absorbed once it stayed still


def test_bad_frame_for_the_detector_is_refused():
    detector = ObstacleDetector(DetectConfig(), GROUND, sonar_x_m=0.09, half_width_m=0.09)
    with pytest.raises(ValueError, match=r"frame must be \(240, 320\) float32; got \(240, 320\) uint8"):
        detector.process(0.0, np.zeros((240, 320), np.uint8), None)
    with pytest.raises(ValueError, match="multiple of 8"):
        ChangeDetector(DetectConfig(), (241, 320))


# -- CDnet layout ---------------------------------------------------------------------------


def make_cdnet(root: Path, frames: int = 70) -> Path:
    (root / "input").mkdir(parents=True)
    (root / "groundtruth").mkdir()
    rng = np.random.default_rng(0)
    floor = textured_floor(6).astype(np.uint8)
    for k in range(1, frames + 1):
        image = np.clip(floor.astype(np.float32) + rng.normal(0, 2, floor.shape), 0, 255).astype(np.uint8)
        gt = np.zeros(floor.shape, np.uint8)
        if k > 40:
            x = 20 + 6 * (k - 40)
            image[80:140, x : x + 50] = 240
            gt[80:140, x : x + 50] = 255
        cv2.imwrite(str(root / "input" / f"in{k:06d}.png"), cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
        cv2.imwrite(str(root / "groundtruth" / f"gt{k:06d}.png"), gt)
    cv2.imwrite(str(root / "ROI.bmp"), np.full(floor.shape, 255, np.uint8))
    (root / "temporalROI.txt").write_text(f"41 {frames}\n")
    return root


def test_cdnet_scoring_finds_a_moving_square(tmp_path):
    root = make_cdnet(tmp_path / "set")
    result = evaluate_cdnet(root, methods=("dctdwt", "mog2"))
    ours = result["methods"]["dctdwt"]
    assert ours["f"] > 0.8 and ours["ms_per_frame"] > 0
    assert result["scored_frames"] == "41..70"


def test_cdnet_score_ignores_unknown_and_outside_and_counts_shadow_as_background():
    gt = np.array([[255, 50, 85, 170, 0]], np.uint8)
    score = Score()
    score.add(np.array([[1, 1, 1, 1, 0]], bool), gt, np.ones_like(gt, bool))
    assert (score.tp, score.fp, score.fn, score.tn) == (1, 1, 0, 1)


@pytest.mark.parametrize(
    ("breakage", "message"),
    [
        ("no_input", "input: missing"),
        ("no_temporal", "temporalROI.txt: missing"),
        ("bad_temporal", "temporalROI.txt: expected two frame numbers"),
        ("roi_size", "ROI.bmp: ROI is 160x120; the frames are 320x240"),
        ("gt_size", "gt000045.png: ground truth is 160x120; the frames are 320x240"),
        ("gt_missing", "gt000050.png: missing or unreadable ground truth for frame 50"),
    ],
)
def test_malformed_cdnet_folders_name_the_file(tmp_path, breakage, message, capsys):
    root = make_cdnet(tmp_path / "set", frames=50)
    if breakage == "no_input":
        for f in (root / "input").iterdir():
            f.unlink()
        (root / "input").rmdir()
    elif breakage == "no_temporal":
        (root / "temporalROI.txt").unlink()
    elif breakage == "bad_temporal":
        (root / "temporalROI.txt").write_text("first last")
    elif breakage == "roi_size":
        cv2.imwrite(str(root / "ROI.bmp"), np.full((120, 160), 255, np.uint8))
    elif breakage == "gt_size":
        cv2.imwrite(str(root / "groundtruth" / "gt000045.png"), np.zeros((120, 160), np.uint8))
    elif breakage == "gt_missing":
        (root / "groundtruth" / "gt000050.png").unlink()
    with pytest.raises(DatasetError, match=message):
        evaluate_cdnet(root, methods=("mog2",))
    assert main(["eval", "detection", "--dataset", str(root), "--method", "mog2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("robot: error: ") and "\n" not in err


def test_not_a_folder_is_a_usage_error(tmp_path):
    with pytest.raises(DatasetError, match="not a folder"):
        load_cdnet(tmp_path / "missing")


@pytest.mark.parametrize(("u", "v"), [(160.0, 200.0), (20.0, 230.0), (300.0, 90.0)])
def test_point_to_pixel_inverts_pixel_to_floor_and_rises_with_height(u, v):
    x, y, below = GROUND.pixel_to_floor(np.array([u]), np.array([v]))
    assert below[0]
    back = GROUND.point_to_pixel(float(x[0]), float(y[0]))
    assert back == pytest.approx((u, v), abs=1e-6)
    _u, v_up = GROUND.point_to_pixel(float(x[0]), float(y[0]), 0.03)
    assert v_up < v  # 3 cm up is higher in the image
    assert GROUND.point_to_pixel(-1.0, 0.0) is None  # behind the camera


def test_a_flat_patch_near_the_robot_is_no_obstacle_however_it_is_seen():
    """A seam or shadow a few rows tall close to the robot is lower than min_height_m there."""
    rng = np.random.default_rng(10)
    floor = textured_floor(11)
    u0, v = floor_pixel(0.3, 0.05)
    u1, _ = floor_pixel(0.3, -0.05)
    patch = np.zeros((240, 320), bool)
    patch[int(v) - 12 : int(v) + 1, int(u0) : int(u1)] = True  # 13 rows: about a centimetre up there
    top = GROUND.point_to_pixel(0.3, 0.0, 0.03)
    assert top is not None and v - top[1] > 20  # 3 cm at 0.3 m spans more than 20 rows
    found = {}
    for min_height_m in (0.03, 0.0):
        detector = ObstacleDetector(DetectConfig(min_height_m=min_height_m), GROUND, sonar_x_m=0.09, half_width_m=0.09)
        for k in range(3):
            out = detector.process(k / 30, noisy(floor, rng), PlanarMotion(0.005, 0.0, 0.0), patch)
        found[min_height_m] = len(out.items)
    assert found == {0.03: 0, 0.0: 1}


def test_a_moving_robot_counts_a_cue_obstacle_ahead_once_change_detection_sees_part_of_it():
    """Something that moves in the image (a person crossing, parallax near the robot) changes
    against the aligned reference: its cue group is corroborated and counts ahead."""
    rng = np.random.default_rng(12)
    floor = textured_floor(13)
    detector = ObstacleDetector(DetectConfig(), GROUND, sonar_x_m=0.09, half_width_m=0.09)
    motion = PlanarMotion(0.005, 0.0, 0.0)
    for k in range(5):
        rows, cols = box_on_floor(0.6, 0.1, 40)
        shift = 6 * k  # crossing from left to right
        cols = slice(cols.start + shift, cols.stop + shift)
        scene = floor.copy()
        scene[rows, cols] = 220.0
        cue = np.zeros((240, 320), bool)
        cue[rows, cols] = True
        out = detector.process(k / 30, noisy(scene, rng), motion, cue)
    assert out.mode == "moving" and out.items and all(item.by_change for item in out.items)
    assert out.ahead_m == pytest.approx(0.6 - 0.09, abs=0.03)


def test_eval_detection_on_a_video_counts_the_frames_with_detections(tmp_path, capsys):
    source = make_cdnet(tmp_path / "cd", frames=70)  # a square enters at frame 41
    video = tmp_path / "square.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 240))
    for k in range(1, 71):
        writer.write(cv2.imread(str(source / "input" / f"in{k:06d}.png")))
    writer.release()
    assert main(["eval", "detection", "--video", str(video), "--method", "dctdwt", "--method", "dctdwt-literal", "--json"]) == 0
    import json

    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 70 and result["scored_frames"] == 40 and result["size"] == [320, 240]
    for name in ("dctdwt", "dctdwt-literal"):
        row = result["methods"][name]
        # frames 31-40 show the static scene, 41-70 the square: about three quarters
        assert 0.6 <= row["detection_fraction"] <= 0.8, (name, row)
        assert row["ms_per_frame"] > 0
    (tmp_path / "broken.avi").write_text("not a video")
    assert main(["eval", "detection", "--video", str(tmp_path / "broken.avi")]) == 2
    assert "broken.avi: not a video OpenCV can read" in capsys.readouterr().err

"""The optical-flow speed of a boxed object across the line of sight (paper 001's moving-object
cue), on synthetic frames whose motion is known to the pixel."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from robot.app import ground_plane
from robot.config import load_config
from robot.perception.flow import BoxFlow
from robot.perception.motion import PlanarMotion, floor_homography

GROUND = ground_plane(load_config(None))
STILL = PlanarMotion(0.0, 0.0, 0.0)


def texture(seed: int, shape: tuple[int, int]) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, shape).astype(np.uint8), (5, 5), 1.2)


def scene(object_u: float, *, background_shift_px: int = 0) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """A 320x240 frame: a textured background and a 40x60 textured object centred on column
    ``object_u`` with its bottom on row 150."""
    h, w = GROUND.camera.height_px, GROUND.camera.width_px
    frame = np.roll(texture(1, (h, w + 64)), background_shift_px, axis=1)[:, 32:32 + w].copy()
    patch = texture(2, (60, 40))
    x0 = int(round(object_u)) - 20
    frame[90:150, x0:x0 + 40] = patch
    return frame, (float(x0), 90.0, float(x0 + 40), 150.0)


def test_an_object_sliding_left_before_a_still_camera_has_its_speed() -> None:
    """The object moves 6 px to the left in 0.2 s at 1.5 m (the camera still): about 0.17 m/s
    to the left, as the pinhole camera has it; the background gives none."""
    previous, _ = scene(166.0)
    now, box = scene(160.0)
    floor = (1.5, 0.0)
    (speed,) = BoxFlow(GROUND).measure(previous, now, 0.2, STILL, [box], [floor]).speeds
    expected = 6.0 * 1.5 / GROUND.camera.fx / 0.2  # pixels to metres at 1.5 m, over 0.2 s
    assert speed == pytest.approx(expected, rel=0.1)
    background = (20.0, 20.0, 80.0, 80.0)
    (still,) = BoxFlow(GROUND).measure(previous, now, 0.2, STILL, [background], [floor]).speeds
    assert still == pytest.approx(0.0, abs=0.01)


#: the camera over the robot's axle: a turn then moves every point's image as the floor's
AXLE = dataclasses.replace(GROUND, x_offset_m=0.0)


def turned(image: np.ndarray, box: tuple[float, float, float, float], motion: PlanarMotion):  # type: ignore[no-untyped-def]
    """The frame the camera over the axle sees after the turn ``motion``, and the box there."""
    hom = floor_homography(AXLE, motion)  # current pixel -> previous pixel
    h, w = image.shape
    now = cv2.warpPerspective(image, hom, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)
    corners = cv2.perspectiveTransform(np.array([[box[:2], box[2:]]], np.float64), np.linalg.inv(hom))[0]
    return now, (*corners[0], *corners[1])


def test_a_turn_of_the_robot_is_taken_out_and_measured_on_the_floor() -> None:
    """The robot turns left by 2 degrees between the frames, and its odometry says 1 (the camera
    over the axle, so that a turn moves the whole image as one homography). The floor
    corners give the turn to within 0.1 degree; a standing object then has no speed of its own,
    and one that slid 5 px to the left of where the turn put it moves at 5 px a 0.2 s."""
    fx = GROUND.camera.fx
    turn = PlanarMotion(0.0, 0.0, math.radians(2.0))
    said = PlanarMotion(0.0, 0.0, math.radians(1.0))
    previous, box = scene(160.0)
    now, box_now = turned(previous, box, turn)
    result = BoxFlow(AXLE).measure(previous, now, 0.2, said, [box_now], [(1.5, 0.0)])
    assert result.turn_measured and math.degrees(result.motion.dtheta_rad) == pytest.approx(2.0, abs=0.1)
    (standing,) = result.speeds
    assert standing == pytest.approx(0.0, abs=0.02)
    slid, _ = scene(155.0)  # in the previous frame's pixels, 5 px left of where it stood
    moved, box_moved = turned(slid, (box[0] - 5, box[1], box[2] - 5, box[3]), turn)
    (walking,) = BoxFlow(AXLE).measure(previous, moved, 0.2, said, [box_moved], [(1.5, 0.0)]).speeds
    assert walking == pytest.approx(5.0 * 1.5 / fx / 0.2, rel=0.15)


def test_no_measurement_without_a_floor_point_corners_or_time() -> None:
    flat = np.full((240, 320), 128, np.uint8)
    box = (140.0, 90.0, 180.0, 150.0)
    assert BoxFlow(GROUND).measure(flat, flat, 0.2, STILL, [box, box], [(1.5, 0.0), None]).speeds == (None, None)
    with pytest.raises(ValueError, match="dt_s must be > 0"):
        BoxFlow(GROUND).measure(flat, flat, 0.0, STILL, [box], [(1.5, 0.0)])


def test_compose_chains_a_motion_made_in_the_poses_own_frame() -> None:
    from robot.perception.motion import compose

    x, y, yaw = compose((1.0, 2.0, math.pi / 2), PlanarMotion(0.5, 0.1, 0.2))
    assert (x, y, yaw) == pytest.approx((1.0 - 0.1, 2.0 + 0.5, math.pi / 2 + 0.2))

"""The colour-threshold tape follower on synthetic frames drawn with the same floor geometry."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.types import Frame
from robot.app import ground_plane
from robot.config import Config
from robot.perception.path import ColourPathFollower

TAPE_BGR = (200, 60, 20)  # blue tape in B, G, R


def render(cfg, tape_y):
    """A grey floor with a 5 cm tape whose centre is at lateral offset tape_y(x)."""
    ground = ground_plane(cfg)
    fx, fy = ground.floor_maps()
    bgr = np.full((240, 320, 3), 110, np.uint8)
    bgr[np.isnan(fx)] = (180, 180, 180)  # wall above the horizon
    on_tape = np.isfinite(fx) & (np.abs(fy - tape_y(np.nan_to_num(fx))) < 0.025)
    bgr[on_tape] = TAPE_BGR
    gray = bgr.mean(axis=2).astype(np.uint8)
    return Frame(t=1.0, seq=1, bgr=bgr, gray=gray)


@pytest.fixture
def follower():
    cfg = Config()
    return cfg, ColourPathFollower(cfg.path, ground_plane(cfg), lookahead_m=0.35, black_luma=8)


def test_straight_tape_ahead_gives_zero_curvature(follower):
    cfg, f = follower
    est = f.estimate(render(cfg, lambda x: 0.0 * x))
    assert est.found and est.frame_ok
    assert est.target_x_m == pytest.approx(0.35, abs=0.03)
    assert abs(est.target_y_m) < 0.01
    assert abs(est.curvature_1_m) < 0.1
    assert est.visible_m > 1.0


@pytest.mark.parametrize("offset", [-0.08, 0.08])
def test_offset_tape_steers_towards_it(follower, offset):
    cfg, f = follower
    est = f.estimate(render(cfg, lambda x: offset + 0.0 * x))
    assert est.target_y_m == pytest.approx(offset, abs=0.012)
    assert np.sign(est.curvature_1_m) == np.sign(offset)


def test_no_tape_and_black_frame(follower):
    cfg, f = follower
    est = f.estimate(render(cfg, lambda x: 5.0 + 0.0 * x))
    assert not est.found and est.frame_ok
    black = Frame(t=1.0, seq=2, bgr=np.zeros((240, 320, 3), np.uint8), gray=np.zeros((240, 320), np.uint8))
    est = f.estimate(black)
    assert not est.found and not est.frame_ok


def test_wrong_frame_size_is_rejected(follower):
    _cfg, f = follower
    small = Frame(t=0.0, seq=0, bgr=np.zeros((120, 160, 3), np.uint8), gray=np.zeros((120, 160), np.uint8))
    with pytest.raises(ValueError, match="expects 320x240 frames; got"):
        f.estimate(small)

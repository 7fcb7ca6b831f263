"""robot/learn/common.py: the helpers the trainers share (numpy only, no PyTorch)."""

from __future__ import annotations

import numpy as np


def test_channel_mean_std_matches_numpy_on_the_whole_set() -> None:
    from robot.learn.common import channel_mean_std

    images = np.random.default_rng(3).integers(0, 256, (37, 9, 7, 3), dtype=np.uint8)
    mean, std = channel_mean_std(images, chunk=5)  # several chunks, the last one short
    x = images.astype(np.float64) / 255.0
    np.testing.assert_allclose(mean, x.mean(axis=(0, 1, 2)), rtol=1e-10)
    np.testing.assert_allclose(std, x.std(axis=(0, 1, 2), ddof=1), rtol=1e-9)


def test_a_constant_channel_gets_the_floor_not_a_zero_deviation() -> None:
    from robot.learn.common import channel_mean_std

    images = np.full((4, 3, 3, 3), 128, np.uint8)
    images[..., 0] = np.arange(4, dtype=np.uint8)[:, None, None] * 60
    mean, std = channel_mean_std(images)
    np.testing.assert_allclose(mean[1:], 128 / 255)
    assert std[0] > 0.1 and std[1] == std[2] == 1e-3

"""Baseline tape follower: a colour threshold in the lower image, projected onto the floor.

This is the comparison baseline that the U-Net path segmentation replaces. Pixels inside an
HSV box (the tape's colour) below ``roi_top`` are projected onto the floor with the calibrated
ground-plane geometry; the look-ahead point is the mean of the tape points near the
look-ahead distance, and the pure-pursuit curvature to it is ``2 y / (x^2 + y^2)``.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from robot.config import PathConfig
from robot.geometry import GroundPlane
from robot.state import Frame, PathEstimate

_KERNEL = np.ones((3, 3), np.uint8)


def frame_is_dark(frame: Frame, black_luma: float) -> bool:
    """True when the frame shows no usable picture (mean luma below ``black_luma``)."""
    return float(frame.gray[::4, ::4].mean()) < black_luma


class ColourPathFollower:
    """Finds the tape by colour and returns a :class:`PathEstimate` per frame (pure, thread-safe)."""

    def __init__(self, cfg: PathConfig, ground: GroundPlane, *, lookahead_m: float, black_luma: float) -> None:
        self.cfg = cfg
        self.lookahead_m = lookahead_m
        self.black_luma = black_luma
        height = ground.camera.height_px
        self.top = int(round(cfg.roi_top * height))
        floor_x, floor_y = ground.floor_maps()
        self.floor_x = floor_x[self.top :]
        self.floor_y = floor_y[self.top :]
        self.usable = np.isfinite(self.floor_x) & (self.floor_x <= cfg.max_range_m)
        #: floor distance of every pixel of the region (NaN above the horizon)
        self.floor_d = np.hypot(self.floor_x, self.floor_y).astype(np.float32)
        self.low = np.array(cfg.hsv_low, np.uint8)
        self.high = np.array(cfg.hsv_high, np.uint8)
        self.size = (ground.camera.width_px, height)

    def mask(self, frame: Frame) -> np.ndarray:
        """Tape mask of the region of interest (rows from ``roi_top`` down), uint8 0/255."""
        roi = frame.bgr[self.top :]
        hsv = cv2.cvtColor(roi, cv2.COLOR_BGR2HSV)
        mask = cv2.inRange(hsv, self.low, self.high)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _KERNEL)
        mask[~self.usable] = 0
        return mask

    def full_mask(self, frame: Frame) -> np.ndarray:
        """Tape mask over the whole frame (zeros above the region of interest), bool."""
        out = np.zeros(frame.gray.shape, bool)
        out[self.top :] = self.mask(frame) > 0
        return out

    def estimate(self, frame: Frame) -> PathEstimate:
        return self._estimate(frame, lambda: self.mask(frame))

    def _estimate(self, frame: Frame, mask: Callable[[], np.ndarray]) -> PathEstimate:
        """The look-ahead point from the tape mask ``mask()`` gives (not asked for a dark frame)."""
        if frame.size != self.size:
            raise ValueError(f"path follower expects {self.size[0]}x{self.size[1]} frames; got {frame.size}")
        if frame_is_dark(frame, self.black_luma):
            return PathEstimate(t=frame.t, found=False, frame_ok=False)
        on = mask() > 0
        pixels = int(np.count_nonzero(on))
        if pixels < self.cfg.min_pixels:
            return PathEstimate(t=frame.t, found=False, pixels=pixels)
        dist = self.floor_d[on]
        visible = float(dist.max())
        reach = min(self.lookahead_m, visible)
        band = np.abs(dist - reach) < 0.05
        if np.count_nonzero(band) < 5:
            band = dist >= np.percentile(dist, 80)
        tx, ty = float(self.floor_x[on][band].mean()), float(self.floor_y[on][band].mean())
        curvature = 2.0 * ty / max(tx * tx + ty * ty, 1e-6)
        return PathEstimate(
            t=frame.t,
            found=True,
            pixels=pixels,
            target_x_m=tx,
            target_y_m=ty,
            curvature_1_m=curvature,
            visible_m=visible,
        )

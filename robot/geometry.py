"""Camera and ground-plane geometry (pinhole camera over a flat floor).

Robot frame: x forward from the axle midpoint, y to the left, z up, metres. The camera sits
at ``camera_x_m`` ahead of the axle, ``camera_height_m`` above the floor, pitched down by
``camera_pitch_deg``; image coordinates u (right) and v (down) in pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width_px: int, height_px: int, hfov_deg: float, vfov_deg: float) -> PinholeCamera:
        """Intrinsics of an ideal camera with the given fields of view (principal point centred)."""
        fx = (width_px / 2) / math.tan(math.radians(hfov_deg) / 2)
        fy = (height_px / 2) / math.tan(math.radians(vfov_deg) / 2)
        return cls(width_px, height_px, fx, fy, width_px / 2, height_px / 2)


@dataclass(frozen=True)
class GroundPlane:
    """Maps pixels to floor points for a camera at a known height and pitch."""

    camera: PinholeCamera
    height_m: float
    pitch_deg: float
    x_offset_m: float = 0.0

    def pixel_to_floor(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Floor points (x_m, y_m) seen at pixel centres (u, v), and a mask of pixels below the
        horizon (those whose ray meets the floor ahead)."""
        cam = self.camera
        xc = (np.asarray(u, dtype=np.float64) + 0.5 - cam.cx) / cam.fx
        yc = (np.asarray(v, dtype=np.float64) + 0.5 - cam.cy) / cam.fy
        s, c = math.sin(math.radians(self.pitch_deg)), math.cos(math.radians(self.pitch_deg))
        # ray = forward + xc * right + yc * down, with forward = (c, 0, -s), down = (-s, 0, -c),
        # right = (0, -1, 0)
        ray_x = c - yc * s
        ray_y = -xc
        ray_z = -s - yc * c
        below = ray_z < -1e-6
        scale = np.where(below, self.height_m / np.where(below, -ray_z, 1.0), np.nan)
        return self.x_offset_m + scale * ray_x, scale * ray_y, below

    def floor_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel floor x and y (NaN above the horizon), shape (H, W), float32."""
        v, u = np.mgrid[0 : self.camera.height_px, 0 : self.camera.width_px]
        x, y, _ = self.pixel_to_floor(u, v)
        return x.astype(np.float32), y.astype(np.float32)

    def horizon_v(self) -> float:
        """Image row of the horizon (may lie outside the image)."""
        cam = self.camera
        return cam.cy - cam.fy * math.tan(math.radians(self.pitch_deg)) - 0.5

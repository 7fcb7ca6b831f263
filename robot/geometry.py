"""Camera and ground-plane geometry (pinhole camera over a flat floor).

Robot frame: x forward from the axle midpoint, y to the left, z up, metres. The camera sits
at ``camera_x_m`` ahead of the axle, ``camera_height_m`` above the floor, pitched down by
``camera_pitch_deg``; image coordinates u (right) and v (down) in pixels.

Pixel conventions. :class:`PinholeCamera` keeps ``cx``, ``cy`` in continuous image
coordinates (the image spans ``[0, width]``, pixel index ``u`` covers ``[u, u + 1]``), so
scaling the image scales them directly. OpenCV (and the intrinsics file ``robot calibrate
camera`` writes) puts pixel centres at integer coordinates: ``cx_opencv = cx - 0.5``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot.errors import ConfigError

#: the distortion vector lengths OpenCV's models take (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]])
DIST_LENGTHS = (4, 5, 8, 12, 14)
#: a calibrated image whose aspect ratio differs from the configured stream's by more than this
#: (relative) was taken through a different crop: scaling cannot map one onto the other
MAX_ASPECT_MISMATCH = 0.01
#: an undistorted pixel that does not distort back to within this (pixels) is outside the
#: region where the lens model can be inverted, and maps to no floor point
UNDISTORT_TOLERANCE_PX = 0.05


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics at ``width_px`` x ``height_px``; ``cx``, ``cy`` in continuous coordinates
    (see the module docstring). ``dist`` are OpenCV distortion coefficients (empty: none);
    they act on normalised coordinates, so they do not change when the image is scaled."""

    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    @classmethod
    def from_fov(cls, width_px: int, height_px: int, hfov_deg: float, vfov_deg: float) -> PinholeCamera:
        """Intrinsics of an ideal camera with the given fields of view (principal point centred)."""
        fx = (width_px / 2) / math.tan(math.radians(hfov_deg) / 2)
        fy = (height_px / 2) / math.tan(math.radians(vfov_deg) / 2)
        return cls(width_px, height_px, fx, fy, width_px / 2, height_px / 2)

    @classmethod
    def from_opencv(
        cls,
        image_size: tuple[int, int],
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        dist: Sequence[float] = (),
        *,
        width_px: int | None = None,
        height_px: int | None = None,
        source: str = "intrinsics",
    ) -> PinholeCamera:
        """Intrinsics calibrated by OpenCV at ``image_size`` (width, height), scaled to
        ``width_px`` x ``height_px`` (default: the calibrated size).

        Both axes scale by their own factor, which is right when the two images show the same
        field of view (the same sensor area, scaled by the ISP). An aspect ratio that differs
        by more than :data:`MAX_ASPECT_MISMATCH` means a different crop and is refused with a
        :class:`ConfigError` naming ``source``."""
        w0, h0 = image_size
        width = w0 if width_px is None else width_px
        height = h0 if height_px is None else height_px
        aspect0, aspect = w0 / h0, width / height
        if abs(aspect / aspect0 - 1.0) > MAX_ASPECT_MISMATCH:
            raise ConfigError(
                f"{source}: calibrated at {w0}x{h0} (aspect {aspect0:.3f}) but the camera streams "
                f"{width}x{height} (aspect {aspect:.3f}); a different aspect ratio means a different crop "
                "of the sensor, which scaling cannot undo: calibrate with images of the stream's field of view"
            )
        sx, sy = width / w0, height / h0
        return cls(
            width, height, fx * sx, fy * sy, (cx + 0.5) * sx, (cy + 0.5) * sy, tuple(float(k) for k in dist)
        )

    @classmethod
    def from_file(cls, path: str | Path, width_px: int, height_px: int) -> PinholeCamera:
        """The intrinsics file ``robot calibrate camera`` writes (JSON: ``image_size``, ``fx``,
        ``fy``, ``cx``, ``cy`` in OpenCV's convention, ``dist``), scaled to ``width_px`` x
        ``height_px`` (:meth:`from_opencv`). Every problem is a :class:`ConfigError` naming
        the file, the key and what is allowed."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: intrinsics file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read the intrinsics file: {exc}") from None
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not a JSON intrinsics file: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: an intrinsics file holds a JSON object; got {type(data).__name__}")
        size = data.get("image_size")
        if (
            not isinstance(size, list)
            or len(size) != 2
            or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in size)
        ):
            raise ConfigError(f"{path}: `image_size` must be [width, height] in pixels, positive integers; got {size!r}")
        w0, h0 = size

        def number(key: str, lo: float, hi: float) -> float:
            value = data.get(key)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ConfigError(f"{path}: `{key}` must be a number in [{lo:g}, {hi:g}]; got {value!r}")
            if not lo <= value <= hi:
                raise ConfigError(f"{path}: `{key}` must be a number in [{lo:g}, {hi:g}]; got {value!r}")
            return float(value)

        fx = number("fx", 1e-3, 1e6)
        fy = number("fy", 1e-3, 1e6)
        cx = number("cx", -0.5, w0 - 0.5)
        cy = number("cy", -0.5, h0 - 0.5)
        dist = data.get("dist", [])
        if (
            not isinstance(dist, list)
            or (dist and len(dist) not in DIST_LENGTHS)
            or not all(isinstance(k, int | float) and not isinstance(k, bool) and math.isfinite(k) for k in dist)
        ):
            lengths = ", ".join(map(str, DIST_LENGTHS))
            raise ConfigError(f"{path}: `dist` must be a list of {lengths} finite numbers (OpenCV's order) or empty; got {dist!r}")
        return cls.from_opencv((w0, h0), fx, fy, cx, cy, dist, width_px=width_px, height_px=height_px, source=str(path))

    @property
    def distorted(self) -> bool:
        return any(k != 0.0 for k in self.dist)

    def camera_matrix(self) -> np.ndarray:
        """OpenCV's 3x3 camera matrix (pixel centres at integer coordinates)."""
        return np.array([[self.fx, 0.0, self.cx - 0.5], [0.0, self.fy, self.cy - 0.5], [0.0, 0.0, 1.0]])

    def undistort_pixels(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where pixels (u, v) of the real, distorted image (OpenCV's convention: pixel
        centres at integers) would be in an ideal pinhole image with the same matrix, and a
        mask of those whose inversion is trustworthy (they distort back to within
        :data:`UNDISTORT_TOLERANCE_PX`). Without distortion: the input, all valid."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if not self.distorted:
            return u, v, np.ones(np.broadcast(u, v).shape, bool)
        import cv2

        shape = np.broadcast(u, v).shape
        pts = np.stack(np.broadcast_arrays(u, v), axis=-1).reshape(-1, 1, 2)
        k = self.camera_matrix()
        dist = np.asarray(self.dist, dtype=np.float64)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        ideal = cv2.undistortPointsIter(pts, k, dist, None, k, criteria).reshape(-1, 2)
        # distort back: normalised ideal points through the lens model
        normalised = np.column_stack([(ideal[:, 0] - k[0, 2]) / k[0, 0], (ideal[:, 1] - k[1, 2]) / k[1, 1], np.ones(len(ideal))])
        back, _ = cv2.projectPoints(normalised.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, dist)
        error = np.hypot(*(back.reshape(-1, 2) - pts.reshape(-1, 2)).T)
        valid = np.isfinite(ideal).all(axis=1) & (error <= UNDISTORT_TOLERANCE_PX)
        return ideal[:, 0].reshape(shape), ideal[:, 1].reshape(shape), valid.reshape(shape)


@dataclass(frozen=True)
class GroundPlane:
    """Maps pixels to floor points for a camera at a known height and pitch."""

    camera: PinholeCamera
    height_m: float
    pitch_deg: float
    x_offset_m: float = 0.0

    def pixel_to_floor(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Floor points (x_m, y_m) seen at pixel centres (u, v), and a mask of pixels below the
        horizon (those whose ray meets the floor ahead).

        With lens distortion the pixels are first undistorted
        (:meth:`PinholeCamera.undistort_pixels`); a pixel where the lens model cannot be
        inverted maps to no floor point."""
        u, v, valid = self.camera.undistort_pixels(u, v)
        ray_x, ray_y, ray_z = self.rays(u, v)
        below = (ray_z < -1e-6) & valid
        scale = np.where(below, self.height_m / np.where(below, -ray_z, 1.0), np.nan)
        return self.x_offset_m + scale * ray_x, scale * ray_y, below

    def rays(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Directions (x ahead, y left, z up; robot frame, not unit length) of the rays from
        the camera through pixel centres (u, v) of the ideal pinhole image (undistorted
        pixels): the inverse of :meth:`points_to_pixels`."""
        cam = self.camera
        xc = (u + 0.5 - cam.cx) / cam.fx
        yc = (v + 0.5 - cam.cy) / cam.fy
        s, c = math.sin(math.radians(self.pitch_deg)), math.cos(math.radians(self.pitch_deg))
        # ray = forward + xc * right + yc * down, with forward = (c, 0, -s), down = (-s, 0, -c),
        # right = (0, -1, 0)
        return c - yc * s, -xc, -s - yc * c

    def points_to_pixels(self, x_m: np.ndarray, y_m: np.ndarray, z_m: np.ndarray | float = 0.0
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (u, v) of the ideal pinhole image (OpenCV's pixel-centre convention, as
        :meth:`pixel_to_floor` inverts) where the points (x ahead, y left, z up) of the robot
        frame are seen; NaN for a point behind the camera."""
        cam = self.camera
        s, c = math.sin(math.radians(self.pitch_deg)), math.cos(math.radians(self.pitch_deg))
        dx, dy, dz = np.asarray(x_m, np.float64) - self.x_offset_m, np.asarray(y_m, np.float64), \
            np.asarray(z_m, np.float64) - self.height_m
        forward = c * dx - s * dz
        forward = np.where(forward > 1e-9, forward, np.nan)
        right = -dy
        down = -s * dx - c * dz
        return cam.cx + cam.fx * right / forward - 0.5, cam.cy + cam.fy * down / forward - 0.5

    def point_to_pixel(self, x_m: float, y_m: float, z_m: float = 0.0) -> tuple[float, float] | None:
        """:meth:`points_to_pixels` of one point; ``None`` behind the camera."""
        u, v = self.points_to_pixels(np.array([x_m]), np.array([y_m]), z_m)
        if not np.isfinite(u[0]):
            return None
        return float(u[0]), float(v[0])

    def floor_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel floor x and y (NaN above the horizon), shape (H, W), float32."""
        v, u = np.mgrid[0 : self.camera.height_px, 0 : self.camera.width_px]
        x, y, _ = self.pixel_to_floor(u, v)
        return x.astype(np.float32), y.astype(np.float32)

    def horizon_v(self) -> float:
        """Image row of the horizon (may lie outside the image); of the ideal pinhole image,
        which with lens distortion is the real horizon only near the principal point."""
        cam = self.camera
        return cam.cy - cam.fy * math.tan(math.radians(self.pitch_deg)) - 0.5

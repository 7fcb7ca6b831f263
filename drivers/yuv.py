"""Frames from the YUV420 (I420) layout that picamera2's ``lores`` stream delivers.

On a Pi 4 the lores stream must be YUV420: ``make_array("lores")`` returns a
(H * 3 / 2, W) uint8 array, the full-resolution Y plane followed by the quarter-size U and
V planes. The real camera and the simulated one both go through :func:`frame_from_yuv420`,
so perception sees the same conversion either way.
"""

from __future__ import annotations

import cv2
import numpy as np

from drivers.errors import FrameFormatError
from drivers.types import Frame


def check_yuv420(yuv: np.ndarray, size: tuple[int, int]) -> None:
    """Raise :class:`FrameFormatError` unless ``yuv`` is an I420 array for ``size`` (w, h)."""
    width, height = size
    expected = (height * 3 // 2, width)
    if not isinstance(yuv, np.ndarray) or yuv.dtype != np.uint8 or yuv.shape != expected:
        got = (yuv.shape, yuv.dtype) if isinstance(yuv, np.ndarray) else type(yuv).__name__
        raise FrameFormatError(f"YUV420 frame for {width}x{height} must be {expected} uint8; got {got}")


def frame_from_yuv420(t: float, seq: int, yuv: np.ndarray, size: tuple[int, int]) -> Frame:
    """Build a :class:`Frame` (BGR and luma) from an I420 array of ``size`` (width, height)."""
    check_yuv420(yuv, size)
    bgr = cv2.cvtColor(yuv, cv2.COLOR_YUV2BGR_I420)
    gray = np.ascontiguousarray(yuv[: size[1]])
    return Frame(t=t, seq=seq, bgr=bgr, gray=gray)


def yuv420_from_rgb(rgb: np.ndarray) -> np.ndarray:
    """The I420 array a sensor would deliver for an (H, W, 3) uint8 RGB image (even H and W)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or rgb.shape[0] % 2 or rgb.shape[1] % 2:
        raise FrameFormatError(f"RGB image must be (H, W, 3) uint8 with even H and W; got {rgb.shape} {rgb.dtype}")
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)

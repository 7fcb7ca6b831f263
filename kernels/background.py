"""The background model of paper 000 (eq 1) and the pixel mask inside the changed blocks.

- :func:`background_init`: eq 1, ``B = sum_r I_r / N`` over N frames of a static robot.
- :func:`background_update`: the slow update ``B += alpha (I - B)`` (an exponential moving
  average, the running form of eq 1), frozen (or slowed to ``alpha_masked``) where the
  current frame has something in front of the background, so an obstacle that stops does
  not melt into the model at once.
- :func:`refine_mask`: the pixels that differ from B by more than a threshold, kept only
  inside the blocks the detection flagged (grown by a margin of blocks): the block decision
  says where to look, the pixel test gives the outline.
"""

from __future__ import annotations

import numba
import numpy as np

from kernels._checks import (
    BLOCK,
    _all_finite,
    check_finite,
    check_image,
    check_int,
    check_number,
    check_writable,
    describe,
    writable,
)
from kernels.errors import KernelInputError

_F32 = np.float32


def background_init(frames: np.ndarray) -> np.ndarray:
    """Eq 1: the mean of an (N, H, W) uint8 stack of camera frames, (H, W) float32.

    The frames are the camera's 8-bit luma (4x less memory than float copies; the warm-up
    keeps them as they come). The sum is integer, so the mean is exact to float32 rounding
    for any N: 16-bit sums up to N = 257 (257 x 255 = 65535), 32-bit beyond.
    """
    check_frames("frames", frames)
    out = np.empty(frames.shape[1:], _F32)
    acc = np.empty(frames.shape[2], np.uint16 if frames.shape[0] <= _U16_FRAMES else np.uint32)
    _mean_frames(writable(frames), out, acc)
    return out


#: 16-bit sums hold this many 8-bit frames
_U16_FRAMES = 65535 // 255


def check_frames(name: str, frames: object) -> None:
    """Check an (N, H, W) stack of uint8 frames (N >= 1, H and W multiples of 8)."""
    allowed = "a C-contiguous (N, H, W) uint8 array (8-bit frames) with N >= 1 and H, W positive multiples of 8"
    if (
        not isinstance(frames, np.ndarray)
        or frames.ndim != 3
        or frames.dtype != np.uint8
        or frames.shape[0] < 1
        or frames.shape[1] < BLOCK
        or frames.shape[2] < BLOCK
        or frames.shape[1] % BLOCK
        or frames.shape[2] % BLOCK
    ):
        raise KernelInputError(name, allowed, describe(frames))
    if not frames.flags.c_contiguous:
        raise KernelInputError(name, allowed, f"a non-contiguous {describe(frames)} view")


def background_update(
    bg: np.ndarray, frame: np.ndarray, mask: np.ndarray, alpha: float, alpha_masked: float = 0.0
) -> None:
    """Update the background ``bg`` in place: ``bg += a (frame - bg)``.

    ``a = alpha`` where ``mask == 0`` and ``alpha_masked`` where ``mask != 0`` (both in
    [0, 1]). ``mask`` is either per pixel, (H, W) (e.g. :func:`refine_mask`'s output), or
    per block, (BH, BW) (e.g. the ``changed`` map, each entry covering its 8x8 block); bool
    or uint8.
    """
    grid = check_image("bg", bg, finite=False)
    check_writable("bg", bg)
    check_image("frame", frame, like=bg.shape, finite=False)
    per_block = _check_mask("mask", mask, bg.shape, grid)
    alpha = check_number("alpha", alpha, low=0.0, high=1.0)
    alpha_masked = check_number("alpha_masked", alpha_masked, low=0.0, high=1.0)
    kernel = _update_blocks if per_block else _update_pixels
    frame = writable(frame)
    mask = writable(mask)
    if not kernel(bg, frame, mask, _F32(alpha), _F32(alpha_masked)):
        # nothing was written: NaN or inf in an input, or (then nothing is raised and the
        # update runs) a difference that overflowed
        check_finite("bg", bg)
        check_finite("frame", frame)
        kernel(bg, frame, mask, _F32(alpha), _F32(alpha_masked), True)


_MASK_DTYPES = (np.dtype(np.bool_), np.dtype(np.uint8))


def _check_mask(name: str, mask: object, shape: tuple[int, int], grid: tuple[int, int]) -> bool:
    """True for a per-block mask, False for a per-pixel one."""
    # the common case first, cheaply (this runs on every frame)
    if isinstance(mask, np.ndarray) and mask.flags.c_contiguous and mask.dtype in _MASK_DTYPES:
        if mask.shape == shape:
            return False
        if mask.shape == grid:
            return True
    allowed = f"a C-contiguous bool or uint8 array of {tuple(shape)} (per pixel) or {tuple(grid)} (per block)"
    if (
        not isinstance(mask, np.ndarray)
        or mask.dtype not in (np.bool_, np.uint8)
        or mask.shape not in (tuple(shape), tuple(grid))
    ):
        raise KernelInputError(name, allowed, describe(mask))
    if not mask.flags.c_contiguous:
        raise KernelInputError(name, allowed, f"a non-contiguous {describe(mask)} view")
    return mask.shape == tuple(grid)


def refine_mask(
    frame: np.ndarray, bg: np.ndarray, changed: np.ndarray, *, threshold: float, grow: int = 1
) -> np.ndarray:
    """Pixel mask of what differs from the background inside the changed blocks: (H, W) uint8.

    255 where ``|frame - bg| > threshold`` (grey levels) and the pixel's block is within
    ``grow`` blocks (in rows, columns or diagonally) of a block with ``changed`` True; 0
    elsewhere. ``changed`` is the (BH, BW) bool map of :func:`detect_changed_blocks`.
    The NaN/inf check of ``frame`` and ``bg`` runs inside the same pass.
    """
    grid = check_image("frame", frame, finite=False)
    check_image("bg", bg, like=frame.shape, finite=False)
    if not isinstance(changed, np.ndarray) or changed.shape != grid or changed.dtype != np.bool_:
        raise KernelInputError(
            "changed", f"a {grid} bool array (one entry per block)", describe(changed)
        )
    if not changed.flags.c_contiguous:
        raise KernelInputError(
            "changed",
            f"a C-contiguous {grid} bool array",
            f"a non-contiguous {describe(changed)} view",
        )
    threshold = check_number("threshold", threshold, low=0.0)
    grow = check_int("grow", grow, low=0)
    out = np.empty(frame.shape, np.uint8)
    if _refine(writable(frame), writable(bg), writable(changed), _F32(threshold), grow, out):
        # NaN or inf in an input, or (then nothing is raised) a difference that overflowed
        check_finite("frame", frame)
        check_finite("bg", bg)
    return out


@numba.njit(cache=True, nogil=True)
def _mean_frames(frames, out, acc):
    """Eq 1 row by row: the row's integer sum over the frames (in ``acc``, one row of uint16
    or uint32) stays in L1 while the frames' rows stream past; one division per pixel."""
    n, h, w = frames.shape
    for r in range(h):
        acc[:] = 0
        for i in range(n):
            row = frames[i, r]
            for c in range(w):
                acc[c] += row[c]
        o = out[r]
        for c in range(w):
            o[c] = acc[c] / n


@numba.njit(cache=True, nogil=True)
def _update_pixels(bg, frame, mask, alpha, alpha_masked, checked=False):
    """``bg += a (frame - bg)`` with a per-pixel mask; False (and nothing written) when some
    ``frame - bg`` is not finite, unless ``checked``."""
    if not checked and not _pair_finite(bg, frame):
        return False
    h, w = bg.shape
    for r in range(h):
        b = bg[r]
        f = frame[r]
        m = mask[r]
        for c in range(w):
            a = alpha_masked if m[c] != 0 else alpha
            b[c] = b[c] + a * (f[c] - b[c])
    return True


@numba.njit(cache=True, nogil=True)
def _update_blocks(bg, frame, mask, alpha, alpha_masked, checked=False):
    """As :func:`_update_pixels` with a per-block mask (entry [i, j] covers block i, j)."""
    if not checked and not _pair_finite(bg, frame):
        return False
    h, w = bg.shape
    rate = np.empty(w, np.float32)
    for r in range(h):
        if r % 8 == 0:
            m = mask[r // 8]
            for c in range(w):
                rate[c] = alpha_masked if m[c // 8] != 0 else alpha
        b = bg[r]
        f = frame[r]
        for c in range(w):
            b[c] = b[c] + rate[c] * (f[c] - b[c])
    return True


@numba.njit(cache=True, nogil=True)
def _dilate(changed, grow):
    """Chebyshev dilation of a block map by ``grow`` blocks (rows, then columns)."""
    bh, bw = changed.shape
    rows = np.zeros((bh, bw), np.bool_)
    for by in range(bh):
        for bx in range(bw):
            if changed[by, bx]:
                for y in range(max(0, by - grow), min(bh, by + grow + 1)):
                    rows[y, bx] = True
    out = np.zeros((bh, bw), np.bool_)
    for by in range(bh):
        for bx in range(bw):
            if rows[by, bx]:
                for x in range(max(0, bx - grow), min(bw, bx + grow + 1)):
                    out[by, x] = True
    return out


@numba.njit(cache=True, nogil=True)
def _refine(frame, bg, changed, threshold, grow, out):
    """Fill ``out``; return True when some ``frame - bg`` is not finite.

    That happens exactly when an input is NaN or inf, or when a difference overflows; the
    per-column accumulators of ``(frame - bg) * 0`` keep the check in the same vector pass.
    """
    h, w = frame.shape
    near = _dilate(changed, grow)
    inside = np.empty(w, np.uint8)
    acc = np.zeros(w, _F32)
    zero = _F32(0.0)
    for r in range(h):
        if r % 8 == 0:
            m = near[r // 8]
            for c in range(w):
                inside[c] = 255 if m[c // 8] else 0
        f = frame[r]
        b = bg[r]
        o = out[r]
        for c in range(w):
            d = f[c] - b[c]
            o[c] = inside[c] if np.abs(d) > threshold else 0
            acc[c] += d * zero
    for c in range(w):
        if not np.isfinite(acc[c]):
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _pair_finite(a, b):
    """False when some ``a - b`` is not finite (an input is NaN or inf, or it overflowed)."""
    h, w = a.shape
    acc = np.zeros(w, _F32)
    zero = _F32(0.0)
    for r in range(h):
        ar = a[r]
        br = b[r]
        for c in range(w):
            acc[c] += (ar[c] - br[c]) * zero
    for c in range(w):
        if not np.isfinite(acc[c]):
            return False
    return True


def block_abs_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean ``|a - b|`` over each 8x8 block: (BH, BW) float32 (how much each block changed
    between two frames; the detection stage uses it to tell a still block from a moving one)."""
    grid = check_image("a", a, finite=False)
    check_image("b", b, like=a.shape, finite=False)
    out = np.empty(grid, _F32)
    _block_abs_diff(a, b, out)
    if not _all_finite(out.reshape(-1)):  # a NaN or inf pixel makes its block's mean one
        check_finite("a", a)
        check_finite("b", b)
    return out


@numba.njit(cache=True, nogil=True)
def _block_abs_diff(a, b, out):
    h, w = a.shape
    bw = w // BLOCK
    row = np.zeros(bw, _F32)
    scale = _F32(1.0 / (BLOCK * BLOCK))
    for r in range(h):
        if r % BLOCK == 0:
            row[:] = 0
        ar = a[r]
        br = b[r]
        for j in range(bw):
            s = _F32(0.0)
            for c in range(j * BLOCK, j * BLOCK + BLOCK):
                s += np.abs(ar[c] - br[c])
            row[j] += s
        if r % BLOCK == BLOCK - 1:
            o = out[r // BLOCK]
            for j in range(bw):
                o[j] = row[j] * scale

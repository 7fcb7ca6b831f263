"""Slow, obviously-correct versions of every kernel: numpy, ``scipy.fft`` and PyWavelets.

Each function has the signature of the fast kernel of the same name in :mod:`kernels` and
computes the same thing the plain way, on the (BH, BW, 8, 8) block view of the image:
``scipy.fft.dctn(..., norm='ortho')`` for the DCT, ``pywt.dwt2(..., 'haar')`` for the Haar
DWT, ``np.pad(mode='edge')`` for the one-pixel shifts, numpy reductions for the features.
The tests compare the kernels with them and ``robot bench`` times them as the baseline
doing the same work. They validate their inputs with the same checks, so a test can feed
both the same arguments.

The formulas, with paper 000's equation numbers, are documented in :mod:`kernels.detect`
and ``docs/kernels.md``.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import pywt
import scipy.fft
from scipy import ndimage

from kernels._checks import (
    BLOCK,
    check_block_map,
    check_image,
    check_int,
    check_mode,
    check_number,
    check_writable,
)
from kernels.background import _check_mask, check_frames
from kernels.detect import (
    BlockFeatures,
    check_block_floats,
    check_features,
    noise_blocks,
    robust_lambda1,
)

#: coefficients (u, v) of an 8x8 block by frequency band u + v
BAND = np.add.outer(np.arange(BLOCK), np.arange(BLOCK))
#: the one-pixel shifts of eq 11: right, down, diagonal (down-right), as (rows, columns)
SHIFTS = ((0, 1), (1, 0), (1, 1))


class _Reference(Protocol):
    feats: BlockFeatures
    t1: np.ndarray
    mode: str


def blocks(x: np.ndarray) -> np.ndarray:
    """The (BH, BW, 8, 8) view of an (H, W) image: ``blocks(x)[i, j]`` is block row i, column j."""
    h, w = x.shape[-2:]
    return x.reshape(*x.shape[:-2], h // BLOCK, BLOCK, w // BLOCK, BLOCK).swapaxes(-3, -2)


def block_dct(x: np.ndarray, *, parallel: bool = False) -> np.ndarray:
    """Orthonormal 2-D DCT-II of every 8x8 block (eq 3), with ``scipy.fft.dctn``."""
    check_image("x", x)
    return scipy.fft.dctn(blocks(x), axes=(-2, -1), norm="ortho").astype(np.float32)


def block_haar(x: np.ndarray, *, parallel: bool = False) -> np.ndarray:
    """One-level 2-D Haar DWT of every 8x8 block (eq 7), laid out ``[[LL, HL], [LH, HH]]``.

    From ``pywt.dwt2(block, 'haar')``: LL = cA, HL = cV (left - right), LH = cH
    (top - bottom), HH = cD.
    """
    check_image("x", x)
    return _haar(blocks(x))


def _haar(b: np.ndarray) -> np.ndarray:
    ca, (ch, cv, cd) = pywt.dwt2(b, "haar", axes=(-2, -1))
    top = np.concatenate([ca, cv], axis=-1)
    bottom = np.concatenate([ch, cd], axis=-1)
    return np.concatenate([top, bottom], axis=-2).astype(np.float32)


def features_of(c: np.ndarray, d: np.ndarray, mode: str) -> BlockFeatures:
    """Per-block features from the block DCTs ``c`` and Haar DWTs ``d`` (both (..., 8, 8))."""
    c64 = c.astype(np.float64)
    d64 = d.astype(np.float64)
    flat = c64.reshape(*c.shape[:-2], BLOCK * BLOCK)
    if mode == "robust":
        p = np.sqrt(np.abs(c64 * d64))
        ev = np.stack([p[..., BAND == j].mean(axis=-1) for j in range(1, 8)], axis=-1)
        texture = np.abs(flat[..., 1:]).mean(axis=-1)
    else:
        ev = np.matmul(c64, d64)[..., 0, 1:8]  # eq 8, eq 9
        texture = flat.mean(axis=-1)  # eq 5
    variance = flat.var(axis=-1)
    return BlockFeatures(
        ev.astype(np.float32), texture.astype(np.float32), variance.astype(np.float32)
    )


def block_features(x: np.ndarray, mode: str = "robust") -> BlockFeatures:
    """Features of every block of ``x`` (ev, texture = lambda2, variance of C)."""
    check_mode(mode)
    check_image("x", x)
    b = blocks(x)
    return features_of(scipy.fft.dctn(b, axes=(-2, -1), norm="ortho"), _haar(b), mode)


def mean_difference(ev_cur: np.ndarray, ev_ref: np.ndarray, mode: str) -> np.ndarray:
    """Eq 10: the signed mean of ``ev_cur - ev_ref`` (divided by 8 as printed, or by 7)."""
    diff = ev_cur.astype(np.float64) - ev_ref.astype(np.float64)
    return diff.sum(axis=-1) / (8.0 if mode == "literal" else 7.0)


def shift(x: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """``x`` with its content moved ``rows`` down and ``cols`` right, edge pixels replicated."""
    h, w = x.shape
    return np.ascontiguousarray(np.pad(x, ((rows, 0), (cols, 0)), mode="edge")[:h, :w])


def shift_response(
    ref: np.ndarray, mode: str = "robust", feats: BlockFeatures | None = None
) -> np.ndarray:
    """Eq 11: T1 per block from the reference's responses to one-pixel shifts."""
    check_mode(mode)
    check_image("ref", ref)
    if feats is None:
        feats = block_features(ref, mode)
    means = [
        mean_difference(block_features(shift(ref, dy, dx), mode).ev, feats.ev, mode)
        for dy, dx in SHIFTS
    ]
    stack = np.stack(means)
    t1 = np.abs(stack).mean(axis=0) if mode == "robust" else stack.mean(axis=0)
    return t1.astype(np.float32)


def noise_sigma(x: np.ndarray) -> float:
    """MAD noise estimate: median |HH| of the (subsampled) blocks' Haar detail / 0.6745."""
    grid = check_image("x", x)
    rows, cols = noise_blocks(grid)
    b = blocks(x)[np.ix_(rows, cols)]
    _, (_, _, cd) = pywt.dwt2(b, "haar", axes=(-2, -1))
    return float(np.median(np.abs(cd.astype(np.float64)))) / 0.6745


def decide(
    cur: BlockFeatures,
    ref: BlockFeatures,
    t1: np.ndarray,
    *,
    mode: str = "robust",
    sigma_n: float = 0.0,
    n_frames: int = 30,
    k_noise: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Eqs 10, 4-6 and 12-13 in float64: (mean, changed) per block."""
    check_mode(mode)
    grid = check_features("cur", cur)
    check_features("ref", ref, grid=grid)
    check_block_floats("t1", t1, grid)
    sigma_n = check_number("sigma_n", sigma_n, low=0.0)
    n_frames = check_int("n_frames", n_frames, low=2)
    k_noise = check_number("k_noise", k_noise, low=0.0)
    mean = mean_difference(cur.ev, ref.ev, mode)
    t = t1.astype(np.float64)
    lam2 = ref.texture.astype(np.float64)
    var = ref.variance.astype(np.float64)
    if mode == "literal":
        root = math.sqrt(math.log(n_frames))
        lam3 = (lam2 + var) * var * root  # eq 6
        a = (np.abs(mean) < lam2) & (np.abs(mean) < t)  # eq 12
        b = (lam2 < t) & (mean < lam3)
    else:
        lam1 = robust_lambda1(sigma_n, k_noise)
        lam3 = lam2 + lam1
        m = np.abs(mean)
        a = (m <= lam1 + lam2) & (m <= lam1 + t)
        b = (lam2 < t) & (m <= lam3 + t)
    return mean.astype(np.float32), ~(a | b)  # eq 13


class ReferenceState:
    """The reference image's features and T1, computed with the functions above."""

    def __init__(self, ref: np.ndarray, mode: str = "robust") -> None:
        self.mode = check_mode(mode)
        self.shape = ref.shape
        self.feats = block_features(ref, mode)
        self.t1 = shift_response(ref, mode, self.feats)

    def refresh_rows(self, ref: np.ndarray, start_row: int, n_rows: int) -> None:
        """Recompute block rows ``start_row`` to ``start_row + n_rows - 1`` from ``ref``."""
        fresh = ReferenceState(ref, self.mode)
        rows = slice(start_row, start_row + n_rows)
        for mine, new in zip(self.feats, fresh.feats, strict=True):
            mine[rows] = new[rows]
        self.t1[rows] = fresh.t1[rows]


def detect_changed_blocks(
    cur: np.ndarray,
    ref_state: _Reference,
    *,
    sigma_n: float,
    n_frames: int = 30,
    k_noise: float = 1.0,
    parallel: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The current frame's features, then :func:`decide` against the reference's."""
    cur_feats = block_features(cur, ref_state.mode)
    return decide(
        cur_feats,
        ref_state.feats,
        ref_state.t1,
        mode=ref_state.mode,
        sigma_n=sigma_n,
        n_frames=n_frames,
        k_noise=k_noise,
    )


def background_init(frames: np.ndarray) -> np.ndarray:
    """Eq 1: B = sum of the N 8-bit frames / N, accumulated in float64."""
    check_frames("frames", frames)
    return frames.mean(axis=0, dtype=np.float64).astype(np.float32)


def background_update(
    bg: np.ndarray, frame: np.ndarray, mask: np.ndarray, alpha: float, alpha_masked: float = 0.0
) -> None:
    """``bg += a * (frame - bg)`` in place, ``a = alpha`` where ``mask == 0``, else ``alpha_masked``."""
    grid = check_image("bg", bg)
    check_writable("bg", bg)
    check_image("frame", frame, like=bg.shape)
    per_block = _check_mask("mask", mask, bg.shape, grid)
    alpha = check_number("alpha", alpha, low=0.0, high=1.0)
    alpha_masked = check_number("alpha_masked", alpha_masked, low=0.0, high=1.0)
    masked = mask != 0
    if per_block:
        masked = np.kron(masked, np.ones((BLOCK, BLOCK), bool))
    rate = np.where(masked, np.float32(alpha_masked), np.float32(alpha))
    bg += rate * (frame - bg)


def refine_mask(
    frame: np.ndarray, bg: np.ndarray, changed: np.ndarray, *, threshold: float, grow: int = 1
) -> np.ndarray:
    """Pixels with ``|frame - bg| > threshold`` inside the changed blocks grown by ``grow`` blocks."""
    grid = check_image("frame", frame)
    check_image("bg", bg, like=frame.shape)
    check_block_map("changed", changed, grid)
    threshold = np.float32(check_number("threshold", threshold, low=0.0))
    grow = check_int("grow", grow, low=0)
    near = changed
    if grow:
        near = ndimage.binary_dilation(changed, structure=np.ones((2 * grow + 1,) * 2, bool))
    inside = np.kron(near, np.ones((BLOCK, BLOCK), bool))
    return np.where(inside & (np.abs(frame - bg) > threshold), np.uint8(255), np.uint8(0))


def block_abs_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean ``|a - b|`` over each 8x8 block."""
    check_image("a", a)
    check_image("b", b, like=a.shape)
    return np.abs(blocks(a) - blocks(b)).mean(axis=(-2, -1)).astype(np.float32)


def cast_rays(origins: np.ndarray, headings: np.ndarray, segments: np.ndarray, *, cos_max_incidence: float,
              max_range_m: float) -> np.ndarray:
    """:func:`kernels.cast_rays` over the whole (rays, segments) matrix at once: the ray
    ``o + t d`` meets the segment ``p + s e`` where ``t = (p - o) x e / (d x e)`` and
    ``s = (p - o) x d / (d x e)``; the cosine between the ray and the segment's normal is
    ``|d x e| / |e|``."""
    from kernels.raycast import check_rays

    check_rays(origins, headings, segments)
    cos_min = check_number("cos_max_incidence", cos_max_incidence, low=0.0, high=1.0)
    max_range = check_number("max_range_m", max_range_m, low=0.0, low_open=True)
    o = origins[:, None, :]
    d = np.stack([np.cos(headings), np.sin(headings)], axis=1)[:, None, :]
    p, e = segments[None, :, :2], (segments[:, 2:] - segments[:, :2])[None]
    length = np.hypot(e[..., 0], e[..., 1])

    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    denom = cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(p - o, e) / denom
        s = cross(p - o, d) / denom
    ok = ((length > 0) & (np.abs(denom) >= 1e-12) & (np.abs(denom) >= cos_min * length)
          & (t > 0) & (t <= max_range) & (s >= 0) & (s <= 1))
    return np.where(ok, t, np.inf).min(axis=1, initial=np.inf)

"""Blockwise transforms of paper 000 (section II.A): the 8x8 DCT (eq 3) and Haar DWT (eq 7).

Both return (BH, BW, 8, 8) float32 for an (H, W) image, block ``[i, j]`` covering rows
``8i..8i+7`` and columns ``8j..8j+7``; inside a block, row index u is the vertical
frequency and column index v the horizontal one, low frequencies top-left in both.

- :func:`block_dct`: orthonormal 2-D DCT-II, equal to ``scipy.fft.dctn(block, norm='ortho')``
  and to ``cv2.dct(block)``.
- :func:`block_haar`: one level of the 2-D Haar DWT laid out ``[[LL, HL], [LH, HH]]`` (each
  4x4). With PyWavelets' ``cA, (cH, cV, cD) = pywt.dwt2(block, 'haar')``:

  ========  ===========  =====================================================
  quadrant  pywt         per 2x2 cell (a b / c d) of the block
  ========  ===========  =====================================================
  LL        cA           (a + b + c + d) / 2
  HL        cV           (a - b + c - d) / 2   left - right: horizontal detail
  LH        cH           (a + b - c - d) / 2   top - bottom: vertical detail
  HH        cD           (a - b - c + d) / 2
  ========  ===========  =====================================================

  so HL (high horizontal frequency, top-right like the DCT's) is pywt's cV and LH is cH.

``parallel=True`` runs the block rows on Numba's thread pool (``prange``); the default is one
thread (the caller's).
"""

from __future__ import annotations

import numba
import numpy as np

from kernels import _rows
from kernels._checks import check_finite, check_image, writable

_F32 = np.float32


def block_dct(x: np.ndarray, *, parallel: bool = False) -> np.ndarray:
    """Orthonormal 8x8 DCT-II of every block of ``x`` (eq 3): (BH, BW, 8, 8) float32."""
    bh, bw = check_image("x", x, finite=False)
    out = np.empty((bh, bw, 8, 8), _F32)
    if (_dct_parallel if parallel else _dct)(writable(x), out):
        check_finite("x", x)  # raises, unless a column sum merely overflowed
    return out


def block_haar(x: np.ndarray, *, parallel: bool = False) -> np.ndarray:
    """One-level 2-D Haar DWT of every block of ``x`` (eq 7): (BH, BW, 8, 8) float32.

    Block layout ``[[LL, HL], [LH, HH]]`` = ``[[cA, cV], [cH, cD]]`` of ``pywt.dwt2``.
    """
    bh, bw = check_image("x", x)
    out = np.empty((bh, bw, 8, 8), _F32)
    (_haar_parallel if parallel else _haar)(writable(x), out)
    return out


@_rows.inline
def _dct_row(x, by, v, acc, out):
    """Block row ``by`` of the DCT straight into the block layout.

    The vertical pass runs over whole image rows (contiguous: vector code); the horizontal
    pass is one 8-point DCT per segment of ``v``, stored as 8 contiguous coefficients of
    ``out[by, bx, u]``, which spares the transposition the vector-over-blocks layout of the
    features would need here. ``acc[c] += (sum of the 8 pixels) * 0`` turns NaN exactly when
    a pixel of column ``c`` is NaN or inf (or the sum overflowed): the input check rides on
    the vertical pass.
    """
    w = x.shape[1]
    bw = w // 8
    r = 8 * by
    x0 = x[r]
    x1 = x[r + 1]
    x2 = x[r + 2]
    x3 = x[r + 3]
    x4 = x[r + 4]
    x5 = x[r + 5]
    x6 = x[r + 6]
    x7 = x[r + 7]
    v0 = v[0]
    v1 = v[1]
    v2 = v[2]
    v3 = v[3]
    v4 = v[4]
    v5 = v[5]
    v6 = v[6]
    v7 = v[7]
    zero = _F32(0.0)
    for c in range(w):
        a0 = x0[c]
        a1 = x1[c]
        a2 = x2[c]
        a3 = x3[c]
        a4 = x4[c]
        a5 = x5[c]
        a6 = x6[c]
        a7 = x7[c]
        y0, y1, y2, y3, y4, y5, y6, y7 = _rows.dct8(a0, a1, a2, a3, a4, a5, a6, a7)
        v0[c] = y0
        v1[c] = y1
        v2[c] = y2
        v3[c] = y3
        v4[c] = y4
        v5[c] = y5
        v6[c] = y6
        v7[c] = y7
        acc[c] += (a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7) * zero
    o = out[by].reshape(bw * 64)
    for bx in range(bw):
        for u in range(8):
            vu = v[u]
            i = 8 * bx
            y0, y1, y2, y3, y4, y5, y6, y7 = _rows.dct8(
                vu[i], vu[i + 1], vu[i + 2], vu[i + 3], vu[i + 4], vu[i + 5], vu[i + 6], vu[i + 7]
            )
            j = 64 * bx + 8 * u
            o[j] = y0
            o[j + 1] = y1
            o[j + 2] = y2
            o[j + 3] = y3
            o[j + 4] = y4
            o[j + 5] = y5
            o[j + 6] = y6
            o[j + 7] = y7


@_rows.inline
def _haar_row(flat, w, by, rows, blocks, out):
    bw = w // 8
    src = flat[8 * by * w : 8 * (by + 1) * w]
    _rows.deinterleave(src, 8 * bw, rows[0])
    _rows.hpass_haar(rows[0], 8 * bw, rows[2])
    _rows.vpass_haar(rows[2], bw, blocks[1])
    _scatter(blocks[1], bw, out[by])


@_rows.inline
def _scatter(c, bw, out_row):
    """``out_row[bx, u, v] = c[u, v, bx]``: from the vectorised layout to the block layout."""
    for bx in range(bw):
        o = out_row[bx]
        for u in range(8):
            for v in range(8):
                o[u, v] = c[u, v, bx]


@numba.njit(cache=True, nogil=True)
def _dct(x, out):
    """The block DCT, one thread; True when some pixel may be NaN or inf."""
    w = x.shape[1]
    v = np.empty((8, w), _F32)
    acc = np.zeros(w, _F32)
    for by in range(x.shape[0] // 8):
        _dct_row(x, by, v, acc, out)
    return not _rows.all_finite(acc)


@numba.njit(cache=True, nogil=True, parallel=True)
def _dct_parallel(x, out):
    """:func:`_dct` with the block rows spread over Numba's threads."""
    w = x.shape[1]
    bad = 0
    for i in numba.prange(x.shape[0] // 8):
        v = np.empty((8, w), _F32)
        acc = np.zeros(w, _F32)
        _dct_row(x, np.int64(i), v, acc, out)
        bad += not _rows.all_finite(acc)
    return bad > 0


@numba.njit(cache=True, nogil=True)
def _haar(x, out):
    h_px, w = x.shape
    flat = x.reshape(h_px * w)
    rows, blocks = _rows.row_scratch(w // 8)
    for by in range(h_px // 8):
        _haar_row(flat, w, by, rows, blocks, out)


@numba.njit(cache=True, nogil=True, parallel=True)
def _haar_parallel(x, out):
    h_px, w = x.shape
    flat = x.reshape(h_px * w)
    for by in numba.prange(h_px // 8):
        rows, blocks = _rows.row_scratch(w // 8)
        _haar_row(flat, w, by, rows, blocks, out)

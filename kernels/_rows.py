"""The building blocks of every kernel: one block row (8 image rows) at a time.

The kernels vectorise over blocks. A block row's two transforms take three passes, each
over contiguous memory:

1. :func:`deinterleave` splits the 8 image rows, one flat run of 8-pixel segments (segment
   ``s = r * BW + bx`` is row ``r`` of block ``bx``), into 8 planes ``p[n, s]`` = pixel ``n``
   of segment ``s``; it is the one pass that reads across segments (vector loads and
   shuffles), the transposition every blockwise transform needs somewhere;
2. the horizontal passes combine the planes element by element: the 8-point DCT of every
   segment into ``h[k, s]``, the Haar sums and differences into ``g[k, s]``;
3. the vertical passes combine, for each ``k``, the 8 rows ``h[k, r * BW : (r + 1) * BW]``
   element by element over ``bx`` and write the block row's coefficients as
   ``C[u, v, bx]``: coefficient (u, v) of every block of the row, side by side.

Features and the decision then work on ``C[u, v, :]`` and ``D[u, v, :]`` as vectors over the
blocks of the row, so LLVM turns every inner loop into SIMD code. Scratch arrays hold one
block row (tens of kB at 320 pixels: they stay in L1/L2 cache).

No fast-math: every operation keeps IEEE order, so a feature computed here is bit-identical
whichever kernel computes it (the fused detection equals ``decide`` on ``block_features``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_F32 = np.float32

#: orthonormal DCT-II scale factors: sqrt(1/8) for k = 0 (= cos(pi/4) / 2) and
#: cos(k pi / 16) / 2 for the others (the 1/2 is sqrt(2/8))
_S0 = _F32(1.0 / (2.0 * math.sqrt(2.0)))
_C1 = _F32(0.5 * math.cos(1 * math.pi / 16))
_C2 = _F32(0.5 * math.cos(2 * math.pi / 16))
_C3 = _F32(0.5 * math.cos(3 * math.pi / 16))
_C5 = _F32(0.5 * math.cos(5 * math.pi / 16))
_C6 = _F32(0.5 * math.cos(6 * math.pi / 16))
_C7 = _F32(0.5 * math.cos(7 * math.pi / 16))
_HALF = _F32(0.5)
_ZERO = _F32(0.0)

inline = numba.njit(inline="always")


@inline
def dct8(x0, x1, x2, x3, x4, x5, x6, x7):
    """8-point orthonormal DCT-II by its even/odd decomposition (22 multiplications).

    ``X[k] = s(k) sum_n x[n] cos((2n + 1) k pi / 16)``. With ``a_n = x_n + x_{7-n}`` and
    ``b_n = x_n - x_{7-n}`` the even outputs are a 4-point DCT of ``a`` (itself split once
    more into ``a0 + a3, a1 + a2`` and ``a0 - a3, a1 - a2``) and the odd outputs a 4x4
    product with ``b`` (the factorisation at the root of Loeffler's and AAN's; Rao and Yip,
    "Discrete Cosine Transform", 1990, ch. 4).
    """
    a0 = x0 + x7
    a1 = x1 + x6
    a2 = x2 + x5
    a3 = x3 + x4
    b0 = x0 - x7
    b1 = x1 - x6
    b2 = x2 - x5
    b3 = x3 - x4
    e0 = a0 + a3
    e1 = a1 + a2
    d0 = a0 - a3
    d1 = a1 - a2
    y0 = _S0 * (e0 + e1)
    y4 = _S0 * (e0 - e1)
    y2 = _C2 * d0 + _C6 * d1
    y6 = _C6 * d0 - _C2 * d1
    y1 = _C1 * b0 + _C3 * b1 + _C5 * b2 + _C7 * b3
    y3 = _C3 * b0 - _C7 * b1 - _C1 * b2 - _C5 * b3
    y5 = _C5 * b0 - _C1 * b1 + _C7 * b2 + _C3 * b3
    y7 = _C7 * b0 - _C5 * b1 + _C3 * b2 - _C1 * b3
    return y0, y1, y2, y3, y4, y5, y6, y7


@inline
def dct8_dc(x0, x1, x2, x3, x4, x5, x6, x7):
    """Only ``X[0]`` of :func:`dct8`, with the same operations in the same order."""
    return _S0 * ((x0 + x7 + (x3 + x4)) + (x1 + x6 + (x2 + x5)))


@inline
def deinterleave(src, nseg, p):
    """``p[n, s] = src[8 s + n]``: pixel n of every 8-pixel segment, as 8 contiguous planes.

    The one pass that reads across the segments (LLVM turns it into vector loads and
    shuffles); every later pass is element by element.
    """
    for s in range(nseg):
        i = 8 * s
        p[0, s] = src[i]
        p[1, s] = src[i + 1]
        p[2, s] = src[i + 2]
        p[3, s] = src[i + 3]
        p[4, s] = src[i + 4]
        p[5, s] = src[i + 5]
        p[6, s] = src[i + 6]
        p[7, s] = src[i + 7]


@inline
def hpass_dct(p, nseg, h):
    """Horizontal 8-point DCT of every segment from its planes: ``h[k, s]``."""
    p0 = p[0]
    p1 = p[1]
    p2 = p[2]
    p3 = p[3]
    p4 = p[4]
    p5 = p[5]
    p6 = p[6]
    p7 = p[7]
    h0 = h[0]
    h1 = h[1]
    h2 = h[2]
    h3 = h[3]
    h4 = h[4]
    h5 = h[5]
    h6 = h[6]
    h7 = h[7]
    for s in range(nseg):
        y0, y1, y2, y3, y4, y5, y6, y7 = dct8(
            p0[s], p1[s], p2[s], p3[s], p4[s], p5[s], p6[s], p7[s]
        )
        h0[s] = y0
        h1[s] = y1
        h2[s] = y2
        h3[s] = y3
        h4[s] = y4
        h5[s] = y5
        h6[s] = y6
        h7[s] = y7


@inline
def vpass_dct(h, bw, c):
    """Vertical 8-point DCT of the horizontal pass: ``c[u, v, bx]`` = C_uv of block ``bx``."""
    for v in range(8):
        hv = h[v]
        for bx in range(bw):
            y0, y1, y2, y3, y4, y5, y6, y7 = dct8(
                hv[bx],
                hv[bw + bx],
                hv[2 * bw + bx],
                hv[3 * bw + bx],
                hv[4 * bw + bx],
                hv[5 * bw + bx],
                hv[6 * bw + bx],
                hv[7 * bw + bx],
            )
            c[0, v, bx] = y0
            c[1, v, bx] = y1
            c[2, v, bx] = y2
            c[3, v, bx] = y3
            c[4, v, bx] = y4
            c[5, v, bx] = y5
            c[6, v, bx] = y6
            c[7, v, bx] = y7


@inline
def vpass_dct_dc(h, bw, c0):
    """Only the first row ``C[0, v]`` of :func:`vpass_dct` (bit-identical): ``c0[v, bx]``."""
    for v in range(8):
        hv = h[v]
        for bx in range(bw):
            c0[v, bx] = dct8_dc(
                hv[bx],
                hv[bw + bx],
                hv[2 * bw + bx],
                hv[3 * bw + bx],
                hv[4 * bw + bx],
                hv[5 * bw + bx],
                hv[6 * bw + bx],
                hv[7 * bw + bx],
            )


@inline
def hpass_haar(p, nseg, g):
    """Horizontal Haar step of every segment from its planes, unnormalised.

    Sums ``g[j] = x[2j] + x[2j + 1]`` and differences ``g[4 + j] = x[2j] - x[2j + 1]``
    (left - right), j = 0..3.
    """
    for j in range(4):
        left = p[2 * j]
        right = p[2 * j + 1]
        low = g[j]
        high = g[4 + j]
        for s in range(nseg):
            low[s] = left[s] + right[s]
            high[s] = left[s] - right[s]


@inline
def vpass_haar(g, bw, d):
    """Vertical Haar step: ``d[u, v, bx]`` in the layout ``[[LL, HL], [LH, HH]]``.

    With pywt's ``cA, (cH, cV, cD) = dwt2(block, 'haar')``: LL = cA (top + bottom of the
    sums), LH = cH (top - bottom of the sums), HL = cV (top + bottom of the left - right
    differences), HH = cD; each scaled by 1/2 (1/sqrt(2) per 1-D step).
    """
    for v in range(8):
        gv = g[v]
        for i in range(4):
            top = gv[2 * i * bw : (2 * i + 1) * bw]
            bottom = gv[(2 * i + 1) * bw : (2 * i + 2) * bw]
            for bx in range(bw):
                t = top[bx]
                b = bottom[bx]
                d[i, v, bx] = (t + b) * _HALF
                d[4 + i, v, bx] = (t - b) * _HALF


@inline
def row_scratch(bw):
    """(rows, blocks) scratch for one block row.

    ``rows[0..2]`` are the planes ``p`` and the horizontal passes ``h`` (DCT) and ``g``
    (Haar), (8, 8 BW) each; ``blocks[0]`` is ``c`` (DCT) and ``blocks[1]`` is ``d`` (Haar),
    (8, 8, BW) each.
    """
    return np.empty((3, 8, 8 * bw), _F32), np.empty((2, 8, 8, bw), _F32)


@inline
def transforms(src, bw, rows, blocks):
    """DCT ``blocks[0]`` and Haar ``blocks[1]`` of the block row whose 8 image rows are the
    flat ``src`` (scratch from :func:`row_scratch`)."""
    deinterleave(src, 8 * bw, rows[0])
    hpass_dct(rows[0], 8 * bw, rows[1])
    vpass_dct(rows[1], bw, blocks[0])
    hpass_haar(rows[0], 8 * bw, rows[2])
    vpass_haar(rows[2], bw, blocks[1])


@inline
def transforms_literal(src, bw, rows, blocks):
    """What literal mode needs of :func:`transforms`: the first row of C, all of D."""
    deinterleave(src, 8 * bw, rows[0])
    hpass_dct(rows[0], 8 * bw, rows[1])
    vpass_dct_dc(rows[1], bw, blocks[0, 0])
    hpass_haar(rows[0], 8 * bw, rows[2])
    vpass_haar(rows[2], bw, blocks[1])


@inline
def ev_robust(c, d, bw, ev):
    """Robust feature: ``ev[j - 1, bx]`` = mean of sqrt(|C_uv D_uv|) over the band u + v = j.

    j = 1..7 (the DC band 0 is left out, as eq 9 starts at the second element).
    """
    for j in range(1, 8):
        out = ev[j - 1]
        for bx in range(bw):
            out[bx] = _ZERO
        for u in range(j + 1):
            cu = c[u, j - u]
            du = d[u, j - u]
            for bx in range(bw):
                out[bx] += np.sqrt(np.abs(cu[bx] * du[bx]))
        inv = _F32(j + 1)
        for bx in range(bw):
            out[bx] = out[bx] / inv


@inline
def ev_literal(c0, d, bw, ev):
    """Literal feature (eqs 8-9): ``ev[k - 1, bx] = (C @ D)[0, k]`` for k = 1..7.

    ``c0[m, bx]`` is the first row ``C[0, m]`` of the block's DCT.
    """
    for k in range(1, 8):
        out = ev[k - 1]
        for bx in range(bw):
            out[bx] = c0[0, bx] * d[0, k, bx]
        for m in range(1, 8):
            cm = c0[m]
            dm = d[m, k]
            for bx in range(bw):
                out[bx] += cm[bx] * dm[bx]


@inline
def texture_variance(c, bw, literal, tex, var):
    """lambda2 per block into ``tex`` (eq 5) and var(C) over the 64 coefficients into ``var``.

    Literal: lambda2 = the signed mean of the 64 coefficients. Robust: the mean |C| over the
    63 AC coefficients. (The loops run over ``coef.shape[0]`` = 64 rather than a literal so
    that LLVM does not unroll 64 copies of the vector loop: same speed, shorter compile.)
    """
    coef = c.reshape((c.shape[0] * c.shape[1], bw))
    n_coef = coef.shape[0]
    for bx in range(bw):
        tex[bx] = _ZERO
        var[bx] = _ZERO
    for k in range(n_coef):
        ck = coef[k]
        for bx in range(bw):
            tex[bx] += ck[bx]
    n = _F32(n_coef)
    for bx in range(bw):
        tex[bx] = tex[bx] / n
    for k in range(n_coef):
        ck = coef[k]
        for bx in range(bw):
            e = ck[bx] - tex[bx]
            var[bx] += e * e
    for bx in range(bw):
        var[bx] = var[bx] / n
    if not literal:
        for bx in range(bw):
            tex[bx] = _ZERO
        for k in range(1, n_coef):
            ck = coef[k]
            for bx in range(bw):
                tex[bx] += np.abs(ck[bx])
        n_ac = _F32(n_coef - 1)
        for bx in range(bw):
            tex[bx] = tex[bx] / n_ac


@inline
def mean_difference(ev_cur, ev_ref, bw, literal, out):
    """Eq 10 per block of the row: sum_j (ev_cur - ev_ref) / 8 (literal) or / 7 (robust)."""
    for bx in range(bw):
        out[bx] = _ZERO
    for j in range(7):
        cur = ev_cur[j]
        ref = ev_ref[j]
        for bx in range(bw):
            out[bx] += cur[bx] - ref[bx]
    n = _F32(8.0) if literal else _F32(7.0)
    for bx in range(bw):
        out[bx] = out[bx] / n


@inline
def decide_one(mean, lam2, var, t1, literal, lam1, root):
    """Eqs 12-13 for one block: True when the block changed.

    Literal: a = |mean| < lambda2 and |mean| < T1, b = lambda2 < T1 and mean < lambda3 with
    lambda3 = (lambda2 + var) var sqrt(log N) (eq 6; ``root`` = sqrt(log N)).
    Robust: a = |mean| <= lambda1 + lambda2 and |mean| <= lambda1 + T1,
    b = lambda2 < T1 and |mean| <= lambda3 + T1 with lambda3 = lambda2 + lambda1.
    """
    m = np.abs(mean)
    if literal:
        lam3 = (lam2 + var) * var * root
        a = (m < lam2) & (m < t1)
        b = (lam2 < t1) & (mean < lam3)
    else:
        lam3 = lam2 + lam1
        a = (m <= lam1 + lam2) & (m <= lam1 + t1)
        b = (lam2 < t1) & (m <= lam3 + t1)
    return not (a | b)


@inline
def all_finite(a):
    """True when no element of the 1-D ``a`` is NaN or inf."""
    for i in range(a.size):
        if not np.isfinite(a[i]):
            return False
    return True


@inline
def shifted_rows(x, by, dy, dx, dst):
    """The 8 image rows of block row ``by`` of ``x`` shifted by (dy, dx), flat into ``dst``.

    ``x_shifted[r, c] = x[r - dy, c - dx]``: content moves ``dy`` down and ``dx`` right; the
    missing pixels come from the neighbouring block, or replicate the image's first row or
    column at the border (``np.pad(mode='edge')``).
    """
    w = x.shape[1]
    for r in range(8):
        row = x[max(8 * by + r - dy, 0)]
        out = dst[r * w : (r + 1) * w]
        for c in range(dx):
            out[c] = row[0]
        for c in range(dx, w):
            out[c] = row[c - dx]

"""Obstacle detection of paper 000, section II.A (eqs 3-13): per-block features and thresholds.

For every 8x8 block, C is its DCT and D its Haar DWT (:mod:`kernels.transforms`, same
layout: low frequencies top-left). The current frame's blocks are compared with the
reference's (the background model B of eq 1 for a static robot, the aligned previous
reference for a moving one) through a per-block feature vector ``ev``; the signed mean of
the feature differences (eq 10) is tested against thresholds lambda1..3 (eqs 4-6) and T1
(eq 11, the reference's own response to one-pixel shifts) by the rule of eqs 12-13.

The paper leaves parts undefined (what N is, which product eq 8 means, how a 64-coefficient
matrix product turns into 7 features, the units of the thresholds). Two readings are behind
one switch, ``mode``:

``"literal"``: the formulas as printed.
    - eq 8: ``EV = C @ D`` (matrix product); eq 9: ``ev = EV[0, 1:8]`` (7 values);
    - eq 10: ``mean = sum(ev_cur - ev_ref) / 8`` (8 as printed, for 7 values);
    - eq 4: ``lambda1 = var(C_ref) sqrt(log N)``, var over the block's 64 coefficients, N the
      number of frames of the background model, natural log (it appears in no decision);
    - eq 5: ``lambda2`` = the signed mean of the 64 coefficients of C_ref;
    - eq 6: ``lambda3 = (lambda2 + var(C_ref)) var(C_ref) sqrt(log N)``;
    - eq 11: beta, kappa, varsigma = the eq-10 ``mean`` between the reference shifted one
      pixel right, down and down-right and the unshifted reference, ``T1`` their signed mean;
    - eqs 12-13: ``a = |mean| < lambda2 and |mean| < T1``,
      ``b = lambda2 < T1 and mean < lambda3``, changed = not (a or b).

``"robust"`` (the default): the documented reading, every quantity in grey levels.
    - feature: ``ev_j`` = mean over the band u + v = j of ``sqrt(|C_uv D_uv|)``, j = 1..7
      (the element-wise product pairs DCT and Haar coefficients of the same frequency
      region; the root brings it back to grey levels; the DC band is left out as eq 9 drops
      the first element);
    - ``mean = sum_j (ev_cur_j - ev_ref_j) / 7``, signed;
    - ``lambda1 = k_noise sigma_n sqrt(2 ln 64)``: the universal (VisuShrink) threshold of
      Donoho and Johnstone for the block's 64 samples (the N of eq 4 read as the number of
      samples), with ``sigma_n`` the noise level of the current frame (:func:`noise_sigma`);
    - ``lambda2`` = mean |C_ref| over the 63 AC coefficients (the reference's texture);
    - ``lambda3 = lambda2 + lambda1``;
    - ``T1`` = the mean over the three shifts of ``|mean(shifted ref, ref)|``;
    - ``a = |mean| <= lambda1 + lambda2 and |mean| <= lambda1 + T1``,
      ``b = lambda2 < T1 and |mean| <= lambda3 + T1``, changed = not (a or b).
      The comparisons of ``|mean|`` are non-strict so that a block equal to its reference
      (``mean = 0``) is unchanged even when every threshold is 0 (a flat, noise-free wall).

``docs/kernels.md`` has the table of both readings with the reasons. Every function here
validates its inputs (:class:`~kernels.errors.KernelInputError`, a ``ValueError``) and then
runs a compiled kernel; :mod:`kernels.reference` has the plain numpy/scipy/pywt version of
each.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from kernels import _rows
from kernels._checks import (
    check_finite,
    check_image,
    check_int,
    check_mode,
    check_number,
    describe,
    writable,
)
from kernels.errors import KernelInputError

_F32 = np.float32
_F32_DTYPE = np.dtype(np.float32)
#: the number of features per block (eq 9: ev_k2 .. ev_k8)
N_FEATURES = 7
#: the MAD estimator's constant: median |X| / 0.6745 estimates sigma of Gaussian X
MAD_TO_SIGMA = 0.6745
#: at most this many blocks go into :func:`noise_sigma` (a regular subsample beyond it)
NOISE_MAX_BLOCKS = 300
#: sqrt(2 ln 64): the universal threshold's factor for a block's 64 coefficients
UNIVERSAL_64 = math.sqrt(2.0 * math.log(64.0))


class BlockFeatures(NamedTuple):
    """Per-block features of one image.

    ``ev``: (BH, BW, 7) float32, the feature vector of eq 9 (mode-dependent);
    ``texture``: (BH, BW) float32, lambda2 of eq 5 when the image is the reference
    (literal: signed mean of the 64 DCT coefficients; robust: mean |AC coefficient|);
    ``variance``: (BH, BW) float32, var(C) over the 64 coefficients (eqs 4 and 6, literal).
    """

    ev: np.ndarray
    texture: np.ndarray
    variance: np.ndarray


def robust_lambda1(sigma_n: float, k_noise: float) -> float:
    """Robust lambda1 (eq 4 read as the universal threshold): ``k sigma_n sqrt(2 ln 64)``."""
    return k_noise * sigma_n * UNIVERSAL_64


def literal_root(n_frames: int) -> float:
    """``sqrt(log N)`` of eqs 4 and 6 (natural log, N frames of the background model)."""
    return math.sqrt(math.log(n_frames))


def noise_blocks(
    grid: tuple[int, int], max_blocks: int = NOISE_MAX_BLOCKS
) -> tuple[np.ndarray, np.ndarray]:
    """Block rows and columns :func:`noise_sigma` samples: every s-th in both directions.

    ``s = ceil(sqrt(BH BW / max_blocks))``: all 1200 blocks of 320x240 give s = 2 (300
    blocks, 4800 HH coefficients), 640x480 gives s = 4; small images use every block.
    """
    bh, bw = grid
    step = max(1, math.ceil(math.sqrt(bh * bw / max_blocks)))
    return np.arange(0, bh, step, dtype=np.int64), np.arange(0, bw, step, dtype=np.int64)


def check_features(
    name: str, feats: object, *, grid: tuple[int, int] | None = None, finite: bool = True
) -> tuple[int, int]:
    """Check a :class:`BlockFeatures` (C-contiguous finite float32 arrays of one grid).

    ``finite=False`` leaves the NaN/inf check to a caller that gets it from its kernel.
    """
    if type(feats) is BlockFeatures and not finite:  # the fast path: it is called per frame
        ev, texture, variance = feats
        if type(ev) is np.ndarray and ev.ndim == 3 and ev.shape[2] == N_FEATURES:
            own = ev.shape[:2]
            if (
                (grid is None or own == grid)
                and _is_block_floats(ev, ev.shape)
                and _is_block_floats(texture, own)
                and _is_block_floats(variance, own)
            ):
                return own
    if not isinstance(feats, BlockFeatures):
        raise KernelInputError(name, "a BlockFeatures (from block_features)", describe(feats))
    ev = feats.ev
    if (
        not isinstance(ev, np.ndarray)
        or ev.ndim != 3
        or ev.shape[2] != N_FEATURES
        or ev.dtype != _F32
    ):
        raise KernelInputError(f"{name}.ev", "a (BH, BW, 7) float32 array", describe(ev))
    own = (ev.shape[0], ev.shape[1])
    if grid is not None and own != tuple(grid):
        raise KernelInputError(
            f"{name}.ev",
            f"a {(*grid, N_FEATURES)} float32 array like the other input",
            describe(ev),
        )
    for field in ("ev", "texture", "variance"):
        arr = getattr(feats, field)
        shape = (*own, N_FEATURES) if field == "ev" else own
        label = f"{name}.{field}"
        if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != _F32:
            raise KernelInputError(label, f"a {shape} float32 array", describe(arr))
        if not arr.flags.c_contiguous:
            raise KernelInputError(
                label,
                f"a C-contiguous {shape} float32 array",
                f"a non-contiguous {describe(arr)} view",
            )
        if finite:
            check_finite(label, arr)
    return own


def _is_block_floats(arr: object, shape: tuple[int, ...]) -> bool:
    return (
        type(arr) is np.ndarray
        and arr.shape == shape
        and arr.dtype == _F32_DTYPE
        and arr.flags.c_contiguous
    )


def check_block_floats(
    name: str, arr: object, grid: tuple[int, int], *, finite: bool = True
) -> np.ndarray:
    """Check a (BH, BW) float32 per-block array (C-contiguous, finite unless told)."""
    if not isinstance(arr, np.ndarray) or arr.shape != tuple(grid) or arr.dtype != _F32:
        raise KernelInputError(name, f"a {tuple(grid)} float32 array", describe(arr))
    if not arr.flags.c_contiguous:
        raise KernelInputError(
            name,
            f"a C-contiguous {tuple(grid)} float32 array",
            f"a non-contiguous {describe(arr)} view",
        )
    if finite:
        check_finite(name, arr)
    return arr


def _empty_features(grid: tuple[int, int]) -> BlockFeatures:
    bh, bw = grid
    return BlockFeatures(
        np.empty((bh, bw, N_FEATURES), _F32), np.empty((bh, bw), _F32), np.empty((bh, bw), _F32)
    )


def block_features(x: np.ndarray, mode: str = "robust") -> BlockFeatures:
    """Features of every block of ``x``: ev (eqs 8-9), texture (eq 5), variance (eqs 4, 6).

    Literal: ``ev = (C @ D)[0, 1:8]``, texture = signed mean of C. Robust: ``ev_j`` = band
    mean of sqrt(|C_uv D_uv|) for u + v = j = 1..7, texture = mean |C_AC|.
    """
    mode = check_mode(mode)
    grid = check_image("x", x)
    feats = _empty_features(grid)
    _features(writable(x), mode == "literal", 0, grid[0], feats.ev, feats.texture, feats.variance)
    return feats


def shift_response(
    ref: np.ndarray, mode: str = "robust", feats: BlockFeatures | None = None
) -> np.ndarray:
    """T1 of eq 11 per block: (BH, BW) float32.

    beta, kappa and varsigma are the eq-10 ``mean`` between the reference shifted one pixel
    right, down and down-right (``x_shifted[r, c] = x[r - dy, c - dx]``, the missing pixels
    taken from the neighbouring block, the image's edge replicated) and the reference
    itself. Literal: ``T1 = (beta + kappa + varsigma) / 3``; robust: the mean of their
    absolute values. ``feats``, the reference's :func:`block_features` in the same mode, is
    computed when not given.
    """
    mode = check_mode(mode)
    grid = check_image("ref", ref)
    if feats is None:
        feats = block_features(ref, mode)
    else:
        check_features("feats", feats, grid=grid)
    t1 = np.empty(grid, _F32)
    _shift_response(writable(ref), mode == "literal", writable(feats.ev), 0, grid[0], t1)
    return t1


def noise_sigma(x: np.ndarray) -> float:
    """Noise level of ``x`` in grey levels: median |HH| / 0.6745 (MAD estimator).

    HH is the finest Haar diagonal detail of the blocks (the ``cD`` of one level of
    ``pywt.dwt2`` per block, i.e. ``(a - b - c + d) / 2`` per 2x2 cell); Donoho and
    Johnstone's estimate for the universal threshold. Texture adds to it: on a textured,
    noise-free image it is the texture's diagonal-detail level. To stay cheap it reads at
    most :data:`NOISE_MAX_BLOCKS` blocks on a regular grid (:func:`noise_blocks`).
    """
    grid = check_image("x", x)
    rows, cols = noise_blocks(grid)
    return float(_noise_median(writable(x), rows, cols)) / MAD_TO_SIGMA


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
    """Eq 10 and eqs 12-13 per block: (mean (BH, BW) float32, changed (BH, BW) bool).

    ``cur`` and ``ref`` are the :func:`block_features` of the current frame and of the
    reference, ``t1`` the reference's :func:`shift_response`, all in ``mode``. ``sigma_n``
    (grey levels, robust lambda1) and ``k_noise`` matter only in robust mode, ``n_frames``
    (the N of eqs 4 and 6, >= 2) only in literal mode.
    """
    mode = check_mode(mode)
    grid = check_features("cur", cur, finite=False)
    check_features("ref", ref, grid=grid, finite=False)
    check_block_floats("t1", t1, grid, finite=False)
    lam1, root = _thresholds(mode, sigma_n, n_frames, k_noise)
    mean = np.empty(grid, _F32)
    changed = np.empty(grid, np.bool_)
    arrays = (
        writable(cur.ev),
        writable(ref.ev),
        writable(ref.texture),
        writable(ref.variance),
        writable(t1),
    )
    if _decide(*arrays, mode == "literal", lam1, root, mean, changed):
        # NaN or inf in an input, or (then nothing is raised) a sum that overflowed
        check_features("cur", cur)
        check_features("ref", ref)
        check_block_floats("t1", t1, grid)
    return mean, changed


def _thresholds(
    mode: str, sigma_n: object, n_frames: object, k_noise: object
) -> tuple[np.float32, np.float32]:
    """(robust lambda1, literal sqrt(log N)) as the float32 scalars the kernels compare with."""
    sigma_n = check_number("sigma_n", sigma_n, low=0.0)
    n_frames = check_int("n_frames", n_frames, low=2)
    k_noise = check_number("k_noise", k_noise, low=0.0)
    lam1 = robust_lambda1(sigma_n, k_noise) if mode == "robust" else 0.0
    return _F32(lam1), _F32(literal_root(n_frames))


class ReferenceState:
    """The reference image's per-block features and T1, kept for the fused detection.

    ``ReferenceState(ref, mode)`` computes everything from ``ref`` (the background model B of
    eq 1, or the aligned previous reference); :meth:`refresh_rows` recomputes a band of block
    rows after the reference changed there (a rolling update spreads the cost over frames).
    Attributes: ``feats`` (:class:`BlockFeatures` of ``ref``), ``t1`` (its
    :func:`shift_response`), ``mode``, ``shape`` ((H, W) of ``ref``), ``grid`` ((BH, BW)).

    T1 of block row ``i`` reads the last pixel row of block row ``i - 1`` (the down and
    diagonal shifts bring it in), so after a change in row ``i - 1`` alone row ``i``'s T1 is
    slightly stale until it is refreshed too; a rolling refresh over all rows catches up.
    Not thread-safe: do not refresh while a detection reads the state on another thread.
    """

    def __init__(self, ref: np.ndarray, mode: str = "robust") -> None:
        self.mode = check_mode(mode)
        self.grid = check_image("ref", ref)
        self.shape = ref.shape
        self.feats = _empty_features(self.grid)
        self.t1 = np.empty(self.grid, _F32)
        #: ev as (BH, 7, BW): contiguous over the blocks of a row, the fused kernel's layout
        self._ev_rows = np.empty((self.grid[0], N_FEATURES, self.grid[1]), _F32)
        self._compute(ref, 0, self.grid[0])
        #: what the fused kernel reads, in its argument order
        self._kernel_args = (
            self.mode == "literal",
            self._ev_rows,
            self.feats.texture,
            self.feats.variance,
            self.t1,
        )

    def refresh_rows(self, ref: np.ndarray, start_row: int, n_rows: int) -> None:
        """Recompute block rows ``start_row .. start_row + n_rows - 1`` from ``ref``."""
        check_image("ref", ref, like=self.shape)
        bh = self.grid[0]
        start_row = check_int("start_row", start_row, low=0, high=bh - 1)
        n_rows = check_int("n_rows", n_rows, low=1, high=bh - start_row)
        self._compute(ref, start_row, start_row + n_rows)

    def _compute(self, ref: np.ndarray, row0: int, row1: int) -> None:
        literal = self.mode == "literal"
        ref = writable(ref)
        ev, texture, variance = self.feats
        _features(ref, literal, row0, row1, ev, texture, variance)
        _shift_response(ref, literal, ev, row0, row1, self.t1)
        self._ev_rows[row0:row1] = ev[row0:row1].transpose(0, 2, 1)

    def __repr__(self) -> str:
        return f"ReferenceState(mode={self.mode!r}, shape={self.shape})"


def detect_changed_blocks(
    cur: np.ndarray,
    ref_state: ReferenceState,
    *,
    sigma_n: float,
    n_frames: int = 30,
    k_noise: float = 1.0,
    parallel: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(mean, changed) of ``cur`` against the cached reference, in one fused pass.

    Equal to ``decide(block_features(cur, mode), ref_state.feats, ref_state.t1, ...)`` bit
    for bit, without the intermediate arrays: per block row the transforms, the features and
    the decision run on one row of scratch. Literal mode needs only the first row of C.
    Non-finite input is caught from the output (a NaN or inf pixel makes its block's mean
    non-finite), which saves a pass over the frame.
    """
    if not isinstance(ref_state, ReferenceState):
        raise KernelInputError("ref_state", "a ReferenceState", describe(ref_state))
    check_image("cur", cur, like=ref_state.shape, finite=False)
    lam1, root = _thresholds(ref_state.mode, sigma_n, n_frames, k_noise)
    mean = np.empty(ref_state.grid, _F32)
    changed = np.empty(ref_state.grid, np.bool_)
    kernel = _detect_parallel if parallel else _detect
    literal, ev_rows, texture, variance, t1 = ref_state._kernel_args
    if kernel(writable(cur), literal, ev_rows, texture, variance, t1, lam1, root, mean, changed):
        check_finite("cur", cur)
        raise KernelInputError(
            "cur", "values small enough for float32 products", "an overflow to inf"
        )
    return mean, changed


# --- compiled kernels -------------------------------------------------------------------


@_rows.inline
def _feature_row(flat, w, by, literal, rows, blocks, ev_row, ev, tex, var):
    bw = w // 8
    _rows.transforms(flat[8 * by * w : 8 * (by + 1) * w], bw, rows, blocks)
    c = blocks[0]
    d = blocks[1]
    if literal:
        _rows.ev_literal(c[0], d, bw, ev_row)
    else:
        _rows.ev_robust(c, d, bw, ev_row)
    _rows.texture_variance(c, bw, literal, tex[by], var[by])
    out = ev[by]
    for bx in range(bw):
        for j in range(7):
            out[bx, j] = ev_row[j, bx]


@numba.njit(cache=True, nogil=True)
def _features(x, literal, row0, row1, ev, tex, var):
    h_px, w = x.shape
    bw = w // 8
    flat = x.reshape(h_px * w)
    rows, blocks = _rows.row_scratch(bw)
    ev_row = np.empty((7, bw), _F32)
    for by in range(row0, row1):
        _feature_row(flat, w, by, literal, rows, blocks, ev_row, ev, tex, var)


@numba.njit(cache=True, nogil=True)
def _shift_response(x, literal, ev_ref, row0, row1, t1):
    _, w = x.shape
    bw = w // 8
    src = np.empty(8 * w, _F32)
    rows, blocks = _rows.row_scratch(bw)
    c = blocks[0]
    d = blocks[1]
    ev_s = np.empty((7, bw), _F32)
    ev_r = np.empty((7, bw), _F32)
    m = np.empty(bw, _F32)
    third = _F32(3.0)
    for by in range(row0, row1):
        for bx in range(bw):
            for j in range(7):
                ev_r[j, bx] = ev_ref[by, bx, j]
        out = t1[by]
        for bx in range(bw):
            out[bx] = _F32(0.0)
        for shift in range(3):
            dy = 0 if shift == 0 else 1  # right, down, diagonal
            dx = 0 if shift == 1 else 1
            _rows.shifted_rows(x, by, dy, dx, src)
            _rows.transforms(src, bw, rows, blocks)
            if literal:
                _rows.ev_literal(c[0], d, bw, ev_s)
            else:
                _rows.ev_robust(c, d, bw, ev_s)
            _rows.mean_difference(ev_s, ev_r, bw, literal, m)
            for bx in range(bw):
                out[bx] += m[bx] if literal else np.abs(m[bx])
        for bx in range(bw):
            out[bx] = out[bx] / third


@numba.njit(cache=True, nogil=True)
def _noise_median(x, rows, cols):
    out = np.empty(rows.size * cols.size * 16, _F32)
    n = 0
    half = _F32(0.5)
    for by in rows:
        for bx in cols:
            for i in range(4):
                top = x[8 * by + 2 * i]
                bottom = x[8 * by + 2 * i + 1]
                for j in range(4):
                    c = 8 * bx + 2 * j
                    out[n] = np.abs(((top[c] - top[c + 1]) - (bottom[c] - bottom[c + 1])) * half)
                    n += 1
    return np.median(out)


@numba.njit(cache=True, nogil=True)
def _decide(ev_cur, ev_ref, tex_ref, var_ref, t1, literal, lam1, root, mean, changed):
    """Fill ``mean`` and ``changed``; return how many blocks may hold a NaN or inf input.

    ``(mean + lambda2 + var + T1) * 0`` is NaN exactly when one of them is not finite (the
    mean is, when an ev is); an overflowing sum gives a false alarm the caller clears. The
    blocks run as one flat loop (its seven loads per block become vector loads and shuffles);
    the sum keeps :func:`_rows.mean_difference`'s order, so the mean is bit-identical.
    """
    nb = mean.size
    ec = ev_cur.reshape(nb * 7)
    er = ev_ref.reshape(nb * 7)
    tex = tex_ref.reshape(nb)
    var = var_ref.reshape(nb)
    t = t1.reshape(nb)
    out_mean = mean.reshape(nb)
    out_changed = changed.reshape(nb)
    n = _F32(8.0) if literal else _F32(7.0)
    zero = _F32(0.0)
    bad = 0
    for i in range(nb):
        b = 7 * i
        s = zero + (ec[b] - er[b])
        s += ec[b + 1] - er[b + 1]
        s += ec[b + 2] - er[b + 2]
        s += ec[b + 3] - er[b + 3]
        s += ec[b + 4] - er[b + 4]
        s += ec[b + 5] - er[b + 5]
        s += ec[b + 6] - er[b + 6]
        m = s / n
        out_mean[i] = m
        out_changed[i] = _rows.decide_one(m, tex[i], var[i], t[i], literal, lam1, root)
        bad += not np.isfinite((m + tex[i] + var[i] + t[i]) * zero)
    return bad


@numba.njit(nogil=True)
def _detect_row(
    flat,
    w,
    by,
    literal,
    ev_ref,
    tex_ref,
    var_ref,
    t1,
    lam1,
    root,
    rows,
    blocks,
    ev_row,
    mean,
    changed,
):
    """One block row of the fused detection; returns how many of its means are not finite."""
    bw = w // 8
    src = flat[8 * by * w : 8 * (by + 1) * w]
    if literal:
        _rows.transforms_literal(src, bw, rows, blocks)
        _rows.ev_literal(blocks[0, 0], blocks[1], bw, ev_row)
    else:
        _rows.transforms(src, bw, rows, blocks)
        _rows.ev_robust(blocks[0], blocks[1], bw, ev_row)
    m = mean[by]
    _rows.mean_difference(ev_row, ev_ref[by], bw, literal, m)
    tex = tex_ref[by]
    var = var_ref[by]
    t = t1[by]
    out = changed[by]
    bad = 0
    for bx in range(bw):
        out[bx] = _rows.decide_one(m[bx], tex[bx], var[bx], t[bx], literal, lam1, root)
        bad += not np.isfinite(m[bx])
    return bad


@numba.njit(cache=True, nogil=True)
def _detect(x, literal, ev_ref, tex_ref, var_ref, t1, lam1, root, mean, changed):
    """The fused detection, one thread; returns the number of non-finite means.

    A NaN or inf pixel makes its block's mean non-finite (every DCT coefficient of a block
    depends on every pixel with a non-zero weight), so the count doubles as the input check.
    """
    h_px, w = x.shape
    bw = w // 8
    flat = x.reshape(h_px * w)
    rows, blocks = _rows.row_scratch(bw)
    ev_row = np.empty((7, bw), _F32)
    bad = 0
    for by in range(h_px // 8):
        bad += _detect_row(
            flat,
            w,
            by,
            literal,
            ev_ref,
            tex_ref,
            var_ref,
            t1,
            lam1,
            root,
            rows,
            blocks,
            ev_row,
            mean,
            changed,
        )
    return bad


@numba.njit(cache=True, nogil=True, parallel=True)
def _detect_parallel(x, literal, ev_ref, tex_ref, var_ref, t1, lam1, root, mean, changed):
    """:func:`_detect` with the block rows spread over Numba's threads."""
    h_px, w = x.shape
    bw = w // 8
    flat = x.reshape(h_px * w)
    bad = 0
    for i in numba.prange(h_px // 8):
        rows, blocks = _rows.row_scratch(bw)
        ev_row = np.empty((7, bw), _F32)
        by = np.int64(i)  # prange counts in uint64: one specialisation of the row kernel only
        bad += _detect_row(
            flat,
            w,
            by,
            literal,
            ev_ref,
            tex_ref,
            var_ref,
            t1,
            lam1,
            root,
            rows,
            blocks,
            ev_row,
            mean,
            changed,
        )
    return bad

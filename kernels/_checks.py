"""Input checks shared by the public wrappers: shape, dtype, layout, finiteness, numbers.

Every check raises :class:`~kernels.errors.KernelInputError` naming the parameter, what is
allowed and what came (after PyWavelets' and trio's messages).
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import numba
import numpy as np

from kernels.errors import KernelInputError

#: the decision rules of paper 000's eqs 12-13 the kernels implement
MODES = ("literal", "robust")
#: edge of the square blocks the transforms work on (paper 000, eq 3 and eq 7)
BLOCK = 8

_F32_DTYPE = np.dtype(np.float32)
_IMAGE = "a C-contiguous (H, W) float32 array with H and W positive multiples of 8"


def describe(value: object) -> str:
    """Short description of ``value`` for an error message: shape and dtype of an array."""
    if isinstance(value, np.ndarray):
        return f"{value.shape} {value.dtype}"
    return type(value).__name__


def check_mode(mode: object) -> str:
    """``mode`` unchanged when it is one of :data:`MODES`."""
    if not isinstance(mode, str) or mode not in MODES:
        allowed = ", ".join(repr(m) for m in sorted(MODES))
        raise KernelInputError("mode", f"one of {allowed}", repr(mode))
    return mode


def check_image(
    name: str, x: object, *, like: tuple[int, int] | None = None, finite: bool = True
) -> tuple[int, int]:
    """Check an (H, W) float32 image; return its block grid (BH, BW) = (H / 8, W / 8).

    ``like`` is the (H, W) the image must have (the reference's, the other input's);
    ``finite=False`` leaves the NaN/inf check to a caller that gets it from its output.
    """
    if not isinstance(x, np.ndarray):
        raise KernelInputError(name, _IMAGE, describe(x))
    if (
        x.ndim != 2
        or x.dtype != _F32_DTYPE
        or x.shape[0] < BLOCK
        or x.shape[1] < BLOCK
        or x.shape[0] % BLOCK
        or x.shape[1] % BLOCK
    ):
        raise KernelInputError(
            name, "(H, W) float32 with H and W positive multiples of 8", describe(x)
        )
    if not x.flags.c_contiguous:
        raise KernelInputError(
            name,
            _IMAGE + " (pass np.ascontiguousarray(...))",
            f"a non-contiguous {describe(x)} view with strides {x.strides}",
        )
    if like is not None and x.shape != tuple(like):
        raise KernelInputError(name, f"{tuple(like)} float32 like the other input", describe(x))
    if finite:
        check_finite(name, x)
    return x.shape[0] // BLOCK, x.shape[1] // BLOCK


def writable(x: np.ndarray) -> np.ndarray:
    """``x`` itself, or a copy when it is read-only.

    Numba types a read-only array as a type of its own, so handing one to a kernel would
    compile (seconds, in the middle of a run) and cache a second version of it. Frames from
    the drivers are read-only; the copy costs a pass over the image only then.
    """
    return x if x.flags.writeable else x.copy()


def check_writable(name: str, x: np.ndarray) -> None:
    """Refuse a read-only array that a kernel would have to update in place."""
    if not x.flags.writeable:
        raise KernelInputError(
            name, "a writable array (it is updated in place)", f"a read-only {describe(x)}"
        )


def check_finite(name: str, x: np.ndarray) -> None:
    """Refuse NaN and inf; the message says how many there are and where the first one is."""
    if _all_finite(x.reshape(-1)):
        return
    bad = ~np.isfinite(x)
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    where = ", ".join(f"{axis} {i}" for axis, i in zip(_axis_names(x.ndim), first, strict=True))
    raise KernelInputError(
        name,
        "finite (no NaN or inf)",
        f"{int(bad.sum())} NaN/inf values, the first at {where} ({x[first]})",
    )


def _axis_names(ndim: int) -> tuple[str, ...]:
    return {2: ("row", "column"), 3: ("frame", "row", "column")}.get(
        ndim, tuple(f"axis {i}" for i in range(ndim))
    )


def check_block_map(
    name: str, m: object, grid: tuple[int, int], *, dtype: type = np.bool_
) -> np.ndarray:
    """Check a (BH, BW) per-block map (bool by default)."""
    if not isinstance(m, np.ndarray) or m.shape != tuple(grid) or m.dtype != dtype:
        raise KernelInputError(
            name, f"a {tuple(grid)} {np.dtype(dtype).name} per-block array", describe(m)
        )
    if not m.flags.c_contiguous:
        raise KernelInputError(
            name, f"a C-contiguous {tuple(grid)} array", f"a non-contiguous {describe(m)} view"
        )
    return m


def check_number(
    name: str,
    value: object,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``value`` as a float when it is a real number inside the interval; bools are refused."""
    kind = type(value)
    if kind is float or kind is int:  # the common case first: the ABC check costs a microsecond
        ok = math.isfinite(value)
    else:
        ok = isinstance(value, Real) and kind is not bool and math.isfinite(float(value))
    v = float(value) if ok else math.nan
    if ok:
        ok = (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        left = "(" if low_open or math.isinf(low) else "["
        right = ")" if high_open or math.isinf(high) else "]"
        raise KernelInputError(
            name, f"a finite number in {left}{_fmt(low)}, {_fmt(high)}{right}", repr(value)
        )
    return v


def check_int(name: str, value: object, *, low: int, high: int | None = None) -> int:
    """``value`` as an int when it is an integer in [low, high]; bools are refused."""
    ok = type(value) is int or (isinstance(value, Integral) and not isinstance(value, bool))
    if ok:
        ok = int(value) >= low and (high is None or int(value) <= high)
    if not ok:
        span = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise KernelInputError(name, f"an integer {span}", repr(value))
    return int(value)


def _fmt(v: float) -> str:
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:g}"


@numba.njit(cache=True, nogil=True)
def _all_finite(flat):
    """True when no float32 of ``flat`` is NaN or inf (its exponent bits are not all ones).

    Counting on the integer bits keeps the loop a plain integer sum that vectorises without
    fast-math (which would assume there are no NaNs to find).
    """
    bits = flat.view(np.uint32)
    bad = 0
    for i in range(bits.size):
        bad += (bits[i] & np.uint32(0x7F800000)) == np.uint32(0x7F800000)
    return bad == 0

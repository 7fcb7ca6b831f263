"""Plan-view ray casting against line segments: the range a map gives along a sonar's rays.

:func:`cast_rays` takes N rays (an origin and a heading each) and M segments, and returns for
each ray the distance to the nearest segment it crosses, counting only segments met within a
given angle of their normal (an ultrasonic echo off a surface met at a grazing angle is lost)
and nearer than a maximum range; ``inf`` where none counts. The localization
(:mod:`robot.perception.localize`) casts five rays over the sonar's cone for every particle,
every step: 2 500 rays on a map of a few hundred segments, where numpy's broadcasting over the
whole (N, M) matrix costs tens of milliseconds and this loop a fraction of one.
:func:`kernels.reference.cast_rays` is the numpy version the tests compare it with.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from kernels._checks import check_number, describe
from kernels.errors import KernelInputError

_F64 = np.dtype(np.float64)


def check_rays(origins: object, headings: object, segments: object) -> None:
    """Check (N, 2) float64 origins, (N,) float64 headings and (M, 4) float64 segments
    (x0, y0, x1, y1), all C-contiguous and finite."""
    for name, x, ndim, cols in (("origins", origins, 2, 2), ("headings", headings, 1, None), ("segments", segments, 2, 4)):
        shape = "(N, 2)" if name == "origins" else "(N,)" if name == "headings" else "(M, 4) x0, y0, x1, y1"
        allowed = f"a C-contiguous {shape} float64 array of finite values"
        if (not isinstance(x, np.ndarray) or x.dtype != _F64 or x.ndim != ndim
                or (cols is not None and x.shape[1] != cols) or not x.flags.c_contiguous):
            raise KernelInputError(name, allowed, describe(x))
        if not np.isfinite(x).all():
            raise KernelInputError(name, allowed, f"{describe(x)} with NaN or inf")
    assert isinstance(origins, np.ndarray) and isinstance(headings, np.ndarray)
    if headings.shape[0] != origins.shape[0]:
        raise KernelInputError("headings", f"one heading per origin, ({origins.shape[0]},)", describe(headings))


def cast_rays(origins: np.ndarray, headings: np.ndarray, segments: np.ndarray, *, cos_max_incidence: float,
              max_range_m: float) -> np.ndarray:
    """For each ray (``origins[i]``, heading ``headings[i]`` in radians), the distance to the
    nearest of ``segments`` it crosses at a distance in (0, ``max_range_m``], met with the
    cosine between the ray and the segment's normal at least ``cos_max_incidence``; ``inf``
    where there is none. (N,) float64."""
    check_rays(origins, headings, segments)
    cos_min = check_number("cos_max_incidence", cos_max_incidence, low=0.0, high=1.0)
    max_range = check_number("max_range_m", max_range_m, low=0.0, low_open=True)
    out = np.empty(origins.shape[0], np.float64)
    _cast(origins, headings, segments, cos_min, max_range, out)
    return out


@numba.njit(cache=True, nogil=True)
def _cast(origins, headings, segments, cos_min, max_range, out):
    m = segments.shape[0]
    for i in range(origins.shape[0]):
        ox, oy = origins[i, 0], origins[i, 1]
        dx, dy = math.cos(headings[i]), math.sin(headings[i])
        best = math.inf
        for j in range(m):
            ex = segments[j, 2] - segments[j, 0]
            ey = segments[j, 3] - segments[j, 1]
            denom = dx * ey - dy * ex
            length = math.sqrt(ex * ex + ey * ey)
            if length == 0.0 or abs(denom) < 1e-12 or abs(denom) < cos_min * length:
                continue
            px = segments[j, 0] - ox
            py = segments[j, 1] - oy
            t = (px * ey - py * ex) / denom
            s = (px * dy - py * dx) / denom
            if t > 0.0 and t <= max_range and t < best and 0.0 <= s <= 1.0:
                best = t
        out[i] = best

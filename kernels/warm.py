"""Compile every kernel once, so that a service starts from Numba's cache.

Numba compiles a kernel on its first call and, with ``cache=True``, keeps the machine code
beside the source (or under ``NUMBA_CACHE_DIR``) for the next process. The cache key holds
the source's absolute path, the CPU and the Python version, so on the robot it has to be
built in the install path, as the user the service runs as:
``python -c "import kernels; kernels.warm_up()"`` (a cold compile of everything takes about
40 s on the development machine; loading it from the cache well under a second).
"""

from __future__ import annotations

import time

import numpy as np

from kernels import _checks, background, detect, raycast, transforms


def warm_up() -> float:
    """Call every kernel with the types the pipeline uses (both modes, serial and parallel).

    Returns the seconds it took: the compile time on a cold cache, the load time on a warm one.
    """
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    x = (rng.random((16, 24)) * 255).astype(np.float32)
    grid = (2, 3)
    for parallel in (False, True):
        transforms.block_dct(x, parallel=parallel)
        transforms.block_haar(x, parallel=parallel)
    for mode in _checks.MODES:
        feats = detect.block_features(x, mode)
        state = detect.ReferenceState(x, mode)
        state.refresh_rows(x, 0, 1)
        detect.shift_response(x, mode, feats)
        detect.decide(feats, state.feats, state.t1, mode=mode)
        for parallel in (False, True):
            detect.detect_changed_blocks(x, state, sigma_n=1.0, parallel=parallel)
    detect.noise_sigma(x)
    frames = np.zeros((2, *x.shape), np.uint8)
    background.background_init(frames)
    background._mean_frames(frames, np.empty(x.shape, np.float32), np.empty(x.shape[1], np.uint32))  # N > 257
    bg = x.copy()
    for mask in (
        np.zeros(x.shape, np.uint8),
        np.zeros(x.shape, bool),
        np.zeros(grid, bool),
        np.zeros(grid, np.uint8),
    ):
        background.background_update(bg, x, mask, 0.1)
    background.refine_mask(x, bg, np.zeros(grid, bool), threshold=1.0)
    raycast.cast_rays(np.zeros((1, 2)), np.zeros(1), np.array([[1.0, -1.0, 1.0, 1.0]]), cos_max_incidence=0.5,
                      max_range_m=4.0)
    return time.perf_counter() - start

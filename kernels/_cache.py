"""Where Numba writes the compiled kernels, and a check that it can.

``@njit(cache=True)`` picks the first writable of ``NUMBA_CACHE_DIR`` (in a subfolder named
after the source folder and a hash of its path), the ``__pycache__`` folder next to the
source, and a per-user folder (``numba/core/caching.py``, ``_CacheLocator`` and its
subclasses), and raises "no locator available" only when all fail. On the robot that
fallback hides a misconfigured service (the cache lands somewhere the unit does not keep, and
every start compiles again), so :mod:`kernels` checks the location it is meant to use at
import: ``NUMBA_CACHE_DIR`` if set, else ``__pycache__`` beside the source, and fails with
:class:`~kernels.errors.KernelCacheError` naming it.
"""

from __future__ import annotations

import hashlib
import os
import tempfile

import numba

from kernels.errors import KernelCacheError

_SOURCE_DIR = os.path.dirname(os.path.abspath(__file__))


def numba_cache_dir() -> tuple[str, bool]:
    """(directory Numba will cache the kernels in, whether it comes from ``NUMBA_CACHE_DIR``)."""
    user_dir = numba.config.CACHE_DIR
    if user_dir:
        # the same subfolder name as numba's _CacheLocator.get_suitable_cache_subpath
        hashed = hashlib.sha1(_SOURCE_DIR.encode()).hexdigest()
        return os.path.join(user_dir, f"{os.path.basename(_SOURCE_DIR)}_{hashed}"), True
    return os.path.join(_SOURCE_DIR, "__pycache__"), False


def check_numba_cache() -> None:
    """Raise :class:`KernelCacheError` unless Numba can write its cache where it should.

    Does nothing with ``NUMBA_DISABLE_JIT=1`` (nothing is compiled, nothing is cached).
    """
    if numba.config.DISABLE_JIT:
        return
    path, from_env = numba_cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
        # the same probe Numba uses (_CacheLocator.ensure_cache_path)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        shown = numba.config.CACHE_DIR if from_env else path
        raise KernelCacheError(shown, exc, from_env=from_env) from exc

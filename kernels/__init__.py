"""Pure numerics for perception: no I/O and no imports from the rest of the project.

Every kernel has a public wrapper that validates shape, dtype and contiguity with a clear
error, and a slow, obviously-correct reference beside it that the tests compare against.

The obstacle detection of paper 000 (section II.A, eqs 1-13), on 8x8 blocks:

- :func:`block_dct`, :func:`block_haar`: the per-block transforms C (eq 3) and D (eq 7);
- :func:`block_features`, :func:`shift_response`, :func:`noise_sigma`, :func:`decide`: the
  features (eqs 8-10), the thresholds (eqs 4-6, 11) and the decision (eqs 12-13), in the
  two readings of :data:`MODES` (``docs/kernels.md``);
- :class:`ReferenceState` and :func:`detect_changed_blocks`: the cached reference and the
  fused per-frame pass the pipeline calls;
- :func:`background_init`, :func:`background_update`: the background model (eq 1);
- :func:`refine_mask`: the pixel mask inside the changed blocks;
- :func:`cast_rays`: plan-view rays against line segments (the localization's sonar on its map);
- :func:`warm_up`: compile everything once (to build Numba's cache at install time).

Images are C-contiguous, finite (H, W) float32 with H and W multiples of 8; anything else is
refused with :class:`KernelInputError` (a ``ValueError``) naming the parameter.
:mod:`kernels.reference` holds the slow versions.

The kernels are compiled by Numba with ``cache=True``. Importing this package checks that
the cache can be written where Numba will put it (``NUMBA_CACHE_DIR`` if set, else
``__pycache__`` beside the source) and raises :class:`KernelCacheError` otherwise.
"""

from kernels._cache import check_numba_cache as _check_numba_cache
from kernels.errors import KernelCacheError, KernelError, KernelInputError

_check_numba_cache()

from kernels._checks import MODES  # noqa: E402
from kernels.background import (  # noqa: E402
    background_init,
    background_update,
    block_abs_diff,
    refine_mask,
)
from kernels.detect import (  # noqa: E402
    BlockFeatures,
    ReferenceState,
    block_features,
    decide,
    detect_changed_blocks,
    noise_sigma,
    shift_response,
)
from kernels.raycast import cast_rays  # noqa: E402
from kernels.transforms import block_dct, block_haar  # noqa: E402
from kernels.warm import warm_up  # noqa: E402

__all__ = [
    "MODES",
    "BlockFeatures",
    "KernelCacheError",
    "KernelError",
    "KernelInputError",
    "ReferenceState",
    "background_init",
    "background_update",
    "block_abs_diff",
    "cast_rays",
    "block_dct",
    "block_features",
    "block_haar",
    "decide",
    "detect_changed_blocks",
    "noise_sigma",
    "refine_mask",
    "shift_response",
    "warm_up",
]

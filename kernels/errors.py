"""The errors of the kernels, each also a builtin (after gpiozero's ``exc.py``).

``except ValueError`` catches a bad input as well as ``except KernelInputError`` does; the
message names the parameter, what was expected and what was got.
"""

from __future__ import annotations


class KernelError(Exception):
    """Base of every error raised by the kernels."""


class KernelInputError(KernelError, ValueError):
    """A kernel was given an input of the wrong shape, dtype, layout or value.

    ``parameter`` is the argument's name, ``expected`` what is allowed and ``got`` what came.
    """

    def __init__(self, parameter: str, expected: str, got: str) -> None:
        self.parameter = parameter
        self.expected = expected
        self.got = got
        super().__init__(f"`{parameter}` must be {expected}; got {got}")


class KernelCacheError(KernelError, RuntimeError):
    """Numba cannot write its cache (raised when :mod:`kernels` is imported).

    ``directory`` is the cache directory Numba would use; ``cause`` the OS error.
    """

    def __init__(self, directory: str, cause: OSError, *, from_env: bool) -> None:
        self.directory = directory
        self.cause = cause
        where = (
            "NUMBA_CACHE_DIR points to"
            if from_env
            else "NUMBA_CACHE_DIR is not set, so Numba caches next to the source in"
        )
        super().__init__(
            f"kernels: Numba cannot write its cache: {where} {directory!r}, which is not writable "
            f"({cause.strerror or cause}). Set NUMBA_CACHE_DIR to a directory the process can write "
            "(under systemd: a StateDirectory= or CacheDirectory= of the unit), then warm the cache "
            "as the user that runs the service."
        )

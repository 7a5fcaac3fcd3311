"""Compile a kernel with Numba where it is installed; run it as plain Python where not.

A kernel is written once, in scalar loops over NumPy arrays, in the subset of Python that
Numba compiles. With Numba the loops run as machine code (the joint filter's step: tens of
microseconds instead of hundreds); without it the same function runs unchanged in the
interpreter, and gives the same numbers (`tests/core/test_jit.py` compares the two). The
compiled code is cached on disk beside the source, or under ``$NUMBA_CACHE_DIR``; where no
cache directory is writable each process compiles it again (a few seconds at start-up).

Numba's own ``NUMBA_DISABLE_JIT=1`` turns compilation off (the interpreter path, for
comparison).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., object])

numba: Any
try:  # pragma: no cover - which branch runs depends on the installation
    import numba
except (ImportError, OSError):
    # OSError: Numba checks at import that the process may run code it writes, which a
    # W^X policy (systemd's MemoryDenyWriteExecute=, SELinux's deny_execmem) refuses.
    numba = None

COMPILED = numba is not None and not numba.config.DISABLE_JIT
"""Whether kernels are compiled (Numba installed and not turned off)."""


def kernel(func: F) -> F:
    """``func`` compiled (lazily, at its first call) if Numba is there, else ``func`` itself.

    The plain function stays reachable as ``func.py_func`` either way."""
    if not COMPILED:
        func.py_func = func  # type: ignore[attr-defined]
        return func
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return cast(F, numba.njit(cache=True)(func))
        except RuntimeError:  # no writable cache directory
            return cast(F, numba.njit()(func))

"""Compiled CPU kernels (numba), optional: one switch for the whole package.

The hot loops of the network's CPU path (the radius neighbour search of the pyramid, the fast KPConv) run as numba
kernels when numba imports, and fall back to their numpy / torch formulations otherwise; both give the same
neighbour tables bit for bit, and the KPConv kernel the same features within float32 rounding
(test_compiled_kernels). Kernels are compiled on their first call and cached next to their module (numba's
``cache=True``; a read-only install falls back to numba's user cache folder), so a process pays the compilation
(~2-5 s a kernel) once per machine, not once per run.

``RDMNET_NO_JIT=1`` in the environment turns the kernels off (the reference paths everywhere); numba's own kernels
run on one thread (no ``parallel``): the caller already spreads clouds over torch's thread budget.
"""
from __future__ import annotations

import os
from typing import Callable

__all__ = ["jit_enabled", "njit"]

try:  # numba is a dependency (setup.py); a platform without its wheels still runs the reference paths
    import numba as _numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _numba = None


def jit_enabled() -> bool:
    """Whether the compiled kernels run: numba imports and ``RDMNET_NO_JIT`` is not set (read at every call, so a
    test can compare both paths in one process)."""
    return _numba is not None and os.environ.get("RDMNET_NO_JIT", "") in ("", "0")


def njit(fn: Callable) -> Callable:
    """``numba.njit(cache=True, nogil=True)`` (no fastmath: IEEE float32 in program order, so results do not depend
    on the CPU's vector width); the plain Python function where numba is missing (never called there)."""
    if _numba is None:  # pragma: no cover
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)

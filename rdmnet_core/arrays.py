"""Reductions of (N, k) point arrays along their short axis, as k passes over columns.

numpy reduces ``a.all(axis=1)`` / ``a.min(axis=0)`` of an (N, 3) array through a 3-element inner loop per row:
on a 126k-point scan that is 3-7 ms, against 0.2-0.5 ms for three strided column passes (measured on the
2-core CPU of the README). These run on every scan of the tracking path.
"""
from __future__ import annotations

import numpy as np

__all__ = ["rows_all", "column_min", "column_max"]


def rows_all(mask: np.ndarray) -> np.ndarray:
    """``mask.all(axis=1)`` of an (N, k) boolean array."""
    if mask.ndim != 2 or mask.shape[1] == 0:
        return mask.all(axis=1)
    out = mask[:, 0].copy()
    for k in range(1, mask.shape[1]):
        out &= mask[:, k]
    return out


def column_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of a non-empty (N, k) array."""
    return np.array([a[:, k].min() for k in range(a.shape[1])], dtype=a.dtype)


def column_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)`` of a non-empty (N, k) array."""
    return np.array([a[:, k].max() for k in range(a.shape[1])], dtype=a.dtype)

"""Per-point time heuristic of PointCloud2 decoding (split out of :mod:`rdmnet_core.pointcloud2`, which re-exports
every name): the result of :func:`time_offsets` is always seconds relative to the header stamp.

- Integer fields hold relative nanoseconds (Ouster ``t``, nebula ``time_stamp``, Livox ``offset_time``): a 32-bit
  field cannot hold an absolute epoch time with sub-second resolution.
- Float fields hold seconds, relative or absolute. With ``r`` the median of the values: ``|r| >= 1e12`` means
  absolute epoch *nanoseconds* (livox_ros_driver2 writes its float64 ``timestamp`` in ns; 1e12 ns = 1000 s, far more
  than any sweep offset), ``|r| >= 1e5`` means absolute epoch seconds (Hesai; no sweep offset is a day long), and
  ``|r| > 1 s`` with ``|r - stamp| < 1 s`` means absolute seconds of a small clock (simulation time). Anything else
  is a relative offset in seconds (Velodyne ``time``). Absolute values are converted by subtracting the stamp.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

from .pointcloud2_layout import _FLOAT_TYPES

# Thresholds of the time heuristic (module docstring).
ABS_NS_THRESHOLD = 1e12
ABS_S_THRESHOLD = 1e5


def time_offsets(values: np.ndarray, datatype: int, stamp_ns: int) -> Tuple[np.ndarray, str]:
    """Per-point times converted to float64 seconds relative to ``stamp_ns`` (heuristic in the module docstring).

    Returns (offsets, mode) with mode one of "relative_ns", "relative_s", "absolute_s", "absolute_ns".
    """
    if datatype not in _FLOAT_TYPES:
        return values.astype(np.float64) * 1e-9, "relative_ns"
    v = values.astype(np.float64)
    finite = v[np.isfinite(v)]
    if finite.size == 0:
        return v, "relative_s"
    r = float(np.median(finite))
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if abs(r) >= ABS_NS_THRESHOLD:
        # Subtract the integer seconds first: keeps the float64 rounding to that of the input (~256 ns at 2025).
        return ((v - sec * 1e9) - nsec) * 1e-9, "absolute_ns"
    stamp_s = sec + nsec * 1e-9
    if abs(r) >= ABS_S_THRESHOLD or (abs(r) > 1.0 and abs(r - stamp_s) < 1.0):
        return (v - sec) - nsec * 1e-9, "absolute_s"
    return v, "relative_s"

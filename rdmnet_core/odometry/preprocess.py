"""Preprocessing of every scan before registration: input checks, the coordinate bound, range crop and the one voxel
filter (the keyframe cloud is kept in this form)."""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from ..arrays import column_max, column_min, rows_all
from .config import OdometryConfig
from .names import SkipReason
from .stats import EngineStats

# Largest |cell index| voxel_downsample accepts: cell indices and their per-axis ranges stay exact in int64
# (and in float64), whatever the point coordinates.
_MAX_CELL_INDEX = 2.0**52


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Barycentre of the points in each occupied ``voxel`` cell, cells in lexicographic (ix, iy, iz) order.

    Every point must be finite and within 2^52 cells of the origin, else ``ValueError`` (the engine drops such points
    first and counts them, see ``OdometryConfig.max_abs_coordinate``). Cells are never merged: when the occupied
    box is too large for one int64 key per cell, the cells are compared as (ix, iy, iz) rows instead."""
    if voxel <= 0 or len(points) == 0:
        return np.ascontiguousarray(points, dtype=np.float32)
    p = points[:, :3].astype(np.float64)
    scaled = p / voxel
    if not np.isfinite(scaled).all() or np.abs(scaled).max() > _MAX_CELL_INDEX:
        bad = int((~np.isfinite(scaled) | (np.abs(scaled) > _MAX_CELL_INDEX)).any(axis=1).sum())
        raise ValueError(f"voxel_downsample: {bad} of {len(p)} points are non-finite or beyond "
                         f"{_MAX_CELL_INDEX * voxel:.3g} m (voxel {voxel} m); drop them first")
    cells = np.floor(scaled).astype(np.int64)
    cells -= column_min(cells)
    dims = column_max(cells) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, inverse_idx, counts = np.unique(keys, return_inverse=True, return_counts=True)
    else:  # one int64 key per cell would overflow and merge distinct cells
        _, inverse_idx, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
        inverse_idx = inverse_idx.reshape(-1)
    # Per-cell sums by bincount: the same sequential float64 sums as np.add.at, about 10x faster.
    out = np.stack([np.bincount(inverse_idx, weights=p[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return (out / counts[:, None]).astype(np.float32)



def preprocess(pts: np.ndarray, c: OdometryConfig, stats: EngineStats) -> Tuple[Optional[np.ndarray], str]:
    """(the cloud registration sees, "") or (None, the skip reason). Points dropped on the way (non-finite, beyond
    ``max_abs_coordinate``) are counted in ``stats.points_dropped``: a scan is never silently thinned."""
    if len(pts) == 0:
        return None, SkipReason.EMPTY
    finite = rows_all(np.isfinite(pts))
    if not finite.any():
        return None, SkipReason.NON_FINITE
    dropped = stats.dropped()
    if not finite.all():
        dropped.non_finite += int(len(pts) - finite.sum())
        pts = pts[finite]
    bound = c.max_abs_coordinate if c.max_abs_coordinate > 0 else 1e12  # 0: only what the voxel keys need
    inside = rows_all(np.abs(pts[:, :3]) <= bound)
    if not inside.all():
        dropped.out_of_bounds += int(len(pts) - inside.sum())
        pts = pts[inside]
        if len(pts) < c.min_points:  # the scan is lost because of the bound: say so
            return None, SkipReason.OUT_OF_BOUNDS
    if c.min_range > 0 or c.max_range > 0:
        r2 = np.einsum("ij,ij->i", pts, pts)
        keep = np.ones(len(pts), bool)
        if c.min_range > 0:
            keep &= r2 >= c.min_range**2
        if c.max_range > 0:
            keep &= r2 <= c.max_range**2
        pts = pts[keep]
    pts = voxel_downsample(pts, c.voxel_size)
    if len(pts) < c.min_points:
        return None, SkipReason.TOO_FEW
    return pts, ""

"""Canonical voxel-grid subsampling of stacked point clouds (the barycentre of every occupied voxel).

It reproduces the official C++ op (`grid_subsampling`) in float32 arithmetic, with one documented change: the output
order is canonical, occupied cells sorted lexicographically by (ix, iy, iz), instead of `unordered_map` order. The
RDMNet golden data uses the same convention. Every later index (neighbour tables, NMS, which is greedy in node order)
depends on that order, so every formula below is bit-exact on purpose:

    v32    = float32(v),  inv = float32(1 / float64(v32))
    origin = floor(min_xyz * inv) * v32                           (per cloud, float32)
    cell   = floor((p - origin) / v32)                            (float32, then integer)
    out    = (sequential float32 sum of the cell's points in input order) * float32(1 / count)

Two back ends give identical bits: numpy (CPU) and torch (any device, used for CUDA tensors).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable, List, Optional, Sequence, Tuple, TypeVar

import numpy as np
import torch

__all__ = ["grid_subsample", "grid_subsample_cloud_numpy", "grid_subsample_cloud_torch", "select_backend",
           "map_clouds"]

_T = TypeVar("_T")
_PARALLEL_MIN_POINTS = 4000  # below this the per-cloud work (~1 ms) does not pay for a thread pool


def map_clouds(fn: Callable[..., _T], items: Sequence[tuple], num_points: int) -> List[_T]:
    """[fn(*item) for item in items], the clouds in parallel threads when torch may use several
    (`torch.get_num_threads()`, the process's intra-op thread budget) and the work is large enough.

    The numpy/scipy back ends are single-threaded per call but release the GIL in their heavy parts (KD-tree
    traversals, sorts, gathers), so the two clouds of a pair run side by side; results are the same as serial."""
    workers = min(len(items), torch.get_num_threads())
    if workers < 2 or num_points < _PARALLEL_MIN_POINTS:
        return [fn(*item) for item in items]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda item: fn(*item), items))


def select_backend(tensor: torch.Tensor, backend: Optional[str]) -> str:
    """'numpy' for CPU tensors, 'torch' otherwise, unless the caller forces one ('numpy' needs CPU tensors)."""
    if backend is None:
        return "numpy" if tensor.device.type == "cpu" else "torch"
    if backend not in ("numpy", "torch"):
        raise ValueError(f"backend must be None, 'numpy' or 'torch', got {backend!r}")
    if backend == "numpy" and tensor.device.type != "cpu":
        raise ValueError("the numpy back end needs CPU tensors")
    return backend


def _check_inputs(points: torch.Tensor, lengths: torch.Tensor) -> List[int]:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if points.dtype != torch.float32:
        raise TypeError(f"points must be float32 (the canonical formulas are float32), got {points.dtype}")
    lens = [int(x) for x in lengths.tolist()]
    if any(n < 0 for n in lens) or sum(lens) != points.shape[0]:
        raise ValueError(f"lengths {lens} do not add up to the {points.shape[0]} stacked points")
    return lens


def _voxel_constants(voxel_size: float) -> Tuple[np.float32, np.float32]:
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    v32 = np.float32(voxel_size)
    inv = np.float32(1.0 / np.float64(v32))
    return v32, inv


def grid_subsample_cloud_numpy(p: np.ndarray, voxel_size: float) -> np.ndarray:
    """One cloud (N, 3) float32 -> (M, 3) float32 barycentres in canonical cell order."""
    if p.shape[0] == 0:
        return np.zeros((0, 3), np.float32)
    v32, inv = _voxel_constants(voxel_size)
    # Coordinate-major copy: reductions along a contiguous row are ~20x faster than down an (N, 3) column, and
    # every elementwise formula is unchanged (same bits).
    pt = np.ascontiguousarray(p.T)
    origin = np.floor(pt.min(axis=1) * inv) * v32  # float32 throughout (NEP 50 keeps np.float32 scalars)
    cell = np.floor((pt - origin[:, None]) / v32).astype(np.int64)  # (3, N)
    cell -= cell.min(axis=1, keepdims=True)  # non-negative (rounding can give -1), order unchanged
    ext = cell.max(axis=1) + 1
    key = (cell[0] * ext[1] + cell[1]) * ext[2] + cell[2]  # ascending key == lexicographic (ix, iy, iz)
    inverse, counts = _cell_ranks(key)
    sums = np.zeros((3, counts.shape[0]), np.float32)
    # np.add.at is unbuffered and walks the points in input order: the exact float32 sequential sum of the C++ code.
    # One coordinate at a time: the 1-D case takes numpy's fast path (~8x the (N, 3) one), same order, same bits.
    for c in range(3):
        np.add.at(sums[c], inverse, pt[c])
    scale = (1.0 / counts.astype(np.float64)).astype(np.float32)
    out = np.empty((counts.shape[0], 3), np.float32)
    np.multiply(sums.T, scale[:, None], out=out)
    return out


def _cell_ranks(key: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """np.unique(key, return_inverse=True, return_counts=True) without the unique values: each point's rank
    among the sorted distinct keys and each key's count (~2x faster than np.unique, which does more)."""
    perm = np.argsort(key)  # any sort: the ranks depend on the key values only
    sorted_key = key[perm]
    first = np.empty(key.shape[0], bool)
    first[:1] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=first[1:])
    inverse = np.empty(key.shape[0], np.int64)
    inverse[perm] = np.cumsum(first) - 1
    counts = np.diff(np.flatnonzero(first), append=key.shape[0])
    return inverse, counts


def grid_subsample_cloud_torch(p: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """Same result as `grid_subsample_cloud_numpy`, bit for bit, with torch ops on p's device.

    Scatter-adds on CUDA are atomics in no fixed order, so the sequential per-cell sum is done rank by rank: the
    r-th point (in input order) of every cell is added in pass r, and no two points of one pass share a cell.
    """
    if p.shape[0] == 0:
        return p.new_zeros((0, 3))
    v32, inv = _voxel_constants(voxel_size)
    v32_t = torch.tensor(v32, dtype=torch.float32, device=p.device)
    inv_t = torch.tensor(inv, dtype=torch.float32, device=p.device)
    origin = torch.floor(p.min(dim=0).values * inv_t) * v32_t
    cell = torch.floor((p - origin) / v32_t).to(torch.int64)
    cell = cell - cell.min(dim=0).values
    ext = cell.max(dim=0).values + 1
    key = (cell[:, 0] * ext[1] + cell[:, 1]) * ext[2] + cell[:, 2]
    _, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    order = torch.sort(inverse, stable=True).indices  # input order inside each cell
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(inverse)
    rank[order] = torch.arange(p.shape[0], device=p.device) - starts[inverse[order]]
    sums = p.new_zeros((counts.shape[0], 3))
    for r in range(int(counts.max())):
        sel = rank == r
        sums[inverse[sel]] += p[sel]
    scale = (1.0 / counts.to(torch.float64)).to(torch.float32)
    return sums * scale[:, None]


def grid_subsample(
    points: torch.Tensor, lengths: torch.Tensor, voxel_size: float, *, backend: Optional[str] = None
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Subsample stacked clouds cloud by cloud; returns (points (M, 3) float32, lengths (B,) int64) on the input
    device, clouds in input order and cells in canonical order inside each cloud."""
    lens = _check_inputs(points, lengths)
    which = select_backend(points, backend)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(int).tolist() if lens else []
    if which == "numpy":
        p_np = points.detach().numpy()
        outs = [torch.from_numpy(o) for o in map_clouds(
            lambda s, n: grid_subsample_cloud_numpy(p_np[s:s + n], voxel_size), list(zip(starts, lens)),
            points.shape[0])]
    else:
        outs = [grid_subsample_cloud_torch(points[s:s + n].detach(), voxel_size) for s, n in zip(starts, lens)]
    out_lengths = torch.tensor([o.shape[0] for o in outs], dtype=torch.int64, device=points.device)
    return torch.cat(outs, 0).to(points.device), out_lengths

"""Canonical radius neighbour search between stacked point clouds (KPConv neighbour tables).

Reproduces the official C++ op (`radius_neighbors`, nanoflann) plus the Python truncation of the official
`radius_search`, in float32 arithmetic, with ties broken by support index (nanoflann leaves them unspecified):

    d2 = (dx*dx + dy*dy) + dz*dz          dx = q - s in float32
    s is a neighbour of q   iff   d2 < float32(r) * float32(r)   (strict)
    row = neighbours sorted by (d2, support index), truncated to `neighbor_limit`
    width = min(neighbor_limit, largest neighbour count), padding = sentinel = total number of supports

Each cloud is searched on its own, indices are global in the stacked support array.

Back ends (identical output):
* numpy/scipy (CPU tensors): a KD-tree proposes the `limit + margin` nearest candidates in float64; membership and
  order are then decided with the exact float32 formula. A row whose truncation boundary is too close to the farthest
  proposed candidate (a case float64 could order differently) is redone with an exact full ball query.
* torch (CUDA tensors, or forced): exact brute force in chunks of spatially sorted queries, each against the
  supports inside its bounding box grown by r.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from .grid_subsample import select_backend

__all__ = ["radius_search", "RadiusSearchResult", "radius_search_cloud_numpy", "radius_search_cloud_torch"]

_KEY_INVALID = np.iinfo(np.int64).max
_MARGIN = 8  # extra KD-tree candidates beyond the limit, absorbs float64-vs-float32 order swaps
_REL_GUARD = 1e-5  # relative guard band (float32 d2 error is ~3 ulp = 4e-7)


class RadiusSearchResult:
    """Per-cloud result before stacking: sorted global indices (n_q, k) with sentinel padding, neighbour counts
    (n_q,) before truncation, and how many rows needed the exact full ball query (numpy back end)."""

    __slots__ = ("indices", "counts", "num_exact_rows")

    def __init__(self, indices, counts, num_exact_rows: int = 0):
        self.indices = indices
        self.counts = counts
        self.num_exact_rows = num_exact_rows


def _radius2_f32(radius: float) -> np.float32:
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    r32 = np.float32(radius)
    return r32 * r32


def _d2_f32_np(q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Exact canonical squared distance between broadcast float32 arrays (..., 3)."""
    d = q - s
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]


def _gathered_d2_np(q: np.ndarray, s_cols: Sequence[np.ndarray], idx: np.ndarray) -> np.ndarray:
    """Canonical d2 between q[i] and support idx[i, j] -> (n_q, k) float32. Coordinate by coordinate, in place,
    because this is the hot loop of the CPU pyramid."""
    d2 = None
    for c in range(3):
        d = s_cols[c][idx]  # (n_q, k)
        np.subtract(q[:, c:c + 1], d, out=d)
        d *= d
        if d2 is None:
            d2 = d
        else:
            d2 += d  # ((dx*dx + dy*dy) + dz*dz): same association as the C++ code
    return d2


def radius_search_cloud_numpy(
    q: np.ndarray, s: np.ndarray, radius: float, limit: int, offset: int, sentinel: int,
    out: Optional[np.ndarray] = None, tree: Optional[cKDTree] = None,
) -> RadiusSearchResult:
    """One cloud: q (n_q, 3), s (n_s, 3) float32 -> up to `limit` sorted neighbours per query (global indices =
    local + offset, padding `sentinel`), written into `out` (n_q, W >= min(limit, n_s)) when given."""
    n_q, n_s = q.shape[0], s.shape[0]
    width = min(limit, n_s)
    if out is None:
        out = np.empty((n_q, width), np.int64)
    out[:, width:] = sentinel
    if n_q == 0 or n_s == 0:
        out[:] = sentinel
        return RadiusSearchResult(out, np.zeros(n_q, np.int64))
    r2 = _radius2_f32(radius)
    thresh = np.int64(np.array(r2).view(np.int32)) << 32  # key < thresh  <=>  d2 < r2
    bound = float(np.sqrt(np.float64(r2))) * (1.0 + _REL_GUARD) + 1e-9
    tree = tree if tree is not None else cKDTree(s.astype(np.float64))
    q64 = q.astype(np.float64)
    k = min(limit + _MARGIN, n_s)
    num_exact = 0
    dist, idx = tree.query(q64, k=k, distance_upper_bound=bound, workers=-1)
    dist = dist.reshape(n_q, k)
    idx = idx.reshape(n_q, k)
    saturated = idx[:, -1] < n_s  # KD-tree rows are distance sorted, misses (index n_s) last
    # Missing candidates (index n_s) hit an infinitely far dummy support: d2 = inf, never valid, sorted last.
    s_cols = [np.append(s[:, c], np.float32(np.inf)) for c in range(3)]
    d2 = _gathered_d2_np(q, s_cols, idx)
    idx += offset
    keys = d2.view(np.int32).astype(np.int64)
    keys <<= 32
    keys |= idx
    keys.sort(axis=1)  # rows arrive almost sorted (float64 order), so this is cheap
    counts = (keys < thresh).sum(axis=1)

    # Rows that may hide a closer (float32) neighbour beyond the k proposed ones: all k found and the limit-th
    # float32 distance is not clearly below the farthest proposed float64 distance.
    if k < n_s:
        d2_lim = (keys[:, width - 1] >> 32).astype(np.int32).view(np.float32).astype(np.float64)
        safe = (counts >= limit) & (d2_lim < dist[:, -1] ** 2 * (1.0 - _REL_GUARD))
        redo = np.flatnonzero(saturated & ~safe)
        num_exact = int(redo.size)
        if redo.size:
            keys_r, counts_r = _exact_rows_numpy(tree, q, s, q64[redo], redo, r2, bound, width, offset)
            keys[redo, :width] = keys_r
            counts[redo] = counts_r

    head = keys[:, :width]
    np.bitwise_and(head, 0xFFFFFFFF, out=out[:, :width])
    out[:, :width][head >= thresh] = sentinel
    return RadiusSearchResult(out, counts, num_exact)


def _exact_rows_numpy(tree, q, s, q64_rows, rows, r2, bound, width, offset):
    """Full ball query + exact float32 test/sort for a few rows -> keys (len(rows), width), counts."""
    lists = tree.query_ball_point(q64_rows, bound, return_sorted=False)
    sizes = np.array([len(x) for x in lists], np.int64)
    cand = np.concatenate([np.asarray(x, np.int64) for x in lists]) if sizes.sum() else np.zeros(0, np.int64)
    row_of = np.repeat(np.arange(len(rows)), sizes)
    d2 = _d2_f32_np(q[rows][row_of], s[cand])
    key = (d2.view(np.int32).astype(np.int64) << 32) | (cand + offset)
    order = np.lexsort((key, row_of))
    key, row_of = key[order], row_of[order]
    starts = np.cumsum(sizes) - sizes
    rank = np.arange(key.shape[0]) - starts[row_of]
    keys = np.full((len(rows), width), _KEY_INVALID, np.int64)
    keep = rank < width
    keys[row_of[keep], rank[keep]] = key[keep]
    counts = np.bincount(row_of[d2[order] < r2], minlength=len(rows)).astype(np.int64)
    return keys, counts


def _morton_order(p: torch.Tensor, cell: float) -> torch.Tensor:
    """Permutation that walks the points along a Z-order curve of cells of size `cell` (query locality only)."""
    c = torch.floor((p - p.min(dim=0).values) / cell).to(torch.int64).clamp_(0, (1 << 20) - 1)

    def spread(x):
        x = (x | (x << 32)) & 0x1F00000000FFFF
        x = (x | (x << 16)) & 0x1F0000FF0000FF
        x = (x | (x << 8)) & 0x100F00F00F00F00F
        x = (x | (x << 4)) & 0x10C30C30C30C30C3
        x = (x | (x << 2)) & 0x1249249249249249
        return x

    code = spread(c[:, 0]) | (spread(c[:, 1]) << 1) | (spread(c[:, 2]) << 2)
    return torch.argsort(code)


def radius_search_cloud_torch(
    q: torch.Tensor, s: torch.Tensor, radius: float, limit: int, offset: int, sentinel: int,
    chunk_size: int = 256,
) -> RadiusSearchResult:
    """One cloud, exact brute force with torch ops (any device); same output as the numpy back end."""
    n_q, n_s = q.shape[0], s.shape[0]
    dev = q.device
    if n_q == 0 or n_s == 0:
        return RadiusSearchResult(torch.full((n_q, 0), sentinel, dtype=torch.int64, device=dev),
                                  torch.zeros(n_q, dtype=torch.int64, device=dev))
    r2 = torch.tensor(_radius2_f32(radius), dtype=torch.float32, device=dev)
    # Bounding-box margin: beyond r by more than the float32 rounding of coordinates up to ~8 km.
    pad = float(np.float32(radius)) * 1.001 + 1e-3
    invalid = torch.iinfo(torch.int64).max
    order = _morton_order(q, float(radius))
    width = min(limit, n_s)
    keys_all = torch.full((n_q, width), invalid, dtype=torch.int64, device=dev)
    counts_all = torch.zeros(n_q, dtype=torch.int64, device=dev)
    for start in range(0, n_q, chunk_size):
        rows = order[start:start + chunk_size]
        qc = q[rows]
        lo = qc.min(dim=0).values - pad
        hi = qc.max(dim=0).values + pad
        cand = torch.nonzero(((s >= lo) & (s <= hi)).all(dim=1)).squeeze(1)
        if cand.numel() == 0:
            continue
        sc = s[cand]
        # Separate elementwise ops (no fused multiply-add) keep the float32 rounding of the canonical formula.
        dx = qc[:, None, 0] - sc[None, :, 0]
        dy = qc[:, None, 1] - sc[None, :, 1]
        dz = qc[:, None, 2] - sc[None, :, 2]
        d2 = (dx * dx + dy * dy) + dz * dz
        valid = d2 < r2
        key = (d2.view(torch.int32).to(torch.int64) << 32) | cand[None, :]
        key = torch.where(valid, key, torch.full_like(key, invalid))
        kk = min(width, cand.numel())
        top = torch.topk(key, kk, dim=1, largest=False, sorted=True).values
        keys_all[rows, :kk] = top
        counts_all[rows] = valid.sum(dim=1)
    out = torch.where(keys_all != invalid, (keys_all & 0xFFFFFFFF) + offset,
                      torch.full_like(keys_all, sentinel))
    return RadiusSearchResult(out, counts_all)


def _split(lengths: torch.Tensor) -> List[Tuple[int, int]]:
    lens = [int(x) for x in lengths.tolist()]
    if any(n < 0 for n in lens):
        raise ValueError(f"negative length in {lens}")
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(int).tolist() if lens else []
    return list(zip(starts, lens))


def radius_search(
    q_points: torch.Tensor, s_points: torch.Tensor, q_lengths: torch.Tensor, s_lengths: torch.Tensor,
    radius: float, neighbor_limit: int, *, backend: Optional[str] = None,
) -> torch.Tensor:
    """Neighbour table (Nq, W) int64 on the input device; see the module docstring for the exact definition."""
    for name, p in (("q_points", q_points), ("s_points", s_points)):
        if p.ndim != 2 or p.shape[1] != 3 or p.dtype != torch.float32:
            raise ValueError(f"{name} must be (N, 3) float32, got {tuple(p.shape)} {p.dtype}")
    if q_lengths.numel() != s_lengths.numel():
        raise ValueError("q_lengths and s_lengths must have one entry per cloud")
    q_split, s_split = _split(q_lengths), _split(s_lengths)
    if sum(n for _, n in q_split) != q_points.shape[0] or sum(n for _, n in s_split) != s_points.shape[0]:
        raise ValueError("lengths do not add up to the stacked point counts")
    if neighbor_limit < 1:
        raise ValueError(f"neighbor_limit must be >= 1, got {neighbor_limit}")
    which = select_backend(q_points, backend)
    sentinel = s_points.shape[0]
    if which == "numpy":
        return _radius_search_numpy(q_points, s_points, q_split, s_split, radius, neighbor_limit, sentinel)
    results = [
        radius_search_cloud_torch(q_points[qs:qs + qn].detach(), s_points[ss:ss + sn].detach(),
                                  radius, neighbor_limit, ss, sentinel)
        for (qs, qn), (ss, sn) in zip(q_split, s_split)
    ]
    max_count = max((int(r.counts.max()) for r in results if r.counts.numel()), default=0)
    width = min(neighbor_limit, max_count)
    cols = []
    for r in results:
        idx = r.indices[:, :width]
        if idx.shape[1] < width:  # a cloud with fewer supports than the width
            fill = torch.full((idx.shape[0], width - idx.shape[1]), sentinel, dtype=torch.int64, device=idx.device)
            idx = torch.cat([idx, fill], 1)
        cols.append(idx)
    return torch.cat(cols, 0)


def _radius_search_numpy(q_points, s_points, q_split, s_split, radius, limit, sentinel) -> torch.Tensor:
    q_np = q_points.detach().numpy()
    s_np = s_points.detach().numpy()
    alloc = min(limit, max((n for _, n in s_split), default=0))
    out = np.empty((q_np.shape[0], alloc), np.int64)  # filled in place cloud by cloud (no concatenation copy)
    max_count = 0
    for (qs, qn), (ss, sn) in zip(q_split, s_split):
        res = radius_search_cloud_numpy(q_np[qs:qs + qn], s_np[ss:ss + sn], radius, limit, ss, sentinel,
                                        out=out[qs:qs + qn])
        if res.counts.size:
            max_count = max(max_count, int(res.counts.max()))
    width = min(limit, max_count)
    if width < alloc:
        out = np.ascontiguousarray(out[:, :width])
    return torch.from_numpy(out)

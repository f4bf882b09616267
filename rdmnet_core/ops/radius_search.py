"""Canonical radius neighbour search between stacked point clouds (KPConv neighbour tables).

Reproduces the official C++ op (`radius_neighbors`, nanoflann) plus the Python truncation of the official
`radius_search`, in float32 arithmetic, with ties broken by support index (nanoflann leaves them unspecified):

    d2 = (dx*dx + dy*dy) + dz*dz          dx = q - s in float32
    s is a neighbour of q   iff   d2 < float32(r) * float32(r)   (strict)
    row = neighbours sorted by (d2, support index), truncated to `neighbor_limit`
    width = min(neighbor_limit, largest neighbour count), padding = sentinel = total number of supports

Each cloud is searched on its own, indices are global in the stacked support array.

Back ends (identical output):
* numpy/scipy (CPU tensors), two methods chosen per cloud by the expected number of neighbour pairs:
  - "pairs" (the usual case: pyramid stages of grid-subsampled clouds): KD-trees enumerate every (query, support)
    pair within the radius grown by a guard band (`query_pairs` for a self search, which finds each unordered pair
    once, `sparse_distance_matrix` between two trees otherwise); membership is decided with the exact float32 d2,
    and ONE sort of 64-bit keys (row, d2 bits, support index) orders every row at once. 2-5x faster than k-NN
    queries, memory proportional to the neighbour pairs.
  - "knn" (dense clouds, e.g. raw scans fed without voxelization, where rows hold thousands of neighbours): a
    KD-tree proposes the `limit + margin` nearest candidates in float64; membership and order are then decided with
    the exact float32 formula. A row whose truncation boundary is too close to the farthest proposed candidate (a
    case float64 could order differently) is redone with an exact full ball query. Memory O(n_q * limit).
* torch (CUDA tensors, or forced): exact brute force in chunks of spatially sorted queries, each against the
  supports inside its bounding box grown by r.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from .grid_subsample import map_clouds, select_backend

__all__ = ["radius_search", "RadiusSearchResult", "radius_search_cloud_numpy", "radius_search_cloud_torch"]

_KEY_INVALID = np.iinfo(np.int64).max
_MARGIN = 8  # extra KD-tree candidates beyond the limit, absorbs float64-vs-float32 order swaps
_REL_GUARD = 1e-5  # relative guard band (float32 d2 error is ~3 ulp = 4e-7)
_SAMPLE_QUERIES = 64  # queries sampled to estimate a search's neighbour pairs ("auto"; 256: same within 3 %)
_PAIRS_BUDGET = 2.0  # "pairs" while the expected pairs <= this x n_q x (limit + margin) (the k-NN candidates)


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


def _guard_bound(r2: np.float32) -> float:
    """KD-tree (float64) search radius that contains every pair with float32 d2 < r2."""
    return float(np.sqrt(np.float64(r2))) * (1.0 + _REL_GUARD) + 1e-9


def _kd_tree(points: np.ndarray) -> cKDTree:
    """float64 KD-tree of (n, 3) points. Sliding-midpoint splits build in 2/3 of the time of median splits, same
    query speed; the tree only proposes candidates (tests and order are exact float32): no result depends on it."""
    return cKDTree(points.astype(np.float64), balanced_tree=False)


def _expected_pairs(q: np.ndarray, s_tree: cKDTree, bound: float) -> float:
    """Neighbour pairs within `bound`, estimated from ~_SAMPLE_QUERIES evenly strided queries (cheap: ~1 % of
    the search). Only picks the method; both methods give the same result."""
    step = max(1, q.shape[0] // _SAMPLE_QUERIES)
    counts = s_tree.query_ball_point(q[::step].astype(np.float64), bound, return_length=True)
    return float(np.mean(counts)) * q.shape[0]


def radius_search_cloud_numpy(
    q: np.ndarray, s: np.ndarray, radius: float, limit: int, offset: int, sentinel: int,
    out: Optional[np.ndarray] = None, tree: Optional[cKDTree] = None, *, q_tree: Optional[cKDTree] = None,
    self_search: bool = False, method: str = "auto",
) -> RadiusSearchResult:
    """One cloud: q (n_q, 3), s (n_s, 3) float32 -> up to `limit` sorted neighbours per query (global indices =
    local + offset, padding `sentinel`), written into `out` (n_q, W >= min(limit, n_s)) when given.

    `tree` / `q_tree`: float64 KD-trees of s / q when the caller already has them. `self_search=True` promises that
    q is s (the same points in the same order), which lets the "pairs" method visit every pair once.
    `method`: "auto" (pairs unless the expected neighbour pairs exceed `_PAIRS_BUDGET` x the k-NN work), "pairs"
    or "knn" (see the module docstring; identical results)."""
    if method not in ("auto", "pairs", "knn"):
        raise ValueError(f"method must be 'auto', 'pairs' or 'knn', got {method!r}")
    n_q, n_s = q.shape[0], s.shape[0]
    width = min(limit, n_s)
    if out is None:
        out = np.empty((n_q, width), np.int64)
    out[:, width:] = sentinel
    if n_q == 0 or n_s == 0:
        out[:] = sentinel
        return RadiusSearchResult(out, np.zeros(n_q, np.int64))
    r2 = _radius2_f32(radius)
    bound = _guard_bound(r2)
    tree = tree if tree is not None else _kd_tree(s)
    # Keys (row, d2, index) need row bits + index bits + 31 (non-negative float32 d2) <= 63.
    key_bits_ok = _bits(n_q) + _bits(n_s) <= 32
    if method == "auto":
        k = min(limit + _MARGIN, n_s)
        method = "pairs" if key_bits_ok and _expected_pairs(q, tree, bound) <= _PAIRS_BUDGET * n_q * k else "knn"
    if method == "pairs" and key_bits_ok:
        return _cloud_pairs(q, s, r2, bound, width, offset, sentinel, out, tree, q_tree, self_search)
    return _cloud_knn(q, s, r2, bound, limit, width, offset, sentinel, out, tree)


def _bits(n: int) -> int:
    """Bits of a local index in [0, n)."""
    return max(1, int(n - 1).bit_length())


def _cloud_pairs(q, s, r2, bound, width, offset, sentinel, out, tree, q_tree, self_search) -> RadiusSearchResult:
    n_q, n_s = q.shape[0], s.shape[0]
    # Contiguous coordinate columns: the pair gathers below read them at random positions.
    q_cols = np.ascontiguousarray(q.T)
    s_cols = q_cols if self_search else np.ascontiguousarray(s.T)
    if self_search:
        # Each unordered pair {a, b} (a < b) once: d2(a, b) == d2(b, a) bit for bit (q - s is an exact negation
        # of s - q, the squares are equal), so one d2 serves both directed entries; the diagonal is d2 = 0.
        a, b = np.ascontiguousarray(tree.query_pairs(bound, output_type="ndarray").T)
        diag = np.arange(n_q, dtype=np.int64)
        parts = [(a, b, True), (b, a, True), (diag, diag, False)]
    else:
        q_tree = q_tree if q_tree is not None else _kd_tree(q)
        hits = q_tree.sparse_distance_matrix(tree, bound, output_type="ndarray")
        a, b = np.ascontiguousarray(hits["i"]), np.ascontiguousarray(hits["j"])
        parts = [(a, b, True)]
    d2 = _pair_d2(q_cols, s_cols, a, b)
    # ONE sort of 64-bit keys row | d2 bits (31, order-preserving for d2 >= 0) | support index orders every row.
    # The guard band's pairs (d2 >= r2, found by the KD-tree, no neighbours) stay in: they sort after every
    # neighbour of their row; `found` counts them, `counts` does not.
    col_bits = _bits(n_s)
    mid = np.left_shift(d2.view(np.int32), col_bits, dtype=np.int64)
    outside = np.flatnonzero(d2 >= r2)
    keys = np.empty(sum(rows.shape[0] for rows, _, _ in parts), np.int64)
    found, counts, start = np.zeros(n_q, np.int64), np.zeros(n_q, np.int64), 0
    for rows, cols, has_d2 in parts:
        part = keys[start:start + rows.shape[0]]
        start += rows.shape[0]
        np.left_shift(rows, 31 + col_bits, out=part)
        if has_d2:
            part |= mid
            if outside.size:
                counts -= np.bincount(rows[outside], minlength=n_q)
        part |= cols
        found += np.bincount(rows, minlength=n_q)
    keys.sort()
    counts += found
    # Row r's keys start at the sum of the earlier rows' `found`; its first min(counts, width) are the head.
    # Sorted support indices plus one sentinel slot at the end that every missing rank points to.
    sorted_cols = np.empty(keys.shape[0] + 1, np.int64)
    np.bitwise_and(keys, (1 << col_bits) - 1, out=sorted_cols[:-1])
    sorted_cols[:-1] += offset
    sorted_cols[-1] = sentinel
    rank = np.arange(width, dtype=np.int64)
    pos = (np.cumsum(found) - found)[:, None] + rank
    np.putmask(pos, rank >= counts[:, None], keys.shape[0])
    head = out[:, :width]
    if head.flags.c_contiguous:
        np.take(sorted_cols, pos, out=head)
    else:
        head[:] = sorted_cols.take(pos)
    return RadiusSearchResult(out, counts)


def _pair_d2(q_cols, s_cols, qi: np.ndarray, si: np.ndarray) -> np.ndarray:
    """Canonical float32 d2 between query qi and support si (index arrays of broadcastable shapes, si's the
    result's), coordinate by coordinate and in place (the hot loop of the CPU pyramid); q_cols / s_cols: the
    (3, n) coordinate columns (or 3 sequences)."""
    d2 = None
    for c in range(3):
        d = s_cols[c].take(si)
        np.subtract(q_cols[c].take(qi), d, out=d)
        d *= d
        if d2 is None:
            d2 = d
        else:
            d2 += d  # ((dx*dx + dy*dy) + dz*dz): same association as the C++ code
    return d2


def _cloud_knn(q, s, r2, bound, limit, width, offset, sentinel, out, tree) -> RadiusSearchResult:
    n_q, n_s = q.shape[0], s.shape[0]
    thresh = np.int64(np.array(r2).view(np.int32)) << 32  # key < thresh  <=>  d2 < r2
    q64 = q.astype(np.float64)
    # Spare candidates only make exact redos rarer (correctness never depends on them): a 1-neighbour search
    # (the decoder's nearest upsampling) takes 2, not 8.
    k = min(limit + min(_MARGIN, limit + 1), n_s)
    num_exact = 0
    # One worker: the caller already runs the clouds in parallel (map_clouds) within the torch thread budget.
    dist, idx = tree.query(q64, k=k, distance_upper_bound=bound, workers=1)
    dist = dist.reshape(n_q, k)
    idx = idx.reshape(n_q, k)
    saturated = idx[:, -1] < n_s  # KD-tree rows are distance sorted, misses (index n_s) last
    # Missing candidates (index n_s) hit an infinitely far dummy support: d2 = inf, never valid, sorted last.
    s_cols = [np.append(s[:, c], np.float32(np.inf)) for c in range(3)]
    d2 = _pair_d2(np.ascontiguousarray(q.T), s_cols, np.arange(n_q)[:, None], idx)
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
    d2 = _pair_d2(np.ascontiguousarray(q.T), np.ascontiguousarray(s.T), rows[row_of], cand)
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
    radius: float, neighbor_limit: int, *, backend: Optional[str] = None, tree_cache: Optional[dict] = None,
) -> torch.Tensor:
    """Neighbour table (Nq, W) int64 on the input device; see the module docstring for the exact definition.

    `tree_cache` (numpy back end): a dict that keeps the per-cloud KD-trees between calls on the SAME, unmodified
    point tensors (keyed by storage address and cloud range; `build_pyramid` uses one per pyramid). Never share
    it across tensors that may be freed or written in between."""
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
        return _radius_search_numpy(q_points, s_points, q_split, s_split, radius, neighbor_limit, sentinel,
                                    tree_cache)
    results = [
        radius_search_cloud_torch(q_points[qs:qs + qn].detach(), s_points[ss:ss + sn].detach(),
                                  radius, neighbor_limit, ss, sentinel)
        for (qs, qn), (ss, sn) in zip(q_split, s_split)
    ]
    width = min(neighbor_limit, max((int(r.counts.max()) for r in results if r.counts.numel()), default=0))
    # A cloud with fewer supports than the width is padded with the sentinel.
    return torch.cat([F.pad(r.indices[:, :width], (0, width - min(width, r.indices.shape[1])), value=sentinel)
                      for r in results], 0)


def _radius_search_numpy(q_points, s_points, q_split, s_split, radius, limit, sentinel,
                         tree_cache: Optional[dict] = None) -> torch.Tensor:
    q_np = q_points.detach().numpy()
    s_np = s_points.detach().numpy()
    # Same points as queries and supports (a pyramid's `neighbors` tables): the pair enumeration visits each
    # unordered pair once.
    self_search = (q_np.shape == s_np.shape and q_np.strides == s_np.strides
                   and q_np.__array_interface__["data"][0] == s_np.__array_interface__["data"][0]
                   and q_split == s_split)
    cache = {} if tree_cache is None else tree_cache

    def tree_of(arr: np.ndarray, start: int, n: int) -> cKDTree:
        key = (arr.__array_interface__["data"][0], arr.shape, start, n)
        if key not in cache:
            cache[key] = _kd_tree(arr[start:start + n])
        return cache[key]

    alloc = min(limit, max((n for _, n in s_split), default=0))
    out = np.empty((q_np.shape[0], alloc), np.int64)  # filled in place cloud by cloud (no concatenation copy)

    def one_cloud(qs: int, qn: int, ss: int, sn: int) -> int:
        tree = tree_of(s_np, ss, sn) if qn and sn else None
        q_tree = None
        if qn and sn and (self_search or tree_cache is not None):
            q_tree = tree if self_search else tree_of(q_np, qs, qn)
        res = radius_search_cloud_numpy(q_np[qs:qs + qn], s_np[ss:ss + sn], radius, limit, ss, sentinel,
                                        out=out[qs:qs + qn], tree=tree, q_tree=q_tree, self_search=self_search)
        return int(res.counts.max()) if res.counts.size else 0

    # Clouds write disjoint row blocks of `out` and their own cache keys: safe in parallel threads.
    max_count = max(map_clouds(one_cloud, [(qs, qn, ss, sn) for (qs, qn), (ss, sn) in zip(q_split, s_split)],
                               q_np.shape[0]), default=0)
    width = min(limit, max_count)
    if width < alloc:
        out = np.ascontiguousarray(out[:, :width])
    return torch.from_numpy(out)

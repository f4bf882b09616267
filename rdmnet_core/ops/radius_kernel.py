"""The radius neighbour search of one cloud as a compiled kernel (numba, rdmnet_core.ops.jit): same definition and
bits as rdmnet_core.ops.radius_search (float32 d2 = (dx*dx + dy*dy) + dz*dz, strict d2 < float32(r)^2, rows
sorted by (d2, support index), truncated), 3-5x faster than its KD-tree pair enumeration on the pyramid.

A uniform grid of cells one guarded radius wide: every support within the radius of a query lies in the 3 x 3 x 3
cells around the query's cell. Supports are sorted by cell (z fastest, so the three z cells of an (x, y) column are
one contiguous run: 9 binary searches a query cell), queries are visited in cell order so that the runs of a cell
are looked up once for all its queries, and each query's hits are sorted by (d2, index) on the spot.
"""
from __future__ import annotations

import numpy as np

from .jit import njit

__all__ = ["radius_search_cloud_compiled"]

_INSERTION_MAX = 16  # hits sorted by plain insertion up to this many, bucketed first above


@njit
def _insertion_sort(keys, c):
    for a in range(1, c):
        v = keys[a]
        b = a - 1
        while b >= 0 and keys[b] > v:
            keys[b + 1] = keys[b]
            b -= 1
        keys[b + 1] = v


@njit
def _sort_hits(keys, d2, c, r2, scratch, bucket_count):
    """Sort keys[:c] (int64: d2 bits << 32 | support index, i.e. (d2, index) order; d2[:c] their float32 d2 < r2)
    in place. Rows are long (50-70 hits at the pyramid's radii), so a comparison sort would dominate: the hits are
    first scattered into c buckets of equal d2 width (monotonic in d2, and nearly one hit a bucket, since points on
    surfaces spread evenly in d2), which leaves an insertion sort almost nothing to move."""
    if c <= _INSERTION_MAX:
        _insertion_sort(keys, c)
        return
    scale = np.float64(c) / np.float64(r2)
    bucket_count[:c + 1] = 0
    for a in range(c):
        b = min(np.int64(np.float64(d2[a]) * scale), c - 1)
        bucket_count[b + 1] += 1
    for b in range(c):
        bucket_count[b + 1] += bucket_count[b]
    for a in range(c):
        b = min(np.int64(np.float64(d2[a]) * scale), c - 1)
        scratch[bucket_count[b]] = keys[a]
        bucket_count[b] += 1
    keys[:c] = scratch[:c]
    _insertion_sort(keys, c)


@njit
def _search(q, s, r2, cell, width, offset, sentinel, out, counts):
    n_q, n_s = q.shape[0], s.shape[0]
    lo = np.empty(3, np.float64)
    for c in range(3):
        lo[c] = np.float64(s[0, c])
        for j in range(1, n_s):
            lo[c] = min(lo[c], np.float64(s[j, c]))
    inv = 1.0 / cell
    s_cell = np.empty((n_s, 3), np.int64)
    dims = np.zeros(3, np.int64)
    for j in range(n_s):
        for c in range(3):
            v = np.int64(np.floor((np.float64(s[j, c]) - lo[c]) * inv))
            s_cell[j, c] = v
            dims[c] = max(dims[c], v + 1)
    nx, ny, nz = dims[0], dims[1], dims[2]
    s_key = np.empty(n_s, np.int64)
    for j in range(n_s):
        s_key[j] = (s_cell[j, 0] * ny + s_cell[j, 1]) * nz + s_cell[j, 2]
    order = np.argsort(s_key, kind="mergesort")
    sorted_key = s_key[order]
    sx, sy, sz = s[order, 0].copy(), s[order, 1].copy(), s[order, 2].copy()

    # Query cells, clamped to one cell beyond the grid on each side (farther ones have no neighbours at all).
    q_cell = np.empty((n_q, 3), np.int64)
    q_key = np.empty(n_q, np.int64)
    for i in range(n_q):
        for c in range(3):
            v = np.floor((np.float64(q[i, c]) - lo[c]) * inv)
            v = min(max(v, -2.0), np.float64(dims[c] + 1))
            q_cell[i, c] = np.int64(v)
        q_key[i] = ((q_cell[i, 0] + 2) * (ny + 4) + q_cell[i, 1] + 2) * (nz + 4) + q_cell[i, 2] + 2
    q_order = np.argsort(q_key)

    run_start = np.empty(9, np.int64)
    run_end = np.empty(9, np.int64)
    hit_d = np.empty(n_s, np.float32)
    hit_bits = hit_d.view(np.int32)  # non-negative float32 order == their bits' integer order
    hit_i = np.empty(n_s, np.int64)
    keys = np.empty(n_s, np.int64)
    scratch = np.empty(n_s, np.int64)
    bucket_count = np.empty(n_s + 1, np.int64)
    last_key = np.int64(-1)
    n_runs = 0
    for t in range(n_q):
        i = q_order[t]
        if q_key[i] != last_key:
            last_key = q_key[i]
            ix, iy, iz = q_cell[i, 0], q_cell[i, 1], q_cell[i, 2]
            z0, z1 = max(iz - 1, 0), min(iz + 1, nz - 1)
            n_runs = 0
            if z0 <= z1:
                for cx in range(max(ix - 1, 0), min(ix + 1, nx - 1) + 1):
                    for cy in range(max(iy - 1, 0), min(iy + 1, ny - 1) + 1):
                        column = (cx * ny + cy) * nz
                        a = np.searchsorted(sorted_key, column + z0, side="left")
                        b = np.searchsorted(sorted_key, column + z1, side="right")
                        if b > a:
                            run_start[n_runs] = a
                            run_end[n_runs] = b
                            n_runs += 1
        qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
        c = 0
        for r in range(n_runs):
            for u in range(run_start[r], run_end[r]):
                dx = qx - sx[u]
                dy = qy - sy[u]
                dz = qz - sz[u]
                d2 = (dx * dx + dy * dy) + dz * dz  # float32, the C++ op's association
                if d2 < r2:
                    hit_d[c] = d2
                    hit_i[c] = order[u]
                    c += 1
        for a in range(c):
            keys[a] = (np.int64(hit_bits[a]) << 32) | hit_i[a]
        if width == 1:  # the decoder's nearest upsampling: the least key, no sort
            for a in range(1, c):
                if keys[a] < keys[0]:
                    keys[0] = keys[a]
        else:
            _sort_hits(keys, hit_d, c, r2, scratch, bucket_count)
        k = min(c, width)
        for a in range(k):
            out[i, a] = (keys[a] & 0xFFFFFFFF) + offset
        for a in range(k, width):
            out[i, a] = sentinel
        counts[i] = c


def radius_search_cloud_compiled(q: np.ndarray, s: np.ndarray, r2: np.float32, bound: float, width: int,
                                 offset: int, sentinel: int, out: np.ndarray) -> np.ndarray:
    """One cloud: q (n_q, 3), s (n_s, 3) float32 (n_s > 0) -> writes the sorted global indices into out[:, :width]
    (sentinel padding) and returns the neighbour counts (n_q,) before truncation. ``bound``: the float64 radius
    that holds every pair with float32 d2 < r2 (the cell size)."""
    counts = np.empty(q.shape[0], np.int64)
    _search(np.ascontiguousarray(q, np.float32), np.ascontiguousarray(s, np.float32), np.float32(r2), float(bound),
            int(width), int(offset), int(sentinel), out, counts)
    return counts

"""The road of a procedural street scene (split out of :mod:`rdmnet_core.sim.scene`, which re-exports it): the
driven path (LiDAR positions of the trajectory) becomes the road centre of the vehicle's lane, with a road
cross-section per fixed stretch of arc length, and the seeded random streams that make the world depend only on
(seed, arc length).
"""
from __future__ import annotations

import numpy as np

from .ground import RoadPath


def _chunk_rng(seed: int, stream: int, *key: int) -> np.random.Generator:
    """Generator of one stretch of road: the world depends on (seed, arc length), never on which part of the
    trajectory a run simulates, so --scans / --start-index / --stride only move the sensor through it."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, stream, *[int(k) % 2**32 for k in key]])


def _chunks(s0: float, s1: float, size: float):
    """Indices k of the fixed arc-length chunks [k size, (k+1) size) overlapping [s0, s1)."""
    return range(int(np.floor(s0 / size)), int(np.ceil(s1 / size)))


def build_path(positions: np.ndarray, sensor_height: float, run_in: float, seed: int, step: float = 1.0,
               s_offset: float = 0.0, segment: float = 150.0) -> RoadPath:
    """Resample LiDAR positions (N, 3) every ``step`` m of arc length, extended straight at both ends.

    ``s_offset`` is the arc length of ``positions[0]`` along the whole trajectory: samples sit on a fixed grid
    of absolute arc length and the road cross-section is drawn per fixed ``segment``, so every stretch of a
    trajectory gets the same road whatever span is generated.
    """
    p = np.asarray(positions, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    s = s_offset + np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-3])  # standing still adds no arc length
    p, s = p[keep], s[keep]
    if len(p) < 2:
        p = np.vstack([p[:1], p[:1] + [1.0, 0.0, 0.0]])  # parked vehicle: any direction will do
        s = np.array([s[0], s[0] + 1.0])
    d0 = _unit(p[min(len(p) - 1, np.searchsorted(s, s[0] + 3.0)), :2] - p[0, :2])
    d1 = _unit(p[-1, :2] - p[max(0, np.searchsorted(s, s[-1] - 3.0) - 1), :2])
    sg = step * np.arange(np.floor((s[0] - run_in) / step), np.ceil((s[-1] + run_in) / step) + 1)
    xy = np.column_stack([np.interp(sg, s, p[:, 0]), np.interp(sg, s, p[:, 1])])
    before, after = sg < s[0], sg > s[-1]
    xy[before] = p[0, :2] + (sg[before, None] - s[0]) * d0
    xy[after] = p[-1, :2] + (sg[after, None] - s[-1]) * d1
    z = np.interp(sg, s, p[:, 2]) - sensor_height
    # Tangent smoothed over +-4 m so that GPS jitter of the GT path does not wiggle kerbs and facades.
    tang = np.gradient(xy, axis=0)
    k = np.ones(9) / 9.0
    tang = np.column_stack([np.convolve(np.pad(tang[:, i], 4, mode="edge"), k, mode="valid") for i in range(2)])
    heading = np.arctan2(tang[:, 1], tang[:, 0])
    # Road cross-section, constant per 150 m segment (lane counts and sidewalks change at junctions).
    seg_id = np.floor(sg / segment).astype(np.int64)
    ids, inv = np.unique(seg_id, return_inverse=True)
    table = np.zeros((len(ids), 8))
    for row, k in enumerate(ids):
        rng = _chunk_rng(seed, 1, k)
        table[row] = [rng.uniform(3.5, 8.0), rng.uniform(2.4, 3.6), rng.random() < 0.5, rng.random() < 0.5,
                      rng.uniform(1.5, 4.5), rng.uniform(1.5, 4.5), rng.uniform(0.10, 0.18), 0.0]
    v = table[inv]
    # Revisits (loops, KITTI's street grids): a stretch driven again keeps the street of the first pass, with its
    # cross-section (sides swapped when driven the other way), and adds no second set of roadside objects.
    first = _first_pass(xy, sg, heading)
    revisit = first >= 0
    src = first[revisit]
    rows = v[src].copy()
    flip = np.cos(heading[revisit] - heading[src]) < 0  # driven the other way: left is the first pass's right
    rows[flip] = rows[flip][:, [1, 0, 3, 2, 5, 4, 6, 7]]
    v[revisit] = rows
    park_l, park_r = v[:, 2] > 0, v[:, 3] > 0
    return RoadPath(xy, z, heading, sg, v[:, 0] + 2.3 * park_l, v[:, 1] + 2.3 * park_r, v[:, 4], v[:, 5], v[:, 6],
                    park_l, park_r, revisit)


def _first_pass(xy: np.ndarray, s: np.ndarray, heading: np.ndarray, radius: float = 6.0, gap: float = 60.0):
    """Per sample, the index of a sample of an earlier pass over the same street (-1 if none): within
    ``radius`` in the plane, at least ``gap`` metres of arc length earlier, and parallel (not a crossing)."""
    from scipy.spatial import cKDTree

    d, nn = cKDTree(xy).query(xy, k=64, distance_upper_bound=radius)
    valid = np.isfinite(d)
    nn = np.where(valid, nn, 0)
    earlier = valid & (s[nn] < s[:, None] - gap) & (np.abs(np.cos(heading[nn] - heading[:, None])) > 0.9)
    score = np.where(earlier, s[nn], np.inf)
    k = np.argmin(score, axis=1)  # the earliest pass
    found = np.isfinite(score[np.arange(len(s)), k])
    return np.where(found, nn[np.arange(len(s)), k], -1)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0])

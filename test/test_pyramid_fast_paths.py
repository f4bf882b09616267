"""The CPU fast paths of the per-cloud pyramid and encoder input (issue #32) against independent references, on a
real KITTI scan: the pair-enumeration radius search (guard-band pairs kept in its one key sort) against the k-NN
method and a brute force, the numpy grid subsampling against the torch back end, and the numpy NeighborGeometry
against its torch (CUDA) path."""
import importlib

import numpy as np
import pytest
import torch

from rdmnet_core.model.kpconv import NeighborGeometry
from rdmnet_core.ops import build_cloud_pyramid, grid_subsample
from rdmnet_core.ops.grid_subsample import grid_subsample_cloud_numpy, grid_subsample_cloud_torch
from rdmnet_core.ops.radius_search import radius_search_cloud_numpy

kpconv = importlib.import_module("rdmnet_core.model.kpconv")
kpconv_neighbors = importlib.import_module("rdmnet_core.model.kpconv_neighbors")
LIMITS = (65, 62, 68, 70, 80)


@pytest.fixture(scope="module")
def scan(kitti09) -> np.ndarray:
    return np.fromfile(kitti09 / "velodyne" / "000014.bin", np.float32).reshape(-1, 4)[:, :3].copy()


@pytest.fixture(scope="module")
def pyramid(scan):
    """The shipped model's settings (input voxel 0.45 m, radius 1.9125 m)."""
    cloud, _ = grid_subsample(torch.from_numpy(scan), torch.tensor([scan.shape[0]]), 0.45)
    return build_cloud_pyramid(cloud, 5, 0.45, 1.9125, LIMITS)


def _brute_force(q, s, radius, limit):
    """Every (query, support) d2 in the canonical float32 formula, rows sorted by (d2, index)."""
    r2 = np.float32(radius) * np.float32(radius)
    rows, counts = [], []
    for p in q:
        d = p - s
        d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
        idx = np.flatnonzero(d2 < r2)
        rows.append(idx[np.lexsort((idx, d2[idx]))][:limit])
        counts.append(idx.size)
    out = np.full((len(q), min(limit, max(counts))), len(s), np.int64)
    for i, r in enumerate(rows):
        out[i, :r.size] = r[:out.shape[1]]
    return out, np.array(counts)


@pytest.mark.parametrize("self_search", [True, False])
def test_pairs_method_drops_guard_band_pairs(self_search):
    """Integer lattice, radius 1 and 2: many supports lie EXACTLY on the radius (d2 == r2, not neighbours) and
    inside the KD-tree's guard band, so the pair list holds non-neighbours that must sort after every neighbour
    of their row and stay out of the counts."""
    g = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    s = g[np.random.default_rng(1).permutation(len(g))]
    q = s if self_search else s[::3] + np.float32(1.0)  # cross: lattice points again, distances still integer
    for radius, limit in ((1.0, 5), (2.0, 12), (2.0, 100)):
        res = radius_search_cloud_numpy(q, s, radius, limit, 0, len(s), method="pairs", self_search=self_search)
        expected, counts = _brute_force(q, s, radius, limit)
        assert np.array_equal(res.indices[:, :expected.shape[1]], expected), radius
        assert np.array_equal(res.counts, counts)
        d2 = ((q[:, None] - s[None]) ** 2).sum(-1)
        assert np.any(d2 == np.float32(radius) ** 2)  # the boundary case is really there


def test_pairs_and_knn_methods_agree_on_kitti(pyramid):
    """Stage 1 and 2 of a real scan's pyramid: self search and subsampling search, the pair enumeration (one sort
    of all pair keys) equals the independent k-NN method (float64 candidates, exact float32 re-check), counts
    included up to the limit."""
    for i, radius in ((0, 1.9125), (1, 3.825)):
        p, p2 = pyramid.points[i].numpy(), pyramid.points[i + 1].numpy()
        for q, self_search in ((p, True), (p2, False)):
            pairs = radius_search_cloud_numpy(q, p, radius, LIMITS[i], 7, 99999, method="pairs",
                                              self_search=self_search)
            knn = radius_search_cloud_numpy(q, p, radius, LIMITS[i], 7, 99999, method="knn")
            assert np.array_equal(pairs.indices, knn.indices), (i, self_search)
            assert np.array_equal(np.minimum(pairs.counts, LIMITS[i]), np.minimum(knn.counts, LIMITS[i]))
            assert pairs.counts.max() > LIMITS[i]  # rows are really truncated


def test_pairs_method_equals_brute_force_on_kitti_rows(pyramid):
    """A strided sample of stage-2 rows against the brute force over all supports."""
    p = pyramid.points[1].numpy()
    res = radius_search_cloud_numpy(p, p, 3.825, LIMITS[1], 0, len(p), method="pairs", self_search=True)
    rows = np.arange(0, len(p), 17)
    expected, counts = _brute_force(p[rows], p, 3.825, LIMITS[1])
    width = expected.shape[1]
    assert np.array_equal(res.indices[rows, :width], expected) and np.array_equal(res.counts[rows], counts)


def test_grid_subsample_numpy_equals_torch_on_raw_scan(scan):
    """The input voxelization of a raw 127k-point scan (cells of up to hundreds of points): the numpy path (1-D
    ufunc.at sums, argsort ranks) gives the torch back end's bits, and the reference np.unique + (N, 3) add.at."""
    got = grid_subsample_cloud_numpy(scan, 0.45)
    assert np.array_equal(got, grid_subsample_cloud_torch(torch.from_numpy(scan), 0.45).numpy())
    v32 = np.float32(0.45)
    inv = np.float32(1.0 / np.float64(v32))
    cell = np.floor((scan - np.floor(scan.min(0) * inv) * v32) / v32).astype(np.int64)
    cell -= cell.min(0)
    ext = cell.max(0) + 1
    _, inverse, counts = np.unique((cell[:, 0] * ext[1] + cell[:, 1]) * ext[2] + cell[:, 2], return_inverse=True,
                                   return_counts=True)
    sums = np.zeros((counts.size, 3), np.float32)
    np.add.at(sums, inverse, scan)
    assert np.array_equal(got, sums * (1.0 / counts.astype(np.float64)).astype(np.float32)[:, None])
    assert got.flags.c_contiguous and counts.max() > 50


def _geometry_fields(g: NeighborGeometry):
    return {"sup": g.sup, "x_aug": g.x_aug, "row_start": g.row_start, "sup_k": g.sup_k}


@pytest.mark.parametrize("table", ["neighbors", "subsampling"])
def test_neighbor_geometry_numpy_path_equals_torch_path(pyramid, monkeypatch, table):
    """Stage-1 tables of a real scan: the numpy helpers (mask row counts, np.repeat of the query rows) and the
    torch ones the CUDA path runs give the same pairs bit for bit, and both match their definition."""
    q = pyramid.points[1] if table == "subsampling" else pyramid.points[0]
    s = pyramid.points[0]
    nb = getattr(pyramid, table)[0]
    fast = NeighborGeometry(q, s, nb, 15)
    monkeypatch.setattr(kpconv_neighbors, "_on_numpy", lambda x: False)
    slow = NeighborGeometry(q, s, nb, 15)
    for name, value in _geometry_fields(fast).items():
        assert torch.equal(value, _geometry_fields(slow)[name]), name
    assert fast.chunks == slow.chunks and len(fast.chunks) > 1
    real = nb < s.shape[0]
    row = torch.nonzero(real)[:, 0]
    assert torch.equal(fast.sup, nb[real])
    assert torch.equal(fast.x_aug[:3], (s[fast.sup] - q[row]).T)
    assert torch.equal(fast.row_start, torch.cumsum(real.sum(1), 0) - real.sum(1))
    e = torch.arange(fast.sup.shape[0])
    e0 = torch.tensor([c[2] for c in fast.chunks for _ in range(c[3] - c[2])])
    assert fast.stride == 16 and torch.equal(fast.sup_k, fast.sup * 15 - (e - e0) * 16)


@pytest.mark.parametrize("numpy_index_path", [True, False])
def test_fast_kpconv_matches_exact_on_kitti(pyramid, monkeypatch, numpy_index_path):
    """KPConv's fast path (16-wide distance blocks with a far padding column, chunked bags) against the official
    operation order on a real stage-2 table, with the numpy index helpers (CPU) and the torch ones (CUDA path)."""
    if not numpy_index_path:
        monkeypatch.setattr(kpconv_neighbors, "_on_numpy", lambda x: False)
    torch.manual_seed(0)
    conv = kpconv.KPConv(16, 16, 15, 3.825, 1.8)
    p, nb = pyramid.points[1], pyramid.neighbors[1]
    feats = torch.rand(p.shape[0], 16)
    with torch.no_grad():
        fast = conv(feats, p, p, nb)
        conv.exact = True
        exact = conv(feats, p, p, nb)
    assert NeighborGeometry(p, p, nb, 15).stride == 16
    assert torch.allclose(fast, exact, rtol=1e-4, atol=1e-5 * float(exact.abs().max()))
    assert float(exact.abs().max()) > 0.1

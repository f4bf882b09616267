"""Pyramid ops (grid subsampling, radius search) against the official-code golden collate arrays, plus exactness
properties on synthetic clouds with exact distance ties (where a KD-tree alone would be ambiguous)."""
import numpy as np
import pytest
import torch

from golden_utils import PAIRS, assert_collate_matches, load_golden
from rdmnet_core.ops import PyramidError, build_pyramid, grid_subsample, radius_search
from rdmnet_core.ops.radius_search import radius_search_cloud_numpy

LIMITS = (65, 62, 68, 70, 80)


def _t(a):
    return torch.from_numpy(np.array(a))


def _golden_stage(g, stage):
    return _t(g[f"points_s{stage}"]), _t(g[f"lengths_s{stage}"])


def _check_pyramid(g, pyr, stages=range(5)):
    for i in stages:
        s = i + 1
        assert pyr.lengths[i].tolist() == g[f"lengths_s{s}"].tolist()
        assert np.array_equal(pyr.points[i].numpy(), g[f"points_s{s}"]), f"points_s{s} not bitwise equal"
        assert pyr.neighbors[i].dtype == torch.int64
        assert_collate_matches(g, f"neighbors_s{s}", pyr.neighbors[i])
        if i < 4:
            assert_collate_matches(g, f"subsampling_s{s}_to_s{s + 1}", pyr.subsampling[i])
            assert_collate_matches(g, f"upsampling_s{s + 1}_to_s{s}", pyr.upsampling[i])


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_pyramid_matches_golden(golden_dir, pair):
    """Every stage's points bitwise, all 13 collate arrays exactly (full array or sha256 + counts + col0)."""
    g = load_golden(golden_dir, pair)
    pts, lens = _golden_stage(g, 1)
    n_ref = int(lens[0])
    assert list(g["neighbor_limits"]) == list(LIMITS)
    pyr = build_pyramid(pts[:n_ref], pts[n_ref:], 5, 0.3, 1.275, LIMITS)
    assert pyr.num_stages == 5 and len(pyr.subsampling) == 4 and len(pyr.upsampling) == 4
    _check_pyramid(g, pyr)


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_grid_subsample_torch_backend_bitwise(golden_dir, pair):
    """The torch back end (CUDA path) gives the golden bits too, stage by stage from the golden inputs."""
    g = load_golden(golden_dir, pair)
    for stage in range(1, 5):
        pts, lens = _golden_stage(g, stage)
        out, out_lens = grid_subsample(pts, lens, 0.3 * 2 ** stage, backend="torch")
        assert out_lens.tolist() == g[f"lengths_s{stage + 1}"].tolist()
        assert np.array_equal(out.numpy(), g[f"points_s{stage + 1}"])


def test_radius_search_torch_backend_matches_golden(golden_dir):
    """The torch brute force (CUDA path) on CPU tensors, stages 2..5 of pair A (stage 1 is slow on CPU)."""
    g = load_golden(golden_dir, "A")
    for i in range(1, 5):
        s = i + 1
        r = 1.275 * 2 ** i
        p, n = _golden_stage(g, s)
        assert_collate_matches(g, f"neighbors_s{s}", radius_search(p, p, n, n, r, LIMITS[i], backend="torch"))
        if s < 5:
            p2, n2 = _golden_stage(g, s + 1)
            sub = radius_search(p2, p, n2, n, r, LIMITS[i], backend="torch")
            assert_collate_matches(g, f"subsampling_s{s}_to_s{s + 1}", sub)
            up = radius_search(p, p2, n, n2, 2 * r, LIMITS[i + 1], backend="torch")
            assert_collate_matches(g, f"upsampling_s{s + 1}_to_s{s}", up)


def _naive_radius_search(q, s, q_len, s_len, radius, limit):
    """Reference: all pairs, canonical float32 d2, strict test, lexsort by (d2, index) per row."""
    r2 = np.float32(radius) * np.float32(radius)
    rows, counts = [], []
    qs = ss = 0
    for nq, ns in zip(q_len, s_len):
        for i in range(qs, qs + nq):
            d = q[i] - s[ss:ss + ns]
            d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
            idx = np.flatnonzero(d2 < r2)
            order = np.lexsort((idx, d2[idx]))
            rows.append(idx[order] + ss)
            counts.append(idx.size)
        qs += nq
        ss += ns
    width = min(limit, max(counts))
    out = np.full((len(rows), width), s.shape[0], np.int64)
    for i, r in enumerate(rows):
        out[i, :min(width, r.size)] = r[:width]
    return out


def _lattice(n, seed):
    """Integer lattice points (exact in float32) -> many exactly equal distances; shuffled index order."""
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    return g[np.random.default_rng(seed).permutation(len(g))]


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_radius_search_exact_ties_broken_by_index(backend):
    # Two clouds of lattice points: neighbour rows are full of exact d2 ties, and truncation (limit 10) cuts
    # through a tie group, so the (d2, index) order decides.
    ref, src = _lattice(7, 0), _lattice(6, 1)[:150]
    pts = np.concatenate([ref, src])
    lens = [len(ref), len(src)]
    expected = _naive_radius_search(pts, pts, lens, lens, 1.9, 10)
    got = radius_search(_t(pts), _t(pts), _t(lens), _t(lens), 1.9, 10, backend=backend)
    assert np.array_equal(got.numpy(), expected)


def test_numpy_backend_redoes_ambiguous_rows_exactly():
    """k-NN method: ties at the KD-tree candidate boundary must go through the exact ball query and still match the
    naive result (the float64 KD-tree alone picks an arbitrary subset of the tied candidates)."""
    pts = _lattice(7, 2)
    res = radius_search_cloud_numpy(pts, pts, 2.5, 40, 0, len(pts), method="knn")  # ranks 34..57 tie at d2 = 5
    assert res.num_exact_rows > 0
    expected = _naive_radius_search(pts, pts, [len(pts)], [len(pts)], 2.5, 40)
    assert np.array_equal(res.indices[:, :expected.shape[1]], expected)


@pytest.mark.parametrize("self_search", [True, False])
@pytest.mark.parametrize("method", ["pairs", "knn"])
def test_numpy_methods_equal_naive_on_ties(method, self_search):
    """Both CPU methods (pair enumeration + one key sort, k-NN + exact redo), for a self search (each pair visited
    once, mirrored) and a cross search, on lattice clouds where truncation cuts through exact d2 ties; with an
    index offset and a sentinel as inside a stacked search."""
    s = _lattice(7, 4)
    q = s if self_search else _lattice(6, 5) + np.float32(0.5)
    for radius, limit in ((2.5, 40), (1.5, 7), (2.5, 400)):
        res = radius_search_cloud_numpy(q, s, radius, limit, 1000, 5000, method=method, self_search=self_search)
        expected = _naive_radius_search(q, s, [len(q)], [len(s)], radius, limit) + 1000
        expected[expected == len(s) + 1000] = 5000
        width = expected.shape[1]
        assert np.array_equal(res.indices[:, :width], expected), (radius, limit)
        assert np.all(res.indices[:, width:] == 5000)
        d2 = ((q[:, None, :] - s[None]) ** 2).sum(-1)
        counts = (d2 < np.float32(radius) ** 2).sum(1)
        # k-NN counts are only exact up to the limit (all the width needs); pair enumeration counts every one.
        assert np.array_equal(res.counts if method == "pairs" else np.minimum(res.counts, limit),
                              counts if method == "pairs" else np.minimum(counts, limit))


def test_auto_method_falls_back_to_knn_for_dense_clouds(monkeypatch):
    """Rows with far more neighbours than the limit (raw, unvoxelized scans) use the k-NN method (memory
    O(n_q * limit)); the result is the same either way."""
    import importlib

    rs = importlib.import_module("rdmnet_core.ops.radius_search")  # the package attribute is the function

    rng = np.random.default_rng(8)
    pts = rng.uniform(-1, 1, (3000, 3)).astype(np.float32)
    used = []
    for name in ("_cloud_pairs", "_cloud_knn"):
        fn = getattr(rs, name)
        monkeypatch.setattr(rs, name, lambda *a, _fn=fn, _name=name, **k: used.append(_name) or _fn(*a, **k))
    dense = radius_search(_t(pts), _t(pts), _t([3000]), _t([3000]), 0.8, 10)  # ~250 neighbours per row
    sparse = radius_search(_t(pts), _t(pts), _t([3000]), _t([3000]), 0.1, 10)  # ~1 neighbour per row
    assert used == ["_cloud_knn", "_cloud_pairs"]
    for table, radius in ((dense, 0.8), (sparse, 0.1)):
        assert np.array_equal(table.numpy(), _naive_radius_search(pts, pts, [3000], [3000], radius, 10))


def test_lazy_upsampling_and_nearest_column():
    """`upsampling` is built on first access and equals the direct radius search; `nearest_upsampling` is its
    column 0 whether computed before or after, also after `to()` and pickling (DataLoader workers)."""
    import pickle

    rng = np.random.default_rng(9)
    ref = _t(rng.uniform(-20, 20, (800, 3)).astype(np.float32))
    src = _t(rng.uniform(-20, 20, (700, 3)).astype(np.float32))
    pyr = build_pyramid(ref, src, 5, 0.3, 1.275, LIMITS)
    near = [pyr.nearest_upsampling(i) for i in range(4)]
    moved = pickle.loads(pickle.dumps(pyr.to("cpu")))
    r = 1.275
    for i in range(4):
        p, n, p2, n2 = pyr.points[i], pyr.lengths[i], pyr.points[i + 1], pyr.lengths[i + 1]
        direct = radius_search(p, p2, n, n2, 2 * r, LIMITS[i + 1])
        assert torch.equal(moved.upsampling[i], direct)
        assert torch.equal(pyr.upsampling[i], direct)
        assert torch.equal(near[i], direct[:, 0]) and torch.equal(pyr.nearest_upsampling(i), direct[:, 0])
        r *= 2


def test_nearest_upsampling_without_any_neighbour_is_sentinel():
    """Two far-apart single-cluster clouds at a tiny radius: no stage-1 point has a stage-2 support within 2 r
    except its own cell's barycentre; a 0-wide table gives the sentinel."""
    q = np.array([[0, 0, 0], [10, 0, 0]], np.float32)
    s = np.array([[5, 5, 5]], np.float32)
    table = radius_search(_t(q), _t(s), _t([2]), _t([1]), 0.5, 3)
    assert table.shape == (2, 0)
    from rdmnet_core.ops import Pyramid

    pyr = Pyramid([_t(q), _t(s)], [_t([2]), _t([1])], [], [], [table])
    assert pyr.nearest_upsampling(0).tolist() == [1, 1]


def test_radius_strict_inequality_and_width():
    # Support exactly at the radius is not a neighbour (d2 < r2 strict); width = largest count when < limit.
    q = np.zeros((2, 3), np.float32)
    s = np.array([[0.5, 0, 0], [0, 0.25, 0], [0, 0, 0.5]], np.float32)  # 0.5 is exact in float32
    got = radius_search(_t(q), _t(s), _t([1, 1]), _t([2, 1]), 0.5, 10).numpy()
    # cloud 0: supports 0 (d=0.5, excluded) and 1 (d=0.25); cloud 1: support 2 at d=0.5, excluded
    assert got.tolist() == [[1], [3]]


def test_radius_search_across_clouds_never_mixes():
    rng = np.random.default_rng(3)
    a = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
    pts = np.concatenate([a, a + np.float32(0.01)])  # the clouds overlap in space
    got = radius_search(_t(pts), _t(pts), _t([50, 50]), _t([50, 50]), 0.8, 30).numpy()
    valid = got < 100
    assert np.all(got[:50][valid[:50]] < 50) and np.all(got[50:][valid[50:]] >= 50)
    assert np.array_equal(got, _naive_radius_search(pts, pts, [50, 50], [50, 50], 0.8, 30))


def test_bad_inputs_raise_typed_errors():
    p = torch.zeros((4, 3))
    with pytest.raises(ValueError):
        grid_subsample(p, torch.tensor([3]), 0.3)  # lengths do not add up
    with pytest.raises(TypeError):
        grid_subsample(p.double(), torch.tensor([4]), 0.3)
    with pytest.raises(ValueError):
        grid_subsample(p, torch.tensor([4]), 0.0)
    with pytest.raises(ValueError):
        radius_search(p, p, torch.tensor([4]), torch.tensor([4]), -1.0, 5)
    with pytest.raises(PyramidError):
        build_pyramid(torch.zeros((0, 3)), p)
    with pytest.raises(PyramidError):
        build_pyramid(p, p, 5, 0.3, 1.275, (1, 2, 3))


def test_small_pyramid_backends_agree():
    """A tiny pair through both back ends of the whole pyramid: identical arrays."""
    rng = np.random.default_rng(5)
    ref = _t(rng.uniform(-20, 20, (600, 3)).astype(np.float32))
    src = _t(rng.uniform(-20, 20, (500, 3)).astype(np.float32))
    a = build_pyramid(ref, src, backend="numpy")
    b = build_pyramid(ref, src, backend="torch")
    for name in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
        for x, y in zip(getattr(a, name), getattr(b, name)):
            assert torch.equal(x, y), name


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_far_from_origin_coordinates(backend):
    """Map-frame style coordinates (km offsets, coarse float32 ulps): still the exact canonical result."""
    rng = np.random.default_rng(7)
    ref = (rng.uniform(-5, 5, (400, 3)) + [3000.0, -2000.0, 50.0]).astype(np.float32)
    src = (rng.uniform(-5, 5, (300, 3)) + [3001.0, -2001.0, 50.0]).astype(np.float32)
    pts = np.concatenate([ref, src])
    lens = [400, 300]
    expected = _naive_radius_search(pts, pts, lens, lens, 1.275, 25)
    got = radius_search(_t(pts), _t(pts), _t(lens), _t(lens), 1.275, 25, backend=backend)
    assert np.array_equal(got.numpy(), expected)
    sub_np = grid_subsample(_t(pts), _t(lens), 0.6, backend="numpy")
    sub = grid_subsample(_t(pts), _t(lens), 0.6, backend=backend)
    assert torch.equal(sub[0], sub_np[0]) and torch.equal(sub[1], sub_np[1])


def test_kpconv_fast_path_torch_index_branch_equals_numpy_branch(monkeypatch):
    """The KPConv fast path finds its non-zero influences with numpy on CPU and with torch elsewhere (CUDA); both
    branches must give the same output bits (rows are never split across chunks, so the chunk size does not
    change a row's sum either) and the same gradients. Run here by disabling the numpy branch, on a sentinel-padded
    radius-search table of two stacked flat clouds."""
    import rdmnet_core.model.kpconv as kp
    import rdmnet_core.model.kpconv_neighbors as kpn

    rng = np.random.default_rng(10)
    pts = rng.uniform(-15, 15, (3000, 3)).astype(np.float32) * np.float32([1, 1, 0.1])
    p = _t(pts)
    nbr = radius_search(p, p, _t([1500, 1500]), _t([1500, 1500]), 1.9, 40)
    torch.manual_seed(2)
    conv = kp.KPConv(8, 6, 15, 1.9, 0.9)
    feats = torch.randn(3000, 8)

    def run():
        f = feats.clone().requires_grad_(True)
        conv.weights.grad = None
        out = conv(f, p, p, nbr)
        out.square().sum().backward()
        return out.detach(), f.grad, conv.weights.grad.clone()

    fast_numpy = run()
    monkeypatch.setattr(kpn, "_on_numpy", lambda x: False)
    monkeypatch.setattr(kpn, "_CHUNK_ELEMENTS", 1 << 12)  # many chunks on the torch branch too
    fast_torch = run()
    assert torch.equal(fast_numpy[0], fast_torch[0])
    for a, b in zip(fast_numpy[1:], fast_torch[1:]):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)

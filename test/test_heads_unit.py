"""Property tests of the RDMNet heads on synthetic data (no checkpoint): rotary attention geometry, NMS guarantees,
Sinkhorn marginals, LGR / RANSAC pose recovery under outliers, partition invariants, device-following."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rdmnet_core.model import roformer as roformer_mod
from rdmnet_core.model.lgr import LocalGlobalRegistration, apply_transform, weighted_procrustes
from rdmnet_core.model.matching import SuperPointMatching, SuperPointTargetGenerator, point_to_node_partition
from rdmnet_core.model.ransac import ransac_registration, ransac_transform
from rdmnet_core.model.roformer import RoFormer, rotate_pairs
from rdmnet_core.model.sinkhorn import LearnableLogOptimalTransport
from rdmnet_core.model.vote import VoteLayer, greedy_nms, nms_mask, radius_neighbors_dense


def _random_transform(rng: np.random.Generator, max_deg: float = 40.0, max_t: float = 5.0) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) / math.sqrt(3) * math.radians(max_deg)).as_matrix()
    t[:3, 3] = rng.uniform(-max_t, max_t, 3)
    return t


def _pose_error(est: np.ndarray, gt: np.ndarray):
    rel = np.linalg.inv(gt) @ est
    angle = math.degrees(np.linalg.norm(Rotation.from_matrix(rel[:3, :3]).as_rotvec()))
    return angle, float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))


# ---------------------------------------------------------------- RoFormer
def test_rotate_pairs_is_relative():
    """<R(a) q, R(b) k> = <q, R(b - a) k> per channel pair: rotary attention only sees angle differences."""
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(5, 8, generator=g, dtype=torch.float64), torch.randn(5, 8, generator=g, dtype=torch.float64)
    a = torch.rand(5, 4, generator=g, dtype=torch.float64).repeat_interleave(2, -1) * 6
    b = torch.rand(5, 4, generator=g, dtype=torch.float64).repeat_interleave(2, -1) * 6
    lhs = (rotate_pairs(q, a) * rotate_pairs(k, b)).sum(-1)
    rhs = (q * rotate_pairs(k, b - a)).sum(-1)
    torch.testing.assert_close(lhs, rhs)
    # and the rotation is a proper rotation of each pair (norm preserving)
    torch.testing.assert_close(rotate_pairs(q, a).norm(dim=-1), q.norm(dim=-1))


def test_roformer_fused_attention_equals_explicit():
    """The fused (flash) attention default and the official explicit form (exact=True) agree to float rounding."""
    torch.manual_seed(2)
    model = RoFormer(input_dim=24, hidden_dim=32, output_dim=16, num_heads=4, blocks=2).eval()
    gen = torch.Generator().manual_seed(5)
    args = (torch.randn(300, 3, generator=gen) * 10, torch.randn(257, 3, generator=gen) * 10,
            torch.randn(300, 24, generator=gen), torch.randn(257, 24, generator=gen))
    fused = _roformer_outputs(model, *args)
    for sub in model.modules():
        if isinstance(sub, roformer_mod.MultiHeadAttention):
            sub.exact = True
    explicit = _roformer_outputs(model, *args)
    for a, b in zip(fused, explicit):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def _roformer_outputs(model, ref_p, src_p, ref_f, src_f):
    with torch.no_grad():
        return model(ref_p, src_p, ref_f, src_f)


def test_roformer_translation_invariance_with_linear_angles(monkeypatch):
    """Why a *linear* angle map: the official angles are theta = 2*pi*sigmoid(W x + b). Rotary attention depends on
    theta_j - theta_i only; with theta linear in x that difference is W (x_j - x_i), so translating BOTH clouds by the
    same c leaves every self-attention score, hence the whole output, unchanged. The sigmoid breaks this (the
    difference then depends on absolute position), so the property is tested with the sigmoid replaced by the
    identity (theta = W x + b, same per-head split and x2 repetition), and the real model is checked to NOT be
    invariant, which shows that the positions are actually used. This fails if q/k were rotated with different
    channel pairings, if v were rotated, or if positions leaked into the cross-attention."""
    torch.manual_seed(0)
    model = RoFormer(input_dim=24, hidden_dim=32, output_dim=16, num_heads=4, blocks=2).double().eval()
    gen = torch.Generator().manual_seed(1)
    ref_p, src_p = torch.randn(30, 3, generator=gen, dtype=torch.float64) * 3, torch.randn(40, 3, generator=gen, dtype=torch.float64) * 3
    ref_f, src_f = torch.randn(30, 24, generator=gen, dtype=torch.float64), torch.randn(40, 24, generator=gen, dtype=torch.float64)
    shift = torch.tensor([7.0, -3.0, 1.5], dtype=torch.float64)

    real_a = _roformer_outputs(model, ref_p, src_p, ref_f, src_f)
    real_b = _roformer_outputs(model, ref_p + shift, src_p + shift, ref_f, src_f)
    assert (real_a[0] - real_b[0]).abs().max() > 1e-3  # the sigmoid map is position dependent

    def linear_angles(self, pos_emb):
        n = pos_emb.shape[0]
        return pos_emb.view(n, self.num_heads, self.head_dim // 2).transpose(0, 1).repeat_interleave(2, dim=-1)

    monkeypatch.setattr(roformer_mod.RotaryMultiHeadAttention, "angles", linear_angles)
    lin_a = _roformer_outputs(model, ref_p, src_p, ref_f, src_f)
    lin_b = _roformer_outputs(model, ref_p + shift, src_p + shift, ref_f, src_f)
    torch.testing.assert_close(lin_a[0], lin_b[0], atol=1e-9, rtol=0)
    torch.testing.assert_close(lin_a[1], lin_b[1], atol=1e-9, rtol=0)
    # Positions enter only the per-cloud self-attention, so even shifting ONE cloud is invariant ...
    lin_d = _roformer_outputs(model, ref_p + shift, src_p, ref_f, src_f)
    torch.testing.assert_close(lin_a[1], lin_d[1], atol=1e-9, rtol=0)
    # ... while a non-rigid change of the positions (scaling) must change the output.
    lin_c = _roformer_outputs(model, ref_p * 2, src_p, ref_f, src_f)
    assert (lin_a[0] - lin_c[0]).abs().max() > 1e-3


def test_roformer_state_dict_names_and_div_term():
    """Key layout of the official checkpoint, incl. the unused div_term buffer (1, 1, 1, head_dim) in self layers."""
    model = RoFormer(input_dim=512, hidden_dim=32, output_dim=64, num_heads=4, blocks=4)
    keys = model.state_dict().keys()
    assert "transformer.layers.0.attention.attention.pos_encoder.div_term" in keys
    assert "transformer.layers.1.attention.attention.pos_encoder.div_term" not in keys  # cross layer
    div = model.state_dict()["transformer.layers.6.attention.attention.pos_encoder.div_term"]
    torch.testing.assert_close(div, torch.tensor([[[[1, 1, 0.1, 0.1, 0.01, 0.01, 0.001, 0.001]]]]))
    assert len(keys) == 4 + 8 * 16 + 4 * 1 + 2  # embedding, in_proj, 8 layers x 16 params, 4 buffers, out_proj
    with pytest.raises(ValueError):
        RoFormer(8, 32, 8, 4, blocks=["self", "bogus"])


# ---------------------------------------------------------------- NMS
def _sequential_greedy(neighbors: np.ndarray) -> np.ndarray:
    kept = np.zeros(neighbors.shape[0] + 1, dtype=bool)  # + sentinel slot, never kept
    for i in range(neighbors.shape[0]):
        kept[i] = not kept[neighbors[i]].any()
    return kept[:-1]


@pytest.mark.parametrize("limit", [80, 3])
def test_radius_neighbors_match_kdtree(limit):
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 20, (500, 3)).astype(np.float32)
    lengths = torch.tensor([230, 270])
    nb = radius_neighbors_dense(torch.from_numpy(pts), lengths, 2.4, limit).numpy()
    for lo, hi in ((0, 230), (230, 500)):
        tree = cKDTree(pts[lo:hi].astype(np.float64))
        for i in range(lo, hi, 37):
            d, j = tree.query(pts[i].astype(np.float64), k=min(limit, hi - lo), distance_upper_bound=2.4)
            expect = set((j[np.isfinite(d)] + lo).tolist())
            got = set(nb[i][nb[i] < 500].tolist())
            assert got == expect
            assert got <= set(range(lo, hi))  # never crosses clouds


def test_nms_keeps_no_two_nodes_within_radius_and_is_maximal():
    rng = np.random.default_rng(4)
    pts = torch.from_numpy(rng.uniform(0, 30, (700, 3)).astype(np.float32))
    lengths = torch.tensor([300, 400])
    keep = nms_mask(pts, lengths, 2.4, 1000).numpy()
    assert 0 < keep.sum() < 700
    p = pts.numpy().astype(np.float64)
    for lo, hi in ((0, 300), (300, 700)):
        k = np.flatnonzero(keep[lo:hi]) + lo
        d = np.linalg.norm(p[k][:, None] - p[k][None], axis=-1) + np.eye(len(k)) * 1e9
        assert d.min() >= 2.4 - 1e-5  # no two kept nodes of one cloud within the radius
        # maximal: every dropped node has an earlier kept node within the radius
        for i in np.flatnonzero(~keep[lo:hi]) + lo:
            earlier_kept = k[k < i]
            assert (np.linalg.norm(p[earlier_kept] - p[i], axis=1) < 2.4).any()


def test_greedy_nms_equals_sequential_on_truncated_rows():
    """Truncation to the neighbour limit makes the relation asymmetric; the round-based solver must still equal
    the sequential greedy loop exactly."""
    rng = np.random.default_rng(5)
    for limit in (2, 4, 80):
        pts = torch.from_numpy(rng.uniform(0, 10, (400, 3)).astype(np.float32))
        nb = radius_neighbors_dense(pts, torch.tensor([150, 250]), 2.0, limit)
        np.testing.assert_array_equal(greedy_nms(nb).numpy(), _sequential_greedy(nb.numpy()))
    assert greedy_nms(torch.zeros((0, 1), dtype=torch.long)).shape == (0,)


def test_vote_layer_clamps_offsets():
    torch.manual_seed(0)
    vote = VoteLayer(16, [32, 16], [3.0, 3.0, 3.0])
    with torch.no_grad():
        vote.ctr_reg.bias[:3] = torch.tensor([100.0, -100.0, 0.0])
        pts = torch.zeros(10, 3)
        voted, feats, raw = vote(pts, torch.randn(10, 16))
    assert torch.all(voted[:, 0] == 3.0) and torch.all(voted[:, 1] == -3.0)
    assert feats.shape == (10, 16) and raw.shape == (10, 19)
    with pytest.raises(ValueError):
        VoteLayer(16, [8], [3.0, 3.0])


# ---------------------------------------------------------------- partition / coarse matching
def test_point_to_node_partition_invariants():
    rng = np.random.default_rng(6)
    pts = torch.from_numpy(rng.uniform(0, 10, (2000, 3)).astype(np.float32))
    nodes = torch.from_numpy(rng.uniform(0, 10, (40, 3)).astype(np.float32))
    nodes[-1] = 1e3  # far node: owns nothing
    p2n, masks, knn, knn_masks = point_to_node_partition(pts, nodes, 32)
    d = torch.cdist(pts.double(), nodes.double())
    assert torch.equal(p2n, d.argmin(1))
    assert not masks[-1] and masks[:-1].all()
    assert torch.equal(knn_masks, knn < 2000)
    for m in range(40):
        own = torch.nonzero(p2n == m).view(-1)
        sel = knn[m][knn_masks[m]]
        assert sel.numel() == min(32, own.numel())
        assert set(sel.tolist()) <= set(own.tolist())
        dist = d[sel, m]
        assert torch.all(dist[1:] >= dist[:-1])  # ascending
        if own.numel() > 32:  # the nearest ones are kept
            assert dist.max() <= d[own, m].sort().values[31] + 1e-6
    # tiny cloud: fewer points than the patch width -> padded with the sentinel
    _, _, knn_small, m_small = point_to_node_partition(pts[:5], nodes[:2], 32)
    assert knn_small.shape == (2, 32) and int(m_small.sum()) == 5 and torch.all(knn_small[~m_small] == 5)


def test_point_to_node_partition_blocks_do_not_change_results():
    """Bounded memory: tiny blocks (many partial ones) give bitwise the same partition as one dense block."""
    rng = np.random.default_rng(9)
    pts = torch.from_numpy(rng.uniform(-40, 40, (3001, 3)).astype(np.float32))
    nodes = torch.from_numpy(rng.uniform(-40, 40, (77, 3)).astype(np.float32))
    dense = point_to_node_partition(pts, nodes, 64, chunk_elements=10 ** 9)
    blocked = point_to_node_partition(pts, nodes, 64, chunk_elements=5000)
    for a, b in zip(dense, blocked):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dual", [True, False])
def test_superpoint_matching_blocks_equal_one_block(dual):
    """Bounded memory: blocked row/column sums and per-block top-k candidates give the one-block result (the same
    pairs in the same order; scores to float32 rounding: BLAS may round a row block's products differently)."""
    g = torch.Generator().manual_seed(3)
    ref = torch.nn.functional.normalize(torch.randn(203, 32, generator=g), dim=1)
    src = torch.nn.functional.normalize(torch.randn(157, 32, generator=g), dim=1)
    rm, sm = torch.rand(203, generator=g) > 0.1, torch.rand(157, generator=g) > 0.1
    one = SuperPointMatching(300, dual, chunk_elements=10 ** 9)(ref, src, rm, sm)
    blocked = SuperPointMatching(300, dual, chunk_elements=700)(ref, src, rm, sm)
    assert torch.equal(one[0], blocked[0]) and torch.equal(one[1], blocked[1])
    torch.testing.assert_close(blocked[2], one[2], rtol=1e-6, atol=0)
    assert rm[one[0]].all() and sm[one[1]].all()
    none = SuperPointMatching(5, dual)(ref, src, torch.zeros(203, dtype=torch.bool), sm)
    assert all(x.numel() == 0 for x in none)


def test_superpoint_matching_finds_identical_features():
    g = torch.Generator().manual_seed(7)
    f = torch.nn.functional.normalize(torch.randn(30, 16, generator=g), dim=1)
    perm = torch.randperm(30, generator=g)
    masks = torch.ones(30, dtype=torch.bool)
    masks[perm[0]] = False  # a src node without points must never be matched
    ref_idx, src_idx, scores = SuperPointMatching(29, True)(f, f[perm], torch.ones(30, dtype=torch.bool), masks)
    assert torch.all(scores[:-1] >= scores[1:])
    assert torch.equal(perm[src_idx], ref_idx)  # every match is the true one
    assert perm[0].item() not in src_idx.tolist()


def test_superpoint_target_generator_filters_and_samples():
    idx = torch.stack([torch.arange(300), torch.arange(300) + 1], 1)
    ov = torch.linspace(0, 1, 300)
    gen = SuperPointTargetGenerator(128, 0.1)
    r, s, o = gen(idx, ov, torch.Generator().manual_seed(0))
    assert r.shape == (128,) and torch.all(o > 0.1) and torch.equal(s, r + 1)
    assert len(set(r.tolist())) == 128  # without replacement
    r2, _, _ = gen(idx, ov, torch.Generator().manual_seed(0))
    assert torch.equal(r, r2)
    r3, _, o3 = SuperPointTargetGenerator(1000, 0.5)(idx, ov)  # fewer than num_targets: all of them, in order
    assert torch.equal(o3, ov[ov > 0.5]) and torch.equal(r3, torch.arange(300)[ov > 0.5])


# ---------------------------------------------------------------- Sinkhorn
def test_sinkhorn_marginals():
    g = torch.Generator().manual_seed(8)
    b, m, n = 3, 20, 25
    scores = torch.randn(b, m, n, generator=g, dtype=torch.float64)  # the scale of feats.feats/sqrt(d)
    row_masks = torch.rand(b, m, generator=g) > 0.3
    col_masks = torch.rand(b, n, generator=g) > 0.3
    ot = LearnableLogOptimalTransport(100).double()
    with torch.no_grad():
        out = ot(scores, row_masks, col_masks)
    assert out.shape == (b, m + 1, n + 1)
    for i in range(b):
        mv, nv = int(row_masks[i].sum()), int(col_masks[i].sum())
        plan = torch.exp(out[i]) / (mv + nv)  # output = log plan + log(M' + N')
        rows, cols = plan.sum(1), plan.sum(0)
        torch.testing.assert_close(rows[:m][row_masks[i]], torch.full((mv,), 1.0 / (mv + nv), dtype=torch.float64), atol=1e-6, rtol=1e-4)
        torch.testing.assert_close(rows[m], torch.tensor(nv / (mv + nv), dtype=torch.float64), atol=1e-6, rtol=1e-4)
        torch.testing.assert_close(cols[:n][col_masks[i]], torch.full((nv,), 1.0 / (mv + nv), dtype=torch.float64), atol=1e-9, rtol=1e-7)
        torch.testing.assert_close(cols[n], torch.tensor(mv / (mv + nv), dtype=torch.float64), atol=1e-9, rtol=1e-7)
        assert torch.all(out[i, :m][~row_masks[i]] < -1e11) and torch.all(out[i, :, :n][:, ~col_masks[i]] < -1e11)


def test_sinkhorn_cropped_equals_full_on_prefix_masks():
    """Patches from point_to_node_partition have valid-prefix masks: the bucketed/cropped solve must agree with the
    full-size one on valid entries and give exactly -1e12 on masked ones."""
    g = torch.Generator().manual_seed(12)
    b, k = 12, 64
    scores = torch.randn(b, k, k, generator=g)
    counts_r = torch.randint(1, k + 1, (b,), generator=g)
    counts_c = torch.randint(1, k + 1, (b,), generator=g)
    counts_r[:4] = torch.randint(1, 12, (4,), generator=g)  # buckets 16/32/64, incl. tiny patches
    rm = torch.arange(k) < counts_r[:, None]
    cm = torch.arange(k) < counts_c[:, None]
    with torch.no_grad():
        full = LearnableLogOptimalTransport(100, crop=False)(scores, rm, cm)
        crop = LearnableLogOptimalTransport(100, crop=True)(scores, rm, cm)
    valid = full > -1e6
    assert torch.equal(valid, crop > -1e6)
    torch.testing.assert_close(crop[valid], full[valid], atol=1e-4, rtol=1e-5)
    assert torch.all(crop[~valid] == -1e12)


def test_sinkhorn_exp_domain_equals_log_domain():
    """The exp-domain default runs the same iterates as the official log-domain loop: equal on valid entries, -1e12
    on masked ones, for cropped and full-size solves, arbitrary (non-prefix) masks and large score ranges (scores
    up to +-60: plan entries far below float32's e^-87 must not corrupt the scalings); gradients stay finite."""
    g = torch.Generator().manual_seed(21)
    b, m, n = 6, 40, 33
    scores = torch.randn(b, m, n, generator=g, dtype=torch.float64) * 20.0
    rm = torch.rand(b, m, generator=g) > 0.3
    cm = torch.rand(b, n, generator=g) > 0.3
    for crop in (False, True):
        exact = LearnableLogOptimalTransport(100, crop=crop, method="log").double()
        fast = LearnableLogOptimalTransport(100, crop=crop, method="exp", absorb_every=7).double()
        with torch.no_grad():
            e, f = exact(scores, rm, cm), fast(scores, rm, cm)
        valid = e > -1e6
        assert torch.equal(valid, f > -1e6)
        torch.testing.assert_close(f[valid], e[valid], atol=1e-8, rtol=1e-8)
        assert torch.all(f[~valid] < -1e11)
    s = scores.float().requires_grad_(True)
    LearnableLogOptimalTransport(20)(s, rm, cm)[:, :m, :n].masked_fill(~(rm[:, :, None] & cm[:, None, :]), 0).sum().backward()
    assert torch.isfinite(s.grad).all() and s.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        LearnableLogOptimalTransport(10, method="fast")


# ---------------------------------------------------------------- LGR and RANSAC pose recovery
def _synthetic_patches(rng, gt, num_patches=24, k=32, noise=0.02):
    """Patch pairs around random centres; even patches are true pairs, odd patches pair unrelated places (wrong
    coarse matches), so half the fine correspondences are outliers. Log scores favour the diagonal of each pair
    (own index), dustbin scores are low; a few points per patch are padding."""
    ref_pts = np.zeros((num_patches, k, 3))
    src_pts = np.zeros((num_patches, k, 3))
    for p in range(num_patches):
        centre = rng.uniform(-30, 30, 3)
        src = centre + rng.normal(0, 1.5, (k, 3))
        src_pts[p] = src
        if p % 2 == 0:
            ref_pts[p] = src @ gt[:3, :3].T + gt[:3, 3] + rng.normal(0, noise, (k, 3))
        else:
            ref_pts[p] = rng.uniform(-30, 30, 3) + rng.normal(0, 1.5, (k, 3))
    masks = np.ones((num_patches, k), dtype=bool)
    masks[:, -3:] = False
    log_scores = np.full((num_patches, k + 1, k + 1), -8.0)
    idx = np.arange(k)
    log_scores[:, idx, idx] = -0.1 + rng.normal(0, 0.01, (num_patches, k))
    log_scores[:, -1, :] = log_scores[:, :, -1] = -5.0
    return (torch.tensor(ref_pts, dtype=torch.float32), torch.tensor(src_pts, dtype=torch.float32),
            torch.from_numpy(masks), torch.from_numpy(masks.copy()), torch.tensor(log_scores, dtype=torch.float32))


def test_lgr_recovers_transform_with_half_outliers():
    rng = np.random.default_rng(9)
    gt = _random_transform(rng)
    ref_pts, src_pts, ref_m, src_m, log_scores = _synthetic_patches(rng, gt)
    lgr = LocalGlobalRegistration(topk=1, acceptance_radius=0.6, mutual=False, confidence_threshold=0.0,
                                  use_dustbin=True, correspondence_threshold=3, num_refinement_steps=5)
    ref_c, src_c, scores, est = lgr(ref_pts, src_pts, ref_m, src_m, log_scores, torch.ones(24))
    assert ref_c.shape[0] == 24 * 29  # the diagonal of every valid point, nothing from padding or dustbins
    truth = np.linalg.norm(ref_c.numpy() - (src_c.numpy() @ gt[:3, :3].T + gt[:3, 3]), axis=1) < 0.2
    assert 0.45 < truth.mean() < 0.55  # really half outliers
    ang, trans = _pose_error(est.double().numpy(), gt)
    assert ang < 0.05 and trans < 0.02, (ang, trans)
    # A dustbin that beats every match kills every correspondence; the pose is then the identity, not NaN.
    log_scores[:, :, -1] = 0.0
    log_scores[:, -1, :] = 0.0
    ref_c, _, _, est = lgr(ref_pts, src_pts, ref_m, src_m, log_scores, torch.ones(24))
    assert ref_c.shape[0] == 0 and torch.equal(est, torch.eye(4))


def test_coarse_to_fine_lgr_keeps_the_hypothesis_of_many_coarse_correspondences():
    """60 right correspondences with 0.5 m noise per axis (the quantisation of coarse voxels) against 28 that fit a
    wrong pose tightly: at the official 0.6 m radius the wrong patch has more inliers (about 18 against 28); chosen
    at 0.9 m (about 38 against 28) and then refined at 0.6 m the right pose wins. Without selection settings the
    module is the official LGR."""
    rng = np.random.default_rng(4)
    gt = _random_transform(rng)
    wrong = gt.copy()
    wrong[:3, 3] += [3.0, -2.0, 0.0]
    src = rng.uniform(-15, 15, (88, 3))
    ref = np.empty_like(src)
    ref[:60] = src[:60] @ gt[:3, :3].T + gt[:3, 3] + rng.normal(0, 0.5, (60, 3))
    ref[60:] = src[60:] @ wrong[:3, :3].T + wrong[:3, 3] + rng.normal(0, 0.02, (28, 3))
    args = [torch.tensor(ref, dtype=torch.float32), torch.tensor(src, dtype=torch.float32), torch.ones(88),
            torch.tensor([0] * 60 + [1] * 28)]
    kw = dict(topk=1, acceptance_radius=0.6, mutual=False, confidence_threshold=0.0, use_dustbin=True,
              correspondence_threshold=3, num_refinement_steps=5)
    official = LocalGlobalRegistration(**kw).local_to_global(*args).double().numpy()
    assert _pose_error(official, wrong)[1] < 0.05  # the tight wrong patch
    c2f = LocalGlobalRegistration(**kw, selection_radius=0.9, selection_steps=2).local_to_global(*args)
    ang, trans = _pose_error(c2f.double().numpy(), gt)
    assert trans < 0.6 and ang < 2.0, (ang, trans)  # the right basin (the wrong pose is 3.6 m away), as noisy
    assert _pose_error(c2f.double().numpy(), wrong)[1] > 3.0  # as its 0.5 m correspondences allow
    same = LocalGlobalRegistration(**kw, selection_radius=None, selection_steps=0).local_to_global(*args)
    assert torch.equal(same, torch.as_tensor(official, dtype=same.dtype))


def _planar_patches(gt: np.ndarray):
    """Six 8 x 8 patches (0.45 m grid) on the road, a side wall and a wall ahead, in the ref frame, and their source
    points matched with an in-plane offset per plane (a sensor-fixed sampling pattern: 25 cm short of the motion on
    road and side wall, 10 cm sideways on the wall ahead): every residual lies in its plane."""
    u, v = np.meshgrid(np.arange(8) * 0.45, np.arange(8) * 0.45)
    u, v = u.ravel(), v.ravel()
    planes = [  # (points of a patch, in-plane offset)
        (np.stack([4 + u, -2 + v, np.full(64, -1.7)], 1), [-0.25, 0.05, 0.0]),
        (np.stack([12 + u, 1 + v, np.full(64, -1.7)], 1), [-0.25, 0.05, 0.0]),
        (np.stack([3 + u, np.full(64, 6.0), -1.5 + v], 1), [-0.25, 0.0, 0.03]),
        (np.stack([15 + u, np.full(64, 6.0), -1.5 + v], 1), [-0.25, 0.0, 0.03]),
        (np.stack([np.full(64, 25.0), -4 + u, -1.5 + v], 1), [0.0, 0.1, -0.05]),
        (np.stack([np.full(64, 25.0), 3 + u, -1.5 + v], 1), [0.0, 0.1, -0.05]),
    ]
    ref = np.stack([pts for pts, _ in planes])
    inv = np.linalg.inv(gt)
    src = np.stack([(pts + off) @ inv[:3, :3].T + inv[:3, 3] for pts, off in planes])
    return torch.tensor(ref, dtype=torch.float32), torch.tensor(src, dtype=torch.float32)


def test_plane_to_plane_solve_removes_the_in_plane_pull_of_matched_sampling_patterns():
    """Correspondences that are right along every plane normal but 25 cm short of the motion within the planes (what
    rings on the road and azimuth steps on walls do to point matches): the LGR's Procrustes answer inherits the
    shortfall; the plane-to-plane steps over the same correspondences recover the motion to the millimetre (the
    in-plane terms keep 1/1000 of the normal weight: 0.25 m x 1e-3). plane_steps 0 is the official LGR, unchanged."""
    gt = Rotation.from_euler("z", 3.0, degrees=True).as_matrix()
    gt = np.block([[gt, np.array([[1.2], [-0.3], [0.05]])], [np.zeros((1, 3)), np.ones((1, 1))]])
    ref, src = _planar_patches(gt)
    b, k = ref.shape[:2]
    log_scores = torch.full((b, k + 1, k + 1), -20.0)
    log_scores[:, torch.arange(k), torch.arange(k)] = 0.0  # point i of a patch matches point i
    masks = torch.ones(b, k, dtype=torch.bool)
    kw = dict(topk=1, acceptance_radius=0.6, mutual=False, confidence_threshold=0.0, use_dustbin=True,
              correspondence_threshold=3, num_refinement_steps=5, selection_radius=0.9, selection_steps=2)
    official = LocalGlobalRegistration(**kw)(ref, src, masks, masks, log_scores)[3].double().numpy()
    assert _pose_error(official, gt)[1] > 0.1  # the Procrustes answer is short
    plane = LocalGlobalRegistration(**kw, plane_steps=6)(ref, src, masks, masks, log_scores)[3].double().numpy()
    ang, trans = _pose_error(plane, gt)
    assert trans < 0.005 and ang < 0.05, (ang, trans)
    off = LocalGlobalRegistration(**kw, plane_steps=0)(ref, src, masks, masks, log_scores)[3].double().numpy()
    assert np.array_equal(off, official)


def test_plane_to_plane_solve_keeps_the_input_pose_without_enough_inliers():
    """Five correspondences (fewer than the 6 a pose needs) or none within the acceptance radius: the LGR pose comes
    back unchanged; a point with fewer than 3 valid patch neighbours gets a point-to-point (identity) covariance."""
    gt = np.eye(4)
    gt[:3, 3] = [1.0, 0.0, 0.0]
    ref, src = _planar_patches(gt)
    lgr = LocalGlobalRegistration(topk=1, acceptance_radius=0.6, plane_steps=6)
    idx = torch.arange(5)
    cov = lgr.plane_covariances(ref, torch.ones(6, 64, dtype=torch.bool), torch.zeros(5, dtype=torch.long), idx)
    start = torch.eye(4)
    start[:3, 3] = torch.tensor([0.9, 0.1, 0.0])
    kept = lgr.plane_to_plane(ref[0, :5], src[0, :5], torch.ones(5), start, cov, cov)
    assert torch.equal(kept, start)
    far = start.clone()
    far[:3, 3] += 5.0  # nothing within 0.6 m
    cov64 = lgr.plane_covariances(ref, torch.ones(6, 64, dtype=torch.bool), torch.zeros(64, dtype=torch.long),
                                  torch.arange(64))
    assert torch.equal(lgr.plane_to_plane(ref[0], src[0], torch.ones(64), far, cov64, cov64), far)
    sparse = torch.zeros(6, 64, dtype=torch.bool)
    sparse[0, :2] = True  # two valid points in patch 0
    one = lgr.plane_covariances(ref, sparse, torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long))
    torch.testing.assert_close(one[0], torch.eye(3, dtype=one.dtype))
    normal = torch.linalg.eigh(cov64[10])[1][:, 0]  # road patch: the flat axis is z
    assert abs(float(normal[2])) > 0.999


def test_weighted_procrustes_exact_and_reflection_safe():
    rng = np.random.default_rng(10)
    gt = _random_transform(rng, 170.0)
    src = torch.tensor(rng.normal(size=(50, 3)))
    ref = apply_transform(src, torch.tensor(gt))
    est = weighted_procrustes(src, ref, torch.rand(50, dtype=torch.float64) + 0.1)
    # eps = 1e-5 in the weight normalisation (official) shrinks the centroids by ~1e-5: translation ~1e-6 off.
    torch.testing.assert_close(est[:3, :3], torch.tensor(gt[:3, :3]), atol=1e-9, rtol=0)
    torch.testing.assert_close(est[:3, 3], torch.tensor(gt[:3, 3]), atol=1e-5, rtol=0)
    assert torch.det(est[:3, :3]) > 0


def test_ransac_recovers_transform_with_half_outliers():
    rng = np.random.default_rng(11)
    gt = _random_transform(rng)
    n = 600
    src = rng.uniform(-25, 25, (n, 3))
    ref = src @ gt[:3, :3].T + gt[:3, 3] + rng.normal(0, 0.03, (n, 3))
    outliers = rng.random(n) < 0.5
    ref[outliers] = rng.uniform(-25, 25, (int(outliers.sum()), 3))
    res = ransac_registration(ref, src, distance_threshold=0.3, seed=0)
    assert res.success
    ang, trans = _pose_error(res.transform, gt)
    assert ang < 0.1 and trans < 0.05, (ang, trans)
    assert np.array_equal(res.inlier_mask[~outliers], np.ones((~outliers).sum(), bool)) or \
        res.inlier_mask[~outliers].mean() > 0.99
    assert res.inlier_mask[outliers].mean() < 0.01
    assert res.num_iterations < 50000  # the confidence bound stopped it early
    # seeded -> reproducible
    np.testing.assert_array_equal(ransac_transform(ref, src, seed=0), res.transform)


def test_ransac_degenerate_and_bad_input():
    res = ransac_registration(np.zeros((3, 3)), np.zeros((3, 3)))
    assert not res.success and np.array_equal(res.transform, np.eye(4))
    with pytest.raises(ValueError):
        ransac_registration(np.zeros((5, 3)), np.zeros((4, 3)))
    bad = np.zeros((10, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError):
        ransac_registration(bad, np.zeros((10, 3)))


# ---------------------------------------------------------------- no hard-coded device
def test_modules_follow_input_device_meta():
    """Run the data-independent modules on the 'meta' device: any tensor created on a fixed device (e.g. CPU or
    a hard-coded .cuda()) would fail to combine with meta tensors."""
    meta = torch.device("meta")
    rof = RoFormer(16, 32, 8, 4, 1).to(meta)
    r, s = rof(torch.empty(7, 3, device=meta), torch.empty(9, 3, device=meta),
               torch.empty(7, 16, device=meta), torch.empty(9, 16, device=meta))
    assert r.device == meta and r.shape == (7, 8) and s.shape == (9, 8)
    vote = VoteLayer(8, [16, 8], [3, 3, 3]).to(meta)
    vp, vf, raw = vote(torch.empty(5, 3, device=meta), torch.empty(5, 8, device=meta))
    assert vp.device == meta and vf.shape == (5, 8)
    ot = LearnableLogOptimalTransport(3).to(meta)
    out = ot(torch.empty(2, 4, 5, device=meta), torch.ones(2, 4, dtype=torch.bool, device=meta),
             torch.ones(2, 5, dtype=torch.bool, device=meta))
    assert out.device == meta and out.shape == (2, 5, 6)

"""End to end against the official code: the golden reduced checkpoint (loaded with no config), raw ``points_s1`` in
(``voxelize=False``), every golden intermediate and the final transform out.

Tolerances (float32 re-implementation, same inputs, same thread count as the golden run):
  * index / bool arrays: exact. Coarse pairs: the same set, in the same order except inside near ties (consecutive
    golden scores within 1e-6 relative: pair A has an exact float32 tie and several such gaps; a 1e-7 relative
    float difference legitimately swaps them);
  * continuous arrays: |a - g| <= 1e-4 * |g| + 1e-5 * max|g| (1e-4 relative; the absolute floor, 1e-5 of the
    array's range, only covers entries near zero);
  * Sinkhorn log-scores on unmasked entries only (masked ones are -1e12 by construction);
  * estimated transform: pair B (well-conditioned inlier set) rotation within 1e-4 rad, translation within 1 mm
    (measured on AVX2 / portable kernels: every entry within 9.5e-5 of the official); pairs A and C (degenerate
    inlier sets, golden_utils.DEGENERATE_PAIRS): the official inliers are inliers of ours and mapped within 1 mm.
The run uses the official operation order (`set_exact_arithmetic`). Measured spread against the golden run across
kernel settings (AMD EPYC without AVX-512: default = ATEN_CPU_CAPABILITY=avx2 = MKL_ENABLE_INSTRUCTIONS=AVX2, and
ATEN_CPU_CAPABILITY=default): every continuous array within 0.18 of the bound above (the worst: n2n logits), i.e.
a margin of >= 5x; every discrete decision equal (pair A: coarse pairs swapped only inside near ties). It is
bit-identical to the golden run only on the golden machine's kernels: test_exact_arithmetic_is_bit_identical runs
with RDMNET_GOLDEN_BITWISE=1 only.
"""
import numpy as np
import pytest
import torch

from golden_utils import (DEGENERATE_PAIRS, PAIRS, determined_part_error, load_golden, requires_golden_kernels,
                          stacked_head_rows)

import rdmnet_core.model.backbone  # noqa: E402,F401  (a broken install fails, never skips)
from rdmnet_core import Registrar  # noqa: E402
from rdmnet_core.geometry import rotation_angle  # noqa: E402
from rdmnet_core.model.kpconv import set_exact_arithmetic  # noqa: E402

RTOL = 1e-4
ATOL_OF_RANGE = 1e-5
NEAR_TIE = 1e-6


def assert_close(name, actual, golden, rtol=RTOL):
    a = actual.detach().cpu().numpy() if isinstance(actual, torch.Tensor) else np.asarray(actual)
    g = np.asarray(golden)
    assert a.shape == g.shape, f"{name}: shape {a.shape} != golden {g.shape}"
    scale = float(np.abs(g).max()) if g.size else 0.0
    err = np.abs(a.astype(np.float64) - g.astype(np.float64))
    bound = rtol * np.abs(g) + ATOL_OF_RANGE * scale
    bad = err > bound
    assert not bad.any(), (f"{name}: {bad.sum()} of {bad.size} entries outside tolerance; max abs err "
                           f"{err.max():.3g}, max |golden| {scale:.3g}")


def assert_equal(name, actual, golden):
    a = actual.detach().cpu().numpy() if isinstance(actual, torch.Tensor) else np.asarray(actual)
    g = np.asarray(golden)
    assert a.shape == g.shape, f"{name}: shape {a.shape} != golden {g.shape}"
    bad = np.flatnonzero(a.reshape(-1) != g.reshape(-1))
    assert bad.size == 0, f"{name}: {bad.size} entries differ, first flat indices {bad[:10].tolist()}"


def assert_patches_equal(side, out, g):
    """Patch membership exactly; order (ascending distance to the superpoint) exactly except between points whose
    squared distances to it are equal within the float32 noise of the official distance formula (the superpoints
    are ~1 ulp away from the official ones, which reshuffles that noise)."""
    name = f"p2n_{side}_node_knn_indices"
    a, gi = out[name].numpy(), np.asarray(g[name])
    assert a.shape == gi.shape, name
    assert_equal(f"{name} (membership)", np.sort(a, 1), np.sort(gi, 1))
    rows, cols = np.nonzero(a != gi)
    if rows.size:
        n2 = out[f"p2n_{side}_point_to_node"].shape[0]
        pts = np.concatenate([np.asarray(g["points_s2"])[:int(g["lengths_s2"][0])] if side == "ref"
                              else np.asarray(g["points_s2"])[int(g["lengths_s2"][0]):], np.zeros((1, 3))])
        assert pts.shape[0] == n2 + 1
        nodes = np.asarray(g[f"superpoints_{side}"], np.float64)
        d_ours = ((pts[a[rows, cols]] - nodes[rows]) ** 2).sum(1)
        d_gold = ((pts[gi[rows, cols]] - nodes[rows]) ** 2).sum(1)
        # Float32 noise of the official x^2 - 2xy + y^2 distance: a few ulps of |x|^2 + |y|^2 (1e-3 m^2 at 60 m).
        noise = 8 * np.finfo(np.float32).eps * ((nodes[rows] ** 2).sum(1) + (pts[gi[rows, cols]] ** 2).sum(1))
        bad = np.abs(d_ours - d_gold) > noise
        assert not bad.any(), (f"{name}: {bad.sum()} entries out of order by more than the float32 noise of the "
                               f"distance formula (up to {np.abs(d_ours - d_gold).max():.3g} m^2)")


@pytest.fixture(scope="module")
def registrar(golden_dir, test_device):
    """The network in the official operation order (`set_exact_arithmetic`): the fast defaults are within float32
    rounding of it (test_backbone_golden, test_heads_golden); on the golden machine's kernels the official order
    also reproduces the degenerate A/C transforms, which are rounding noise of the official run.

    Exception, for time: the Sinkhorn layer keeps its bucketed crop (official log-domain iteration on the cropped
    patches). Cropping only re-orders the sums over padded zeros (valid log scores within ~1e-7, fine scores within
    1e-6) and leaves every decision and the A/C transforms bit-identical (measured), while the full 129x129 loop
    costs 4-6x the Sinkhorn time (~20 s per pair on the loaded CI box). test_heads_golden's
    test_sinkhorn_full_size_path checks the uncropped exact loop bit for bit."""
    reg = Registrar.from_checkpoint(golden_dir / "rdmnet_reduced_seed0.pth.tar", device=test_device)
    set_exact_arithmetic(reg.model, True)
    reg.model.optimal_transport.crop = True
    return reg


@pytest.fixture(scope="module")
def runs(golden_dir, registrar):
    """One end-to-end run per golden pair, at the golden run's thread count (2)."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        out = {}
        for pair in PAIRS:
            g = load_golden(golden_dir, pair)
            pts = np.array(g["points_s1"])
            n_ref = int(g["lengths_s1"][0])
            result, outputs = registrar.register_with_outputs(pts[n_ref:], pts[:n_ref], voxelize=False)
            outputs = {k: v.detach().cpu() if torch.is_tensor(v) else v for k, v in outputs.items()}  # CUDA runs
            out[pair] = (g, result, outputs)
        return out
    finally:
        torch.set_num_threads(before)


# The official LGR result of pairs A and C rests on a degenerate inlier set (golden_utils.DEGENERATE_PAIRS): its
# rotation is float32 rounding noise, so only pair B's transform is compared directly; for A and C the test below
# checks what their inlier sets determine (it runs for B too).


@pytest.mark.parametrize("pair", [p for p in PAIRS if p not in DEGENERATE_PAIRS])
def test_final_transform_matches_official(runs, pair):
    g, result, _ = runs[pair]
    T_gold = np.asarray(g["estimated_transform"], dtype=np.float64)
    T = result.transform
    assert T.dtype == np.float64 and T.shape == (4, 4)
    rot_err = rotation_angle(T[:3, :3].T @ T_gold[:3, :3])
    trans_err = np.linalg.norm(T[:3, 3] - T_gold[:3, 3])
    assert rot_err < 1e-4, f"rotation differs by {rot_err:.3g} rad"
    assert trans_err < 1e-3, f"translation differs by {trans_err * 1e3:.3g} mm"
    assert set(result.timings) >= {"pyramid", "encoder", "lgr", "total"}


@pytest.mark.parametrize("pair", list(PAIRS))
def test_final_transform_on_determined_part(runs, pair):
    """Where the official inlier set determines the transform, ours agrees: the official inliers are inliers of our
    transform too, and our transform maps their source points onto the official images within 1 mm."""
    g, result, _ = runs[pair]
    err, all_inliers, n = determined_part_error(g, result.transform)
    assert n >= 3
    assert err < 1e-3, f"{err * 1e3:.3g} mm"
    assert all_inliers
    assert result.num_inliers == n


@pytest.mark.parametrize("pair", list(PAIRS))
def test_network_intermediates_match_official(runs, pair):
    g, result, out = runs[pair]
    lengths5 = np.asarray(g["lengths_s5"])
    # Encoder: full stage 5, head rows and checksums of stages 1-4.
    assert_close("enc_feats_s5", out["enc_feats_s5"], g["enc_feats_s5"])
    for s in range(1, 5):
        f = out[f"enc_feats_s{s}"].numpy()
        ref_rows, src_rows = stacked_head_rows(f, np.asarray(g[f"lengths_s{s}"]))
        assert_close(f"enc_feats_s{s}_ref_first32", ref_rows, g[f"enc_feats_s{s}_ref_first32"])
        assert_close(f"enc_feats_s{s}_src_first32", src_rows, g[f"enc_feats_s{s}_src_first32"])
        sums = np.array([f.astype(np.float64).sum(), np.abs(f.astype(np.float64)).sum()])
        np.testing.assert_allclose(sums[1], g[f"enc_feats_s{s}_sum"][1], rtol=RTOL)
    for name in ("roformer1_ref_feats", "roformer1_src_feats", "n2p_ref_logits", "n2p_src_logits",
                 "dec_feats_s2", "p2p_ref_scores", "p2p_src_scores", "vote_ctr_reg_out", "voted_points",
                 "voted_feats", "n2n_ref_logits", "n2n_src_logits"):
        assert_close(name, out[name], g[name])
    # Discrete decisions: exactly the official ones.
    for name in ("nms_mask", "nms_kept_ref_indices", "nms_kept_src_indices"):
        assert_equal(name, out[name], g[name])
    for name in ("superpoints_ref", "superpoints_src", "roformer2_ref_feats", "roformer2_src_feats",
                 "superpoint_ref_feats_norm", "superpoint_src_feats_norm", "superpoint_ref_n2p_scores",
                 "superpoint_src_n2p_scores", "superpoint_ref_n2n_scores", "superpoint_src_n2n_scores"):
        assert_close(name, out[name], g[name])
    for side in ("ref", "src"):
        for name in ("point_to_node", "node_masks", "node_knn_masks"):
            assert_equal(f"p2n_{side}_{name}", out[f"p2n_{side}_{name}"], g[f"p2n_{side}_{name}"])
        assert_patches_equal(side, out, g)
    # Coarse matching: scores in topk order; pairs exactly (pair A: as a set, see module docstring).
    assert_close("coarse_node_corr_scores", out["coarse_node_corr_scores"], g["coarse_node_corr_scores"])
    pairs = np.stack([out["coarse_ref_node_corr_indices"].numpy(), out["coarse_src_node_corr_indices"].numpy()], 1)
    gold = np.stack([g["coarse_ref_node_corr_indices"], g["coarse_src_node_corr_indices"]], 1)
    assert {tuple(p) for p in pairs} == {tuple(p) for p in gold}, "coarse correspondence sets differ"
    gs = np.asarray(g["coarse_node_corr_scores"], dtype=np.float64)
    for i in np.flatnonzero((pairs != gold).any(1)):
        near = [j for j in (i - 1, i + 1) if 0 <= j < len(gs) and abs(gs[j] - gs[i]) <= NEAR_TIE * gs[i]]
        assert near, f"coarse pair at rank {i} differs from the official one and is not in a near tie"
    # Sinkhorn input / output of the first 4 patch pairs (unmasked entries) and the global checksum.
    assert_close("ot_input_scores_first4", out["ot_input_scores"][:4], g["ot_input_scores_first4"])
    log_scores = out["ot_output_log_scores"].numpy()
    gl = np.asarray(g["ot_output_log_scores_first4"])
    valid = gl > -1e6
    assert_equal("ot mask", log_scores[:4] > -1e6, valid)
    assert_close("ot_output_log_scores_first4", log_scores[:4][valid], gl[valid])
    total = log_scores[log_scores > -1e6].astype(np.float64).sum()
    np.testing.assert_allclose(total, g["ot_output_log_scores_sum"][0], rtol=RTOL)
    # Fine correspondences: the same point pairs (exact: they are gathered stage-2 points) and scores.
    if (pairs == gold).all():  # same coarse order: even the order (patch, ref row, src col) is the official one
        assert_equal("fine_ref_corr_points", result.ref_corr_points, g["fine_ref_corr_points"])
        assert_equal("fine_src_corr_points", result.src_corr_points, g["fine_src_corr_points"])
    key = lambda r, s: np.lexsort(np.concatenate([r, s], 1).T[::-1])  # noqa: E731
    o = key(result.ref_corr_points, result.src_corr_points)
    og = key(np.asarray(g["fine_ref_corr_points"]), np.asarray(g["fine_src_corr_points"]))
    assert_equal("fine_ref_corr_points (sorted)", result.ref_corr_points[o], np.asarray(g["fine_ref_corr_points"])[og])
    assert_equal("fine_src_corr_points (sorted)", result.src_corr_points[o], np.asarray(g["fine_src_corr_points"])[og])
    assert_close("fine_corr_scores (sorted)", result.corr_scores[o], np.asarray(g["fine_corr_scores"])[og])
    assert result.num_correspondences == len(g["fine_corr_scores"])
    assert out["n2p_ref_logits"].shape[0] == int(lengths5[0])
    assert out["p2p_ref_scores"].shape[0] == int(np.asarray(g["lengths_s2"])[0])


# Every golden array from the encoder to the Sinkhorn input, in pipeline order (test_heads_golden checks the
# uncropped Sinkhorn output bit for bit; here it is cropped, see the `registrar` fixture).
BITWISE = ("enc_feats_s5", "roformer1_ref_feats", "roformer1_src_feats", "n2p_ref_logits", "n2p_src_logits",
           "dec_feats_s2", "p2p_ref_scores", "p2p_src_scores", "vote_ctr_reg_out", "voted_points", "voted_feats",
           "n2n_ref_logits", "n2n_src_logits", "nms_mask", "superpoints_ref", "superpoints_src",
           "roformer2_ref_feats", "roformer2_src_feats", "superpoint_ref_feats_norm", "superpoint_src_feats_norm",
           "superpoint_ref_n2p_scores", "superpoint_src_n2p_scores", "superpoint_ref_n2n_scores",
           "superpoint_src_n2n_scores", "p2n_ref_node_knn_indices", "p2n_src_node_knn_indices",
           "coarse_ref_node_corr_indices", "coarse_src_node_corr_indices", "coarse_node_corr_scores")


@requires_golden_kernels
@pytest.mark.parametrize("pair", list(PAIRS))
def test_exact_arithmetic_is_bit_identical(runs, pair):
    """`set_exact_arithmetic` reproduces the official run bit for bit on the golden machine's kernels (same torch
    build and thread count): every stored intermediate up to the Sinkhorn input and the final transform. Not on
    other instruction sets (measured on AVX2: 800-900 of the 1024 stage-1 head entries differ by ~1 ulp), hence
    opt-in (RDMNET_GOLDEN_BITWISE=1). Reports the first stage that differs."""
    g, result, out = runs[pair]
    for s in range(1, 5):
        ref_rows, src_rows = stacked_head_rows(out[f"enc_feats_s{s}"].numpy(), np.asarray(g[f"lengths_s{s}"]))
        assert_equal(f"enc_feats_s{s}_ref_first32", ref_rows, g[f"enc_feats_s{s}_ref_first32"])
        assert_equal(f"enc_feats_s{s}_src_first32", src_rows, g[f"enc_feats_s{s}_src_first32"])
    for name in BITWISE:
        assert_equal(name, out[name], g[name])
    assert_equal("ot_input_scores_first4", out["ot_input_scores"][:4], g["ot_input_scores_first4"])
    assert_equal("estimated_transform", out["estimated_transform"], g["estimated_transform"])


def test_set_exact_arithmetic_switches_every_part_and_back(golden_dir):
    """One switch for the whole official operation order, and back to exactly the fast defaults."""
    from rdmnet_core.model.kpconv import GroupNorm, KPConv
    from rdmnet_core.model.roformer import MultiHeadAttention, RoFormer

    model = Registrar.from_checkpoint(golden_dir / "rdmnet_reduced_seed0.pth.tar", device="cpu").model

    def switches(m):
        flags = [(type(s).__name__, s.exact) for s in m.modules()
                 if isinstance(s, (KPConv, GroupNorm, RoFormer, MultiHeadAttention))]
        return flags, (m.optimal_transport.method, m.optimal_transport.crop)

    defaults = switches(model)
    assert {f for _, f in defaults[0]} == {False} and defaults[1] == ("exp", True)
    kinds = {k for k, _ in defaults[0]}
    assert kinds == {"KPConv", "GroupNorm", "RoFormer", "MultiHeadAttention", "RotaryMultiHeadAttention"}
    set_exact_arithmetic(model, True)
    exact = switches(model)
    assert {f for _, f in exact[0]} == {True} and exact[1] == ("log", False)
    set_exact_arithmetic(model, False)
    assert switches(model) == defaults

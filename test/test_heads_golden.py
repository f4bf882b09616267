"""Stage-wise checks of the RDMNet parts after the backbone against the official code's golden outputs.

Each stage is fed the reference's *own* inputs (golden_README.md section 5), so an error is pinned to one stage:
RoFormer #1 / #2, vote layer, NMS, point-to-node partition, GT node pairs, coarse matching, Sinkhorn, LGR.
Weights: the reduced random checkpoint (strict load of each sub-module's keys). All three pairs.
Tolerances: index/bool outputs and the fine correspondence points exactly; RoFormer/vote features 1e-5 (measured
< 1e-6 across kernel settings: only BLAS summation order differs); Sinkhorn log scores on unmasked entries; final
pose 1e-4 rad / 1 mm for pair B; pairs A and C (degenerate inlier sets): the official inliers mapped within 1 mm.

Sinkhorn: the official float32 log-domain iteration (method="log") reproduces the golden log scores to 1e-4 and the
LGR's fine correspondences exactly; the LGR checks use it. The golden poses of pairs A and C are decided by float
rounding (degenerate inlier sets, see golden_utils.DEGENERATE_PAIRS), so only what their inliers determine is checked. The fast exp-domain default (method="exp", float64
mat-vecs) is checked against the same iteration run in float64 log domain (1e-6) and against the golden output with
5e-3: the float32 official output itself differs from its float64 evaluation by 1.48e-3 on pair A patch 0 (a 2x1
patch with scores ~80 that has not converged after 100 iterations, so rounding is amplified); elsewhere < 1e-4.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from golden_utils import (DEGENERATE_PAIRS, PAIRS, determined_part_error, load_golden, load_reduced_state_dict,
                          requires_golden_kernels, sub_state_dict)
from rdmnet_core.model.lgr import LocalGlobalRegistration
from rdmnet_core.model.matching import (SuperPointMatching, gather_patches, get_node_correspondences,
                                        point_to_node_partition)
from rdmnet_core.model.roformer import RoFormer
from rdmnet_core.model.sinkhorn import LearnableLogOptimalTransport
from rdmnet_core.model.vote import VoteLayer, greedy_nms, nms_mask, radius_neighbors_dense

PAIR_IDS = sorted(PAIRS)
# Bounds from the spread measured against the golden run across kernel settings (AMD EPYC without AVX-512: the
# default = ATEN_CPU_CAPABILITY=avx2 = MKL_ENABLE_INSTRUCTIONS=AVX2 / SSE4_2, which give identical results there, and
# ATEN_CPU_CAPABILITY=default), with the margin: RoFormer / vote / n2p features up to 2.9e-6 -> 1e-5 (3.4x); the
# RoFormer input projection of the 512-d stage-5 features (largest ~29) up to 6.2e-6 -> 3e-5 (4.8x); superpoint
# matching scores up to 1.0e-6 relative -> 5e-6 (5x).
FEAT_ATOL = 1e-5
IN_PROJ_ATOL = 3e-5
VOTED_POINTS_ATOL = 3e-5
SCORE_RTOL = 5e-6


def t(a) -> torch.Tensor:
    return torch.from_numpy(np.array(a))  # copy: golden arrays are read-only


@pytest.fixture(scope="module")
def state_dict(golden_dir):
    return load_reduced_state_dict(golden_dir)


@pytest.fixture(params=PAIR_IDS)
def g(request, golden_dir):
    return load_golden(golden_dir, request.param)


def _strict(module: torch.nn.Module, state_dict, prefix: str) -> torch.nn.Module:
    module.load_state_dict(sub_state_dict(state_dict, prefix), strict=True)
    return module.eval()


def _split(x, n_ref):
    return x[:n_ref], x[n_ref:]


# ---------------------------------------------------------------- RoFormer #1 / n2p / vote / NMS / RoFormer #2
def test_roformer1(g, state_dict):
    model = _strict(RoFormer(512, 32, 64, 4, 4), state_dict, "transformer")
    n = int(g["lengths_s5"][0])
    ref_p, src_p = _split(t(g["points_s5"]), n)
    ref_f, src_f = _split(t(g["enc_feats_s5"]), n)
    with torch.no_grad():
        np.testing.assert_allclose(model.embedding(ref_p), g["roformer1_ref_pos_emb"], atol=1e-5, rtol=0)
        np.testing.assert_allclose(model.embedding(src_p), g["roformer1_src_pos_emb"], atol=1e-5, rtol=0)
        np.testing.assert_allclose(model.in_proj(ref_f), g["roformer1_ref_in_proj"], atol=IN_PROJ_ATOL, rtol=0)
        np.testing.assert_allclose(model.in_proj(src_f), g["roformer1_src_in_proj"], atol=IN_PROJ_ATOL, rtol=0)
        ref_out, src_out = model(ref_p, src_p, ref_f, src_f)
        np.testing.assert_allclose(ref_out, g["roformer1_ref_feats"], atol=FEAT_ATOL, rtol=0)
        np.testing.assert_allclose(src_out, g["roformer1_src_feats"], atol=FEAT_ATOL, rtol=0)
        # The n2p head the assembly puts on top (plain nn.Linear) closes the loop on the feature layout.
        head = torch.nn.Linear(64, 1)
        _strict(head, state_dict, "proj_n2p_score")
        np.testing.assert_allclose(head(ref_out)[:, 0], g["n2p_ref_logits"], atol=FEAT_ATOL, rtol=0)
        np.testing.assert_allclose(head(src_out)[:, 0], g["n2p_src_logits"], atol=FEAT_ATOL, rtol=0)


def test_vote_layer(g, state_dict):
    vote = _strict(VoteLayer(64, [128, 64], [3.0, 3.0, 3.0]), state_dict, "vote")
    points = t(g["points_s5"])
    feats = torch.cat([t(g["roformer1_ref_feats"]), t(g["roformer1_src_feats"])])
    with torch.no_grad():
        voted_points, voted_feats, raw = vote(points, feats)
    np.testing.assert_allclose(raw, g["vote_ctr_reg_out"], atol=FEAT_ATOL, rtol=0)
    # voted points = nodes + clamped offsets, bitwise (as the golden arrays).
    assert torch.equal(voted_points, points + raw[:, :3].clamp(-3.0, 3.0))
    # coordinates up to ~60 m: 1 float32 ulp is 3.8e-6; measured up to 7.6e-6 (ATEN_CPU_CAPABILITY=default) -> 3e-5
    np.testing.assert_allclose(voted_points, g["voted_points"], atol=VOTED_POINTS_ATOL, rtol=0)
    np.testing.assert_allclose(voted_feats, g["voted_feats"], atol=FEAT_ATOL, rtol=0)


def test_nms(g):
    voted = t(g["voted_points"])
    lengths = t(g["lengths_s5"])
    neighbors = radius_neighbors_dense(voted, lengths, 2.4, 80)
    np.testing.assert_array_equal(neighbors.numpy(), g["nms_neighbors"])
    keep = nms_mask(voted, lengths, 2.4, 80)
    np.testing.assert_array_equal(keep.numpy(), g["nms_mask"])
    assert torch.equal(keep, greedy_nms(t(g["nms_neighbors"])))
    n = int(lengths[0])
    np.testing.assert_array_equal(torch.nonzero(keep[:n]).view(-1).numpy(), g["nms_kept_ref_indices"])
    np.testing.assert_array_equal(torch.nonzero(keep[n:]).view(-1).numpy(), g["nms_kept_src_indices"])
    np.testing.assert_array_equal(voted[:n][keep[:n]].numpy(), g["superpoints_ref"])
    np.testing.assert_array_equal(voted[n:][keep[n:]].numpy(), g["superpoints_src"])


def test_roformer2(g, state_dict):
    model = _strict(RoFormer(64, 32, 64, 4, 4), state_dict, "transformer2")
    n = int(g["lengths_s5"][0])
    ref_keep, src_keep = t(g["nms_kept_ref_indices"]), t(g["nms_kept_src_indices"])
    ref_vf, src_vf = _split(t(g["voted_feats"]), n)
    ref_p, src_p = t(g["superpoints_ref"]), t(g["superpoints_src"])
    with torch.no_grad():
        np.testing.assert_allclose(model.embedding(ref_p), g["roformer2_ref_pos_emb"], atol=1e-5, rtol=0)
        np.testing.assert_allclose(model.embedding(src_p), g["roformer2_src_pos_emb"], atol=1e-5, rtol=0)
        ref_out, src_out = model(ref_p, src_p, ref_vf[ref_keep], src_vf[src_keep])
    np.testing.assert_allclose(ref_out, g["roformer2_ref_feats"], atol=FEAT_ATOL, rtol=0)
    np.testing.assert_allclose(src_out, g["roformer2_src_feats"], atol=FEAT_ATOL, rtol=0)
    np.testing.assert_allclose(F.normalize(ref_out, dim=1), g["superpoint_ref_feats_norm"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(F.normalize(src_out, dim=1), g["superpoint_src_feats_norm"], atol=1e-6, rtol=0)


# ---------------------------------------------------------------- partition, GT node pairs, coarse matching
@pytest.mark.parametrize("side", ["ref", "src"])
def test_point_to_node_partition(g, side):
    n2 = int(g["lengths_s2"][0])
    pts = _split(t(g["points_s2"]), n2)[0 if side == "ref" else 1]
    out = point_to_node_partition(pts, t(g[f"superpoints_{side}"]), 128)
    for name, val in zip(("point_to_node", "node_masks", "node_knn_indices", "node_knn_masks"), out):
        np.testing.assert_array_equal(val.numpy(), g[f"p2n_{side}_{name}"], err_msg=f"p2n_{side}_{name}")


def test_gt_node_correspondences(g):
    n2 = int(g["lengths_s2"][0])
    ref_f, src_f = _split(t(g["points_s2"]), n2)
    corr, overlaps = get_node_correspondences(
        t(g["superpoints_ref"]), t(g["superpoints_src"]),
        gather_patches(ref_f, t(g["p2n_ref_node_knn_indices"])), gather_patches(src_f, t(g["p2n_src_node_knn_indices"])),
        t(g["transform_gt"]), 0.6, t(g["p2n_ref_node_masks"]), t(g["p2n_src_node_masks"]),
        t(g["p2n_ref_node_knn_masks"]), t(g["p2n_src_node_knn_masks"]))
    np.testing.assert_array_equal(corr.numpy(), g["gt_node_corr_indices"])
    np.testing.assert_allclose(overlaps, g["gt_node_corr_overlaps"], atol=1e-6, rtol=0)


@pytest.mark.parametrize("chunk", [1 << 20, 3000], ids=["one-block", "blocks"])
def test_superpoint_matching(g, chunk):
    """Also with small blocks (~10 ref rows / src columns per block) of the bounded-memory matching."""
    ref_idx, src_idx, scores = SuperPointMatching(256, True, chunk_elements=chunk)(
        t(g["superpoint_ref_feats_norm"]), t(g["superpoint_src_feats_norm"]),
        t(g["p2n_ref_node_masks"]), t(g["p2n_src_node_masks"]))
    gr, gs, gsc = g["coarse_ref_node_corr_indices"], g["coarse_src_node_corr_indices"], g["coarse_node_corr_scores"]
    # (score, set): the same 256 pairs with the same scores ...
    assert set(zip(ref_idx.tolist(), src_idx.tolist())) == set(zip(gr.tolist(), gs.tolist()))
    # Scores are products of two softmaxes of ~600 terms: measured up to 1.01e-6 relative (pair B, small blocks)
    # across kernel settings; 5e-6 is 5x that.
    np.testing.assert_allclose(scores, gsc, rtol=SCORE_RTOL, atol=0)
    # ... and the same order, except that an exact float32 tie (pair A ranks 254/255) may come out swapped.
    differ = np.flatnonzero((ref_idx.numpy() != gr) | (src_idx.numpy() != gs))
    for i in differ:
        assert gsc[i] == scores[i].item(), f"rank {i} differs without a score tie"
    assert differ.size in (0, 2)


# ---------------------------------------------------------------- Sinkhorn and LGR
@functools.lru_cache(maxsize=6)
def _fine_inputs(golden_dir: str, pair: str, method: str = "log"):
    """Patch points/masks/scores of the 256 coarse correspondences from the golden arrays + our Sinkhorn output."""
    g = load_golden(golden_dir, pair)
    n2 = int(g["lengths_s2"][0])
    ref_pts, src_pts = _split(t(g["points_s2"]), n2)
    ref_feats, src_feats = _split(t(g["dec_feats_s2"])[:, :64], n2)
    rc, sc = t(g["coarse_ref_node_corr_indices"]), t(g["coarse_src_node_corr_indices"])
    ref_knn, src_knn = t(g["p2n_ref_node_knn_indices"])[rc], t(g["p2n_src_node_knn_indices"])[sc]
    ref_masks, src_masks = t(g["p2n_ref_node_knn_masks"])[rc], t(g["p2n_src_node_knn_masks"])[sc]
    scores = torch.einsum("bnd,bmd->bnm", gather_patches(ref_feats, ref_knn), gather_patches(src_feats, src_knn))
    scores = scores / 64 ** 0.5
    ot = LearnableLogOptimalTransport(100, method=method)
    _strict(ot, load_reduced_state_dict(golden_dir), "optimal_transport")
    with torch.no_grad():
        log_scores = ot(scores, ref_masks, src_masks)
    return dict(ref_points=gather_patches(ref_pts, ref_knn), src_points=gather_patches(src_pts, src_knn),
                ref_masks=ref_masks, src_masks=src_masks, scores=scores, log_scores=log_scores,
                coarse_scores=t(g["coarse_node_corr_scores"]))


def _check_sinkhorn(g, scores, log_scores, atol=1e-4, sum_rel=1e-6):
    np.testing.assert_allclose(scores[:4], g["ot_input_scores_first4"], atol=1e-5, rtol=0)
    golden = g["ot_output_log_scores_first4"]
    valid = golden > -1e6
    out = log_scores[:4].numpy()
    np.testing.assert_array_equal(out > -1e6, valid)
    np.testing.assert_allclose(out[valid], golden[valid], atol=atol, rtol=1e-5)
    assert np.all(out[~valid] == -1e12)
    all_out = log_scores.double()
    total = float(all_out[all_out > -1e6].sum())
    assert total == pytest.approx(float(g["ot_output_log_scores_sum"][0]), rel=sum_rel)


@pytest.mark.parametrize("pair", PAIR_IDS)
def test_sinkhorn(golden_dir, pair):
    """Cropped, bucketed log-domain Sinkhorn: same values as the official full-size one up to summation order."""
    d = _fine_inputs(str(golden_dir), pair)
    _check_sinkhorn(load_golden(golden_dir, pair), d["scores"], d["log_scores"])


@pytest.mark.parametrize("pair", PAIR_IDS)
def test_sinkhorn_exp_domain(golden_dir, state_dict, pair):
    """The fast default: the same iterates as the log domain evaluated in float64 (1e-6 on all valid entries of all
    256 patches) and the golden output within float32's reproducibility of it (module docstring)."""
    d = _fine_inputs(str(golden_dir), pair, "exp")
    ref64 = _strict(LearnableLogOptimalTransport(100, method="log"), state_dict, "optimal_transport").double()
    with torch.no_grad():
        exact = ref64(d["scores"].double(), d["ref_masks"], d["src_masks"])
    valid = exact > -1e6
    assert torch.equal(valid, d["log_scores"] > -1e6)
    torch.testing.assert_close(d["log_scores"].double()[valid], exact[valid], atol=1e-5, rtol=1e-6)
    # golden: 5e-3, 3.4x the measured 1.48e-3 (the official float32 output's own noise on pair A patch 0; the same
    # on every kernel setting measured). The 1e-5 check against float64 above is the tight one.
    _check_sinkhorn(load_golden(golden_dir, pair), d["scores"], d["log_scores"], atol=5e-3, sum_rel=1e-5)


def _full_size_sinkhorn(golden_dir, state_dict):
    d = _fine_inputs(str(golden_dir), "A")
    ot = _strict(LearnableLogOptimalTransport(100, crop=False, method="log"), state_dict, "optimal_transport")
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.no_grad():
            full = ot(d["scores"], d["ref_masks"], d["src_masks"])
    finally:
        torch.set_num_threads(before)
    return d, full


def test_sinkhorn_full_size_path(golden_dir, state_dict):
    """crop=False with the log domain (what `set_exact_arithmetic` selects): the official 129x129 float32
    computation (pair A only: ~5 s unloaded), against the golden output and against the cropped path. Measured
    spread across kernel settings: first-4 patches within 9.6e-7 of the golden (bound 1e-5, 10x); the cropped path
    within 1.9e-5 of the full-size one (ATEN_CPU_CAPABILITY=default, log scores up to ~60: 5 ulps; bound 1e-4 +
    1e-5 relative, the cropped path's bound against the golden, >= 5x)."""
    d, full = _full_size_sinkhorn(golden_dir, state_dict)
    g = load_golden(golden_dir, "A")
    _check_sinkhorn(g, d["scores"], full)
    golden = g["ot_output_log_scores_first4"]
    valid = golden > -1e6
    np.testing.assert_allclose(full[:4].numpy()[valid], golden[valid], atol=1e-5, rtol=0)
    both = (full > -1e6) & (d["log_scores"] > -1e6)
    assert torch.equal(full > -1e6, d["log_scores"] > -1e6)
    np.testing.assert_allclose(full[both].numpy(), d["log_scores"][both].numpy(), atol=1e-4, rtol=1e-5)


@requires_golden_kernels
def test_sinkhorn_full_size_path_is_bit_identical(golden_dir, state_dict):
    """On the golden machine's kernels, bit for bit at the golden run's thread count (opt-in: the elementwise exp
    and the row sums round differently on other instruction sets; measured on AVX2: 428 entries, <= 9.6e-7)."""
    d, full = _full_size_sinkhorn(golden_dir, state_dict)
    g = load_golden(golden_dir, "A")
    np.testing.assert_array_equal(d["scores"][:4].numpy(), g["ot_input_scores_first4"])
    np.testing.assert_array_equal(full[:4].numpy(), g["ot_output_log_scores_first4"])
    all_out = full.double()
    assert float(all_out[all_out > -1e6].sum()) == float(g["ot_output_log_scores_sum"][0])


def _rotation_angle(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle between two rotations via the chord ||R_a - R_b||_F = 2*sqrt(2)*sin(angle/2); unlike arccos of the
    trace it stays accurate for tiny angles and float32 matrices (non-orthonormality ~1e-7)."""
    return float(2.0 * np.arcsin(min(1.0, np.linalg.norm(r_a - r_b) / (2.0 * np.sqrt(2.0)))))


def _assert_lgr_matches_golden(g, d, score_rtol: float, score_atol: float, pair: str = "B"):
    """LGR (official RDMNet settings) on the fine-matching inputs ``d``: the golden fine correspondences exactly,
    their scores to the given tolerance; the golden transform to 1e-4 rad / 1 mm for a well-conditioned pair, and
    for a degenerate one (DEGENERATE_PAIRS) the official inliers mapped within 1 mm. Returns our transform."""
    lgr = LocalGlobalRegistration(topk=1, acceptance_radius=0.6, mutual=False, confidence_threshold=0.0,
                                  use_dustbin=True, correspondence_threshold=3, num_refinement_steps=5)
    ref_c, src_c, scores, transform = lgr(d["ref_points"], d["src_points"], d["ref_masks"], d["src_masks"],
                                          d["log_scores"], d["coarse_scores"])
    np.testing.assert_array_equal(ref_c.numpy(), g["fine_ref_corr_points"])
    np.testing.assert_array_equal(src_c.numpy(), g["fine_src_corr_points"])
    np.testing.assert_allclose(scores, g["fine_corr_scores"], rtol=score_rtol, atol=score_atol)
    est, ref = transform.double().numpy(), g["estimated_transform"].astype(np.float64)
    err, all_inliers, n = determined_part_error(g, est)
    assert err < 1e-3 and all_inliers and n >= 3, (err, all_inliers, n)
    if pair not in DEGENERATE_PAIRS:
        assert _rotation_angle(est[:3, :3], ref[:3, :3]) < 1e-4
        assert np.linalg.norm(est[:3, 3] - ref[:3, 3]) < 1e-3
    return transform


@pytest.mark.parametrize("pair", PAIR_IDS)
def test_lgr(golden_dir, pair):
    transform = _assert_lgr_matches_golden(load_golden(golden_dir, pair), _fine_inputs(str(golden_dir), pair),
                                           score_rtol=1e-5, score_atol=1e-7, pair=pair)
    est = transform.double().numpy()
    np.testing.assert_array_equal(est[3], [0, 0, 0, 1])


def test_lgr_exp_domain_sinkhorn_pair_b(golden_dir):
    """Pair B has a well-conditioned inlier set: the exp-domain Sinkhorn default gives the same fine
    correspondences as the official run and its pose (A and C: degenerate, decided by rounding; see above)."""
    _assert_lgr_matches_golden(load_golden(golden_dir, "B"), _fine_inputs(str(golden_dir), "B", "exp"),
                               score_rtol=1e-4, score_atol=1e-6)

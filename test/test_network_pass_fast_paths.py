"""The inference fast paths of one network pass (issue #32: the register call of a network keyframe edge) against
the forms they replace, on the real KITTI 09 pair (frames 10 -> 14) through the shipped model: the point-to-node
partition of one distance block (sorted own points, the official top-k only on rows with tied distances), the
in-place squared distances, the vote NMS radius search per axis, the RoFormer rotations computed once per cloud,
LGR's correspondence rule on the picks, the plane covariances solved once per patch point, the normal equations by
cross products, the closed-form SE(3) exponential and the one-product hypothesis residuals.

Exact (bit for bit) wherever the fast path does the same float operations; the rest to the measured rounding.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np
import pytest
import torch

from rdmnet_core import Registrar
from rdmnet_core.model import lgr as lgr_mod
from rdmnet_core.model.lgr import apply_transform
from rdmnet_core.model.matching import pairwise_sq_distance, point_to_node_partition
from rdmnet_core.model.vote import radius_neighbors_dense


def _scan(folder: Path, index: int) -> np.ndarray:
    return np.fromfile(folder / "velodyne" / f"{index:06d}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]


@pytest.fixture(scope="module")
def edge(kitti09, shipped_model) -> Dict[str, object]:
    """The network outputs of one edge on prepared clouds, and the clouds' stage-2 points."""
    reg = Registrar.from_checkpoint(shipped_model, device="cpu").ordered()
    src, ref = reg.prepare(_scan(kitti09, 10)), reg.prepare(_scan(kitti09, 14))
    result, out = reg.register_with_outputs(src, ref)
    assert result.success
    return dict(reg=reg, out=out, transform=result.transform, ref_f=ref.pyramid.points[1],
                src_f=src.pyramid.points[1], ref_cloud=ref.points.numpy(), src_cloud=src.points.numpy())


def _official_sq_distance(x, y):
    x2 = torch.sum(x ** 2, dim=-1).unsqueeze(-1)
    y2 = torch.sum(y ** 2, dim=-1).unsqueeze(-2)
    return (x2 - 2 * torch.matmul(x, y.transpose(-1, -2)) + y2).clamp(min=1e-12)


def test_in_place_squared_distances_are_the_official_expression(edge):
    out = edge["out"]
    nodes, points = out["superpoints_ref"], edge["ref_f"]
    assert torch.equal(pairwise_sq_distance(nodes, points), _official_sq_distance(nodes, points))
    feats = out["superpoint_ref_feats_norm"], out["superpoint_src_feats_norm"]
    official = (2.0 - 2.0 * feats[0] @ feats[1].T).clamp(min=1e-12)
    assert torch.equal(pairwise_sq_distance(*feats, normalized=True), official)
    # under autograd (training) the official expression, with its gradient
    grads = []
    for fn in (pairwise_sq_distance, _official_sq_distance):
        leaf = nodes.clone().requires_grad_(True)
        (fn(leaf, points.clone()) ** 0.5).sum().backward()
        grads.append(leaf.grad)
    assert torch.isfinite(grads[0]).all() and torch.equal(grads[0], grads[1])


def _official_partition(points, nodes, limit):
    """The official point-to-node partition: the dense distance matrix, the masked top-k of every node's row."""
    n, m = points.shape[0], nodes.shape[0]
    sq = _official_sq_distance(nodes, points)
    p2n = sq.min(dim=0)[1]
    node_masks = torch.zeros(m, dtype=torch.bool)
    node_masks[p2n] = True
    k = min(limit, n)
    knn = torch.full((m, limit), n)
    knn[:, :k] = sq.masked_fill(p2n[None, :] != torch.arange(m)[:, None], 1e12).topk(k=k, dim=1, largest=False)[1]
    knn_masks = p2n[knn.clamp_max(n - 1)] == torch.arange(m)[:, None]
    knn_masks[:, k:] = False
    return p2n, node_masks, knn.masked_fill(~knn_masks, n), knn_masks


@pytest.mark.parametrize("side", ["ref", "src"])
def test_single_block_partition_is_the_official_dense_one(edge, side):
    """One block (the edge's 160 x 5500 distances: own points sorted, the top-k only on rows with tied own
    distances) against the official dense masked top-k: the same four outputs bit for bit, on the real cloud (which
    has such ties, so both kinds of rows run) and on the cloud snapped to a 5 cm grid (ties everywhere)."""
    nodes, points = edge["out"][f"superpoints_{side}"], edge[f"{side}_f"]
    own_sq, p2n = _official_sq_distance(nodes, points).min(dim=0)
    order = np.lexsort((own_sq.numpy(), p2n.numpy()))
    tied = (np.diff(p2n.numpy()[order]) == 0) & (np.diff(own_sq.numpy()[order]) == 0)
    assert tied.any()  # measured: 1-3 ties per cloud
    for pts in (points, torch.round(points * 20) / 20):
        for limit in (64, 16):
            fast = point_to_node_partition(pts, nodes, limit)
            for name, a, b in zip(("point_to_node", "node_masks", "knn", "knn_masks"), fast,
                                  _official_partition(pts, nodes, limit)):
                assert torch.equal(a, b), name
    assert torch.equal(point_to_node_partition(points, nodes, 64)[2], edge["out"][f"p2n_{side}_node_knn_indices"])


def _official_radius_neighbors(points, lengths, radius, limit):
    """The canonical search: (n, n, 3) differences, a stable sort of every row, truncated and padded."""
    n_total, r2 = points.shape[0], np.float32(radius) * np.float32(radius)
    rows, width = [], 0
    for start, q in ((0, points[:int(lengths[0])]), (int(lengths[0]), points[int(lengths[0]):])):
        d = q[:, None, :] - q[None, :, :]
        d2 = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]
        valid = d2 < torch.tensor(r2)
        order = torch.sort(torch.where(valid, d2, torch.full_like(d2, float("inf"))), dim=1, stable=True).indices
        count = valid.sum(1)
        width = max(width, int(count.max()))
        col = torch.arange(order.shape[1])
        rows.append(torch.where(col[None, :] < count[:, None], order + start, torch.full_like(order, n_total)))
    width = min(width, limit)
    return torch.cat([torch.nn.functional.pad(r[:, :width], (0, max(0, width - r.shape[1])), value=n_total)
                      for r in rows])


def test_nms_radius_search_is_the_official_search(edge):
    """Per-axis differences and a top-k of limit + 1 (stable sort on rows with tied distances): the official
    neighbour table bit for bit, for the model's limit and others, on the edge's voted nodes and on them snapped
    to a 0.5 m grid (many tied distances)."""
    out = edge["out"]
    points, lengths = out["voted_points"], out["lengths_s5"]
    limit = edge["reg"].model.nms_neighbor_limit
    for pts in (points, torch.round(points * 2) / 2):
        for radius in (edge["reg"].config.model.vote.nms_radius, 6.0):
            for lim in (limit, 1, 1000):
                got = radius_neighbors_dense(pts, lengths, radius, lim)
                assert torch.equal(got, _official_radius_neighbors(pts, lengths, radius, lim))
    # real neighbourhoods: up to 5 nodes within the NMS radius (so the limit of 1 truncates rows), 8 within 6 m
    assert radius_neighbors_dense(points, lengths, edge["reg"].config.model.vote.nms_radius, 1000).shape[1] >= 3


def test_roformer_rotations_once_per_cloud_are_every_layers_own(edge):
    """The stack passes each cloud's (cos, sin) to its self layers; each layer computing them from the embedding
    gives the same features bit for bit."""
    out, model = edge["out"], edge["reg"].model
    former = model.transformer2
    n = out["voted_feats"].shape[0] - int(out["lengths_s5"][1])
    args = (out["superpoints_ref"], out["superpoints_src"], out["voted_feats"][:n][out["nms_kept_ref_indices"]],
            out["voted_feats"][n:][out["nms_kept_src_indices"]])
    with torch.inference_mode():
        fast = former(*args)
        ref_pos, src_pos = former.embedding(args[0]), former.embedding(args[1])
        ref, src = former.in_proj(args[2]), former.in_proj(args[3])
        for block, layer in zip(former.transformer.blocks, former.transformer.layers):
            if block == "self":  # positions as tensors: the layer computes the rotation itself
                ref, src = layer(ref, ref, ref_pos, ref_pos.clone()), layer(src, src, src_pos, src_pos.clone())
            else:
                ref = layer(ref, src)
                src = layer(src, ref)
        own = former.out_proj(ref), former.out_proj(src)
    assert torch.equal(fast[0], own[0]) and torch.equal(fast[1], own[1])
    assert torch.equal(fast[0], out["roformer2_ref_feats"])


def _lgr_inputs(out):
    return (out["ref_corr_knn_points"], out["src_corr_knn_points"], out["ref_corr_knn_masks"],
            out["src_corr_knn_masks"], out["ot_output_log_scores"], out["coarse_node_corr_scores"])


def _dense_rule(lgr, score_mat, ref_masks, src_masks):
    """LGR's official correspondence rule on dense (B, K, K) score copies."""
    real, row_d, col_d = score_mat[:, :-1, :-1], score_mat[:, :-1, -1:], score_mat[:, -1:, :-1]
    k = min(lgr.k, real.shape[1])
    ref_s, ref_i = real.topk(k=k, dim=2)
    src_s, src_i = real.topk(k=k, dim=1)
    ref_sel = torch.zeros_like(real).scatter_(2, ref_i, ref_s)
    src_sel = torch.zeros_like(real).scatter_(1, src_i, src_s)
    ref_c = (ref_sel > lgr.confidence_threshold) & (ref_sel > row_d)
    src_c = (src_sel > lgr.confidence_threshold) & (src_sel > col_d)
    corr = (ref_c & src_c) if lgr.mutual else (ref_c | src_c)
    return corr & ref_masks.unsqueeze(2) & src_masks.unsqueeze(1)


@pytest.mark.parametrize("topk,mutual,threshold", [(1, False, 0.0), (2, False, 0.0), (3, True, 0.05)])
def test_correspondence_rule_on_the_picks_is_the_dense_rule(edge, topk, mutual, threshold):
    lgr = lgr_mod.LocalGlobalRegistration(topk, 0.6, mutual, threshold, use_dustbin=True)
    rk, sk, rm, sm, log_scores, _ = _lgr_inputs(edge["out"])
    scores = torch.exp(log_scores)
    got = lgr.compute_correspondence_matrix(scores, rm, sm)
    assert int(got.sum()) > 300
    assert torch.equal(got, _dense_rule(lgr, scores, rm, sm))
    # masks that drop points with real scores (every 7th ref row, every 5th src column) are honoured alike
    rm2, sm2 = rm & (torch.arange(rm.shape[1]) % 7 != 3), sm & (torch.arange(sm.shape[1]) % 5 != 2)
    got2 = lgr.compute_correspondence_matrix(scores, rm2, sm2)
    assert int((got & ~got2).sum()) > 50 and torch.equal(got2, _dense_rule(lgr, scores, rm2, sm2))


def test_plane_covariances_once_per_patch_point(edge):
    """Solved once per (coarse node, point) (about 2000 of 2850 for the edge): each correspondence gets exactly
    the covariance of its own solve."""
    out = edge["out"]
    lgr = edge["reg"].model.fine_matching
    rk, sk, rm, sm, log_scores, _ = _lgr_inputs(out)
    b, r, s = torch.nonzero(lgr.compute_correspondence_matrix(torch.exp(log_scores), rm, sm), as_tuple=True)
    points, masks = torch.cat([rk, sk]), torch.cat([rm, sm])
    patch, point = torch.cat([b, b + rk.shape[0]]), torch.cat([r, s])
    keys = torch.cat([2 * out["coarse_ref_node_corr_indices"], 2 * out["coarse_src_node_corr_indices"] + 1])
    each = lgr._plane_covariances(points, masks, patch, point)  # one solve per correspondence point
    by_key = lgr.plane_covariances(points, masks, patch, point, keys)
    assert torch.equal(by_key, each)
    assert torch.equal(lgr.plane_covariances(points, masks, patch, point), each)
    solved = torch.unique(keys[patch] * rk.shape[1] + point).numel()
    assert solved < 0.8 * patch.numel()


def test_normal_equations_and_se3_exp_are_the_jacobian_products(edge):
    """The cross-product normal equations against J^T W J / J^T W e by matrix products, and the closed-form
    exponential against torch.linalg.matrix_exp (which is the less accurate one: 8e-11 at 0.02 rad, the closed
    form within 1e-16 of a 40-digit reference), on the edge's real correspondences and covariances."""
    out = edge["out"]
    lgr = edge["reg"].model.fine_matching
    p = out["fine_src_corr_points"].double()
    e = (apply_transform(p, out["estimated_transform"].double()) - out["fine_ref_corr_points"].double())
    rk, sk, rm, sm, log_scores, _ = _lgr_inputs(out)
    b, r, _ = torch.nonzero(lgr.compute_correspondence_matrix(torch.exp(log_scores), rm, sm), as_tuple=True)
    info = torch.linalg.inv(2 * lgr.plane_covariances(rk, rm, b, r))
    w = out["fine_corr_scores"].double()
    info_e = (info @ e[..., None])[..., 0]
    hessian, grad = lgr_mod._normal_equations(p, info, info_e, w)
    jac = torch.cat([-lgr_mod._skew(p), torch.eye(3, dtype=p.dtype).expand(p.shape[0], 3, 3)], dim=2)
    jt_info = jac.transpose(1, 2) @ info
    torch.testing.assert_close(hessian, (w[:, None, None] * (jt_info @ jac)).sum(0), rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(grad, (w[:, None] * (jt_info @ e[..., None])[..., 0]).sum(0), rtol=1e-12, atol=1e-9)
    xi = -torch.linalg.solve(hessian, grad)
    gen = torch.Generator().manual_seed(0)
    for twist in [xi, xi * 1e-6] + [torch.randn(6, generator=gen, dtype=torch.float64) * s for s in (1e-3, 0.3, 2)]:
        mat = torch.zeros(4, 4, dtype=torch.float64)
        mat[:3, :3], mat[:3, 3] = lgr_mod._skew(twist[None, :3])[0], twist[3:]
        torch.testing.assert_close(lgr_mod._se3_exp(twist), torch.linalg.matrix_exp(mat), rtol=0, atol=1e-9)
    leaf = xi.clone().requires_grad_(True)  # under autograd: matrix_exp, with a gradient
    lgr_mod._se3_exp(leaf)[:3, 3].sum().backward()
    assert leaf.grad is not None and float(leaf.grad[3:].abs().min()) > 0.5


def test_hypothesis_residuals_in_one_product(edge):
    """All hypotheses' residuals from one (N, 3) x (3, 3P) product: within a few float32 ulp of the batched form
    (coordinates up to ~80 m: ulp 7.6e-6) and the same inlier counts."""
    out = edge["out"]
    ref, src = out["fine_ref_corr_points"], out["fine_src_corr_points"]
    gen = torch.Generator().manual_seed(1)
    turns = torch.linalg.matrix_exp(lgr_mod._skew(torch.randn(40, 3, generator=gen) * 0.02))
    hyps = torch.eye(4).repeat(40, 1, 1)
    hyps[:, :3, :3] = turns @ out["estimated_transform"][:3, :3]
    hyps[:, :3, 3] = out["estimated_transform"][:3, 3] + torch.randn(40, 3, generator=gen) * 0.2
    got = lgr_mod._hypothesis_residuals(ref, src, hyps)
    batched = torch.linalg.norm(ref[None] - apply_transform(src[None], hyps), dim=2)
    torch.testing.assert_close(got, batched, rtol=0, atol=3e-5)
    assert torch.equal((got < 0.9).sum(1), (batched < 0.9).sum(1))


def test_lgr_forward_with_patch_ids_is_the_same_answer(edge):
    out = edge["out"]
    lgr = edge["reg"].model.fine_matching
    with torch.inference_mode():
        plain = lgr(*_lgr_inputs(out))
        keyed = lgr(*_lgr_inputs(out), ref_patch_ids=out["coarse_ref_node_corr_indices"],
                    src_patch_ids=out["coarse_src_node_corr_indices"])
    for a, b in zip(plain, keyed):
        assert torch.equal(a, b)
    assert torch.equal(keyed[3], out["estimated_transform"])


def test_one_shot_fit_is_the_same_fit(edge):
    """The registrar's one-score fit (sliding-midpoint tree) gives the radius and score of the default tree, for
    the edge's answer and a transform 1 m off."""
    from rdmnet_core.fit import FitConfig, ReferenceFit

    ref_np, src_np = edge["ref_cloud"], edge["src_cloud"]
    off = edge["transform"].copy()
    off[0, 3] += 1.0
    default, one_shot = ReferenceFit(ref_np, FitConfig()), ReferenceFit(ref_np, FitConfig(), one_shot=True)
    assert default.radius == one_shot.radius
    scores = [(default.score(src_np, t), one_shot.score(src_np, t)) for t in (edge["transform"], off)]
    assert all(a == b for a, b in scores) and scores[0][0] > scores[1][0] + 0.1

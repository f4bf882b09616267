"""RDMNet training losses (RDMNet ``experiments/loss.py::OverallLoss``), vectorised.

    L = w_coarse L_circle + w_gap L_gap + L_n2p + L_p2p + w_vote (L_vote + L_node_on_pc) + L_n2n
    (official weights 1, 5, 1, 1, 1, 1)

* L_circle: overlap-aware (weighted) circle loss on the L2-normalised superpoint features; positives are GT node
  pairs with overlap > 0.1 (weight sqrt(overlap)), negatives pairs with overlap 0 (GeoTransformer coarse loss).
* L_gap: gap loss on the Sinkhorn log-scores of the GT patch pairs: each valid row (column) has exactly one positive,
  the nearest point of the other patch within 0.6 m after the GT transform, else the dustbin; every other entry is
  a negative; row loss log(1 + sum_neg relu(s_neg - s_pos + gamma)), gamma 0.5; rows whose positive is masked drop.
* L_n2p / L_p2p / L_n2n: class-balanced BCE of the overlap heads (positives weighted 1 - pos_frac, negatives pos_frac).
* L_vote: chamfer distance between GT-aligned voted ref / src nodes, restricted to nodes whose *original* node has
  a partner (squared distance < 2.4, the official mask); L_node_on_pc: mean distance of each voted node to the
  nearest stage-2 point of its own cloud (keeps votes on the surface).

Labels are computed without gradients (KD-trees); everything with a gradient is a batched tensor expression.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LossConfig", "weighted_circle_loss", "coarse_circle_loss", "gap_loss", "gap_loss_labels",
           "balanced_bce", "partner_within", "vote_chamfer_loss", "node_on_cloud_loss", "apply_transform"]


@dataclass
class LossConfig:
    coarse_weight: float = 1.0
    gap_weight: float = 5.0
    n2p_weight: float = 1.0
    p2p_weight: float = 1.0
    n2n_weight: float = 1.0
    vote_weight: float = 1.0  # on L_vote + L_node_on_pc
    # circle loss (GeoTransformer KITTI)
    positive_overlap: float = 0.1
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 40.0
    # gap loss
    gap_gamma: float = 0.5
    positive_radius: float = 0.6  # m: fine GT matches, p2p / n2p labels, GT node-pair overlap
    n2n_radius: float = 1.2  # m
    vote_mask_sq_distance: float = 2.4  # m^2 (official compares the squared distance with 2.4)


def apply_transform(points: Tensor, transform: Tensor) -> Tensor:
    return points @ transform[:3, :3].T + transform[:3, 3]


def weighted_circle_loss(feat_dists: Tensor, pos_masks: Tensor, neg_masks: Tensor, pos_scales: Tensor,
                         cfg: LossConfig) -> Tensor:
    """Circle loss over a (M, N) feature-distance matrix; rows / columns without both a positive and a negative
    are left out. Weights are detached (they only select how hard each pair is pushed)."""
    row_ok = pos_masks.any(1) & neg_masks.any(1)
    col_ok = pos_masks.any(0) & neg_masks.any(0)
    if not (bool(row_ok.any()) or bool(col_ok.any())):
        return feat_dists.sum() * 0.0
    big = 1e5
    pos_w = torch.relu(feat_dists - big * (~pos_masks).float() - cfg.positive_optimal) * pos_scales
    neg_w = torch.relu(cfg.negative_optimal - (feat_dists + big * (~neg_masks).float()))
    pos_w, neg_w = pos_w.detach(), neg_w.detach()
    pos_logits = cfg.log_scale * (feat_dists - cfg.positive_margin) * pos_w
    neg_logits = cfg.log_scale * (cfg.negative_margin - feat_dists) * neg_w
    # Pairs outside a mask have weight 0 -> logit 0, exactly as the reference (they add exp(0) terms).
    row = F.softplus(torch.logsumexp(pos_logits, 1) + torch.logsumexp(neg_logits, 1)) / cfg.log_scale
    col = F.softplus(torch.logsumexp(pos_logits, 0) + torch.logsumexp(neg_logits, 0)) / cfg.log_scale
    parts = []
    if bool(row_ok.any()):
        parts.append(row[row_ok].mean())
    if bool(col_ok.any()):
        parts.append(col[col_ok].mean())
    return sum(parts) / len(parts)


def coarse_circle_loss(ref_feats: Tensor, src_feats: Tensor, gt_corr_indices: Tensor, gt_corr_overlaps: Tensor,
                       cfg: LossConfig) -> Tensor:
    """ref_feats (M, C), src_feats (N, C) L2-normalised; gt_corr_indices (G, 2) [ref, src] with overlaps (G,) > 0."""
    m, n = ref_feats.shape[0], src_feats.shape[0]
    if m == 0 or n == 0 or gt_corr_indices.shape[0] == 0:
        return (ref_feats.sum() + src_feats.sum()) * 0.0
    sq = (2.0 - 2.0 * ref_feats @ src_feats.T).clamp(min=1e-12)
    feat_dists = torch.sqrt(sq)
    overlaps = torch.zeros((m, n), dtype=feat_dists.dtype, device=feat_dists.device)
    overlaps[gt_corr_indices[:, 0], gt_corr_indices[:, 1]] = gt_corr_overlaps.to(feat_dists.dtype)
    pos = overlaps > cfg.positive_overlap
    neg = overlaps == 0
    return weighted_circle_loss(feat_dists, pos, neg, torch.sqrt(overlaps * pos.float()), cfg)


@torch.no_grad()
def gap_loss_labels(ref_knn_points: Tensor, src_knn_points: Tensor, ref_knn_masks: Tensor, src_knn_masks: Tensor,
                    radius: float):
    """Positive column of every row and positive row of every column of the (K+1) x (K+1) patch-pair matrices.

    ref_knn_points (B, K, 3), src_knn_points (B, K', 3) already GT-aligned. Returns (row_labels (B, K) in [0, K'],
    col_labels (B, K') in [0, K]); the last index is the dustbin."""
    d2 = torch.cdist(ref_knn_points, src_knn_points) ** 2
    valid = ref_knn_masks[:, :, None] & src_knn_masks[:, None, :]
    d2 = d2.masked_fill(~valid, float("inf"))
    kr, ks = d2.shape[1], d2.shape[2]
    best_r, arg_r = d2.min(2)  # nearest src for each ref point
    best_c, arg_c = d2.min(1)
    row = torch.where(best_r < radius ** 2, arg_r, torch.full_like(arg_r, ks))
    col = torch.where(best_c < radius ** 2, arg_c, torch.full_like(arg_c, kr))
    return row, col


def _gap_side(scores: Tensor, labels: Tensor, gamma: float) -> Tensor:
    """scores (B, R, C+1) rows to rank, labels (B, R) positive column -> per-row losses of the rows that count."""
    pos = torch.gather(scores, 2, labels[:, :, None])  # (B, R, 1)
    neg_mask = torch.ones_like(scores, dtype=torch.bool).scatter_(2, labels[:, :, None], False)
    hinge = torch.relu(scores - pos + gamma) * neg_mask
    loss = torch.log1p(hinge.sum(2))
    keep = pos[:, :, 0] > -1e11  # masked (padded) rows have a -1e12 positive
    return loss[keep]


def gap_loss(log_scores: Tensor, ref_knn_points: Tensor, src_knn_points: Tensor, ref_knn_masks: Tensor,
             src_knn_masks: Tensor, radius: float = 0.6, gamma: float = 0.5) -> Tensor:
    """Gap loss of Sinkhorn log-scores (B, K+1, K'+1) of GT patch pairs; src points already GT-aligned."""
    if log_scores.shape[0] == 0:
        return log_scores.sum() * 0.0
    kr, ks = ref_knn_points.shape[1], src_knn_points.shape[1]
    row_labels, col_labels = gap_loss_labels(ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks, radius)
    rows = _gap_side(log_scores[:, :kr, :], row_labels, gamma)
    cols = _gap_side(log_scores[:, :, :ks].transpose(1, 2), col_labels, gamma)
    parts = [x.mean() for x in (rows, cols) if x.numel()]
    return sum(parts) / len(parts) if parts else log_scores.sum() * 0.0


def balanced_bce(logits: Tensor, labels: Tensor) -> Tensor:
    """Class-balanced BCE: positives weighted by the negative fraction and vice versa, mean over all entries."""
    labels = labels.to(logits.dtype)
    if logits.numel() == 0:
        return logits.sum() * 0.0
    pos_frac = labels.mean()
    weights = torch.where(labels > 0.5, 1.0 - pos_frac, pos_frac).detach()
    return F.binary_cross_entropy_with_logits(logits, labels, weight=weights)


def partner_within(query: Tensor, support: Tensor, radius: float) -> Tensor:
    """(N,) bool: query point has a support point closer than ``radius`` (KD-tree, no gradient)."""
    if query.shape[0] == 0 or support.shape[0] == 0:
        return torch.zeros(query.shape[0], dtype=torch.bool, device=query.device)
    from scipy.spatial import cKDTree

    q = query.detach().cpu().numpy().astype(np.float64)
    s = support.detach().cpu().numpy().astype(np.float64)
    d, _ = cKDTree(s).query(q, k=1, distance_upper_bound=radius)
    return torch.from_numpy(np.isfinite(d) & (d < radius)).to(query.device)


def vote_chamfer_loss(ref_voted: Tensor, src_voted_aligned: Tensor, ref_mask: Tensor, src_mask: Tensor) -> Tensor:
    """Chamfer distance (mean forward + mean backward nearest distance) between the masked voted nodes."""
    a, b = ref_voted[ref_mask], src_voted_aligned[src_mask]
    if a.shape[0] == 0 or b.shape[0] == 0:
        return (ref_voted.sum() + src_voted_aligned.sum()) * 0.0
    d = torch.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).clamp(min=1e-12))
    return d.min(1)[0].mean() + d.min(0)[0].mean()


def node_on_cloud_loss(voted: Tensor, points: Tensor, chunk: int = 512) -> Tensor:
    """Mean distance from each voted node (N, 3) to the nearest of ``points`` (M, 3) (constant targets)."""
    if voted.shape[0] == 0 or points.shape[0] == 0:
        return voted.sum() * 0.0
    from scipy.spatial import cKDTree

    # Nearest neighbour found without gradient (a KD-tree), then the distance to it is differentiable.
    _, idx = cKDTree(points.detach().cpu().numpy()).query(voted.detach().cpu().numpy(), k=1)
    nearest = points[torch.from_numpy(idx).to(points.device)].detach()
    return torch.sqrt(((voted - nearest) ** 2).sum(-1).clamp(min=1e-12)).mean()


def total_loss(terms: Dict[str, Tensor], cfg: LossConfig) -> Tensor:
    """Weighted sum of the named terms (names as produced by ``rdmnet_core.train.forward.compute_losses``)."""
    return (cfg.coarse_weight * terms["coarse"] + cfg.gap_weight * terms["gap"] + cfg.n2p_weight * terms["n2p"]
            + cfg.p2p_weight * terms["p2p"] + cfg.n2n_weight * terms["n2n"]
            + cfg.vote_weight * (terms["vote"] + terms["node_on_pc"]))


__all__.append("total_loss")

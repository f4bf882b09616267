"""Local-to-global registration (LGR) of GeoTransformer, with RDMNet's dustbin acceptance rule.

Fine correspondences come from the Sinkhorn log scores of each superpoint-pair patch. Every patch with at least
`correspondence_threshold` correspondences yields one weighted-Procrustes hypothesis; the hypothesis with the most
correspondences (over all patches) within `acceptance_radius` wins, and is refined by `num_refinement_steps`
weighted SVDs over its inliers.

Coarse-to-fine variant (not in the official code; ``selection_radius`` None and ``selection_steps`` 0 are the
official LGR): the hypothesis is chosen, and refined ``selection_steps`` more times, with the inliers within the
wider ``selection_radius``, before the refinement at ``acceptance_radius``. A model whose correspondences are
coarser than the radius (rdmnet_small's 0.45 m voxels against the 0.6 m radius of 0.3 m voxels) loses right
hypotheses to a radius that few of its correspondences meet; measured on real KITTI 8-10 m pairs: RR 87.5 ->
95.8 % for the simulated-only model, RTE 33 -> 12.5 cm for a fine-tuned one.

Everything is batched torch on the input device (the 3x3 SVDs included).
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor, nn

__all__ = ["weighted_procrustes", "WeightedProcrustes", "apply_transform", "LocalGlobalRegistration"]


def apply_transform(points: Tensor, transform: Tensor) -> Tensor:
    """points (..., N, 3), transform (..., 4, 4) (batch dims broadcast) -> R p + t."""
    rotation = transform[..., :3, :3]
    translation = transform[..., None, :3, 3]
    return torch.matmul(points, rotation.transpose(-1, -2)) + translation


def weighted_procrustes(src_points: Tensor, ref_points: Tensor, weights: Optional[Tensor] = None,
                        weight_thresh: float = 0.0, eps: float = 1e-5) -> Tensor:
    """Weighted Kabsch: the rigid T minimising sum w_i |R src_i + t - ref_i|^2 (weights normalised to sum 1,
    weights below `weight_thresh` zeroed; eps keeps all-zero weights finite). (B, N, 3) or (N, 3) -> (B, 4, 4) / (4, 4).
    Reflections are fixed by the sign of det(V U^T)."""
    squeeze = src_points.ndim == 2
    if squeeze:
        src_points, ref_points = src_points[None], ref_points[None]
        weights = None if weights is None else weights[None]
    b = src_points.shape[0]
    if weights is None:
        weights = torch.ones_like(src_points[:, :, 0])
    weights = torch.where(weights < weight_thresh, torch.zeros_like(weights), weights)
    weights = (weights / (weights.sum(dim=1, keepdim=True) + eps)).unsqueeze(2)
    src_c = (src_points * weights).sum(dim=1, keepdim=True)
    ref_c = (ref_points * weights).sum(dim=1, keepdim=True)
    h = (src_points - src_c).transpose(1, 2) @ (weights * (ref_points - ref_c))
    u, _, vh = torch.linalg.svd(h)
    v, ut = vh.transpose(1, 2), u.transpose(1, 2)
    fix = torch.eye(3, dtype=h.dtype, device=h.device).repeat(b, 1, 1)
    fix[:, -1, -1] = torch.sign(torch.det(v @ ut))
    r = v @ fix @ ut
    t = ref_c.transpose(1, 2) - r @ src_c.transpose(1, 2)
    transform = torch.eye(4, dtype=h.dtype, device=h.device).repeat(b, 1, 1)
    transform[:, :3, :3] = r
    transform[:, :3, 3] = t.squeeze(2)
    return transform[0] if squeeze else transform


class WeightedProcrustes(nn.Module):
    def __init__(self, weight_thresh: float = 0.0, eps: float = 1e-5):
        super().__init__()
        self.weight_thresh = weight_thresh
        self.eps = eps

    def forward(self, src_points: Tensor, ref_points: Tensor, weights: Optional[Tensor] = None) -> Tensor:
        return weighted_procrustes(src_points, ref_points, weights, self.weight_thresh, self.eps)


class LocalGlobalRegistration(nn.Module):
    """Fine correspondences + LGR pose. Inputs are per patch pair b: knn points (B, K, 3), knn masks (B, K) and the
    Sinkhorn log scores (B, K+1, K+1) with dustbins when `use_dustbin` (else (B, K, K)); global_scores (B,) are the
    coarse scores (used only when `use_global_score`).

    Correspondence rule: entry (i, j) is a candidate from the ref side if j is among the top-k of row i, from the src
    side if i is among the top-k of column j, with score > confidence_threshold; `mutual` = AND else OR. With the
    dustbin (RDMNet), the top-k run over the real entries only and a ref-side pick must also beat row i's dustbin
    score, a src-side pick column j's dustbin score. Both points must be valid."""

    def __init__(self, topk: int, acceptance_radius: float, mutual: bool = True, confidence_threshold: float = 0.05,
                 use_dustbin: bool = False, correspondence_threshold: int = 3, num_refinement_steps: int = 5,
                 use_global_score: bool = False, correspondence_limit: Optional[int] = None,
                 selection_radius: Optional[float] = None, selection_steps: int = 0):
        super().__init__()
        self.k = int(topk)
        self.acceptance_radius = float(acceptance_radius)
        self.mutual = bool(mutual)
        self.confidence_threshold = float(confidence_threshold)
        self.use_dustbin = bool(use_dustbin)
        self.use_global_score = bool(use_global_score)
        self.correspondence_threshold = int(correspondence_threshold)
        self.correspondence_limit = correspondence_limit
        self.num_refinement_steps = int(num_refinement_steps)
        self.selection_radius = float(acceptance_radius if selection_radius is None else selection_radius)
        self.selection_steps = int(selection_steps)
        self.procrustes = WeightedProcrustes()

    def compute_correspondence_matrix(self, score_mat: Tensor, ref_knn_masks: Tensor, src_knn_masks: Tensor) -> Tensor:
        """score_mat: exp of the log scores ((B, K+1, K+1) with dustbin). -> (B, K, K) bool."""
        if self.use_dustbin:
            real = score_mat[:, :-1, :-1]
            row_dustbin = score_mat[:, :-1, -1:]  # (B, K, 1)
            col_dustbin = score_mat[:, -1:, :-1]  # (B, 1, K)
        else:
            real = score_mat
        k = min(self.k, real.shape[1], real.shape[2])
        ref_scores, ref_idx = real.topk(k=k, dim=2)
        ref_sel = torch.zeros_like(real).scatter_(2, ref_idx, ref_scores)
        src_scores, src_idx = real.topk(k=k, dim=1)
        src_sel = torch.zeros_like(real).scatter_(1, src_idx, src_scores)
        ref_corr = ref_sel > self.confidence_threshold
        src_corr = src_sel > self.confidence_threshold
        if self.use_dustbin:
            ref_corr = ref_corr & (ref_sel > row_dustbin)
            src_corr = src_corr & (src_sel > col_dustbin)
        corr = (ref_corr & src_corr) if self.mutual else (ref_corr | src_corr)
        return corr & ref_knn_masks.unsqueeze(2) & src_knn_masks.unsqueeze(1)

    def forward(self, ref_knn_points: Tensor, src_knn_points: Tensor, ref_knn_masks: Tensor, src_knn_masks: Tensor,
                score_mat: Tensor, global_scores: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """-> (ref_corr_points (C, 3), src_corr_points (C, 3), corr_scores (C,), estimated_transform (4, 4) src->ref).
        Correspondence order: row-major over (patch, ref row, src col)."""
        score_mat = torch.exp(score_mat)
        corr_mat = self.compute_correspondence_matrix(score_mat, ref_knn_masks, src_knn_masks)
        if self.use_dustbin:
            score_mat = score_mat[:, :-1, :-1]
        if self.use_global_score and global_scores is not None:
            score_mat = score_mat * global_scores.view(-1, 1, 1)
        score_mat = score_mat * corr_mat.to(score_mat.dtype)
        b_idx, r_idx, s_idx = torch.nonzero(corr_mat, as_tuple=True)
        ref_corr = ref_knn_points[b_idx, r_idx]
        src_corr = src_knn_points[b_idx, s_idx]
        scores = score_mat[b_idx, r_idx, s_idx]
        transform = self.local_to_global(ref_corr, src_corr, scores, b_idx)
        return ref_corr, src_corr, scores, transform

    def _inlier_scores(self, ref_corr: Tensor, src_corr: Tensor, scores: Tensor, transform: Tensor,
                       radius: float) -> Tensor:
        residuals = torch.linalg.norm(ref_corr - apply_transform(src_corr, transform), dim=1)
        return scores * (residuals < radius).to(scores.dtype)

    def local_to_global(self, ref_corr: Tensor, src_corr: Tensor, scores: Tensor, patch_idx: Tensor) -> Tensor:
        device, dtype = ref_corr.device, ref_corr.dtype
        if ref_corr.shape[0] == 0:
            return torch.eye(4, dtype=dtype, device=device)
        # Verification set (optionally the top-`correspondence_limit` scores).
        v_ref, v_src, v_scores = ref_corr, src_corr, scores
        if self.correspondence_limit is not None and scores.shape[0] > self.correspondence_limit:
            top = scores.topk(k=self.correspondence_limit, largest=True)[1]
            v_ref, v_src, v_scores = ref_corr[top], src_corr[top], scores[top]
        # Correspondences of one patch are consecutive (nonzero is row-major): pack patches with enough of them into
        # a zero-padded (P, max_count) batch; padding has weight 0 and so does not affect the Procrustes.
        _, counts = torch.unique_consecutive(patch_idx, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        good = counts >= self.correspondence_threshold
        if bool(good.any()):
            g_counts, g_starts = counts[good], starts[good]
            width = int(g_counts.max())
            col = torch.arange(width, device=device)
            valid = col[None, :] < g_counts[:, None]
            src_rows = torch.where(valid, g_starts[:, None] + col[None, :], torch.zeros_like(col)[None, :])
            w = torch.where(valid, scores[src_rows], torch.zeros((), dtype=dtype, device=device))
            vz = valid[..., None]
            b_ref = torch.where(vz, ref_corr[src_rows], torch.zeros((), dtype=dtype, device=device))
            b_src = torch.where(vz, src_corr[src_rows], torch.zeros((), dtype=dtype, device=device))
            hyps = self.procrustes(b_src, b_ref, w)  # (P, 4, 4)
            residuals = torch.linalg.norm(v_ref[None] - apply_transform(v_src[None], hyps), dim=2)  # (P, Nv)
            inliers = residuals < self.selection_radius
            best = inliers.sum(dim=1).argmax()
            cur_scores = v_scores * inliers[best].to(dtype)
        else:  # degenerate: start from all correspondences
            transform = self.procrustes(v_src, v_ref, v_scores)
            cur_scores = self._inlier_scores(v_ref, v_src, v_scores, transform, self.selection_radius)
        transform = self.procrustes(v_src, v_ref, cur_scores)
        for radius in [self.selection_radius] * self.selection_steps + \
                [self.acceptance_radius] * (self.num_refinement_steps - 1):
            cur_scores = self._inlier_scores(v_ref, v_src, v_scores, transform, radius)
            transform = self.procrustes(v_src, v_ref, cur_scores)
        return transform

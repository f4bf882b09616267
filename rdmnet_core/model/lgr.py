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

Plane-to-plane final solve (not in the official code; ``plane_steps`` 0 is the official LGR): the LGR pose is
refined by ``plane_steps`` Gauss-Newton steps over the same correspondences (no new association), each weighted by
its score and by the plane-to-plane information matrix (C_ref + R C_src R^T)^-1 of generalized ICP, C from the
``plane_neighbours`` nearest points of its own patch with the eigenvalues set to (``plane_epsilon``, 1, 1). Why: a
LiDAR samples a plane in a pattern fixed to the sensor (rings on the road, azimuth steps along walls), so points
matched on a plane are pulled toward zero motion within it; Procrustes counts that pull, the plane-to-plane residual
only the offset along the normal. Measured on the shipped network's correspondences (one pass per order, with the
0.1 m kernel of rdmnet_small.yaml): real KITTI 09 RTE 14.0 -> 3.8 cm, simulated KITTI 08 21.5 -> 11.4 cm, the
answers' shortfall along the motion mostly gone.

Everything is batched torch on the input device (the 3x3 SVDs included).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from ..geometry import twist_exp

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
    weights = weights.masked_fill(weights < weight_thresh, 0.0)
    weights = (weights / (weights.sum(dim=1, keepdim=True) + eps)).unsqueeze(2)
    src_c = (src_points * weights).sum(dim=1, keepdim=True)
    ref_c = (ref_points * weights).sum(dim=1, keepdim=True)
    h = (src_points - src_c).transpose(1, 2) @ (weights * (ref_points - ref_c))
    u, _, vh = torch.linalg.svd(h)
    v, ut = vh.transpose(1, 2), u.transpose(1, 2)
    # v diag(1, 1, sign det(v u^T)) as a column scaling: the same bits as the product with the diagonal matrix
    sign = torch.sign(torch.det(v @ ut))
    r = torch.cat([v[:, :, :2], v[:, :, 2:] * sign[:, None, None]], dim=2) @ ut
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


def _hypothesis_residuals(ref: Tensor, src: Tensor, transforms: Tensor) -> Tensor:
    """|ref_i - T_p src_i| (P, N) for every transform T_p (P, 4, 4): the rotations of all P as one (N, 3) x (3, 3P)
    product instead of P batched (N, 3) x (3, 3) ones (x3 faster at P = 100, N = 1400; the products may round
    differently in the last bit)."""
    p, n = transforms.shape[0], src.shape[0]
    rotations_t = transforms[:, :3, :3].transpose(1, 2).permute(1, 0, 2).reshape(3, 3 * p)  # [R_0^T ... R_P^T]
    moved = (src @ rotations_t).view(n, p, 3).transpose(0, 1) + transforms[:, None, :3, 3]
    return torch.linalg.norm(ref[None] - moved, dim=2)


def _se3_exp(xi: Tensor) -> Tensor:
    """exp of the twist [[omega]x, v; 0, 0] (xi = (omega, v), 6 finite values; same dtype and device): the closed
    form of :func:`rdmnet_core.geometry.twist_exp` (float64 on the host), the same matrix as
    torch.linalg.matrix_exp to rounding without its scaling-and-squaring (80 us a call on the CPU); under autograd
    the differentiable matrix exponential itself."""
    if xi.requires_grad:
        twist = torch.zeros(4, 4, dtype=xi.dtype, device=xi.device)
        twist[:3, :3] = _skew(xi[None, :3])[0]
        twist[:3, 3] = xi[3:]
        return torch.linalg.matrix_exp(twist)
    omega_v = xi.detach().cpu().double().numpy()
    T = twist_exp(np.concatenate([omega_v[3:], omega_v[:3]]))  # twist_exp takes (v, omega)
    return torch.from_numpy(T).to(dtype=xi.dtype, device=xi.device)


def _skew(v: Tensor) -> Tensor:
    """(N, 3) -> (N, 3, 3) cross-product matrices [v]x."""
    zero = torch.zeros_like(v[:, 0])
    return torch.stack([torch.stack([zero, -v[:, 2], v[:, 1]], 1),
                        torch.stack([v[:, 2], zero, -v[:, 0]], 1),
                        torch.stack([-v[:, 1], v[:, 0], zero], 1)], 1)


def _normal_equations(p: Tensor, info: Tensor, info_e: Tensor, w: Tensor) -> Tuple[Tensor, Tensor]:
    """sum_i w_i J_i^T W_i J_i (6, 6) and sum_i w_i J_i^T W_i e_i (6,) for J_i = d(exp(xi) p_i)/d(omega, v) at
    xi = 0 = [-[p_i]x, I], W_i = info_i, info_e = W_i e_i, by cross products instead of (N, 6, 3) matrix products:
    J^T W = [[p]x W; W] (as [p]x^T = -[p]x), and a row g of it times -[p]x is (p x g)^T."""
    pw = p[:, :, None].expand(-1, -1, 3)
    jt_info = torch.cat([torch.linalg.cross(pw, info, dim=1), info], dim=1) * w[:, None, None]  # (N, 6, 3)
    rotational = torch.linalg.cross(p[:, None, :].expand(-1, 6, 3), jt_info, dim=2).sum(0)
    hessian = torch.cat([rotational, jt_info.sum(0)], dim=1)
    wg = info_e * w[:, None]
    grad = torch.cat([torch.linalg.cross(p, wg, dim=1).sum(0), wg.sum(0)])
    return hessian, grad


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
                 selection_radius: Optional[float] = None, selection_steps: int = 0, plane_steps: int = 0,
                 plane_neighbours: int = 8, plane_epsilon: float = 1e-3, plane_kernel: Optional[float] = None):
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
        self.plane_steps = int(plane_steps)
        self.plane_neighbours = int(plane_neighbours)
        self.plane_epsilon = float(plane_epsilon)
        self.plane_kernel = None if plane_kernel is None else float(plane_kernel)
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
        if self.confidence_threshold >= 0 and k > 0:
            return self._sparse_correspondence_matrix(real, k, row_dustbin if self.use_dustbin else None,
                                                      col_dustbin if self.use_dustbin else None,
                                                      ref_knn_masks, src_knn_masks)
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

    def _sparse_correspondence_matrix(self, real: Tensor, k: int, row_dustbin: Optional[Tensor],
                                      col_dustbin: Optional[Tensor], ref_knn_masks: Tensor, src_knn_masks: Tensor
                                      ) -> Tensor:
        """The rule above with the tests run on the (B, K, k) top-k picks only, then scattered as booleans: with
        confidence_threshold >= 0 an entry that is no pick (0 in the dense form) passes no test, so the same matrix
        without the dense score copies and comparisons."""
        if k == 1:  # the maximum: top-1 of torch.topk, ties to the first index as torch.max (tested)
            ref_scores, ref_idx = real.max(dim=2, keepdim=True)
            src_scores, src_idx = real.max(dim=1, keepdim=True)
        else:
            ref_scores, ref_idx = real.topk(k=k, dim=2)
            src_scores, src_idx = real.topk(k=k, dim=1)
        b = real.shape[0]
        # a pick passes the score tests and joins two valid points (the masks on the picks, not on the matrix)
        ref_ok = (ref_scores > self.confidence_threshold) & ref_knn_masks[:, :, None] & \
            src_knn_masks.gather(1, ref_idx.reshape(b, -1)).view_as(ref_idx)
        src_ok = (src_scores > self.confidence_threshold) & src_knn_masks[:, None, :] & \
            ref_knn_masks.gather(1, src_idx.reshape(b, -1)).view_as(src_idx)
        if row_dustbin is not None:
            ref_ok &= ref_scores > row_dustbin
            src_ok &= src_scores > col_dustbin
        corr = torch.zeros(real.shape, dtype=torch.bool, device=real.device).scatter_(2, ref_idx, ref_ok)
        src_corr = torch.zeros_like(corr).scatter_(1, src_idx, src_ok)
        return corr.logical_and_(src_corr) if self.mutual else corr.logical_or_(src_corr)

    def forward(self, ref_knn_points: Tensor, src_knn_points: Tensor, ref_knn_masks: Tensor, src_knn_masks: Tensor,
                score_mat: Tensor, global_scores: Optional[Tensor] = None, ref_patch_ids: Optional[Tensor] = None,
                src_patch_ids: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """-> (ref_corr_points (C, 3), src_corr_points (C, 3), corr_scores (C,), estimated_transform (4, 4) src->ref).
        Correspondence order: row-major over (patch, ref row, src col). ``ref_patch_ids`` / ``src_patch_ids`` (B,)
        (optional, the patches' coarse nodes): pairs with the same id hold the same patch of that side, so its
        points' plane covariances are computed once (a node is in several coarse pairs)."""
        score_mat = torch.exp(score_mat)
        corr_mat = self.compute_correspondence_matrix(score_mat, ref_knn_masks, src_knn_masks)
        if self.use_dustbin:
            score_mat = score_mat[:, :-1, :-1]
        b_idx, r_idx, s_idx = torch.nonzero(corr_mat, as_tuple=True)
        ref_corr = ref_knn_points[b_idx, r_idx]
        src_corr = src_knn_points[b_idx, s_idx]
        # the scores of the picks only (the official product with the 0/1 matrix leaves them as they are)
        scores = score_mat[b_idx, r_idx, s_idx]
        if self.use_global_score and global_scores is not None:
            scores = scores * global_scores[b_idx]
        transform = self.local_to_global(ref_corr, src_corr, scores, b_idx)
        if self.plane_steps > 0 and ref_corr.shape[0] > 0:
            # both sides in one batch (one eigh, one top-k): each covariance is its own patch's alone
            n, b = ref_corr.shape[0], ref_knn_points.shape[0]
            keys = None  # patch identities of the joint batch: even ids the ref side's, odd the src side's
            if ref_patch_ids is not None and src_patch_ids is not None:
                keys = torch.cat([2 * ref_patch_ids, 2 * src_patch_ids + 1])
            cov = self.plane_covariances(torch.cat([ref_knn_points, src_knn_points]),
                                         torch.cat([ref_knn_masks, src_knn_masks]),
                                         torch.cat([b_idx, b_idx + b]), torch.cat([r_idx, s_idx]), keys)
            transform = self.plane_to_plane(ref_corr, src_corr, scores, transform, cov[:n], cov[n:])
        return ref_corr, src_corr, scores, transform

    def plane_covariances(self, knn_points: Tensor, knn_masks: Tensor, patch_idx: Tensor, point_idx: Tensor,
                          patch_keys: Optional[Tensor] = None) -> Tensor:
        """(C, 3, 3) plane-like covariance of each correspondence point from its `plane_neighbours` nearest valid
        points in its own patch: eigenvalues set to (plane_epsilon, 1, 1) along the PCA axes; the identity (a
        point-to-point term) where fewer than 3 neighbours exist. ``patch_keys`` (B,): patches with equal keys are
        equal (default: all distinct)."""
        # A patch point picked more than once (from its row and from columns, by several columns, or in another
        # pair of the same node) is solved once, at its first occurrence.
        keys = point_idx + knn_points.shape[1] * (patch_idx if patch_keys is None else patch_keys[patch_idx])
        unique, inverse = torch.unique(keys, return_inverse=True)
        if unique.shape[0] == keys.shape[0]:
            return self._plane_covariances(knn_points, knn_masks, patch_idx, point_idx)
        first = torch.full_like(unique, keys.shape[0]).scatter_reduce_(
            0, inverse, torch.arange(keys.shape[0], device=keys.device), "amin")
        return self._plane_covariances(knn_points, knn_masks, patch_idx[first], point_idx[first])[inverse]

    def _plane_covariances(self, knn_points: Tensor, knn_masks: Tensor, patch_idx: Tensor, point_idx: Tensor
                           ) -> Tensor:
        patches = knn_points[patch_idx]  # (C, K, 3)
        centre = knn_points[patch_idx, point_idx]  # (C, 3)
        dist = torch.linalg.norm(patches - centre[:, None], dim=2)
        dist = torch.where(knn_masks[patch_idx], dist, torch.full_like(dist, float("inf")))
        near_dist, near = torch.topk(dist, min(self.plane_neighbours, patches.shape[1]), dim=1, largest=False)
        valid = torch.isfinite(near_dist)[..., None]
        nbrs = torch.gather(patches, 1, near[..., None].expand(-1, -1, 3)).double()
        count = valid.sum(1).clamp_min(1)  # (C, 1)
        mean = (nbrs * valid).sum(1) / count
        dev = (nbrs - mean[:, None]) * valid
        _, axes = torch.linalg.eigh(dev.transpose(1, 2) @ dev / count[..., None])  # ascending: axes[..., 0] = normal
        shape = torch.tensor([self.plane_epsilon, 1.0, 1.0], dtype=axes.dtype, device=axes.device)
        cov = (axes * shape) @ axes.transpose(1, 2)  # axes diag(shape) axes^T (the column scaling: the same bits)
        eye = torch.eye(3, dtype=cov.dtype, device=cov.device).expand_as(cov)
        return torch.where((count >= 3)[..., None], cov, eye)

    def plane_to_plane(self, ref_corr: Tensor, src_corr: Tensor, scores: Tensor, transform: Tensor,
                       ref_cov: Tensor, src_cov: Tensor) -> Tensor:
        """`plane_steps` Gauss-Newton steps T <- exp(xi) T minimising sum w_i e_i^T (C_ref + R C_src R^T)^-1 e_i,
        e_i = T src_i - ref_i, over the correspondences within `acceptance_radius` (re-gated each step). With
        `plane_kernel` (m) each step is reweighted by a Geman-McClure kernel of the Mahalanobis residual, scaled so
        that an offset of `plane_kernel` along a shared normal keeps 1/4 of its weight: a wrong match 0.3 m off its
        plane weighs as much as one 7 m off in a point-to-point sum (1/plane_epsilon), and a few of them decide the
        pose of a pair with few correspondences (real seq 00 turns: 0.6 -> 3 deg without the kernel). The input
        transform comes back unchanged if fewer than 6 correspondences are inliers or a step is not finite."""
        dtype = transform.dtype
        src, ref, w = src_corr.double(), ref_corr.double(), scores.double()
        current = transform.double()
        eye6 = torch.eye(6, dtype=src.dtype, device=src.device)
        for _ in range(self.plane_steps):
            rotation = current[:3, :3]
            moved = src @ rotation.T + current[:3, 3]
            err = moved - ref
            inlier = torch.linalg.norm(err, dim=1) < self.acceptance_radius
            if int(inlier.sum()) < 6:
                break
            info = torch.linalg.inv(ref_cov[inlier] + rotation @ src_cov[inlier] @ rotation.T)
            p, e, wi = moved[inlier], err[inlier], w[inlier]
            info_e = (info @ e[..., None])[..., 0]  # (N, 3)
            if self.plane_kernel is not None:
                scale2 = self.plane_kernel ** 2 / (2.0 * self.plane_epsilon)
                mahalanobis2 = (e * info_e).sum(1)
                wi = wi / (1.0 + mahalanobis2 / scale2) ** 2
            hessian, grad = _normal_equations(p, info, info_e, wi)
            xi = -torch.linalg.solve(hessian + 1e-9 * eye6, grad)
            if not bool(torch.isfinite(xi).all()):
                break
            current = _se3_exp(xi) @ current
        return current.to(dtype)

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
            residuals = _hypothesis_residuals(v_ref, v_src, hyps)  # (P, Nv)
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

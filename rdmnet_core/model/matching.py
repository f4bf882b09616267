"""Coarse level of RDMNet: patches around superpoints, superpoint matching and ground-truth node pairs.

A *patch* is a superpoint (kept voted node) plus up to `point_limit` of the nearest stage-2 points that have it as
their nearest superpoint. Patch indices are local to one cloud; the sentinel (padding) index is the number of that
cloud's points, so gathering from points padded with one extra (zero) row gives the patch points.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor, nn

__all__ = ["pairwise_sq_distance", "point_to_node_partition", "gather_patches", "SuperPointMatching",
           "get_node_correspondences", "SuperPointTargetGenerator"]


def pairwise_sq_distance(x: Tensor, y: Tensor, normalized: bool = False) -> Tensor:
    """Squared distances as the official helper: x^2 - 2xy + y^2 (or 2 - 2xy for unit vectors), clamped at 1e-12
    (RDMNet's clamp keeps sqrt differentiable). x (..., N, C), y (..., M, C) -> (..., N, M)."""
    xy = torch.matmul(x, y.transpose(-1, -2))
    if xy.requires_grad:  # autograd: the official expression
        sq = 2.0 - 2.0 * xy if normalized else (torch.sum(x ** 2, dim=-1).unsqueeze(-1) - 2 * xy
                                                + torch.sum(y ** 2, dim=-1).unsqueeze(-2))
        return sq.clamp(min=1e-12)
    # In place on the product: the same roundings as the official expression (-2 xy is exact, and a + b rounds as
    # b + a), without its (N, M) temporaries, each a fresh allocation that page-faults (160 x 5500 on one thread:
    # 2.6 ms against 0.3 ms).
    xy.mul_(-2.0)
    if normalized:
        xy.add_(2.0)
    else:
        xy.add_(torch.sum(x ** 2, dim=-1).unsqueeze(-1)).add_(torch.sum(y ** 2, dim=-1).unsqueeze(-2))
    return xy.clamp_(min=1e-12)


def point_to_node_partition(points: Tensor, nodes: Tensor, point_limit: int, chunk_elements: int = 1 << 22
                            ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Assign each point to its nearest node and collect, per node, its `point_limit` nearest own points.

    points (N, 3), nodes (M, 3) of ONE cloud -> (point_to_node (N,) int64, node_masks (M,) bool (node owns >= 1
    point), node_knn_indices (M, point_limit) int64 local indices in ascending distance, sentinel N,
    node_knn_masks (M, point_limit) bool).

    Exactly the official decisions: nearest node by the official float32 x^2 - 2xy + y^2 distance (clamped at
    1e-12) and the official masked top-k per node, both evaluated on blocks of at most `chunk_elements` entries of
    the (M, N) distance matrix (the same float32 values as the dense matrix, checked bitwise by the golden test),
    so the working memory is bounded instead of O(M * N); time stays O(M * N)."""
    if points.ndim != 2 or nodes.ndim != 2 or points.shape[1] != 3 or nodes.shape[1] != 3:
        raise ValueError(f"points/nodes must be (N, 3)/(M, 3), got {tuple(points.shape)}/{tuple(nodes.shape)}")
    n, m = points.shape[0], nodes.shape[0]
    device = points.device
    knn = torch.full((m, point_limit), n, dtype=torch.long, device=device)
    if m == 0 or n == 0:
        return (torch.zeros(n, dtype=torch.long, device=device), torch.zeros(m, dtype=torch.bool, device=device),
                knn, torch.zeros((m, point_limit), dtype=torch.bool, device=device))
    k = min(point_limit, n)
    if m * n <= int(chunk_elements):
        # One block holds the whole matrix (a keyframe pair: 160 x 5500), the official blocks are that block: one
        # distance matrix for both passes, and the masked rows are built from the minima (an entry keeps its
        # distance iff it is its column's minimum) instead of comparing every entry.
        own_sq, point_to_node = pairwise_sq_distance(nodes, points).min(dim=0)
        node_masks = torch.zeros(m, dtype=torch.bool, device=device)
        node_masks[point_to_node] = True
        _sorted_patches(point_to_node, own_sq, knn, k)
        return point_to_node, node_masks, knn, knn < n
    else:
        point_to_node, node_masks = _blocked_patches(points, nodes, knn, k, int(chunk_elements))
    knn_masks = point_to_node[knn.clamp_max(n - 1)] == torch.arange(m, device=device)[:, None]
    knn_masks[:, k:] = False
    knn = knn.masked_fill(~knn_masks, n)
    return point_to_node, node_masks, knn, knn_masks


def _sorted_patches(point_to_node: Tensor, own_sq: Tensor, knn: Tensor, k: int) -> None:
    """knn[:, :k] of every node (own points in ascending distance, then the sentinel) without the (M, N) top-k
    where it gives the same answer. The masked top-k row of a node holds its own distances and 1e12 elsewhere, so
    its k smallest are its own points sorted by distance (one sort of the N minima) as long as no two of its first
    k + 1 distances are equal; a node with such a tie (1-2 of 160 on a real KITTI cloud) gets the official top-k on
    its row, whose order among equal values only that top-k reproduces."""
    m, n = knn.shape[0], own_sq.shape[0]
    by_distance = torch.argsort(own_sq, stable=True)
    order = by_distance[torch.argsort(point_to_node[by_distance], stable=True)]  # by node, then by distance
    node, dist = point_to_node[order], own_sq[order]
    counts = torch.bincount(point_to_node, minlength=m)
    rank = torch.arange(n, device=order.device) - (torch.cumsum(counts, 0) - counts)[node]
    tie = (node[1:] == node[:-1]) & (dist[1:] == dist[:-1]) & (rank[1:] <= k)
    official = torch.zeros(m, dtype=torch.bool, device=knn.device)
    official[node[1:][tie]] = True
    official[point_to_node[own_sq >= 1e12]] = True  # a distance the mask value does not exceed
    keep = (rank < k) & ~official[node]
    knn[node[keep], rank[keep]] = order[keep]
    rows = torch.nonzero(official).view(-1)
    if rows.numel():
        row_of = torch.full((m,), -1, dtype=torch.long, device=knn.device)
        row_of[rows] = torch.arange(rows.numel(), device=knn.device)
        own = torch.nonzero(official[point_to_node]).view(-1)
        masked = torch.full((rows.numel(), n), 1e12, dtype=own_sq.dtype, device=own_sq.device)
        masked[row_of[point_to_node[own]], own] = own_sq[own]
        top = masked.topk(k=k, dim=1, largest=False)[1]
        knn[rows, :k] = top.masked_fill(point_to_node[top] != rows[:, None], n)


def _blocked_patches(points: Tensor, nodes: Tensor, knn: Tensor, k: int, chunk_elements: int
                     ) -> Tuple[Tensor, Tensor]:
    """point_to_node_partition on blocks of at most `chunk_elements` distances; fills knn[:, :k] (top-k indices of
    each node's row, non-own points masked) and returns (point_to_node, node_masks)."""
    n, m = points.shape[0], nodes.shape[0]
    device = points.device
    block = max(1, chunk_elements // m)
    point_to_node = torch.empty(n, dtype=torch.long, device=device)
    for s in range(0, n, block):
        point_to_node[s:s + block] = pairwise_sq_distance(nodes, points[s:s + block]).min(dim=0)[1]
    node_masks = torch.zeros(m, dtype=torch.bool, device=device)
    node_masks[point_to_node] = True
    # Patches: the official top-k over each node's row with non-own points masked, on row blocks. Not a sort of the
    # own points: exact float32 distance ties occur (golden pairs A-C have them) and top-k orders them depending on
    # the whole row, which only the same top-k on the same row reproduces.
    rows = max(1, chunk_elements // n)
    for s in range(0, m, rows):
        node_ids = torch.arange(s, min(s + rows, m), device=device)
        sq = pairwise_sq_distance(nodes[s:s + rows], points)
        sq = sq.masked_fill_(point_to_node[None, :] != node_ids[:, None], 1e12)
        knn[s:s + rows, :k] = sq.topk(k=k, dim=1, largest=False)[1]
    return point_to_node, node_masks


def gather_patches(values: Tensor, knn_indices: Tensor) -> Tensor:
    """values (N, C) of one cloud, knn_indices (..., K) with sentinel N -> (..., K, C), sentinel rows zero."""
    padded = torch.cat([values, torch.zeros_like(values[:1])], dim=0)
    return padded[knn_indices]


class SuperPointMatching(nn.Module):
    """Global top-k superpoint pairs by s_ij = exp(-(2 - 2 cos)) on L2-normalised features, optionally dual-normalised
    s * s / (row_sum * col_sum); only nodes with masks True take part. Returns (ref_idx, src_idx, scores) in
    `torch.topk` order (descending score); indices refer to the full node lists.

    Memory: the (Mr, Ms) score matrix is never held whole. Row sums come from row blocks, column sums from column
    blocks (each block reduces complete rows / columns), then every row block keeps its own top-k candidates and one
    top-k over the candidates gives the global result; a block holds at most `chunk_elements` scores. Up to 1M
    pairs (about 1000 x 1000 superpoints) are one block, i.e. the official computation bit for bit; beyond, BLAS may
    round a block's dot products differently from the dense product (scores within ~1e-7 relative)."""

    def __init__(self, num_correspondences: int, dual_normalization: bool = True, chunk_elements: int = 1 << 20):
        super().__init__()
        self.num_correspondences = int(num_correspondences)
        self.dual_normalization = bool(dual_normalization)
        self.chunk_elements = int(chunk_elements)

    @staticmethod
    def _similarity(ref: Tensor, src: Tensor) -> Tensor:
        return torch.exp(-pairwise_sq_distance(ref, src, normalized=True))

    def forward(self, ref_feats: Tensor, src_feats: Tensor, ref_masks: Optional[Tensor] = None,
                src_masks: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor]:
        if ref_masks is None:
            ref_masks = torch.ones(ref_feats.shape[0], dtype=torch.bool, device=ref_feats.device)
        if src_masks is None:
            src_masks = torch.ones(src_feats.shape[0], dtype=torch.bool, device=src_feats.device)
        ref_indices = torch.nonzero(ref_masks, as_tuple=True)[0]
        src_indices = torch.nonzero(src_masks, as_tuple=True)[0]
        ref, src = ref_feats[ref_indices], src_feats[src_indices]
        nr, ns = ref.shape[0], src.shape[0]
        if nr == 0 or ns == 0:
            empty = ref_indices.new_zeros(0)
            return empty, empty.clone(), ref_feats.new_zeros(0)
        rows = max(1, self.chunk_elements // ns)
        if self.dual_normalization:
            row_sums = torch.cat([self._similarity(ref[i:i + rows], src).sum(dim=1) for i in range(0, nr, rows)])
            cols = max(1, self.chunk_elements // nr)
            col_sums = torch.cat([self._similarity(ref, src[j:j + cols]).sum(dim=0) for j in range(0, ns, cols)])
        k = min(self.num_correspondences, nr * ns)
        cand_scores, cand_flat = [], []
        for i in range(0, nr, rows):
            scores = self._similarity(ref[i:i + rows], src)
            if self.dual_normalization:
                scores = (scores / row_sums[i:i + rows, None]) * (scores / col_sums[None, :])
            top, flat = scores.reshape(-1).topk(k=min(k, scores.numel()), largest=True)
            cand_scores.append(top)
            cand_flat.append(flat + i * ns)
        cand_scores, cand_flat = torch.cat(cand_scores), torch.cat(cand_flat)
        if len(cand_flat) > k or rows < nr:
            corr_scores, sel = cand_scores.topk(k=k, largest=True)
            flat = cand_flat[sel]
        else:
            corr_scores, flat = cand_scores, cand_flat
        return ref_indices[flat // ns], src_indices[flat % ns], corr_scores


def _apply_transform(points: Tensor, transform: Tensor) -> Tensor:
    return torch.matmul(points, transform[:3, :3].transpose(-1, -2)) + transform[:3, 3]


@torch.no_grad()
def get_node_correspondences(ref_nodes: Tensor, src_nodes: Tensor, ref_knn_points: Tensor, src_knn_points: Tensor,
                             transform: Tensor, pos_radius: float, ref_masks: Tensor, src_masks: Tensor,
                             ref_knn_masks: Tensor, src_knn_masks: Tensor, chunk_size: int = 4096
                             ) -> Tuple[Tensor, Tensor]:
    """Ground-truth superpoint pairs (training targets / coarse-precision metric).

    src is moved by `transform` (src -> ref). Candidate pairs are node pairs (both non-empty) whose enclosing
    spheres, grown by `pos_radius`, intersect. Overlap = mean of the fractions of ref-patch and src-patch points with
    a partner closer than `pos_radius`. Returns (corr_indices (G, 2) [ref, src] in row-major order, overlaps (G,))
    for pairs with overlap > 0. Candidates are processed in chunks to bound the (chunk, K, K) distance memory."""
    src_nodes = _apply_transform(src_nodes, transform)
    src_knn_points = _apply_transform(src_knn_points, transform)
    node_mask_mat = ref_masks[:, None] & src_masks[None, :]
    ref_max = torch.linalg.norm(ref_knn_points - ref_nodes[:, None], dim=-1).masked_fill(~ref_knn_masks, 0.0).max(1)[0]
    src_max = torch.linalg.norm(src_knn_points - src_nodes[:, None], dim=-1).masked_fill(~src_knn_masks, 0.0).max(1)[0]
    dist_mat = torch.sqrt(pairwise_sq_distance(ref_nodes, src_nodes))
    intersect = ((ref_max[:, None] + src_max[None, :] + pos_radius - dist_mat) > 0) & node_mask_mat
    sel_ref, sel_src = torch.nonzero(intersect, as_tuple=True)
    overlaps = []
    for s in range(0, sel_ref.shape[0], chunk_size):
        r_i, s_i = sel_ref[s:s + chunk_size], sel_src[s:s + chunk_size]
        rm, sm = ref_knn_masks[r_i], src_knn_masks[s_i]
        d = pairwise_sq_distance(ref_knn_points[r_i], src_knn_points[s_i])
        d = d.masked_fill(~(rm[:, :, None] & sm[:, None, :]), 1e12)
        close = d < pos_radius ** 2
        ref_ov = torch.count_nonzero(close.sum(-1), dim=-1).float() / rm.sum(-1).float()
        src_ov = torch.count_nonzero(close.sum(-2), dim=-1).float() / sm.sum(-1).float()
        overlaps.append((ref_ov + src_ov) / 2)
    overlaps = torch.cat(overlaps) if overlaps else torch.zeros(0, device=ref_nodes.device)
    keep = overlaps > 0
    return torch.stack([sel_ref[keep], sel_src[keep]], dim=1), overlaps[keep]


class SuperPointTargetGenerator(nn.Module):
    """Training targets for the coarse loss: the GT node pairs with overlap > `overlap_threshold`, of which at most
    `num_targets` are drawn at random without replacement (a torch.Generator makes the draw reproducible)."""

    def __init__(self, num_targets: int, overlap_threshold: float):
        super().__init__()
        self.num_targets = int(num_targets)
        self.overlap_threshold = float(overlap_threshold)

    def forward(self, gt_corr_indices: Tensor, gt_corr_overlaps: Tensor, generator: Optional[torch.Generator] = None
                ) -> Tuple[Tensor, Tensor, Tensor]:
        """(G, 2) pairs, (G,) overlaps -> (ref indices (T,), src indices (T,), overlaps (T,))."""
        keep = gt_corr_overlaps > self.overlap_threshold
        indices, overlaps = gt_corr_indices[keep], gt_corr_overlaps[keep]
        if indices.shape[0] > self.num_targets:
            sel = torch.randperm(indices.shape[0], generator=generator, device="cpu")[:self.num_targets]
            sel = sel.to(indices.device)
            indices, overlaps = indices[sel], overlaps[sel]
        return indices[:, 0], indices[:, 1], overlaps

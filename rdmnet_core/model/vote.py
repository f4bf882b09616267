"""RDMNet vote layer and greedy non-maximum suppression of the voted nodes.

Voting moves every coarse node (stacked ref+src) by a regressed offset (clamped per axis) towards a stable,
repeatable location, and refines its feature with a regressed residual. NMS then thins the voted nodes so that no two
kept nodes of one cloud lie closer than the NMS radius; it is greedy in node *index* order (not score order), as the
official code.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["VoteLayer", "radius_neighbors_dense", "greedy_nms", "nms_mask"]


class VoteLayer(nn.Module):
    """MLP (Linear + LayerNorm + ReLU per width in `mlps`) -> `ctr_reg` Linear(mlps[-1] -> 3 + input_dim).

    Columns 0..2 of the regression are xyz offsets clamped to +-max_translate_range (per axis); the others are a
    feature residual: voted_feats = LayerNorm(feats + residual). State-dict names: mlp_modules.{0,1,3,4},
    ctr_reg, out_proj.0."""

    def __init__(self, input_dim: int, mlps: Sequence[int], max_translate_range: Sequence[float]):
        super().__init__()
        layers = []
        width = input_dim
        for out in mlps:
            layers += [nn.Linear(width, out), nn.LayerNorm(out), nn.ReLU()]
            width = out
        self.mlp_modules = nn.Sequential(*layers)
        self.ctr_reg = nn.Linear(width, 3 + input_dim)
        self.out_proj = nn.Sequential(nn.LayerNorm(input_dim))
        rng = [float(r) for r in (max_translate_range if np.ndim(max_translate_range) else [max_translate_range] * 3)]
        if len(rng) != 3 or min(rng) < 0:
            raise ValueError(f"max_translate_range must be 3 non-negative values, got {max_translate_range}")
        self.max_translate_range: Tuple[float, float, float] = tuple(rng)  # plain config, not a buffer (not in ckpt)

    def forward(self, points: Tensor, feats: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """points (N, 3), feats (N, C) -> (voted_points (N, 3), voted_feats (N, C), raw ctr_reg output (N, 3 + C))."""
        raw = self.ctr_reg(self.mlp_modules(feats))
        limit = torch.tensor(self.max_translate_range, dtype=raw.dtype, device=raw.device)
        offsets = torch.maximum(torch.minimum(raw[:, :3], limit), -limit)
        voted_points = points + offsets
        voted_feats = self.out_proj(feats + raw[:, 3:])
        return voted_points, voted_feats, raw


def _cloud_slices(lengths: Tensor) -> list:
    lens = [int(x) for x in lengths.tolist()]
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(int)
    return [(int(s), int(s) + n) for s, n in zip(starts, lens)]


def radius_neighbors_dense(points: Tensor, lengths: Tensor, radius: float, neighbor_limit: int) -> Tensor:
    """Radius search of stacked points in themselves, per cloud (O(N^2) memory per cloud: meant for the few hundred
    coarse nodes). Exact canonical float32 arithmetic: d2 = (dx*dx + dy*dy) + dz*dz, neighbour iff d2 < r*r (strict),
    rows sorted by (d2, index), truncated to `neighbor_limit`, padded with sentinel = len(points).
    Returns (N, W) int64 global indices, W = min(limit, largest count)."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    n_total = points.shape[0]
    if int(lengths.sum()) != n_total:
        raise ValueError(f"lengths {lengths.tolist()} do not sum to {n_total} points")
    p = points.to(torch.float32)
    r2 = torch.tensor(np.float32(radius) * np.float32(radius), dtype=torch.float32, device=p.device)
    clouds = []
    for start, end in _cloud_slices(lengths):
        # per axis on contiguous (n, n) differences: the same operations as on the (n, n, 3) difference tensor,
        # whose strided channel slices are several times slower
        x, y, z = p[start:end].T.contiguous()
        dx, dy, dz = x[:, None] - x[None, :], y[:, None] - y[None, :], z[:, None] - z[None, :]
        d2 = (dx * dx + dy * dy) + dz * dz
        valid = d2 < r2
        clouds.append((start, d2.masked_fill(~valid, float("inf")), valid.sum(1)))
    width = min(max([int(c.max()) for _, _, c in clouds if c.numel()], default=0), int(neighbor_limit))
    out = torch.full((n_total, width), n_total, dtype=torch.long, device=p.device)
    for start, key, count in clouds:
        order = _nearest_first(key, width)
        col = torch.arange(order.shape[1], device=p.device)
        out[start:start + key.shape[0], :order.shape[1]] = torch.where(
            col[None, :] < count[:, None], order + start, torch.full_like(order, n_total))
    return out


def _nearest_first(key: Tensor, width: int) -> Tensor:
    """The first `width` columns of each row in (key, column index) order (a stable sort of the row), by a top-k
    of width + 1 (an edge's NMS rows: at most 5 of ~250 nodes within the radius): the same columns wherever no two finite keys among those width + 1 are
    equal; rows with such a tie get the stable sort."""
    w = min(width, key.shape[1])
    if w == 0 or key.shape[0] == 0:
        return torch.zeros((key.shape[0], w), dtype=torch.long, device=key.device)
    vals, order = key.topk(min(w + 1, key.shape[1]), dim=1, largest=False)
    tied = ((vals[:, 1:] == vals[:, :-1]) & torch.isfinite(vals[:, 1:])).any(1)
    order = order[:, :w]
    rows = torch.nonzero(tied).view(-1)
    if rows.numel():
        order[rows] = torch.sort(key[rows], dim=1, stable=True).indices[:, :w]
    return order


def greedy_nms(neighbors: Tensor) -> Tensor:
    """Greedy NMS in index order: node i is kept iff none of the nodes in its neighbour row is already kept.

    Only row entries j < i matter (later nodes are not yet decided, the node itself is not kept yet). This is the
    lexicographically-first maximal independent set of the directed "j < i in row i" graph, solved here in rounds
    instead of a per-node loop: a node becomes *kept* once all its earlier neighbours are *suppressed*, and
    *suppressed* as soon as one earlier neighbour is kept. Each round settles at least the lowest undecided node,
    and in practice a few dozen rounds settle all (the dependency chains are short). Exactly equal to the sequential
    greedy (tested). Works on any device; the sentinel (= number of nodes) marks padding."""
    n = neighbors.shape[0]
    device = neighbors.device
    if n == 0:
        return torch.zeros(0, dtype=torch.bool, device=device)
    own = torch.arange(n, device=device)[:, None]
    earlier = neighbors < own  # excludes sentinel (>= n) and self
    safe = torch.where(earlier, neighbors, torch.zeros_like(neighbors))
    UNDECIDED, KEPT, SUPPRESSED = 0, 1, 2
    state = torch.zeros(n, dtype=torch.int8, device=device)
    for _ in range(n):  # upper bound; loop exits after the dependency depth
        nb = state[safe]
        any_kept = ((nb == KEPT) & earlier).any(1)
        all_suppressed = ((nb == SUPPRESSED) | ~earlier).all(1)
        undecided = state == UNDECIDED
        new_state = torch.where(undecided & any_kept, torch.full_like(state, SUPPRESSED), state)
        new_state = torch.where(undecided & ~any_kept & all_suppressed, torch.full_like(state, KEPT), new_state)
        if not bool((new_state == UNDECIDED).any()):
            state = new_state
            break
        state = new_state
    return state == KEPT


def nms_mask(voted_points: Tensor, lengths: Tensor, radius: float, neighbor_limit: int) -> Tensor:
    """Boolean keep-mask of the stacked voted nodes (greedy in index order, neighbours searched per cloud with the
    canonical float32 radius search, `neighbor_limit` nearest only, as the official NMS)."""
    return greedy_nms(radius_neighbors_dense(voted_points, lengths, radius, neighbor_limit))

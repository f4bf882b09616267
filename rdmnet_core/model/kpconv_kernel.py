"""The sparse KPConv correlation as one compiled loop (numba, rdmnet_core.ops.jit): inference on CPU.

The fast torch path of :class:`~rdmnet_core.model.kpconv.KPConv` finds the non-zero influences with a distance
GEMM, a comparison, a flatnonzero and gathers, then sums projected features g = f W_k (N x K x Cout) with
``embedding_bag``: six passes over (pairs x kernel points) arrays and random reads of a table 15x the size of the
features. This kernel makes one pass over the real neighbour pairs of each query row and sums the raw neighbour
features per kernel point,

    a[row, k] = sum over the row's pairs (support - query offset x) of max(0, 1 - |x - k| / sigma) f[support]

(the features, 16-64 floats a row, stay in cache), then ONE GEMM gives out = a (M, K Cin) x W (K Cin, Cout): the
official formula's order of the sums (influence-weighted features, then the weights), about 2x faster than the torch
path. The distances are taken directly (x - k), so the result differs from the GEMM-expanded torch path by float32
rounding (~1e-7 relative; test_compiled_kernels). No autograd: training keeps the torch path.
"""
from __future__ import annotations

import numpy as np
import torch

from ..ops.jit import njit

__all__ = ["kpconv_correlation", "MAX_KERNEL_POINTS"]

_LANES = 16  # kernel points padded to 16 (two AVX2 vectors): the influence loop has a constant trip count
MAX_KERNEL_POINTS = _LANES  # larger kernels take the torch path
_FAR = np.float32(1e18)  # coordinate of the padding kernel points: never within sigma


@njit
def _weighted_features(x_aug, sup, row_start, kx, ky, kz, sigma2, neg_inv_sigma, feats, out):
    """out (M, K, Cin) += w[j] x f[support] for the kernel points j each pair reaches, compacted first without a
    branch (a pair reaches 1-2 of the 15; accumulating all 15, or branching on each, measured 1.5-3x slower)."""
    m, e_total, k, c_in = out.shape[0], sup.shape[0], out.shape[1], out.shape[2]
    w = np.empty(_LANES, np.float32)
    hits = np.empty(_LANES, np.int64)
    zero, one = np.float32(0.0), np.float32(1.0)
    for r in range(m):
        e1 = row_start[r + 1] if r + 1 < m else e_total
        acc = out[r]
        for e in range(row_start[r], e1):
            x0, x1, x2 = x_aug[0, e], x_aug[1, e], x_aug[2, e]
            for j in range(_LANES):  # no branch, a constant trip count: vectorised (sqrt included)
                d0 = x0 - kx[j]
                d1 = x1 - ky[j]
                d2 = x2 - kz[j]
                sq = (d0 * d0 + d1 * d1) + d2 * d2
                w[j] = one + np.sqrt(sq) * neg_inv_sigma if sq < sigma2 else zero
            n = 0
            for j in range(k):  # no branch: the hit count grows by the comparison
                hits[n] = j
                n += w[j] > zero
            f = feats[sup[e]]
            for t in range(n):
                j = hits[t]
                wj = w[j]
                for c in range(c_in):
                    acc[j, c] += wj * f[c]


def kpconv_correlation(geometry, kernel_points: torch.Tensor, sigma: float, feats: torch.Tensor,
                       weights: torch.Tensor) -> torch.Tensor:
    """sum_k (sum over each row's neighbours of influence_k x f) W_k: ``geometry`` a
    :class:`~rdmnet_core.model.kpconv_neighbors.NeighborGeometry`, feats (N, Cin), weights (K, Cin, Cout) float32
    CPU tensors -> (M, Cout), before the neighbour-count normalisation and the bias."""
    k, c_in, c_out = weights.shape
    m = geometry.num_rows
    if k > MAX_KERNEL_POINTS:
        raise ValueError(f"the compiled KPConv takes at most {MAX_KERNEL_POINTS} kernel points, got {k}")
    w = weights.detach()
    if not geometry.sup.shape[0]:
        return feats.new_zeros((m, c_out))
    lanes = np.full((3, _LANES), _FAR, np.float32)
    lanes[:, :k] = kernel_points.detach().numpy().T
    args = (geometry.x_aug.numpy(), geometry.sup.numpy(), geometry.row_start.numpy(), lanes[0], lanes[1], lanes[2],
            np.float32(sigma * sigma), np.float32(-1.0 / sigma), np.ascontiguousarray(feats.detach().numpy(), np.float32))
    a = np.zeros((m, k, c_in), np.float32)
    _weighted_features(*args, a)
    return torch.from_numpy(a).view(m, k * c_in) @ w.reshape(k * c_in, c_out)

"""Rigid KPConv (Thomas et al., ICCV 2019) and the KPConv-FPN blocks used by RDMNet / GeoTransformer.

State-dict names follow the official code so that its checkpoints load with strict=True:
`KPConv.{weights, bias, kernel_points}`, `norm.norm.*`, `unary1/unary2/unary_shortcut.{mlp, norm.norm}.*`,
`norm_conv.norm.*`.

Conventions (all from the official implementation, mirrored on purpose):
* Per-point features are (N, C); stacked clouds share one GroupNorm over (1, C, N): statistics span all points.
* Neighbour tables index the support array; index == len(supports) is padding, which sees a support point at
  +1e6 (influence 0) and a zero feature row.
* KPConv output = sum_k W_k sum_h max(0, 1 - |x_h - q - k_k| / sigma) f_h, divided by the number of neighbours
  whose feature SUM is > 0 (at least 1), plus bias.

Memory: the (M, H, K, C) tensor of the textbook formula is never built. Rows are processed in chunks: influences
(m, H, K) and gathered features (m, H, C) give (m, K, C) by a batched matmul, then one (m, K*C) x (K*C, Cout) GEMM.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "kernel_point_disposition", "KPConv", "GroupNorm", "UnaryBlock", "LastUnaryBlock", "ConvBlock",
    "ResidualBlock", "maxpool", "nearest_upsample",
]

_CHUNK_ELEMENTS = 1 << 21  # 8 MB of float32 per intermediate and chunk: stays cache friendly, bounds memory
_PAD_DISTANCE = 1e6


def kernel_point_disposition(kernel_size: int = 15, shell_radius: float = 0.66) -> np.ndarray:
    """Unit-radius rigid kernel: one point at the centre, the others spread on a sphere of radius `shell_radius`.

    For 15 points the 14 shell directions are the 6 face normals and the 8 vertices of a cube (the directions of
    the 14 vertices of a rhombic dodecahedron, a well-spread symmetric set); other sizes use a Fibonacci sphere. The official
    code loads an optimised disposition from a file (first point at the origin, others at radius ~0.66); trained
    checkpoints carry their own `kernel_points`, so this only matters for freshly initialised models.
    """
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    n = kernel_size - 1
    if n == 14:
        axes = np.concatenate([np.eye(3), -np.eye(3)])
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T / np.sqrt(3)
        dirs = np.concatenate([axes, corners])
    else:
        i = np.arange(n) + 0.5
        z = 1 - 2 * i / max(n, 1)
        phi = np.pi * (1 + 5 ** 0.5) * i
        rho = np.sqrt(1 - z ** 2)
        dirs = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)
    return np.concatenate([np.zeros((1, 3)), shell_radius * dirs]).astype(np.float32)


def _init_kernel_points(kernel_size: int, radius: float) -> torch.Tensor:
    """Disposition scaled by the conv radius, randomly rotated about z, with N(0, 0.01) jitter (as the
    official init); drawn from torch's default generator, so torch.manual_seed makes it reproducible."""
    base = torch.from_numpy(kernel_point_disposition(kernel_size))
    theta = float(torch.rand(()) * 2 * math.pi)
    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pts = base @ rot.T + 0.01 * torch.randn(base.shape)
    pts[0] = 0.0  # keep the centre point exactly at the centre
    return (pts * radius).to(torch.float32)


def _rows_per_chunk(width: int, per_row_cols: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(1, width * per_row_cols))


def _gather_rows(x_padded: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """x_padded[indices] for (m, H) indices -> (m, H, C); index_select on the flat index is the fast path."""
    return x_padded.index_select(0, indices.reshape(-1)).reshape(*indices.shape, x_padded.shape[1])


class KPConv(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 bias: bool = True):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.radius = float(radius)
        self.sigma = float(sigma)
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", _init_kernel_points(kernel_size, radius))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    def forward(self, s_feats: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor,
                neighbor_indices: torch.Tensor) -> torch.Tensor:
        """s_feats (N, Cin), q_points (M, 3), s_points (N, 3), neighbor_indices (M, H) -> (M, Cout)."""
        pad_pt = torch.full_like(s_points[:1], _PAD_DISTANCE)
        s_points_p = torch.cat([s_points, pad_pt], 0)
        s_feats_p = torch.cat([s_feats, torch.zeros_like(s_feats[:1])], 0)
        # "neighbour has a positive feature sum" is a per-support property: evaluate it once, gather later.
        positive = torch.cat([s_feats.sum(-1) > 0, s_feats.new_zeros(1, dtype=torch.bool)])
        m_total, h = neighbor_indices.shape
        k, cin = self.kernel_size, self.in_channels
        w_flat = self.weights.reshape(k * cin, self.out_channels)
        step = _rows_per_chunk(h, max(k, cin, k * cin // max(h, 1)))
        outs = []
        for a in range(0, m_total, step):
            idx = neighbor_indices[a:a + step]
            rel = _gather_rows(s_points_p, idx) - q_points[a:a + step, None, :]  # (m, H, 3)
            # Direct (not |a|^2 - 2ab + |b|^2) distances: no cancellation near kernel points, no (m, H, K, 3).
            dist = torch.cdist(rel, self.kernel_points.expand(rel.shape[0], k, 3),
                               compute_mode="donot_use_mm_for_euclid_dist")  # (m, H, K)
            influence = torch.clamp(1.0 - dist / self.sigma, min=0.0)
            feats = _gather_rows(s_feats_p, idx)  # (m, H, Cin)
            weighted = torch.bmm(influence.transpose(1, 2), feats)  # (m, K, Cin)
            out = weighted.reshape(-1, k * cin) @ w_flat  # (m, Cout)
            count = positive[idx].sum(-1).clamp(min=1)
            outs.append(out / count.unsqueeze(1).to(out.dtype))
        out = torch.cat(outs, 0) if outs else s_feats.new_zeros((0, self.out_channels))
        if self.bias is not None:
            out = out + self.bias
        return out

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"radius={self.radius:g}, sigma={self.sigma:g}")


class GroupNorm(nn.Module):
    """nn.GroupNorm applied to (N, C) features as one (1, C, N) sample (the official wrapper, key `norm.norm`)."""

    def __init__(self, num_groups: int, num_channels: int):
        super().__init__()
        self.norm = nn.GroupNorm(num_groups, num_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.transpose(0, 1).unsqueeze(0)).squeeze(0).transpose(0, 1)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU(0.1) (the activation optional)."""

    def __init__(self, in_channels: int, out_channels: int, group_norm: int, has_relu: bool = True,
                 bias: bool = True, negative_slope: float = 0.1):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels, bias=bias)
        self.norm = GroupNorm(group_norm, out_channels)
        self.negative_slope = negative_slope if has_relu else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.mlp(x))
        return x if self.negative_slope is None else F.leaky_relu(x, self.negative_slope)


class LastUnaryBlock(nn.Module):
    """Plain Linear (the decoder's last layer: features + overlap logit)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU(0.1)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 group_norm: int, negative_slope: float = 0.1):
        super().__init__()
        self.KPConv = KPConv(in_channels, out_channels, kernel_size, radius, sigma)
        self.norm = GroupNorm(group_norm, out_channels)
        self.negative_slope = negative_slope

    def forward(self, s_feats, q_points, s_points, neighbor_indices):
        x = self.KPConv(s_feats, q_points, s_points, neighbor_indices)
        return F.leaky_relu(self.norm(x), self.negative_slope)


def maxpool(x: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max over each row's neighbours; padding sees a zero row (so the max is >= 0 where a row is padded)."""
    x_p = torch.cat([x, torch.zeros_like(x[:1])], 0)
    if neighbor_indices.shape[0] == 0:
        return x.new_zeros((0, x.shape[1]))
    # A bag-max reads the rows in place: no (M, H, C) gather (bit-identical to gather + max).
    return F.embedding_bag(neighbor_indices, x_p, mode="max")


def nearest_upsample(x: torch.Tensor, upsample_indices: torch.Tensor) -> torch.Tensor:
    """Feature of the nearest coarse point (column 0 of the upsampling table; padding -> zero row)."""
    x_p = torch.cat([x, torch.zeros_like(x[:1])], 0)
    return x_p.index_select(0, upsample_indices[:, 0])


class ResidualBlock(nn.Module):
    """Bottleneck KPConv block: unary1 (in -> out/4) -> KPConv -> GN -> LReLU -> unary2 (-> out, no act) plus a
    shortcut (max-pooled over the neighbours when strided, Linear+GN when in != out), then LReLU(0.1)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 group_norm: int, strided: bool = False, negative_slope: float = 0.1):
        super().__init__()
        mid = out_channels // 4
        self.strided = strided
        self.negative_slope = negative_slope
        self.unary1 = UnaryBlock(in_channels, mid, group_norm) if in_channels != mid else nn.Identity()
        self.KPConv = KPConv(mid, mid, kernel_size, radius, sigma)
        self.norm_conv = GroupNorm(group_norm, mid)
        self.unary2 = UnaryBlock(mid, out_channels, group_norm, has_relu=False)
        if in_channels != out_channels:
            self.unary_shortcut = UnaryBlock(in_channels, out_channels, group_norm, has_relu=False)
        else:
            self.unary_shortcut = nn.Identity()

    def forward(self, s_feats, q_points, s_points, neighbor_indices):
        x = self.unary1(s_feats)
        x = self.KPConv(x, q_points, s_points, neighbor_indices)
        x = F.leaky_relu(self.norm_conv(x), self.negative_slope)
        x = self.unary2(x)
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats
        shortcut = self.unary_shortcut(shortcut)
        return F.leaky_relu(x + shortcut, self.negative_slope)

"""Rigid KPConv (Thomas et al., ICCV 2019) and the KPConv-FPN blocks used by RDMNet / GeoTransformer.

State-dict names follow the official code so that its checkpoints load with strict=True:
`KPConv.{weights, bias, kernel_points}`, `norm.norm.*`, `unary1/unary2/unary_shortcut.{mlp, norm.norm}.*`,
`norm_conv.norm.*`.

Conventions (all from the official implementation, mirrored on purpose):
* Per-point features are (N, C); stacked clouds share one GroupNorm over (1, C, N): statistics span all points
  (the official; ``segments`` gives each cloud its own statistics, ``backbone.norm_scope: cloud``).
* Neighbour tables index the support array; index == len(supports) is padding, which sees a support point at
  +1e6 (influence 0) and a zero feature row.
* KPConv output = sum_k W_k sum_h max(0, 1 - |x_h - q - k_k| / sigma) f_h, divided by the number of neighbours
  whose feature SUM is > 0 (at least 1), plus bias.

Speed: the (M, H, K, C) tensor of the textbook formula is never built; `KPConv` describes the sparse fast path and
the official-order `exact` path (bit-identical to the reference, selected with `set_exact_arithmetic`).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .kpconv_neighbors import NeighborGeometry, _flat_nonzero, _floor_div, _less_than

__all__ = ["kernel_point_disposition", "KPConv", "NeighborGeometry", "set_exact_arithmetic", "GroupNorm", "UnaryBlock",
           "LastUnaryBlock", "ConvBlock", "ResidualBlock", "maxpool", "nearest_upsample"]

_FAR = 1e30  # squared distance to the padding columns of the distance GEMM (never within sigma)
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


class KPConv(nn.Module):
    """Rigid KPConv. Two arithmetic paths give the same function (within float32 rounding):

    * fast (default, ``exact = False``): only real (non-padding) neighbours and only non-zero influences are
      touched. On raw KITTI most of a stage-1 neighbour row is padding (70 %) and each neighbour sees 1-2 of the
      15 kernel points (3 % of the (M, H, K) influences are > 0), so the dense formula wastes ~30x the work.
      Squared distances come from one (E, 5) x (5, 16) GEMM (K padded), |x - k|^2 = |x|^2 - 2 x.k + |k|^2 (exact
      where it matters: the centre kernel point is 0 and the query's own neighbour entry is 0, so that pair is 0;
      elsewhere the rounding is ~1e-7 |x|^2, far below the feature tolerance); the non-zero influences are found
      with numpy on CPU (comparison and flatnonzero ~3x faster than torch's there) and the sqrt is taken on them
      only. Features are projected first, g = f W_k for every support and kernel point ((N, Cin) x (Cin, K*Cout),
      one GEMM), so that each output row is ONE ``embedding_bag`` weighted sum of g rows over its non-zero
      (neighbour, kernel point) pairs, which arrive grouped by row from the pair-major distance block: no
      per-(kernel point, row) bags, no transposes. Processed in chunks of whole rows (bounded memory).
    * exact (``exact = True``, see :func:`set_exact_arithmetic`): the official code's operation order, unchunked
      ((M, H, K, 3) differences, ``sum(d ** 2)``, batched (K, H) x (H, C) matmuls, per-kernel-point matmuls summed
      over K). It reproduces the official features bit for bit on the same torch build and thread count, which
      only matters where the official result is itself rounding noise (degenerate Procrustes in the golden tests).
      It is ~3-4x slower and needs O(M H K) memory (0.5 GB for a raw KITTI pair at stage 1).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 bias: bool = True):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.radius = float(radius)
        self.sigma = float(sigma)
        self.exact = False  # plain attribute, not state: checkpoints do not carry it
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", _init_kernel_points(kernel_size, radius))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    def forward(self, s_feats: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor,
                neighbor_indices: torch.Tensor, geometry: Optional["NeighborGeometry"] = None) -> torch.Tensor:
        """s_feats (N, Cin), q_points (M, 3), s_points (N, 3), neighbor_indices (M, H) -> (M, Cout).
        `geometry`: the table's `NeighborGeometry` when the caller shares it between convolutions (fast path)."""
        if self.exact:
            out = self._forward_exact(s_feats, q_points, s_points, neighbor_indices)
        else:
            out = self._forward_fast(s_feats, q_points, s_points, neighbor_indices, geometry)
        if self.bias is not None:
            out = out + self.bias
        return out

    def _forward_fast(self, s_feats, q_points, s_points, neighbor_indices, geometry=None):
        k, c_out = self.kernel_size, self.out_channels
        if geometry is None or geometry.kernel_size != k:
            geometry = NeighborGeometry(q_points, s_points, neighbor_indices, k)
        kp = self.kernel_points
        # Columns of the (5, stride) factor of the squared distance: [x, |x|^2, 1] . [-2 k, 1, |k|^2], then
        # padding columns [0, 0, _FAR] (a distance no influence reaches).
        k_aug = kp.new_zeros((5, geometry.stride))
        k_aug[4, k:] = _FAR
        k_aug[:, :k] = torch.cat([-2.0 * kp, kp.new_ones(k, 1), (kp * kp).sum(1, keepdim=True)], 1).T
        sigma2 = self.sigma * self.sigma
        # Per-support, per-kernel-point outputs: g[n * K + k] = f_n W_k, so that a query's output is ONE weighted
        # sum of rows, sum over its non-zero (neighbour h, kernel point k) pairs of influence * g[h * K + k].
        g = (s_feats @ self.weights.permute(1, 0, 2).reshape(self.in_channels, k * c_out)).view(-1, c_out)
        outs = []
        for r0, r1, e0, e1 in geometry.chunks:
            if e1 == e0:
                outs.append(s_feats.new_zeros((r1 - r0, c_out)))
                continue
            sq = geometry.x_aug[:, e0:e1].T @ k_aug  # (e, stride), pair-major: non-zeros come out grouped by row
            flat = _flat_nonzero(_less_than(sq, sigma2))  # ascending pair * stride + kernel point
            rows_g = geometry.sup_k[e0:e1].index_select(0, _floor_div(flat, geometry.stride)).add_(flat)  # sup*K + k
            influence = sq.reshape(-1).index_select(0, flat).clamp_(min=0.0).sqrt_().mul_(-1.0 / self.sigma).add_(1.0)
            # Each query row's first non-zero: its first pair's first flat position.
            offsets = torch.searchsorted(flat, (geometry.row_start[r0:r1] - e0) * geometry.stride)
            outs.append(F.embedding_bag(rows_g, g, offsets, mode="sum", per_sample_weights=influence))
        out = torch.cat(outs, 0) if len(outs) != 1 else outs[0]
        if out.shape[0] == 0:
            return s_feats.new_zeros((0, c_out))
        # Normalised by the neighbours whose feature sum is > 0 (a per-support property, summed per row).
        if geometry.sup.shape[0] == 0:
            return out
        positive = (s_feats.detach().sum(-1) > 0).to(s_feats.dtype).unsqueeze(1)
        count = F.embedding_bag(geometry.sup, positive, geometry.row_start, mode="sum").clamp_(min=1.0)
        return out / count

    def _forward_exact(self, s_feats, q_points, s_points, neighbor_indices):
        s_points_p = torch.cat([s_points, torch.zeros_like(s_points[:1]) + _PAD_DISTANCE], 0)
        rel = s_points_p[neighbor_indices] - q_points.unsqueeze(1)  # (M, H, 3)
        diff = rel.unsqueeze(2) - self.kernel_points  # (M, H, K, 3)
        sq = torch.sum(diff ** 2, dim=3)
        influence = torch.clamp(1 - torch.sqrt(sq) / self.sigma, min=0.0).transpose(1, 2)  # (M, K, H)
        s_feats_p = torch.cat([s_feats, torch.zeros_like(s_feats[:1])], 0)
        nf = s_feats_p[neighbor_indices]  # (M, H, C)
        weighted = torch.matmul(influence, nf).permute(1, 0, 2)  # (K, M, C)
        out = torch.sum(torch.matmul(weighted, self.weights), dim=0)  # (M, Cout)
        num = torch.sum(torch.gt(torch.sum(nf, dim=-1), 0.0), dim=-1)
        return out / torch.max(num, torch.ones_like(num)).unsqueeze(1)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"radius={self.radius:g}, sigma={self.sigma:g}" + (", exact" if self.exact else ""))


def set_exact_arithmetic(module: nn.Module, exact: bool = True) -> nn.Module:
    """Switch `module` (a whole RDMNet or any part of it) to the official operation order (`exact=True`: bit-identical
    to the reference run on the same torch build and thread count, slow) or back to the fast defaults. Covers every
    KPConv and GroupNorm, every RoFormer (batch-1 layout, explicit attention) and the Sinkhorn layer (official
    full-size float32 log-domain loop instead of the cropped exp-domain default: cropping alone re-orders the sums
    over padded zeros, ~1e-7 in the valid log scores). On the golden pairs every stored intermediate then matches
    bit for bit (test_golden_end_to_end). Returns `module`."""
    # Imported here: the heads are optional parts of `module`, and kpconv stays importable on its own.
    from .roformer import MultiHeadAttention, RoFormer
    from .sinkhorn import LearnableLogOptimalTransport

    for sub in module.modules():
        if isinstance(sub, (KPConv, GroupNorm, RoFormer, MultiHeadAttention)):
            sub.exact = bool(exact)
        elif isinstance(sub, LearnableLogOptimalTransport):
            sub.method = "log" if exact else "exp"
            sub.crop = not exact
    return module


class GroupNorm(nn.Module):
    """nn.GroupNorm applied to (N, C) features as one (1, C, N) sample (the official wrapper, key `norm.norm`).

    Fast path (default): statistics straight on the (N, C) layout (column sums, two-pass variance, then one fused
    scale-and-shift), so the output stays a contiguous (N, C) array. The official wrapper's
    transposes leave a (C, N)-strided view that every later Linear / gather then reads across cache lines (or
    copies). Same function, different summation order (~1e-7 relative); ``exact = True`` (`set_exact_arithmetic`)
    runs the official transpose + nn.GroupNorm instead, bit-identical to the reference.
    """

    def __init__(self, num_groups: int, num_channels: int):
        super().__init__()
        self.norm = nn.GroupNorm(num_groups, num_channels)
        self.exact = False

    def forward(self, x: torch.Tensor, segments: Optional[Sequence[int]] = None) -> torch.Tensor:
        """``segments``: the row counts of the stacked clouds (``backbone.norm_scope: cloud``): statistics per cloud,
        so that a cloud's features do not depend on its partner. None: one set over all rows (the official)."""
        if segments is not None and len(segments) > 1:
            parts, start = [], 0
            for n in segments:
                parts.append(self._normalize(x[start:start + n]))
                start += n
            return torch.cat(parts, 0)
        return self._normalize(x)

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.exact:
            return self.norm(x.transpose(0, 1).unsqueeze(0)).squeeze(0).transpose(0, 1)
        g, n, c = self.norm.num_groups, x.shape[0], x.shape[1]
        cg = c // g
        count = max(n * cg, 1)
        # Two passes (mean, then the centred squares): as accurate as nn.GroupNorm; column sums over the point axis
        # are contiguous-friendly, unlike a variance over the strided (N, C/G) block of each group.
        mean = (x.sum(0).view(g, cg).sum(1) / count).repeat_interleave(cg)
        centred = x - mean
        var = centred.square().sum(0).view(g, cg).sum(1) / count
        scale = torch.rsqrt(var + self.norm.eps).repeat_interleave(cg)
        if self.norm.affine:
            return torch.addcmul(self.norm.bias, centred, scale * self.norm.weight)
        return centred * scale


def upsampled_linear(mlp: nn.Linear, coarse: torch.Tensor, skip: torch.Tensor,
                     upsample_indices: torch.Tensor) -> torch.Tensor:
    """``mlp(cat([nearest_upsample(coarse, upsample_indices), skip], 1))`` (a decoder's Linear), with the coarse
    part projected before it is upsampled: each coarse row is multiplied once instead of once per fine point it
    reaches (2-3x as many), and a padding row stays zero either way. The same function; the two halves of the dot
    products are summed apart (rounding ~1e-7). Decoder of a KITTI pair: ~920 -> ~550 MFLOP."""
    c = coarse.shape[1]
    weight = mlp.weight
    out = nearest_upsample(coarse @ weight[:, :c].T, upsample_indices)
    out = out.addmm_(skip, weight[:, c:].T)
    return out if mlp.bias is None else out.add_(mlp.bias)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU(0.1) (the activation optional)."""

    def __init__(self, in_channels: int, out_channels: int, group_norm: int, has_relu: bool = True,
                 bias: bool = True, negative_slope: float = 0.1):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels, bias=bias)
        self.norm = GroupNorm(group_norm, out_channels)
        self.negative_slope = negative_slope if has_relu else None

    def forward(self, x: torch.Tensor, segments: Optional[Sequence[int]] = None) -> torch.Tensor:
        return self._after_linear(self.mlp(x), segments)

    def forward_upsampled(self, coarse: torch.Tensor, skip: torch.Tensor, upsample_indices: torch.Tensor,
                          segments: Optional[Sequence[int]] = None) -> torch.Tensor:
        """``forward(cat([nearest_upsample(coarse, upsample_indices), skip], 1))`` (see `upsampled_linear`)."""
        return self._after_linear(upsampled_linear(self.mlp, coarse, skip, upsample_indices), segments)

    def _after_linear(self, x: torch.Tensor, segments: Optional[Sequence[int]]) -> torch.Tensor:
        x = self.norm(x, segments)
        return x if self.negative_slope is None else F.leaky_relu(x, self.negative_slope)


class LastUnaryBlock(nn.Module):
    """Plain Linear (the decoder's last layer: features + overlap logit)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)

    def forward_upsampled(self, coarse: torch.Tensor, skip: torch.Tensor,
                          upsample_indices: torch.Tensor) -> torch.Tensor:
        """``forward(cat([nearest_upsample(coarse, upsample_indices), skip], 1))`` (see `upsampled_linear`)."""
        return upsampled_linear(self.mlp, coarse, skip, upsample_indices)


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU(0.1)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 group_norm: int, negative_slope: float = 0.1):
        super().__init__()
        self.KPConv = KPConv(in_channels, out_channels, kernel_size, radius, sigma)
        self.norm = GroupNorm(group_norm, out_channels)
        self.negative_slope = negative_slope

    def forward(self, s_feats, q_points, s_points, neighbor_indices, geometry=None, segments=None):
        x = self.KPConv(s_feats, q_points, s_points, neighbor_indices, geometry)
        return F.leaky_relu(self.norm(x, segments), self.negative_slope)


def maxpool(x: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max over each row's neighbours; padding sees a zero row (so the max is >= 0 where a row is padded)."""
    x_p = torch.cat([x, torch.zeros_like(x[:1])], 0)
    if neighbor_indices.shape[0] == 0:
        return x.new_zeros((0, x.shape[1]))
    if x.requires_grad and torch.is_grad_enabled():
        # A bag-max reads the rows in place (no (M, H, C) gather) and has a backward.
        return F.embedding_bag(neighbor_indices, x_p, mode="max")
    # Inference: a running maximum over the neighbour columns, (M, C) at a time. Same bits as the bag-max, ~2x
    # faster on CPU (the bag-max also records arg-max indices for a backward that is not needed here).
    cols = neighbor_indices.T.contiguous()
    out = x_p.index_select(0, cols[0])
    column = torch.empty_like(out)
    for j in range(1, cols.shape[0]):
        torch.index_select(x_p, 0, cols[j], out=column)
        torch.maximum(out, column, out=out)
    return out


def nearest_upsample(x: torch.Tensor, upsample_indices: torch.Tensor) -> torch.Tensor:
    """Feature of the nearest coarse point (column 0 of the (M, W) upsampling table, or that column alone as (M,);
    padding -> zero row)."""
    x_p = torch.cat([x, torch.zeros_like(x[:1])], 0)
    nearest = upsample_indices if upsample_indices.ndim == 1 else upsample_indices[:, 0]
    return x_p.index_select(0, nearest)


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

    def forward(self, s_feats, q_points, s_points, neighbor_indices, geometry=None, segments=None,
                support_segments=None):
        """``segments`` / ``support_segments``: per-cloud row counts of the query and support points (GroupNorm
        statistics per cloud, ``GroupNorm.forward``); the support ones default to the query ones (not strided)."""
        support_segments = segments if support_segments is None else support_segments
        x = self.unary1(s_feats) if isinstance(self.unary1, nn.Identity) else self.unary1(s_feats, support_segments)
        x = self.KPConv(x, q_points, s_points, neighbor_indices, geometry)
        x = F.leaky_relu(self.norm_conv(x, segments), self.negative_slope)
        x = self.unary2(x, segments)
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats
        shortcut = shortcut if isinstance(self.unary_shortcut, nn.Identity) else self.unary_shortcut(shortcut, segments)
        return F.leaky_relu(x + shortcut, self.negative_slope)

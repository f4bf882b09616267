"""KPConv-FPN encoder (5 stages) and RDMNet's decoder (stage 5 -> stage 2).

Widths with init_dim d: stage outputs 2d, 4d, 8d, 16d, 32d. Block X_1 of stages 2..5 is strided (queries are the
stage-X points, supports the stage-(X-1) points, via `pyramid.subsampling`) and keeps the radius / sigma of the
finer stage; the other blocks of stage X use r * 2**(X-1), sigma * 2**(X-1).

RDMNet's decoder starts from the 3D-RoFormer output of the stage-5 nodes plus the n2p overlap logit (one channel),
upsamples by nearest neighbour (`pyramid.upsampling`, column 0) and concatenates the encoder skip features:
    decoder4: Unary(roformer_out + 1 + 16d -> 16d)   stage 4
    decoder3: Unary(16d + 8d -> 8d)                  stage 3
    decoder2: Linear(8d + 4d -> output_dim + 1)      stage 2: fine features + p2p overlap logit (last channel)
"""
from __future__ import annotations

from typing import List, Sequence

import torch
import torch.nn as nn

from .kpconv import ConvBlock, LastUnaryBlock, NeighborGeometry, ResidualBlock, UnaryBlock, nearest_upsample

__all__ = ["Encoder", "Decoder"]


class Encoder(nn.Module):
    def __init__(self, input_dim: int, init_dim: int, kernel_size: int, init_radius: float, init_sigma: float,
                 group_norm: int):
        super().__init__()
        d, k, gn = init_dim, kernel_size, group_norm
        r = [init_radius * 2 ** i for i in range(5)]
        s = [init_sigma * 2 ** i for i in range(5)]
        self.encoder1_1 = ConvBlock(input_dim, d, k, r[0], s[0], gn)
        self.encoder1_2 = ResidualBlock(d, 2 * d, k, r[0], s[0], gn)

        self.encoder2_1 = ResidualBlock(2 * d, 2 * d, k, r[0], s[0], gn, strided=True)
        self.encoder2_2 = ResidualBlock(2 * d, 4 * d, k, r[1], s[1], gn)
        self.encoder2_3 = ResidualBlock(4 * d, 4 * d, k, r[1], s[1], gn)

        self.encoder3_1 = ResidualBlock(4 * d, 4 * d, k, r[1], s[1], gn, strided=True)
        self.encoder3_2 = ResidualBlock(4 * d, 8 * d, k, r[2], s[2], gn)
        self.encoder3_3 = ResidualBlock(8 * d, 8 * d, k, r[2], s[2], gn)

        self.encoder4_1 = ResidualBlock(8 * d, 8 * d, k, r[2], s[2], gn, strided=True)
        self.encoder4_2 = ResidualBlock(8 * d, 16 * d, k, r[3], s[3], gn)
        self.encoder4_3 = ResidualBlock(16 * d, 16 * d, k, r[3], s[3], gn)

        self.encoder5_1 = ResidualBlock(16 * d, 16 * d, k, r[3], s[3], gn, strided=True)
        self.encoder5_2 = ResidualBlock(16 * d, 32 * d, k, r[4], s[4], gn)
        self.encoder5_3 = ResidualBlock(32 * d, 32 * d, k, r[4], s[4], gn)

        self.output_dims = [2 * d, 4 * d, 8 * d, 16 * d, 32 * d]

    def forward(self, feats: torch.Tensor, pyramid, per_cloud: bool = False) -> List[torch.Tensor]:
        """feats (N1, input_dim); pyramid with lists points, lengths, neighbors, subsampling (rdmnet_core.ops.Pyramid)
        -> [stage-1 .. stage-5 features], each (N_i, output_dims[i]).

        ``per_cloud`` (``backbone.norm_scope: cloud``): GroupNorm statistics per stacked cloud. Every other op of the
        encoder (KPConv over a cloud's own neighbours, Linear per point) already works cloud by cloud, so a cloud's
        features then do not depend on its partner: encoding one cloud alone gives its rows of the pair's encoding,
        and an odometry keyframe is encoded once for its two edges."""
        pts, nb, sub = pyramid.points, pyramid.neighbors, pyramid.subsampling
        seg = ([[int(n) for n in lengths.tolist()] for lengths in pyramid.lengths] if per_cloud
               else [None] * len(pts))
        # The real-neighbour pairs of a table are shared by the blocks that use it (fast KPConv path only).
        exact = self.encoder1_1.KPConv.exact
        geometry = (lambda q, s, table: None) if exact else (
            lambda q, s, table: NeighborGeometry(q, s, table, self.encoder1_1.KPConv.kernel_size))
        g = geometry(pts[0], pts[0], nb[0])
        x = self.encoder1_1(feats, pts[0], pts[0], nb[0], g, segments=seg[0])
        x = self.encoder1_2(x, pts[0], pts[0], nb[0], g, segments=seg[0])
        out = [x]
        for stage in range(1, 5):
            blocks = [getattr(self, f"encoder{stage + 1}_{j}") for j in (1, 2, 3)]
            p, p_prev = pts[stage], pts[stage - 1]
            x = blocks[0](x, p, p_prev, sub[stage - 1], segments=seg[stage], support_segments=seg[stage - 1])
            g = geometry(p, p, nb[stage])
            x = blocks[1](x, p, p, nb[stage], g, segments=seg[stage])
            x = blocks[2](x, p, p, nb[stage], g, segments=seg[stage])
            out.append(x)
        return out


class Decoder(nn.Module):
    def __init__(self, init_dim: int, roformer_output_dim: int, output_dim: int, group_norm: int):
        super().__init__()
        d = init_dim
        self.decoder4 = UnaryBlock(roformer_output_dim + 1 + 16 * d, 16 * d, group_norm)
        self.decoder3 = UnaryBlock(16 * d + 8 * d, 8 * d, group_norm)
        self.decoder2 = LastUnaryBlock(8 * d + 4 * d, output_dim + 1)

    def forward_stages(self, enc_feats: Sequence[torch.Tensor], feats_s5: torch.Tensor, pyramid) -> List[torch.Tensor]:
        """-> [stage-4 (N4, 16d), stage-3 (N3, 8d), stage-2 (N2, output_dim + 1)] decoder outputs."""
        # Column 0 of the upsampling tables only (the nearest coarse point); a Pyramid gives it without building
        # the full tables.
        up = pyramid.nearest_upsampling if hasattr(pyramid, "nearest_upsampling") else (
            lambda i: pyramid.upsampling[i])
        if self.decoder4.norm.exact:  # the official order: upsample, concatenate, then the Linear
            x4 = self.decoder4(torch.cat([nearest_upsample(feats_s5, up(3)), enc_feats[3]], dim=1))
            x3 = self.decoder3(torch.cat([nearest_upsample(x4, up(2)), enc_feats[2]], dim=1))
            x2 = self.decoder2(torch.cat([nearest_upsample(x3, up(1)), enc_feats[1]], dim=1))
            return [x4, x3, x2]
        x4 = self.decoder4.forward_upsampled(feats_s5, enc_feats[3], up(3))
        x3 = self.decoder3.forward_upsampled(x4, enc_feats[2], up(2))
        x2 = self.decoder2.forward_upsampled(x3, enc_feats[1], up(1))
        return [x4, x3, x2]

    def forward(self, enc_feats: Sequence[torch.Tensor], feats_s5: torch.Tensor, pyramid) -> torch.Tensor:
        """enc_feats: the 5 encoder outputs; feats_s5 (N5, roformer_output_dim + 1) = [RoFormer #1 feats, n2p logit]
        -> (N2, output_dim + 1): fine features, last channel = p2p overlap logit."""
        return self.forward_stages(enc_feats, feats_s5, pyramid)[-1]

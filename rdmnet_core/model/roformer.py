"""3D-RoFormer of RDMNet (`ThDRoFormer`): self/cross attention over the coarse nodes of both clouds.

Self-attention layers rotate q and k with a learned 3D rotary position embedding (no pairwise geometry, so the cost
is that of plain attention); cross-attention layers are vanilla multi-head attention without positions.
Every layer is post-LN: x = LN(x + Linear(attn(x))), then x = LN(x + FFN(x)) with a ReLU FFN of width 2*d.
Module/attribute names reproduce the official state-dict keys (``embedding.proj``, ``in_proj``,
``transformer.layers.<i>.attention.attention.proj_q`` ..., ``out_proj``).
"""
from __future__ import annotations

import math
from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["PositionEmbedding3D", "rotate_pairs", "RotaryMultiHeadAttention", "MultiHeadAttention",
           "AttentionLayer", "AttentionOutput", "TransformerLayer", "RoFormerStack", "RoFormer"]


class PositionEmbedding3D(nn.Module):
    """Linear(3 -> hidden/2) on absolute node coordinates (`embedding.proj`). The angles are formed per head
    in `RotaryMultiHeadAttention`, which keeps this output the raw linear map (the golden `*_pos_emb`)."""

    def __init__(self, hidden_dim: int):
        super().__init__()
        if hidden_dim % 2:
            raise ValueError(f"hidden_dim must be even, got {hidden_dim}")
        self.proj = nn.Linear(3, hidden_dim // 2)

    def forward(self, points: Tensor) -> Tensor:
        return self.proj(points)


def rotate_pairs(x: Tensor, theta: Tensor) -> Tensor:
    """Rotate consecutive channel pairs (a, b) of x by theta: (a cos - b sin, b cos + a sin).

    x: (..., C) with C even; theta: broadcastable to (..., C) and equal within each pair."""
    a = x[..., 0::2]
    b = x[..., 1::2]
    rotated_half = torch.stack((-b, a), dim=-1).flatten(-2)  # (-b0, a0, -b1, a1, ...)
    return x * torch.cos(theta) + rotated_half * torch.sin(theta)


class _SinusoidalDivTerm(nn.Module):
    """Holds the official (unused) buffer `pos_encoder.div_term` of shape (1, 1, 1, head_dim) so that checkpoints load
    with strict=True. Values: exp(-ln(1e4) * 2i / head_dim) for i < head_dim/2, each repeated twice."""

    def __init__(self, head_dim: int):
        super().__init__()
        base = torch.exp(torch.arange(0, head_dim, 2, dtype=torch.float32) * (-math.log(10000.0) / head_dim))
        self.register_buffer("div_term", base.repeat_interleave(2).view(1, 1, 1, head_dim))


class MultiHeadAttention(nn.Module):
    """Vanilla scaled dot-product multi-head attention (channels split head-major: (h c))."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} not divisible by num_heads {num_heads}")
        self.d_model = d_model
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)
        self.exact = False  # True: explicit softmax(q k^T / sqrt(c)) v as the official code (O(N M) memory)

    def _split(self, x: Tensor) -> Tensor:  # (N, h*c) -> (h, N, c)
        return x.view(x.shape[0], self.num_heads, self.head_dim).transpose(0, 1)

    def _attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        if self.exact:  # the official operation order (explicit (h, N, M) scores), for bit-level reproduction
            scores = torch.matmul(q, k.transpose(-1, -2)) / self.head_dim ** 0.5
            hidden = torch.matmul(torch.softmax(scores, dim=-1), v)
            return hidden.transpose(0, 1).reshape(q.shape[1], self.d_model)
        # softmax(q k^T / sqrt(c)) v via the fused kernel: on CPU and CUDA it works on key/query blocks with an
        # online softmax, so the (h, N, M) score matrix is never stored (memory linear in the node count). Same
        # result as the explicit form up to float summation order (golden RoFormer tests: < 1e-5).
        # 4-D (1, h, N, c): the CPU flash kernel is only chosen for batched 4-D inputs (3-D falls back to the
        # explicit math path: measured 128 MB at N = 2000 vs 5 MB, and 7x the time).
        hidden = F.scaled_dot_product_attention(q.unsqueeze(0), k.unsqueeze(0), v.unsqueeze(0))[0]  # (h, N, c)
        return hidden.transpose(0, 1).reshape(q.shape[1], self.d_model)

    def forward(self, input_states: Tensor, memory_states: Tensor,
                input_pos: Optional[Tensor] = None, memory_pos: Optional[Tensor] = None) -> Tensor:
        q = self._split(self.proj_q(input_states))
        k = self._split(self.proj_k(memory_states))
        v = self._split(self.proj_v(memory_states))
        return self._attend(q, k, v)


class RotaryMultiHeadAttention(MultiHeadAttention):
    """Self-attention with the 3D rotary embedding: per head, the hidden/2 embedding channels are split into
    num_heads groups of head_dim/2, each value repeated twice, theta = 2*pi*sigmoid(value), and q, k channel
    pairs are rotated by theta before the dot product. v is not rotated."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__(d_model, num_heads)
        self.pos_encoder = _SinusoidalDivTerm(self.head_dim)

    def angles(self, pos_emb: Tensor) -> Tensor:
        """(N, d_model/2) embedding -> (h, N, head_dim) rotation angles."""
        n = pos_emb.shape[0]
        per_head = pos_emb.view(n, self.num_heads, self.head_dim // 2).transpose(0, 1)
        return 2.0 * math.pi * torch.sigmoid(per_head).repeat_interleave(2, dim=-1)

    def forward(self, input_states: Tensor, memory_states: Tensor,
                input_pos: Optional[Tensor] = None, memory_pos: Optional[Tensor] = None) -> Tensor:
        if input_pos is None or memory_pos is None:
            raise ValueError("rotary self-attention needs position embeddings for queries and keys")
        q = rotate_pairs(self._split(self.proj_q(input_states)), self.angles(input_pos))
        k = rotate_pairs(self._split(self.proj_k(memory_states)), self.angles(memory_pos))
        v = self._split(self.proj_v(memory_states))
        return self._attend(q, k, v)


class AttentionLayer(nn.Module):
    """attention -> linear -> LayerNorm(residual)."""

    def __init__(self, d_model: int, num_heads: int, rotary: bool):
        super().__init__()
        self.attention = (RotaryMultiHeadAttention if rotary else MultiHeadAttention)(d_model, num_heads)
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, input_states: Tensor, memory_states: Tensor,
                input_pos: Optional[Tensor] = None, memory_pos: Optional[Tensor] = None) -> Tensor:
        hidden = self.attention(input_states, memory_states, input_pos, memory_pos)
        return self.norm(self.linear(hidden) + input_states)


class AttentionOutput(nn.Module):
    """FFN d -> 2d -> ReLU -> d, LayerNorm(residual)."""

    def __init__(self, d_model: int):
        super().__init__()
        self.expand = nn.Linear(d_model, d_model * 2)
        self.activation = nn.ReLU()
        self.squeeze = nn.Linear(d_model * 2, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x + self.squeeze(self.activation(self.expand(x))))


class TransformerLayer(nn.Module):
    def __init__(self, d_model: int, num_heads: int, rotary: bool):
        super().__init__()
        self.attention = AttentionLayer(d_model, num_heads, rotary)
        self.output = AttentionOutput(d_model)

    def forward(self, input_states: Tensor, memory_states: Tensor,
                input_pos: Optional[Tensor] = None, memory_pos: Optional[Tensor] = None) -> Tensor:
        return self.output(self.attention(input_states, memory_states, input_pos, memory_pos))


class RoFormerStack(nn.Module):
    """The `transformer` sub-module: blocks of 'self' (rotary) and 'cross' (vanilla) layers. Cross updates are
    sequential: ref attends to src first, then src attends to the *updated* ref (as the official code)."""

    def __init__(self, blocks: Sequence[str], d_model: int, num_heads: int):
        super().__init__()
        for b in blocks:
            if b not in ("self", "cross"):
                raise ValueError(f"unknown RoFormer block {b!r} (expected 'self' or 'cross')")
        self.blocks: List[str] = list(blocks)
        self.layers = nn.ModuleList([TransformerLayer(d_model, num_heads, rotary=(b == "self")) for b in blocks])

    def forward(self, ref_feats: Tensor, src_feats: Tensor, ref_pos: Tensor, src_pos: Tensor) -> Tuple[Tensor, Tensor]:
        for block, layer in zip(self.blocks, self.layers):
            if block == "self":
                ref_feats = layer(ref_feats, ref_feats, ref_pos, ref_pos)
                src_feats = layer(src_feats, src_feats, src_pos, src_pos)
            else:
                ref_feats = layer(ref_feats, src_feats)
                src_feats = layer(src_feats, ref_feats)
        return ref_feats, src_feats


class RoFormer(nn.Module):
    """in_proj -> [self, cross] x (blocks/2) -> out_proj (output not normalised).

    `blocks` is the number of self/cross pairs (int, 4 in RDMNet) or an explicit list of 'self'/'cross'."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_heads: int, blocks=4):
        super().__init__()
        if isinstance(blocks, int):
            blocks = ["self", "cross"] * blocks
        self.embedding = PositionEmbedding3D(hidden_dim)
        self.in_proj = nn.Linear(input_dim, hidden_dim)
        self.transformer = RoFormerStack(blocks, hidden_dim, num_heads)
        self.out_proj = nn.Linear(hidden_dim, output_dim)

    def forward(self, ref_points: Tensor, src_points: Tensor, ref_feats: Tensor, src_feats: Tensor) -> Tuple[Tensor, Tensor]:
        """points (N, 3) / (M, 3), feats (N, input_dim) / (M, input_dim) -> (N, output_dim), (M, output_dim)."""
        ref_pos = self.embedding(ref_points)
        src_pos = self.embedding(src_points)
        ref_feats, src_feats = self.transformer(self.in_proj(ref_feats), self.in_proj(src_feats), ref_pos, src_pos)
        return self.out_proj(ref_feats), self.out_proj(src_feats)

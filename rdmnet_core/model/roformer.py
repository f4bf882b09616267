"""3D-RoFormer of RDMNet (`ThDRoFormer`): self/cross attention over the coarse nodes of both clouds.

Self-attention layers rotate q and k with a learned 3D rotary position embedding (no pairwise geometry, so the cost
is that of plain attention); cross-attention layers are vanilla multi-head attention without positions.
Every layer is post-LN: x = LN(x + Linear(attn(x))), then x = LN(x + FFN(x)) with a ReLU FFN of width 2*d.
Module/attribute names reproduce the official state-dict keys (``embedding.proj``, ``in_proj``,
``transformer.layers.<i>.attention.attention.proj_q`` ..., ``out_proj``).

Exact mode (`RoFormer.exact`, set by `rdmnet_core.model.kpconv.set_exact_arithmetic`): the official operation order,
bit-identical to the reference run on the same torch build and thread count. Float32 results depend on more than
the formula: nn.Linear on a (1, N, C) tensor goes through matmul + bias, on (N, C) through one fused addmm (they
differ in the last bit); sigmoid/cos/sin take a vectorised path for whole SIMD blocks and a scalar one for the tail,
so the tensor they run on must have the official shape; einsum and matmul reduce in their own order. Exact mode
therefore runs on batch-1 (1, N, C) tensors as the official code, applies the sigmoid after the x2 repetition of the
angles, and computes attention as explicit einsum scores, softmax, einsum (rotary self) / matmul (cross) values.
"""
from __future__ import annotations

import math
from typing import List, Optional, Sequence, Tuple, Union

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
    return _rotate_by(x, torch.cos(theta), torch.sin(theta))


def _rotate_by(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """rotate_pairs with cos(theta), sin(theta) given (the same operations)."""
    a = x[..., 0::2]
    b = x[..., 1::2]
    rotated_half = torch.stack((-b, a), dim=-1).flatten(-2)  # (-b0, a0, -b1, a1, ...)
    return x * cos + rotated_half * sin


# (cos, sin) of one cloud's rotation angles (RotaryMultiHeadAttention.rotation): what every rotary layer of a
# RoFormer stack computes from the same embedding, so the stack computes it once per cloud and passes it on.
Rotation = Tuple[Tensor, Tensor]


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

    def _split(self, x: Tensor) -> Tensor:  # ([B,] N, h*c) -> ([B,] h, N, c), a view as the official rearrange
        return x.unflatten(-1, (self.num_heads, self.head_dim)).transpose(-3, -2)

    def _merge(self, hidden: Tensor) -> Tensor:  # ([B,] h, N, c) -> ([B,] N, h*c)
        hidden = hidden.transpose(-3, -2)
        return hidden.reshape(*hidden.shape[:-2], self.d_model)

    @staticmethod
    def _weight_values(probs: Tensor, v: Tensor) -> Tensor:
        return torch.matmul(probs, v)  # official vanilla attention: matmul

    def _attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """q ([B,] h, N, c), k/v ([B,] h, M, c) -> ([B,] N, h*c)."""
        batched = q.dim() == 4
        if not batched:
            q, k, v = q.unsqueeze(0), k.unsqueeze(0), v.unsqueeze(0)
        if self.exact:  # the official operation order (explicit (B, h, N, M) scores), for bit-level reproduction
            scores = torch.einsum("bhnc,bhmc->bhnm", q, k) / self.head_dim ** 0.5
            hidden = self._weight_values(torch.softmax(scores, dim=-1), v)
        else:
            # softmax(q k^T / sqrt(c)) v via the fused kernel: on CPU and CUDA it works on key/query blocks with
            # an online softmax, so the (h, N, M) score matrix is never stored (memory linear in the node count).
            # Same result as the explicit form up to float summation order (golden RoFormer tests: < 1e-5).
            # 4-D (1, h, N, c): the CPU flash kernel is only chosen for batched 4-D inputs (3-D falls back to the
            # explicit math path: measured 128 MB at N = 2000 vs 5 MB, and 7x the time).
            hidden = F.scaled_dot_product_attention(q, k, v)
        hidden = self._merge(hidden)
        return hidden if batched else hidden[0]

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

    @staticmethod
    def _weight_values(probs: Tensor, v: Tensor) -> Tensor:
        return torch.einsum("bhnm,bhmc->bhnc", probs, v)  # official rotary attention: einsum

    def angles(self, pos_emb: Tensor) -> Tensor:
        """([B,] N, d_model/2) embedding -> ([B,] h, N, head_dim) rotation angles.

        Official order: repeat x2, sigmoid on the contiguous result, then * pi * 2 (two roundings, the constant
        as the official code writes it) - the same values as 2 pi sigmoid(x) up to the last bit."""
        per_head = pos_emb.unflatten(-1, (self.num_heads, self.head_dim // 2)).transpose(-3, -2)
        return torch.sigmoid(per_head.repeat_interleave(2, dim=-1)) * 3.14159265359 * 2

    def rotation(self, pos_emb: Tensor) -> Rotation:
        """(cos, sin) of :meth:`angles` (the same values, whichever layer of equal width and heads computes them)."""
        theta = self.angles(pos_emb)
        return torch.cos(theta), torch.sin(theta)

    def forward(self, input_states: Tensor, memory_states: Tensor, input_pos: Union[Tensor, Rotation, None] = None,
                memory_pos: Union[Tensor, Rotation, None] = None) -> Tensor:
        """``input_pos`` / ``memory_pos``: position embeddings, or their :meth:`rotation` computed before."""
        if input_pos is None or memory_pos is None:
            raise ValueError("rotary self-attention needs position embeddings for queries and keys")
        q_rot = input_pos if isinstance(input_pos, tuple) else self.rotation(input_pos)
        k_rot = q_rot if memory_pos is input_pos else (
            memory_pos if isinstance(memory_pos, tuple) else self.rotation(memory_pos))
        q = _rotate_by(self._split(self.proj_q(input_states)), *q_rot)
        k = _rotate_by(self._split(self.proj_k(memory_states)), *k_rot)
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
        rotary = [layer.attention.attention for block, layer in zip(self.blocks, self.layers) if block == "self"]
        if rotary:  # every self layer rotates by the same angles (same embedding, width and heads): once per cloud
            ref_pos, src_pos = rotary[0].rotation(ref_pos), rotary[0].rotation(src_pos)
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
        self._exact = False

    @property
    def exact(self) -> bool:
        """True: the official operation order on batch-1 tensors (bit-level reproduction, O(N M) attention
        memory); False (default): 2-D tensors and the fused attention kernel."""
        return self._exact

    @exact.setter
    def exact(self, value: bool) -> None:
        self._exact = bool(value)
        for sub in self.modules():
            if isinstance(sub, MultiHeadAttention):
                sub.exact = self._exact

    def forward(self, ref_points: Tensor, src_points: Tensor, ref_feats: Tensor, src_feats: Tensor) -> Tuple[Tensor, Tensor]:
        """points (N, 3) / (M, 3), feats (N, input_dim) / (M, input_dim) -> (N, output_dim), (M, output_dim)."""
        if self._exact:  # the official batch dimension: nn.Linear on (1, N, C) rounds differently from (N, C)
            ref_points, src_points = ref_points.unsqueeze(0), src_points.unsqueeze(0)
            ref_feats, src_feats = ref_feats.unsqueeze(0), src_feats.unsqueeze(0)
        ref_pos = self.embedding(ref_points)
        src_pos = self.embedding(src_points)
        ref_feats, src_feats = self.transformer(self.in_proj(ref_feats), self.in_proj(src_feats), ref_pos, src_pos)
        ref_feats, src_feats = self.out_proj(ref_feats), self.out_proj(src_feats)
        if self._exact:
            ref_feats, src_feats = ref_feats[0], src_feats[0]
        return ref_feats, src_feats

"""The real neighbour pairs of a KPConv neighbour table (:class:`NeighborGeometry`), shared by the fast-path
convolutions on one table, and the index helpers of that fast path.

The helpers go through numpy for CPU tensors (comparisons, flatnonzero and integer division there are ~3x faster
than torch's) and stay in torch on other devices (CUDA), so both index paths give the same tensors.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["NeighborGeometry"]

_CHUNK_ELEMENTS = 1 << 18  # (real neighbour pairs x K) distance entries per chunk (1 MB: stays in L2)


def _on_numpy(x: torch.Tensor) -> bool:
    """Whether the index helpers below may go through numpy (CPU tensors; other devices stay in torch)."""
    return x.device.type == "cpu"


def _flat_nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Flat (row-major) positions of the True entries. numpy's on CPU: ~3x faster than torch.nonzero there."""
    if _on_numpy(mask):
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return torch.nonzero(mask.reshape(-1)).squeeze(1)


def _less_than(x: torch.Tensor, threshold: float) -> torch.Tensor:
    """x < threshold as a bool tensor (no autograd). numpy's on CPU: ~3x faster than torch's comparison there."""
    x = x.detach()
    if _on_numpy(x):
        a = x.numpy()
        # As torch does: a Python scalar takes the array's dtype (float32 distances compare in float32).
        return torch.from_numpy(a < (a.dtype.type(threshold) if a.dtype.kind == "f" else threshold))
    return x < threshold


def _floor_div(x: torch.Tensor, d: int) -> torch.Tensor:
    """x // d for non-negative int64 x (numpy's division by a scalar on CPU, several times faster there)."""
    if _on_numpy(x):
        return torch.from_numpy(x.numpy() // d)
    return torch.div(x, d, rounding_mode="floor")


class NeighborGeometry:
    """The real (non-padding) neighbour pairs of one neighbour table: what every fast-path KPConv on that table
    needs before its own kernel points and features enter. The encoder builds it once per table and shares it
    between the 2-3 blocks that use it. Pairs are in row-major table order (grouped by query row).

    Attributes: `x_aug` (5, E) float32, columns [x, |x|^2, 1] with x = support - query (coordinate-major, so the
    distance GEMM reads it as a transposed operand without a copy); `sup` (E,) support index; `stride`: K
    rounded up to 16, the row length of the distance blocks; `sup_k` (E,) sup * K - (chunk-local pair index) *
    stride (see the end of __init__);
    `row_start` (M,) index of each row's first pair; `num_rows`; `kernel_size`; `chunks`: (first row, end row,
    first pair, end pair) ranges of whole rows with about `_CHUNK_ELEMENTS / stride` pairs each (bounded
    working memory for the (pairs, stride) distance blocks)."""

    def __init__(self, q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor,
                 kernel_size: int = 15):
        m_total = neighbor_indices.shape[0]
        self.sup, counts = _real_neighbors(neighbor_indices, s_points.shape[0])  # row-major
        self.kernel_size = kernel_size
        # (pairs, 16) distance blocks: MKL writes 64-byte rows ~2x faster than 60-byte ones, same values.
        self.stride = -(-kernel_size // 16) * 16
        self.num_rows = m_total
        e_total = self.sup.shape[0]
        x_aug = q_points.new_empty((5, e_total))
        s_cols, q_cols = s_points.detach().T.contiguous(), q_points.detach().T.contiguous()
        for c in range(3):  # coordinate by coordinate: 1-D gathers into contiguous rows
            torch.index_select(s_cols[c], 0, self.sup, out=x_aug[c])
            x_aug[c].sub_(_repeat_rows(q_cols[c], counts))
        torch.mul(x_aug[0], x_aug[0], out=x_aug[3])
        x_aug[3].addcmul_(x_aug[1], x_aug[1]).addcmul_(x_aug[2], x_aug[2])
        x_aug[4].fill_(1.0)
        self.x_aug = x_aug
        row_end = torch.cumsum(counts, 0)
        self.row_start = row_end - counts
        # Row ranges of ~step pairs each (rows never split: every row's sum stays in one chunk).
        row_end_np = row_end.cpu().numpy()
        step = max(1, _CHUNK_ELEMENTS // self.stride)
        cuts = np.unique(np.searchsorted(row_end_np, np.arange(step, e_total, step), side="left") + 1)
        bounds = [0] + [int(c) for c in cuts if 0 < c < m_total] + [m_total]
        self.chunks = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            e0 = int(row_end_np[a - 1]) if a > 0 else 0
            self.chunks.append((a, b, e0, int(row_end_np[b - 1]) if b > 0 else 0))
        # Row of pair e's support in the (N * K, Cout) per-kernel-point table, minus the chunk-local flat position
        # e_local * stride of its distance row: adding a non-zero's flat position (e_local * stride + k) gives
        # sup * K + k. That is sup * K - (e - e0) * stride, e the pair's index, e0 its chunk's first pair.
        self.sup_k = torch.arange(e_total, device=self.sup.device).mul_(-self.stride).add_(self.sup * kernel_size)
        for a, b, e0, e1 in self.chunks:
            self.sup_k[e0:e1] += e0 * self.stride


def _real_neighbors(table: torch.Tensor, n_s: int):
    """(support index of every real (non-padding) table entry, row-major (E,); real entries per row (M,))."""
    if _on_numpy(table):
        t = table.detach().numpy()
        real = t < n_s
        # Row counts as a float32 matrix-vector product (exact integers): ~4x a bool sum along the short rows.
        counts = (real.view(np.uint8).astype(np.float32) @ np.ones(real.shape[1], np.float32)).astype(np.int64)
        return torch.from_numpy(t[real]), torch.from_numpy(counts)
    flat = _flat_nonzero(_less_than(table, n_s))
    rows = _floor_div(flat, max(table.shape[1], 1))
    return table.reshape(-1).index_select(0, flat), torch.bincount(rows, minlength=table.shape[0])


def _repeat_rows(values: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """values[r] repeated counts[r] times (numpy's on CPU: a sequential copy, ~2x faster than a gather)."""
    if _on_numpy(values):
        return torch.from_numpy(np.repeat(values.numpy(), counts.numpy()))
    return torch.repeat_interleave(values, counts)

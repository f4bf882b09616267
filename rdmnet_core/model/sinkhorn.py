"""Learnable log-domain optimal transport with a dustbin (SuperGlue style), as used for RDMNet's fine matching.

The (B, M, N) patch score matrices get one extra row and column filled with the learnable dustbin score `alpha`;
padded (masked) rows/columns are set to -1e12. Marginals: every valid row/column has mass 1/(M'+N') (M', N' = valid
counts), the dustbin row gets N'/(M'+N') and the dustbin column M'/(M'+N'). The result is the log transport plan
scaled by (M'+N') so that a confident match scores about log(1) = 0.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

__all__ = ["LearnableLogOptimalTransport"]


class LearnableLogOptimalTransport(nn.Module):
    def __init__(self, num_iterations: int, inf: float = 1e12):
        super().__init__()
        if num_iterations < 1:
            raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
        self.num_iterations = int(num_iterations)
        self.alpha = nn.Parameter(torch.tensor(1.0))
        self.inf = float(inf)

    def log_sinkhorn_normalization(self, scores: Tensor, log_mu: Tensor, log_nu: Tensor) -> Tensor:
        u = torch.zeros_like(log_mu)
        v = torch.zeros_like(log_nu)
        for _ in range(self.num_iterations):
            u = log_mu - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
            v = log_nu - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
        return scores + u.unsqueeze(2) + v.unsqueeze(1)

    def forward(self, scores: Tensor, row_masks: Optional[Tensor] = None, col_masks: Optional[Tensor] = None) -> Tensor:
        """scores (B, M, N), row_masks (B, M) / col_masks (B, N) bool (True = valid) -> log scores (B, M+1, N+1)."""
        if scores.ndim != 3:
            raise ValueError(f"scores must be (B, M, N), got {tuple(scores.shape)}")
        b, m, n = scores.shape
        device = scores.device
        if row_masks is None:
            row_masks = torch.ones((b, m), dtype=torch.bool, device=device)
        if col_masks is None:
            col_masks = torch.ones((b, n), dtype=torch.bool, device=device)
        pad_row_masks = torch.zeros((b, m + 1), dtype=torch.bool, device=device)
        pad_row_masks[:, :m] = ~row_masks
        pad_col_masks = torch.zeros((b, n + 1), dtype=torch.bool, device=device)
        pad_col_masks[:, :n] = ~col_masks
        pad_score_masks = pad_row_masks.unsqueeze(2) | pad_col_masks.unsqueeze(1)

        alpha = self.alpha.to(scores.dtype)
        padded = torch.cat([torch.cat([scores, alpha.expand(b, m, 1)], dim=-1), alpha.expand(b, 1, n + 1)], dim=1)
        padded = padded.masked_fill(pad_score_masks, -self.inf)

        num_valid_row = row_masks.to(scores.dtype).sum(1)
        num_valid_col = col_masks.to(scores.dtype).sum(1)
        norm = -torch.log(num_valid_row + num_valid_col)  # (B,)
        log_mu = torch.cat([norm[:, None].expand(b, m), (torch.log(num_valid_col) + norm)[:, None]], dim=1)
        log_mu = log_mu.masked_fill(pad_row_masks, -self.inf)
        log_nu = torch.cat([norm[:, None].expand(b, n), (torch.log(num_valid_row) + norm)[:, None]], dim=1)
        log_nu = log_nu.masked_fill(pad_col_masks, -self.inf)

        out = self.log_sinkhorn_normalization(padded, log_mu, log_nu)
        return out - norm[:, None, None]

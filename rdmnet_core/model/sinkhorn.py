"""Learnable log-domain optimal transport with a dustbin (SuperGlue style), as used for RDMNet's fine matching.

The (B, M, N) patch score matrices get one extra row and column filled with the learnable dustbin score `alpha`;
padded (masked) rows/columns are set to -1e12. Marginals: every valid row/column has mass 1/(M'+N') (M', N' = valid
counts), the dustbin row gets N'/(M'+N') and the dustbin column M'/(M'+N'). The result is the log transport plan
scaled by (M'+N') so that a confident match scores about log(1) = 0.

Speed: RDMNet patches are padded to 128 points but typically hold ~10-30 valid ones. With `crop=True` (default)
patches whose masks are valid-prefixes (what `point_to_node_partition` produces) are grouped into power-of-two size
buckets and each bucket is solved on its cropped matrix; padded entries are exactly exp(-1e12) = 0 in every
logsumexp, so the valid entries agree with the uncropped computation up to float summation order (~1e-7), and the
masked entries are -1e12 as in the official output. `crop=False` runs the official full-size computation.

`method="exp"` (default) runs the same iteration u <- log mu - LSE_j(S + v), v <- log nu - LSE_i(S + u) in the exp
domain: with K = exp(S + u + v) it is a <- mu / (K b), b <- nu / (K^T a), two mat-vecs (products with K summed
along one dimension) instead of two full-matrix exps per iteration. The first iteration is done in the log domain
(then every entry of K is <= 1) and u += log a, v += log b is absorbed into K every `absorb_every` iterations, so
a and b stay near 1 and cannot over- or underflow. Same iterates in exact arithmetic; in float32 the valid log
scores differ from the log-domain ones by ~1e-6 (test_heads_golden checks both against the official output). ~7x
faster on CPU. `method="log"` is the official log-domain computation, kept for reference checks: with
`crop=False` as well it is bit-identical to the official output (what
`rdmnet_core.model.kpconv.set_exact_arithmetic` selects).

Early stop (`tolerance`, exp path only, issue #32): most patches converge long before `num_iterations` (on the
KITTI 09 pair 10/14 with the shipped model, 50 iterations: the 64-point bucket's patches need 11-50, mean 25, the
small buckets 11). At the end of every absorb block each patch's relative row marginal error is known for free
(`_block`); a patch whose error is <= `tolerance` keeps its scalings and leaves the active batch, so the slow
few do not keep the whole batch iterating; `num_iterations` stays the cap. Default 1e-7: there the early-stopped
log scores differ from the full-count ones by <= 1.8e-7 in float64 (a float32 ulp at |score| ~ 1) and by one
float32 ulp in the float32 output (1.9e-6 at |score| in [16, 32)), far below the golden tolerances (1e-4), with the
same fine correspondences; Sinkhorn CPU 45 -> 26 ms per edge. 0 or None: always num_iterations, bit-identical to
the loop before the early stop. Disabled under autograd (see `exp_sinkhorn_normalization`).
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor, nn

__all__ = ["LearnableLogOptimalTransport", "DEFAULT_TOLERANCE"]

DEFAULT_TOLERANCE = 1e-7  # relative row marginal error of a converged patch (module docstring)


class LearnableLogOptimalTransport(nn.Module):
    """`num_iterations`: the Sinkhorn iterations (the cap when `tolerance` > 0); `tolerance`: relative row marginal
    error at which a patch stops early (exp path without autograd; 0 or None: never); see the module docstring."""

    def __init__(self, num_iterations: int, inf: float = 1e12, crop: bool = True, method: str = "exp",
                 absorb_every: int = 10, tolerance: Optional[float] = DEFAULT_TOLERANCE):
        super().__init__()
        if method not in ("exp", "log"):
            raise ValueError(f"method must be 'exp' or 'log', got {method!r}")
        if absorb_every < 1:
            raise ValueError(f"absorb_every must be >= 1, got {absorb_every}")
        if tolerance is not None and not tolerance >= 0:
            raise ValueError(f"tolerance must be >= 0 or None, got {tolerance}")
        self.crop = bool(crop)
        self.method = method
        self.absorb_every = int(absorb_every)
        self.tolerance = float(tolerance or 0.0)
        # Diagnostics of the last forward: per-patch iteration counts of each exp-domain solve (one tensor per size
        # bucket, patches in bucket order); empty when only the log domain ran.
        self.iterations_run: List[Tensor] = []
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

    def exp_sinkhorn_normalization(self, scores: Tensor, log_mu: Tensor, log_nu: Tensor, masks: Tensor) -> Tensor:
        """Exp-domain version of `log_sinkhorn_normalization` (same iterates); `masks` (B, M, N) True = padded entry,
        those come out as -inf (the caller's -1e12)."""
        dtype = scores.dtype
        # float64: a patch row/column whose every plan entry is below e^-87 (float32's range; such entries occur,
        # log scores of -500 are common) would flush to zero in float32 and corrupt its scaling; e^-708 is safe.
        scores, log_mu, log_nu = scores.double(), log_mu.double(), log_nu.double()
        u = log_mu - torch.logsumexp(scores, dim=2)  # iteration 1 in the log domain (v = 0)
        v = log_nu - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
        mu, nu = torch.exp(log_mu).unsqueeze(2), torch.exp(log_nu).unsqueeze(2)  # (B, M, 1), (B, N, 1)
        # Early stop only without autograd: a training loss differentiates the unrolled fixed-count iteration
        # (cfg.sinkhorn_iterations); a data-dependent depth and per-patch re-indexing would change that graph.
        # Not on meta tensors either (shape-only runs: no values to test convergence on).
        grad = torch.is_grad_enabled() and scores.requires_grad
        if self.tolerance > 0 and not grad and scores.device.type != "meta":
            u, v, iterations = self._scale_until_converged(scores, u, v, mu, nu)
        else:
            u, v = self._scale(scores, u, v, mu, nu)
            iterations = torch.full(scores.shape[:1], self.num_iterations, dtype=torch.long, device=scores.device)
        self.iterations_run.append(iterations)
        return (scores + u.unsqueeze(2) + v.unsqueeze(1)).masked_fill(masks, -self.inf).to(dtype)

    def _scale(self, scores: Tensor, u: Tensor, v: Tensor, mu: Tensor, nu: Tensor) -> Tuple[Tensor, Tensor]:
        """Iterations 2..num_iterations on every patch (the loop as before the early stop: tolerance 0 is it)."""
        remaining = self.num_iterations - 1
        while remaining > 0:
            steps = min(self.absorb_every, remaining)
            u, v, _ = self._block(scores, u, v, mu, nu, steps, measure=False)
            remaining -= steps
        return u, v

    def _scale_until_converged(self, scores: Tensor, u: Tensor, v: Tensor, mu: Tensor,
                               nu: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """`_scale`, but a patch leaves the batch once its row marginal error is <= `tolerance` (checked at the end
        of every absorb block), so that a few slow patches do not keep the whole batch iterating. Returns u, v and
        the iterations each patch ran (num_iterations at most). No autograd (in-place writes)."""
        u, v = u.clone(), v.clone()
        iterations = torch.ones(scores.shape[:1], dtype=torch.long, device=scores.device)  # iteration 1: log domain
        active = torch.arange(scores.shape[0], device=scores.device)
        s, ua, va, mua, nua = scores, u, v, mu, nu
        remaining = self.num_iterations - 1
        while remaining > 0 and active.numel() > 0:
            steps = min(self.absorb_every, remaining)
            ua, va, error = self._block(s, ua, va, mua, nua, steps)
            iterations[active] += steps
            remaining -= steps
            done = error <= self.tolerance
            if remaining > 0 and bool(done.any()):
                u[active[done]], v[active[done]] = ua[done], va[done]
                keep = ~done
                active, s, ua, va, mua, nua = active[keep], s[keep], ua[keep], va[keep], mua[keep], nua[keep]
        u[active], v[active] = ua, va
        return u, v, iterations

    @staticmethod
    def _block(scores: Tensor, u: Tensor, v: Tensor, mu: Tensor, nu: Tensor, steps: int,
               measure: bool = True) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
        """`steps` iterations on one absorbed kernel; returns the new u, v and (``measure``; else None) each patch's
        relative row marginal error before the last step, max |a_prev / a - 1| over its valid rows (row sums of
        diag(a_prev) K diag(b_prev) are a_prev * K b_prev = a_prev * mu / a: free, no extra mat-vec; the last plan is
        closer still). Padded rows/columns have a = 0: log(0) = -inf would give NaN gradients when training, hence
        the clamp."""
        tiny = scores.new_full((1, 1, 1), torch.finfo(scores.dtype).tiny)
        kernel = torch.exp(scores + u.unsqueeze(2) + v.unsqueeze(1))  # padded entries: exp(-1e12) = 0
        a = torch.ones_like(mu)  # a = 1: block start = the absorbed plan
        b_row, nu_row = torch.ones_like(nu).transpose(1, 2), nu.transpose(1, 2)  # (B, 1, N): b along K's rows
        # K b and K^T a as products summed along a dimension, not batched mat-vecs: a (B, 65, 65) float64 batch
        # ran 2.6x faster so on this CPU (the K^T one was a strided, transposed GEMV), the same values to ~1e-15.
        # Padded rows have mu = 0 and K b = 0 -> a = 0 (tiny keeps 0 / 0 out).
        for _ in range(steps):
            a_prev = a
            a = mu / (torch.mul(kernel, b_row).sum(2, keepdim=True) + tiny)
            b_row = nu_row / (torch.mul(kernel, a).sum(1, keepdim=True) + tiny)
        b = b_row.transpose(1, 2)
        error = None
        if measure:
            error = torch.where(mu > 0, (a_prev / a - 1.0).abs(), torch.zeros_like(a)).amax(dim=(1, 2))
        u = u + torch.log(a[..., 0].clamp_min(tiny[0, 0, 0]))
        v = v + torch.log(b[..., 0].clamp_min(tiny[0, 0, 0]))
        return u, v, error

    def forward(self, scores: Tensor, row_masks: Optional[Tensor] = None, col_masks: Optional[Tensor] = None) -> Tensor:
        """scores (B, M, N), row_masks (B, M) / col_masks (B, N) bool (True = valid) -> log scores (B, M+1, N+1)."""
        if scores.ndim != 3:
            raise ValueError(f"scores must be (B, M, N), got {tuple(scores.shape)}")
        b, m, n = scores.shape
        device = scores.device
        self.iterations_run = []
        if row_masks is None:
            row_masks = torch.ones((b, m), dtype=torch.bool, device=device)
        if col_masks is None:
            col_masks = torch.ones((b, n), dtype=torch.bool, device=device)
        if self.crop and b > 0 and max(m, n) > 16:
            cropped = self._forward_cropped(scores, row_masks, col_masks)
            if cropped is not None:
                return cropped
        return self._forward_full(scores, row_masks, col_masks)

    def _forward_cropped(self, scores: Tensor, row_masks: Tensor, col_masks: Tensor) -> Optional[Tensor]:
        """Bucketed solve on cropped patches; None when the masks are not valid-prefixes."""
        b, m, n = scores.shape
        rc, cc = row_masks.sum(1), col_masks.sum(1)
        if not (torch.equal(row_masks, torch.arange(m, device=scores.device) < rc[:, None])
                and torch.equal(col_masks, torch.arange(n, device=scores.device) < cc[:, None])):
            return None
        size = torch.clamp(torch.maximum(rc, cc), min=1)
        bucket = torch.pow(2, torch.ceil(torch.log2(size.to(torch.float64)))).to(torch.long)
        bucket = torch.clamp(bucket, min=16)
        out = torch.full((b, m + 1, n + 1), -self.inf, dtype=scores.dtype, device=scores.device)
        for k in torch.unique(bucket).tolist():
            idx = torch.nonzero(bucket == k).view(-1)
            km, kn = min(k, m), min(k, n)
            sub = self._forward_full(scores[idx, :km, :kn], row_masks[idx, :km], col_masks[idx, :kn])
            sub = sub.masked_fill(sub < -self.inf / 2, -self.inf)  # masked entries: exactly -inf as officially
            out[idx, :km, :kn] = sub[:, :km, :kn]
            out[idx, :km, n] = sub[:, :km, kn]
            out[idx, m, :kn] = sub[:, km, :kn]
            out[idx, m, n] = sub[:, km, kn]
        return out

    def _forward_full(self, scores: Tensor, row_masks: Tensor, col_masks: Tensor) -> Tensor:
        b, m, n = scores.shape
        device = scores.device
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

        # (meta tensors carry no values: shape-only runs take the exp path)
        nonempty = scores.device.type == "meta" or bool(((num_valid_row > 0) & (num_valid_col > 0)).all())
        if self.method == "exp" and nonempty:
            out = self.exp_sinkhorn_normalization(padded, log_mu, log_nu, pad_score_masks)
        else:  # official log domain (also for empty patches, whose dustbin marginal log(0) the exp form cannot take)
            out = self.log_sinkhorn_normalization(padded, log_mu, log_nu)
        return out - norm[:, None, None]

"""The Sinkhorn early stop (issue #32) on the real fine-matching patches of the KITTI 09 pair (frames 10 and 14)
through the shipped model: what it changes (far below the golden tolerances, same fine correspondences), what it
saves (iterations run), that a slow patch still runs to the cap, and that tolerance 0 is the old loop bit for bit.

Measured here (shipped model, 50 iterations, default tolerance 1e-7): buckets (1,17,17), (1,33,33), (126,65,65);
11, 11 and 11-50 (mean 24.8) iterations; float64 log scores within 1.8e-7 of the full count, the float32 output
within one ulp (1.9e-6 at |score| in [16, 32)); the registered transform within ~1e-6.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np
import pytest
import torch

from rdmnet_core import Registrar
from rdmnet_core.model.sinkhorn import DEFAULT_TOLERANCE, LearnableLogOptimalTransport

ITERATIONS = 50  # the shipped model's num_sinkhorn_iterations (asserted below)


def _scan(folder: Path, index: int) -> np.ndarray:
    return np.fromfile(folder / "velodyne" / f"{index:06d}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]


@pytest.fixture(scope="module")
def real_pair(kitti09, shipped_model) -> Dict[str, object]:
    """The Sinkhorn inputs of one network edge (frames 10 -> 14) and the registrar that made them."""
    reg = Registrar.from_checkpoint(shipped_model, device="cpu").ordered()
    ot = reg.model.optimal_transport
    assert ot.num_iterations == ITERATIONS and ot.tolerance == DEFAULT_TOLERANCE and ot.method == "exp"
    captured = {}
    hook = ot.register_forward_hook(lambda mod, args, out: captured.update(args=[a.clone() for a in args]))
    try:
        src, ref = _scan(kitti09, 10), _scan(kitti09, 14)
        result = reg.register(src, ref)
    finally:
        hook.remove()
    scores, row_masks, col_masks = captured["args"]
    return dict(reg=reg, src=src, ref=ref, transform=np.asarray(result.transform), scores=scores,
                row_masks=row_masks, col_masks=col_masks, alpha=ot.alpha.detach().clone())


def _solver(pair, tolerance, iterations: int = ITERATIONS, dtype=torch.float32) -> LearnableLogOptimalTransport:
    ot = LearnableLogOptimalTransport(iterations, tolerance=tolerance)
    ot.alpha.data.copy_(pair["alpha"])
    return ot.to(dtype)


def _solve(ot: LearnableLogOptimalTransport, scores, row_masks, col_masks) -> torch.Tensor:
    with torch.no_grad():
        return ot(scores, row_masks, col_masks)


def test_early_stop_keeps_log_scores_and_correspondences(real_pair):
    """Float32 output (what LGR sees): within 1e-5 of the full count (5x the measured one ulp, 1.9e-6; the
    exp-domain default's own bound against float64 in test_heads_golden) and the golden check's 1e-4 is 50x that.
    Float64 output (no output rounding: the truncation alone): within 1e-6 (5.7x the measured 1.8e-7). Row and
    column argmax and the model's own fine correspondence matrix (LGR's top-k + dustbin rule) identical."""
    s, rm, cm = real_pair["scores"], real_pair["row_masks"], real_pair["col_masks"]
    early_ot = _solver(real_pair, DEFAULT_TOLERANCE)
    full, early = _solve(_solver(real_pair, 0.0), s, rm, cm), _solve(early_ot, s, rm, cm)
    iterations = torch.cat(early_ot.iterations_run)
    assert iterations.numel() == s.shape[0] and int(iterations.max()) <= ITERATIONS
    # The point of the change: the real patches do stop early (measured mean 24.8 of 50 in the large bucket).
    assert float(iterations.float().mean()) < 0.7 * ITERATIONS
    valid = full > -1e6
    assert torch.equal(valid, early > -1e6) and torch.all(early[~valid] == -1e12)
    torch.testing.assert_close(early[valid], full[valid], atol=1e-5, rtol=0)
    assert torch.equal(early.argmax(2), full.argmax(2)) and torch.equal(early.argmax(1), full.argmax(1))
    lgr = real_pair["reg"].model.fine_matching
    corr_full = lgr.compute_correspondence_matrix(torch.exp(full), rm, cm)
    assert int(corr_full.sum()) > 100  # a real set of fine correspondences, not an empty comparison
    assert torch.equal(lgr.compute_correspondence_matrix(torch.exp(early), rm, cm), corr_full)
    s64 = s.double()
    full64 = _solve(_solver(real_pair, 0.0, dtype=torch.float64), s64, rm, cm)
    early64 = _solve(_solver(real_pair, DEFAULT_TOLERANCE, dtype=torch.float64), s64, rm, cm)
    torch.testing.assert_close(early64[valid], full64[valid], atol=1e-6, rtol=0)


def test_stopped_patches_meet_the_tolerance(real_pair):
    """A patch that stopped before the cap has its plan's row marginals within the tolerance of mu (the criterion
    is the error of the plan one step before the last, so the final plan is closer still); columns are exact after
    the last column update. Float64 output, so the check sees the iterate and not float32 rounding."""
    s, rm, cm = real_pair["scores"].double(), real_pair["row_masks"], real_pair["col_masks"]
    ot = _solver(real_pair, DEFAULT_TOLERANCE, dtype=torch.float64)
    out = _solve(ot, s, rm, cm)
    stopped = 0
    for start, k in _bucket_runs(rm, cm):
        its = ot.iterations_run[start]
        idx = torch.nonzero(k).view(-1)
        for j, i in enumerate(idx.tolist()):
            if int(its[j]) == ITERATIONS:
                continue
            stopped += 1
            m, n = int(rm[i].sum()), int(cm[i].sum())
            plan = torch.exp(_compact(out[i], m, n)) / (m + n)
            mu = torch.cat([torch.full((m,), 1.0 / (m + n)), torch.tensor([n / (m + n)])]).double()
            assert float((plan.sum(1) / mu - 1).abs().max()) <= DEFAULT_TOLERANCE
    assert stopped > 0.5 * s.shape[0]


def _bucket_runs(rm, cm):
    """(index into iterations_run, patch mask) of each size bucket, in the solver's order (16, 32, 64, ...)."""
    size = torch.clamp(torch.maximum(rm.sum(1), cm.sum(1)), min=1)
    bucket = torch.clamp(torch.pow(2, torch.ceil(torch.log2(size.double()))).long(), min=16)
    return [(j, bucket == k) for j, k in enumerate(torch.unique(bucket).tolist())]


def _compact(log_scores: torch.Tensor, m: int, n: int) -> torch.Tensor:
    """The valid (m + 1, n + 1) block (valid prefix + dustbin) of a patch's (K + 1, K + 1) log scores."""
    rows = list(range(m)) + [log_scores.shape[0] - 1]
    cols = list(range(n)) + [log_scores.shape[1] - 1]
    return log_scores[rows][:, cols]


def test_slow_patch_runs_to_the_cap(real_pair):
    """Real patches with their scores x4 (a sharper plan, as a colder model gives) converge slowly: they run all
    num_iterations even though their batch mates (the same real patches unscaled) leave early, and they get the
    full-count result (float64: same arithmetic on a smaller batch, 1e-12)."""
    s, rm, cm = real_pair["scores"][:8].double(), real_pair["row_masks"][:8], real_pair["col_masks"][:8]
    batch = torch.cat([s, 4.0 * s])
    rm2, cm2 = torch.cat([rm, rm]), torch.cat([cm, cm])
    ot = _solver(real_pair, DEFAULT_TOLERANCE, dtype=torch.float64)
    early = _solve(ot, batch, rm2, cm2)
    full = _solve(_solver(real_pair, 0.0, dtype=torch.float64), batch, rm2, cm2)
    order = torch.cat([torch.nonzero(k).view(-1) for _, k in _bucket_runs(rm2, cm2)])
    iterations = torch.empty(16, dtype=torch.long)
    iterations[order] = torch.cat(ot.iterations_run)
    assert torch.all(iterations[8:] == ITERATIONS), iterations
    assert int((iterations[:8] < ITERATIONS).sum()) >= 4, iterations
    valid = full > -1e6
    torch.testing.assert_close(early[8:][valid[8:]], full[8:][valid[8:]], atol=1e-12, rtol=0)
    # With a larger cap they still run past 50, and most then stop (measured 101-241 iterations; one of the 8
    # never reaches 1e-7 in 2000): the cap held them, not a criterion that cannot be met.
    longer = _solver(real_pair, DEFAULT_TOLERANCE, iterations=2000, dtype=torch.float64)
    _solve(longer, batch[8:], rm2[8:], cm2[8:])
    longer_iterations = torch.cat(longer.iterations_run)
    assert torch.all(longer_iterations > ITERATIONS) and int((longer_iterations < 2000).sum()) >= 4


class _LoopBeforeEarlyStop(LearnableLogOptimalTransport):
    """The exp-domain loop as it was before the early stop (commit 4a5ca15), verbatim: the reference for
    tolerance 0."""

    def exp_sinkhorn_normalization(self, scores, log_mu, log_nu, masks):
        dtype = scores.dtype
        scores, log_mu, log_nu = scores.double(), log_mu.double(), log_nu.double()
        u = log_mu - torch.logsumexp(scores, dim=2)
        v = log_nu - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
        mu, nu = torch.exp(log_mu).unsqueeze(2), torch.exp(log_nu).unsqueeze(2)
        remaining = self.num_iterations - 1
        tiny = scores.new_full((1, 1, 1), torch.finfo(scores.dtype).tiny)
        while remaining > 0:
            steps = min(self.absorb_every, remaining)
            kernel = torch.exp(scores + u.unsqueeze(2) + v.unsqueeze(1))
            kernel_t = kernel.transpose(1, 2)
            b = torch.ones_like(nu)
            for _ in range(steps):
                a = mu / torch.baddbmm(tiny, kernel, b)
                b = nu / torch.baddbmm(tiny, kernel_t, a)
            u = u + torch.log(a[..., 0].clamp_min(tiny[0, 0, 0]))
            v = v + torch.log(b[..., 0].clamp_min(tiny[0, 0, 0]))
            remaining -= steps
        return (scores + u.unsqueeze(2) + v.unsqueeze(1)).masked_fill(masks, -self.inf).to(dtype)


@pytest.mark.parametrize("tolerance", [0.0, None])
def test_tolerance_zero_is_the_old_loop_bit_for_bit(real_pair, tolerance):
    s, rm, cm = real_pair["scores"], real_pair["row_masks"], real_pair["col_masks"]
    old = _LoopBeforeEarlyStop(ITERATIONS)
    old.alpha.data.copy_(real_pair["alpha"])
    ot = _solver(real_pair, tolerance)
    assert torch.equal(_solve(ot, s, rm, cm), _solve(old, s, rm, cm))
    assert all(torch.all(t == ITERATIONS) for t in ot.iterations_run)


def test_autograd_runs_the_full_count(real_pair):
    """With gradients (training) the early stop is off: same values and same gradients as tolerance 0."""
    s, rm, cm = real_pair["scores"][:24], real_pair["row_masks"][:24], real_pair["col_masks"][:24]
    outs, grads = [], []
    for tolerance in (0.0, DEFAULT_TOLERANCE):
        ot = _solver(real_pair, tolerance)
        x = s.clone().requires_grad_(True)
        out = ot(x, rm, cm)
        assert all(torch.all(t == ITERATIONS) for t in ot.iterations_run)
        out.masked_fill(out < -1e6, 0).sum().backward()
        outs.append(out.detach())
        grads.append((x.grad, ot.alpha.grad))
    assert torch.equal(outs[0], outs[1])
    assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])
    assert torch.isfinite(grads[0][0]).all() and grads[0][0].abs().sum() > 0


def test_log_method_ignores_the_tolerance(real_pair):
    """method="log" (the official loop, `set_exact_arithmetic`) is untouched: same output for any tolerance."""
    s, rm, cm = real_pair["scores"][:12], real_pair["row_masks"][:12], real_pair["col_masks"][:12]
    outs = []
    for tolerance in (0.0, 1e-3):
        ot = _solver(real_pair, tolerance)
        ot.method = "log"
        outs.append(_solve(ot, s, rm, cm))
        assert ot.iterations_run == []
    assert torch.equal(outs[0], outs[1])


def test_registration_transform_unchanged(real_pair):
    """The whole edge: the registered transform with the early stop vs tolerance 0 (measured ~1e-6; bound 1e-5,
    1 mm would be 100x that in translation)."""
    reg = real_pair["reg"]
    ot = reg.model.optimal_transport
    try:
        ot.tolerance = 0.0
        full = np.asarray(reg.register(real_pair["src"], real_pair["ref"]).transform)
    finally:
        ot.tolerance = DEFAULT_TOLERANCE
    np.testing.assert_allclose(real_pair["transform"], full, atol=1e-5, rtol=0)

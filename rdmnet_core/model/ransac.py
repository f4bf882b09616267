"""Vectorised RANSAC over putative correspondences (the `ransac` pose option of GeoTransformer/RDMNet evaluation,
which calls Open3D's correspondence RANSAC with distance 0.3 m, 4 points, 50 000 iterations).

Hypotheses are drawn and scored in batches (one batched 3x3 SVD and one (batch, N) residual array per batch), so the
50 000 iterations cost a few dozen numpy calls. Scoring as Open3D: most inliers, ties broken by lower inlier RMSE;
early exit once the confidence bound log(1-p)/log(1-w^s) on the inlier ratio w is reached. The winner is refitted on
its inliers (repeated while the inlier set grows). Deterministic for a given seed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ["RansacResult", "kabsch_batch", "ransac_registration", "ransac_transform"]


@dataclass
class RansacResult:
    transform: np.ndarray  # (4, 4) float64, src -> ref
    inlier_mask: np.ndarray  # (N,) bool
    num_inliers: int
    inlier_rmse: float
    num_iterations: int
    success: bool
    message: str = ""


def kabsch_batch(src: np.ndarray, ref: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Least-squares rigid transforms for a batch: src, ref (B, n, 3), optional mask (B, n) -> (B, 4, 4) float64."""
    src = np.asarray(src, np.float64)
    ref = np.asarray(ref, np.float64)
    w = np.ones(src.shape[:2]) if mask is None else np.asarray(mask, np.float64)
    wsum = np.maximum(w.sum(1, keepdims=True), 1e-12)[..., None]  # (B, 1, 1)
    cs = (src * w[..., None]).sum(1, keepdims=True) / wsum
    cr = (ref * w[..., None]).sum(1, keepdims=True) / wsum
    h = np.einsum("bni,bnj->bij", (src - cs) * w[..., None], ref - cr)
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, 1, 2)
    ut = np.swapaxes(u, 1, 2)
    d = np.sign(np.linalg.det(v @ ut))
    d[d == 0] = 1.0
    fix = np.tile(np.eye(3), (src.shape[0], 1, 1))
    fix[:, 2, 2] = d
    r = v @ fix @ ut
    t = cr[:, 0] - np.einsum("bij,bj->bi", r, cs[:, 0])
    out = np.tile(np.eye(4), (src.shape[0], 1, 1))
    out[:, :3, :3] = r
    out[:, :3, 3] = t
    return out


def _sample_indices(rng: np.random.Generator, n: int, batch: int, k: int) -> np.ndarray:
    """(batch, k) indices, distinct within each row (rows with repeats are redrawn)."""
    idx = rng.integers(0, n, size=(batch, k))
    for _ in range(100):
        s = np.sort(idx, axis=1)
        dup = (s[:, 1:] == s[:, :-1]).any(1)
        if not dup.any():
            break
        idx[dup] = rng.integers(0, n, size=(int(dup.sum()), k))
    return idx


def _score(ref_t: np.ndarray, src_t: np.ndarray, transforms: np.ndarray, thr2: float):
    """Inlier counts of each hypothesis, and the inlier SSE of the hypotheses that reach the batch's top count
    (np.inf elsewhere; only they compete). ref_t, src_t: (3, N) float32. -> (counts (B,), sse (B,)).

    One (3B, 3) x (3, N) GEMM moves src by all hypotheses at once; float32 is ample for a 0.3 m test on clouds of
    ~100 m extent (about 1e-5 m rounding) and halves the memory traffic."""
    b = transforms.shape[0]
    rot = transforms[:, :3, :3].astype(np.float32).reshape(3 * b, 3)
    moved = (rot @ src_t).reshape(b, 3, -1)
    moved += transforms[:, :3, 3].astype(np.float32)[:, :, None]
    moved -= ref_t[None]
    moved *= moved
    d2 = moved[:, 0]
    d2 += moved[:, 1]
    d2 += moved[:, 2]
    inl = d2 < thr2
    counts = inl.sum(1)
    sse = np.full(b, np.inf)
    top = np.flatnonzero(counts == counts.max())
    sse[top] = np.where(inl[top], d2[top], 0.0).sum(1, dtype=np.float64)
    return counts, sse


def ransac_registration(ref_corr: np.ndarray, src_corr: np.ndarray, distance_threshold: float = 0.3,
                        num_samples: int = 4, max_iterations: int = 50000, seed: Optional[int] = None,
                        confidence: float = 0.999, batch_size: int = 1000, max_residual_elements: int = 4_000_000
                        ) -> RansacResult:
    """RANSAC for T (src -> ref) from correspondences ref_corr[i] <-> src_corr[i] ((N, 3) each).

    Fewer than `num_samples` correspondences -> success False with the identity. Non-finite input -> ValueError."""
    ref = np.asarray(ref_corr, np.float64)
    src = np.asarray(src_corr, np.float64)
    if ref.ndim != 2 or ref.shape[1] != 3 or ref.shape != src.shape:
        raise ValueError(f"ref_corr/src_corr must both be (N, 3), got {ref.shape} and {src.shape}")
    if not (np.isfinite(ref).all() and np.isfinite(src).all()):
        raise ValueError("correspondences contain NaN/Inf")
    if not 0.0 < confidence <= 1.0:
        raise ValueError(f"confidence must be in (0, 1], got {confidence}")
    if num_samples < 3:
        raise ValueError(f"num_samples must be >= 3 for a rigid transform, got {num_samples}")
    n = ref.shape[0]
    if n < num_samples:
        return RansacResult(np.eye(4), np.zeros(n, bool), 0, 0.0, 0, False,
                            f"{n} correspondences, need at least {num_samples}")
    rng = np.random.default_rng(seed)
    thr2 = float(distance_threshold) ** 2
    batch = int(max(1, min(batch_size, max_residual_elements // max(n, 1))))
    best_t, best_count, best_sse = np.eye(4), -1, np.inf
    ref_t = np.ascontiguousarray(ref.T, dtype=np.float32)
    src_t = np.ascontiguousarray(src.T, dtype=np.float32)
    done, needed = 0, max_iterations
    while done < min(needed, max_iterations):
        b = min(batch, max_iterations - done)
        idx = _sample_indices(rng, n, b, num_samples)
        hyps = kabsch_batch(src[idx], ref[idx])
        counts, sse = _score(ref_t, src_t, hyps, thr2)
        # Best of the batch: most inliers, then lowest RMSE (lexsort: last key is primary).
        rmse = np.sqrt(sse / np.maximum(counts, 1))
        i = int(np.lexsort((rmse, -counts))[0])
        best_rmse = math.sqrt(best_sse / max(best_count, 1))
        if counts[i] > best_count or (counts[i] == best_count and rmse[i] < best_rmse):
            best_t, best_count, best_sse = hyps[i], int(counts[i]), float(sse[i])
        done += b
        w = best_count / n
        if w >= 1.0:
            needed = done
        elif w > 0 and confidence < 1.0:
            p_good = w ** num_samples
            needed = math.ceil(math.log(1 - confidence) / math.log1p(-p_good)) if p_good > 1e-12 else max_iterations
    # Refit on the inliers while that does not lose any.
    mask = _inliers(ref, src, best_t, thr2)
    for _ in range(10):
        if mask.sum() < 3:
            break
        cand = kabsch_batch(src[mask][None], ref[mask][None])[0]
        cmask = _inliers(ref, src, cand, thr2)
        if cmask.sum() < mask.sum():
            break
        converged = np.array_equal(cmask, mask)
        best_t, mask = cand, cmask
        if converged:
            break
    moved = src @ best_t[:3, :3].T + best_t[:3, 3]
    d2 = ((moved - ref) ** 2).sum(1)
    k = int(mask.sum())
    rmse = float(np.sqrt(d2[mask].mean())) if k else 0.0
    return RansacResult(best_t, mask, k, rmse, done, k >= num_samples,
                        "" if k >= num_samples else "no hypothesis with enough inliers")


def _inliers(ref: np.ndarray, src: np.ndarray, t: np.ndarray, thr2: float) -> np.ndarray:
    moved = src @ t[:3, :3].T + t[:3, 3]
    return ((moved - ref) ** 2).sum(1) < thr2


def ransac_transform(ref_corr: np.ndarray, src_corr: np.ndarray, distance_threshold: float = 0.3,
                     num_samples: int = 4, max_iterations: int = 50000, seed: Optional[int] = None, **kwargs
                     ) -> np.ndarray:
    """(4, 4) float64 src -> ref (identity when RANSAC fails; use `ransac_registration` for the diagnostics)."""
    return ransac_registration(ref_corr, src_corr, distance_threshold, num_samples, max_iterations, seed,
                               **kwargs).transform

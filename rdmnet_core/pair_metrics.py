"""Registration-set metrics of the RDMNet / GeoTransformer KITTI evaluation, and the KITTI pair rule.

Per pair (estimated and true src -> ref transform, the estimate's correspondences):
- RRE (deg) = geodesic angle of R_est^T R_gt, RTE (m) = |t_est - t_gt|;
- IR, inlier ratio = fraction of correspondences (ref_i, src_i) with |ref_i - T_gt src_i| < ``ir_radius``
  (RDMNet: 0.6 m; GeoTransformer's KITTI config: 1.0 m).
Over the set:
- RR, registration recall = fraction of pairs with RRE < 5 deg and RTE < 2 m;
- RRE / RTE means over the *successful* pairs only (RDMNet eval.py; its test.py averages all pairs, also given here);
- IR = mean per-pair IR; FMR, feature matching recall = fraction of pairs with IR >= 5 %.
- translation bias (m) = mean over the successful pairs of (t_est - t_gt) . t_gt / |t_gt|: negative when the
  estimates fall short of the motion (a registrar pulled towards zero motion), positive when they overshoot. Not in
  the papers; it says how much of the RTE is systematic. Pairs that moved less than 0.1 m have no direction: left out.
IR and FMR exist only for registrars that output correspondences (RDMNet); for the others they are reported as
missing with a note, never as zero.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .evaluation import RR_MAX_RRE_DEG, RR_MAX_RTE_M, _rot_angles_deg

IR_RADIUS_M = 0.6
FMR_MIN_IR = 0.05
PAIR_DISTANCE_M = 10.0
PAIR_WINDOW = 100
BIAS_MIN_DISTANCE_M = 0.1  # a pair that moved less has no direction to be short of (translation_bias)


def inlier_ratio(ref_corr: np.ndarray, src_corr: np.ndarray, T_gt: np.ndarray,
                 radius: float = IR_RADIUS_M) -> float:
    """Fraction of correspondences within ``radius`` after moving src by the true transform; NaN if there are none."""
    ref_corr = np.asarray(ref_corr, np.float64).reshape(-1, 3)
    src_corr = np.asarray(src_corr, np.float64).reshape(-1, 3)
    if len(ref_corr) != len(src_corr):
        raise ValueError(f"{len(ref_corr)} ref but {len(src_corr)} src correspondence points")
    if len(ref_corr) == 0:
        return float("nan")
    T = np.asarray(T_gt, np.float64)
    residual = np.linalg.norm(ref_corr - (src_corr @ T[:3, :3].T + T[:3, 3]), axis=1)
    return float(np.mean(residual < radius))


ICP_GT_MAX_DISTANCE_M = 0.5  # RDMNet's ICP refinement of the KITTI pair ground truth (FCGF: 0.2 m)


def icp_refined_ground_truth(ref: np.ndarray, src: np.ndarray, T: np.ndarray,
                             max_distance: float = ICP_GT_MAX_DISTANCE_M, iterations: int = 100) -> np.ndarray:
    """The KITTI benchmark's pair ground truth: the GPS/INS src -> ref transform ``T`` refined by point-to-point ICP of
    the raw scans (small_gicp, clouds downsampled at 0.3 m), i.e. T_icp @ T (the composition order RDMNet
    corrected). On the real seq 00 pairs of 8-10 m the raw poses are off by a median 15 cm (up to 55 cm)."""
    import small_gicp

    ref = np.asarray(ref, np.float64)[:, :3]
    src = np.asarray(src, np.float64)[:, :3]
    result = small_gicp.align(ref[np.isfinite(ref).all(axis=1)], src[np.isfinite(src).all(axis=1)],
                              np.asarray(T, dtype=np.float64), registration_type="ICP", downsampling_resolution=0.3,
                              max_correspondence_distance=max_distance, max_iterations=iterations, num_threads=1)
    return np.asarray(result.T_target_source, dtype=np.float64)


def pair_errors(estimates: np.ndarray, ground_truth: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(RRE deg (N,), RTE m (N,)) of (N,4,4) estimated vs true transforms, vectorised."""
    E = np.asarray(estimates, np.float64).reshape(-1, 4, 4)
    G = np.asarray(ground_truth, np.float64).reshape(-1, 4, 4)
    if E.shape != G.shape:
        raise ValueError(f"{len(E)} estimates but {len(G)} ground-truth transforms")
    rre = _rot_angles_deg(np.transpose(E[:, :3, :3], (0, 2, 1)) @ G[:, :3, :3])
    rte = np.linalg.norm(E[:, :3, 3] - G[:, :3, 3], axis=1)
    return rre, rte


def translation_bias(estimates: np.ndarray, ground_truth: np.ndarray, select: Optional[np.ndarray] = None
                     ) -> float:
    """Mean signed translation error along the true translation direction (m) over the ``select``ed pairs that moved
    at least ``BIAS_MIN_DISTANCE_M`` (NaN if none): < 0 = short of the motion."""
    E = np.asarray(estimates, np.float64).reshape(-1, 4, 4)
    G = np.asarray(ground_truth, np.float64).reshape(-1, 4, 4)
    t = G[:, :3, 3]
    dist = np.linalg.norm(t, axis=1)
    keep = dist >= BIAS_MIN_DISTANCE_M
    if select is not None:
        keep &= np.asarray(select, bool)
    if not keep.any():
        return float("nan")
    along = np.einsum("ij,ij->i", E[keep, :3, 3] - t[keep], t[keep]) / dist[keep]
    return float(along.mean())


def registration_set_metrics(estimates: np.ndarray, ground_truth: np.ndarray,
                             correspondences: Optional[Sequence[Optional[Tuple[np.ndarray, np.ndarray]]]] = None,
                             ir_radius: float = IR_RADIUS_M, fmr_min_ir: float = FMR_MIN_IR) -> Dict[str, object]:
    """RR, RRE, RTE, IR, FMR of a registration set (see the module doc for definitions).

    ``correspondences``: per pair ``(ref_corr (K,3), src_corr (K,3))`` or None; None for the whole set when the
    registrar gives none. A pair with an empty correspondence set has IR 0 (it matched nothing), so it counts
    against FMR.
    """
    rre, rte = pair_errors(estimates, ground_truth)
    n = len(rre)
    out: Dict[str, object] = {"pairs": int(n)}
    if n == 0:
        out["note"] = "no pairs"
        return out
    ok = (rre < RR_MAX_RRE_DEG) & (rte < RR_MAX_RTE_M)
    nan = float("nan")
    out.update({
        "rr": float(ok.mean()), "successful": int(ok.sum()),
        "rre_deg": float(rre[ok].mean()) if ok.any() else nan,
        "rte_m": float(rte[ok].mean()) if ok.any() else nan,
        "rre_all_mean_deg": float(rre.mean()), "rte_all_mean_m": float(rte.mean()),
        "rre_median_deg": float(np.median(rre)), "rte_median_m": float(np.median(rte)),
        "criterion": f"RRE < {RR_MAX_RRE_DEG:g} deg and RTE < {RR_MAX_RTE_M:g} m",
        "translation_bias_m": translation_bias(estimates, ground_truth, ok),
    })
    if correspondences is None or all(c is None for c in correspondences):
        out["ir"] = out["fmr"] = None
        out["ir_note"] = "the registrar gives no correspondences: IR and FMR undefined"
        return out
    if len(correspondences) != n:
        raise ValueError(f"{len(correspondences)} correspondence sets for {n} pairs")
    G = np.asarray(ground_truth, np.float64).reshape(-1, 4, 4)
    irs = np.array([nan if c is None else (0.0 if len(c[0]) == 0 else inlier_ratio(c[0], c[1], g, ir_radius))
                    for c, g in zip(correspondences, G)])
    have = np.isfinite(irs)
    out.update({"ir": float(irs[have].mean()), "fmr": float(np.mean(irs[have] >= fmr_min_ir)),
                "ir_radius_m": float(ir_radius), "fmr_min_ir": float(fmr_min_ir), "ir_pairs": int(have.sum()),
                "ir_per_pair": irs.tolist()})
    return out


def kitti_pair_indices(poses: np.ndarray, distance: float = PAIR_DISTANCE_M,
                       window: int = PAIR_WINDOW) -> List[Tuple[int, int]]:
    """(src, ref) pairs of the FCGF / RDMNet KITTI rule over (N,4,4) poses.

    From frame c, among frames c..c+window-1 the first one farther than ``distance`` from c, minus one, is the pair
    partner n; the next search starts at n + 1 (a non-overlapping chain). The official script measures camera
    centres; here the poses' own origins are used (the LiDAR's on KITTI after calibration: ~0.3 m apart, which
    moves a pair by at most one frame). src = the earlier frame c, ref = n, as the RDMNet loader.
    """
    pos = np.asarray(poses, np.float64)[:, :3, 3]
    pairs: List[Tuple[int, int]] = []
    c = 0
    while c < len(pos):
        d = np.linalg.norm(pos[c:c + window] - pos[c], axis=1)
        far = np.flatnonzero(d > distance)
        if len(far) == 0 or far[0] - 1 <= 0:
            c += 1
            continue
        n = c + int(far[0]) - 1
        pairs.append((c, n))
        c = n + 1
    return pairs


__all__ = ["IR_RADIUS_M", "FMR_MIN_IR", "inlier_ratio", "pair_errors", "registration_set_metrics",
           "kitti_pair_indices"]

"""Trajectory and registration metrics against ground truth.

Trajectory (all poses 4x4, same body frame, matched by stamp):
- ATE: RMSE of translation residuals after the SE(3) Umeyama alignment (no scale) of estimate onto ground truth.
- RPE per frame: relative pose errors between consecutive matched poses (translation RMSE m, rotation RMSE deg).
- RPE per distance: the same over pairs ``delta`` metres apart along the ground-truth path.
- KITTI drift, as the KITTI odometry devkit defines it: for every 10th first frame and each segment length
  100, 200, ..., 800 m of ground-truth path, the relative error of the last frame of the segment; translation error
  as % of the length, rotation error in deg per 100 m; averaged over all segments.
Registration pairs: RRE (deg), RTE (m) as geometry.relative_errors (computed robustly, see pose_error); RR = fraction with RRE < 5 deg and RTE < 2 m
(the KITTI criterion of GeoTransformer / RDMNet).
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .geometry import inverse, make_transform

KITTI_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
RR_MAX_RRE_DEG = 5.0
RR_MAX_RTE_M = 2.0


def _rot_angles_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angles of (N,3,3) rotations in degrees.

    atan2(sin, cos) with sin from the skew part: accurate for small angles even when the matrices are only
    orthonormal to ~1e-7 (KITTI's 7-digit ground truth), where arccos((trace - 1) / 2) rounds 0.02 deg to 0.
    """
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    s = 0.5 * np.linalg.norm(np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                                       R[:, 1, 0] - R[:, 0, 1]], axis=1), axis=1)
    c = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    return np.degrees(np.arctan2(s, c))


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> Tuple[float, float]:
    """(rotation error deg, translation error m) between two poses (RRE / RTE of the RDMNet evaluation)."""
    rre = float(_rot_angles_deg(T_est[:3, :3].T @ T_gt[:3, :3])[0])
    return rre, float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def umeyama_alignment(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid 4x4 T minimising sum |dst - T src|^2 (Umeyama 1991 without scale); (N,3) inputs, N >= 1."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    if len(src) < 3:
        return make_transform(np.eye(3), mu_d - mu_s)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)
    U, _, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    return make_transform(R, mu_d - R @ mu_s)


def interpolate_poses(stamps_ns: np.ndarray, poses: np.ndarray, query_ns: np.ndarray,
                      max_gap_ns: int = 500_000_000) -> Tuple[np.ndarray, np.ndarray]:
    """Poses at ``query_ns`` (linear translation, slerp rotation); returns (valid mask, (M,4,4) poses).

    Queries outside the stamps, or between two poses more than ``max_gap_ns`` apart, are invalid.
    """
    stamps_ns = np.asarray(stamps_ns, np.int64)
    query_ns = np.asarray(query_ns, np.int64)
    out = np.tile(np.eye(4), (len(query_ns), 1, 1))
    if len(stamps_ns) == 0:
        return np.zeros(len(query_ns), bool), out
    exact = np.searchsorted(stamps_ns, query_ns)
    hit = (exact < len(stamps_ns)) & (stamps_ns[np.minimum(exact, len(stamps_ns) - 1)] == query_ns)
    valid = hit.copy()
    out[hit] = poses[exact[hit]]
    if len(stamps_ns) >= 2:
        k = np.clip(exact, 1, len(stamps_ns) - 1)
        inside = (~hit) & (query_ns > stamps_ns[0]) & (query_ns < stamps_ns[-1])
        inside &= (stamps_ns[k] - stamps_ns[k - 1]) <= max_gap_ns
        if inside.any():
            t = (query_ns[inside] - stamps_ns[0]) * 1e-9
            slerp = Slerp((stamps_ns - stamps_ns[0]) * 1e-9, Rotation.from_matrix(poses[:, :3, :3]))
            kk = k[inside]
            w = ((query_ns[inside] - stamps_ns[kk - 1]) / (stamps_ns[kk] - stamps_ns[kk - 1]))[:, None]
            out[inside, :3, :3] = slerp(t).as_matrix()
            out[inside, :3, 3] = (1 - w) * poses[kk - 1, :3, 3] + w * poses[kk, :3, 3]
            valid |= inside
    return valid, out


def match_trajectories(est_stamps: np.ndarray, est_poses: np.ndarray, gt_stamps: np.ndarray,
                       gt_poses: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps, est, gt) at the estimate stamps covered by ground truth, both re-referenced to the first match."""
    valid, gt_at = interpolate_poses(gt_stamps, gt_poses, est_stamps)
    stamps = np.asarray(est_stamps, np.int64)[valid]
    est = np.asarray(est_poses, np.float64)[valid]
    gt = gt_at[valid]
    if len(est):
        est = inverse(est[0])[None] @ est
        gt = inverse(gt[0])[None] @ gt
    return stamps, est, gt


def ate(est: np.ndarray, gt: np.ndarray) -> Dict[str, float]:
    """Absolute trajectory error after SE(3) alignment: RMSE, mean, median, max (m)."""
    T = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3])
    aligned = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    e = np.linalg.norm(aligned - gt[:, :3, 3], axis=1)
    return {"rmse_m": float(np.sqrt(np.mean(e**2))), "mean_m": float(e.mean()), "median_m": float(np.median(e)),
            "max_m": float(e.max())}


def _relative_pair_errors(est: np.ndarray, gt: np.ndarray, i: np.ndarray, j: np.ndarray) -> Tuple[np.ndarray, ...]:
    """(translation m, rotation deg) of inv(est_i^-1 est_j) (gt_i^-1 gt_j), the devkit's pose error.

    General matrix inverses, as the devkit: text ground truth is orthonormal to ~1e-7 only, and at the hundreds of
    metres of a KITTI pose a transpose-based inverse would differ from the devkit's by ~0.1 mm.
    """
    inv = np.linalg.inv
    E = inv(inv(est[i]) @ est[j]) @ (inv(gt[i]) @ gt[j])
    return np.linalg.norm(E[:, :3, 3], axis=1), _rot_angles_deg(E[:, :3, :3])


def rpe_per_frame(est: np.ndarray, gt: np.ndarray) -> Optional[Dict[str, float]]:
    if len(est) < 2:
        return None
    i = np.arange(len(est) - 1)
    et, er = _relative_pair_errors(est, gt, i, i + 1)
    return {"pairs": int(len(i)), "trans_rmse_m": float(np.sqrt(np.mean(et**2))),
            "rot_rmse_deg": float(np.sqrt(np.mean(er**2))), "trans_max_m": float(et.max()),
            "rot_max_deg": float(er.max())}


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length at each pose (m)."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def rpe_per_distance(est: np.ndarray, gt: np.ndarray, delta: float = 10.0) -> Optional[Dict[str, float]]:
    """RPE over pairs whose ground-truth path distance first reaches ``delta`` metres."""
    dist = path_distances(gt)
    i = np.arange(len(gt))
    j = np.searchsorted(dist, dist + delta)
    ok = j < len(gt)
    if not ok.any():
        return None
    et, er = _relative_pair_errors(est, gt, i[ok], j[ok])
    return {"delta_m": float(delta), "pairs": int(ok.sum()), "trans_rmse_m": float(np.sqrt(np.mean(et**2))),
            "rot_rmse_deg": float(np.sqrt(np.mean(er**2))), "trans_percent": float(100 * np.mean(et / delta))}


def kitti_drift(est: np.ndarray, gt: np.ndarray, lengths: Sequence[float] = KITTI_LENGTHS,
                step: int = 10) -> Optional[Dict[str, object]]:
    """KITTI devkit drift: mean t_err (%) and r_err (deg/100 m) over segments; None if the path is too short."""
    dist = path_distances(gt)
    t_errs, r_errs, per_len = [], [], {}
    for length in lengths:
        first = np.arange(0, len(gt), step)
        last = np.searchsorted(dist, dist[first] + length, side="right")  # devkit: first frame with dist > start + len
        ok = last < len(gt)
        if not ok.any():
            continue
        et, er = _relative_pair_errors(est, gt, first[ok], last[ok])
        t_errs.append(et / length)
        r_errs.append(np.radians(er) / length)
        per_len[str(int(length))] = {"segments": int(ok.sum()), "trans_percent": float(100 * np.mean(et / length)),
                                    "rot_deg_per_100m": float(np.degrees(np.mean(np.radians(er) / length)) * 100)}
    if not t_errs:
        return None
    t = np.concatenate(t_errs)
    r = np.concatenate(r_errs)
    return {"segments": int(len(t)), "trans_percent": float(100 * t.mean()),
            "rot_deg_per_100m": float(np.degrees(r.mean()) * 100), "per_length": per_len}


def trajectory_metrics(est_stamps: np.ndarray, est_poses: np.ndarray, gt_stamps: np.ndarray,
                       gt_poses: np.ndarray, rpe_delta: float = 10.0) -> Dict[str, object]:
    """All trajectory metrics of an estimate against ground truth; missing parts carry a ``*_note``."""
    stamps, est, gt = match_trajectories(est_stamps, est_poses, gt_stamps, gt_poses)
    out: Dict[str, object] = {"matched_poses": int(len(stamps)), "estimated_poses": int(len(est_stamps))}
    if len(stamps) == 0:
        out["note"] = "no estimate stamp is covered by the ground truth"
        return out
    length = float(path_distances(gt)[-1])
    out["path_length_m"] = length
    end_rre, end_rte = pose_error(est[-1], gt[-1])
    out["end_pose_error"] = {"trans_m": end_rte, "rot_deg": end_rre}
    out["ate"] = ate(est, gt)
    out["rpe_per_frame"] = rpe_per_frame(est, gt)
    out["rpe_per_distance"] = rpe_per_distance(est, gt, rpe_delta)
    if out["rpe_per_distance"] is None:
        out["rpe_per_distance_note"] = f"path shorter than {rpe_delta:g} m"
    out["kitti_drift"] = kitti_drift(est, gt)
    if out["kitti_drift"] is None:
        out["kitti_drift_note"] = f"path of {length:.1f} m is shorter than the shortest KITTI segment (100 m)"
    return out


def pair_metrics(estimates: np.ndarray, ground_truth: np.ndarray) -> Dict[str, Optional[float]]:
    """RRE / RTE statistics and registration recall of (N,4,4) estimated vs true src->ref transforms."""
    if len(estimates) == 0:
        return {"pairs": 0}
    errs = np.array([pose_error(e, g) for e, g in zip(estimates, ground_truth)])
    rre, rte = errs[:, 0], errs[:, 1]
    ok = (rre < RR_MAX_RRE_DEG) & (rte < RR_MAX_RTE_M)
    res = {"pairs": int(len(errs)), "rr": float(ok.mean()),
           # Means over the successful pairs (the GeoTransformer / RDMNet convention); None (JSON null) if none.
           "rre_mean_deg": float(rre[ok].mean()) if ok.any() else None,
           "rte_mean_m": float(rte[ok].mean()) if ok.any() else None,
           "rre_median_deg": float(np.median(rre)), "rte_median_m": float(np.median(rte)),
           "rre_max_deg": float(rre.max()), "rte_max_m": float(rte.max())}
    return res


__all__ = ["umeyama_alignment", "interpolate_poses", "match_trajectories", "ate", "rpe_per_frame",
           "rpe_per_distance", "kitti_drift", "trajectory_metrics", "pair_metrics", "path_distances", "pose_error"]

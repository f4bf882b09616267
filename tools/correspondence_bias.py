#!/usr/bin/env python3
"""Where the network's translation error comes from: its pose estimator or its correspondences.

Every pair of a set is registered once in each order by the network alone (``Registrar.ordered()``: one pass, no
guess). For the successful registrations it reports
  * the LGR pose (what the registrar returns) and its translation bias (signed error along the true motion);
  * oracle poses: the weighted Procrustes of the same correspondences, kept by their *true* residual (< 0.6 m, the
    inlier radius, and < 0.3 m): what an ideal inlier selection of these correspondences would give;
  * the along-motion residual (under the true transform) of the LGR's inliers by the source point's range: where
    the correspondences fall short of the motion.

    python tools/correspondence_bias.py SET_DIR [--gap K | --all-pairs] [--gt-icp] [--checkpoint FILE] --json OUT

The figures of the README ("Where the RTE came from") are docs/results/correspondence_bias_*.json, measured with
the Procrustes LGR of the release before the plane-to-plane solve (the "lgr" row is whatever the model file sets).

A large oracle gain with an unchanged bias in the inliers says the correspondences carry the error; it does not
say in which direction: that bias lay within the sampled planes, which a plane-to-plane estimator ignores
(model/lgr.py).
"""
from __future__ import annotations

import argparse
import json
from typing import Any, Dict, List

import numpy as np
import torch

from rdmnet_core import Registrar
from rdmnet_core.benchmarks.pairs import choose_pairs
from rdmnet_core.evaluation import RR_MAX_RRE_DEG, RR_MAX_RTE_M, interpolate_poses
from rdmnet_core.geometry import transform_points, weighted_procrustes
from rdmnet_core.pair_metrics import (BIAS_MIN_DISTANCE_M, icp_refined_ground_truth, pair_errors,
                                      registration_set_metrics)
from rdmnet_core.provenance import provenance, with_provenance
from rdmnet_core.sources import open_source

RANGE_EDGES_M = (0.0, 10.0, 20.0, 40.0, np.inf)


def _procrustes(src: np.ndarray, ref: np.ndarray, w: np.ndarray) -> np.ndarray:
    if np.count_nonzero(w) < 3:  # nothing to fit: a failed registration (infinitely far)
        T = np.eye(4)
        T[:3, 3] = np.inf
        return T
    return weighted_procrustes(src, ref, w)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("set", help="sequence folder (KITTI layout) with ground truth")
    ap.add_argument("--gap", type=int, default=None, help="pairs every K scans (default: the 10 m KITTI rule)")
    ap.add_argument("--all-pairs", action="store_true")
    ap.add_argument("--gt-icp", action="store_true", help="refine each pair's ground truth by ICP (real scans)")
    ap.add_argument("--checkpoint", default=None, help="model file (default: the shipped one)")
    ap.add_argument("--inlier-radius", type=float, default=0.6)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    source = open_source(a.set)
    scans = list(source)
    gt = source.ground_truth
    ok_gt, poses = interpolate_poses(gt.stamps_ns, gt.poses, np.array([s.stamp_ns for s in scans]))
    pairs = [(i, j) for i, j in choose_pairs(poses, gap=a.gap, all_pairs=a.all_pairs) if ok_gt[i] and ok_gt[j]]
    registrar = Registrar.from_checkpoint(a.checkpoint, device="cpu").ordered()
    names = ("lgr", "oracle_0.6", "oracle_0.3")
    est: Dict[str, List[np.ndarray]] = {k: [] for k in names}
    truth: List[np.ndarray] = []
    along: List[np.ndarray] = []
    ranges: List[np.ndarray] = []
    for i, j in pairs:
        G = np.linalg.inv(poses[j]) @ poses[i]
        if a.gt_icp:
            G = icp_refined_ground_truth(scans[j].points, scans[i].points, G)
        for s, r, T_true in ((i, j, G), (j, i, np.linalg.inv(G))):
            reg = registrar.register(scans[s].points, scans[r].points)
            ref_c = reg.ref_corr_points.astype(np.float64)
            src_c = reg.src_corr_points.astype(np.float64)
            w = reg.corr_scores.astype(np.float64)
            T = np.asarray(reg.transform, np.float64)
            true_res = np.linalg.norm(ref_c - transform_points(T_true, src_c), axis=1)
            est["lgr"].append(T)
            est["oracle_0.6"].append(_procrustes(src_c, ref_c, w * (true_res < 0.6)))
            est["oracle_0.3"].append(_procrustes(src_c, ref_c, w * (true_res < 0.3)))
            truth.append(T_true)
            rre, rte = (float(e[0]) for e in pair_errors(T, T_true))
            good = rre < RR_MAX_RRE_DEG and rte < RR_MAX_RTE_M  # the RR criterion: the successful registrations
            dist = np.linalg.norm(T_true[:3, 3])
            if good and dist >= BIAS_MIN_DISTANCE_M and len(ref_c):
                inl = np.linalg.norm(ref_c - transform_points(T, src_c), axis=1) < a.inlier_radius
                u = T_true[:3, 3] / dist
                along.append(((ref_c - transform_points(T_true, src_c)) @ u)[inl])
                ranges.append(np.linalg.norm(src_c[inl, :2], axis=1))
        print(f"pair {i} <-> {j} done", flush=True)
    G = np.array(truth)
    out: Dict[str, Any] = {"set": a.set, "pairs": len(pairs), "registrations": len(truth),
                           "orders": "both (one network pass each)", "gt_icp": a.gt_icp, "estimators": {}}
    for k in names:
        m = registration_set_metrics(np.array(est[k]), G)
        out["estimators"][k] = {x: m[x] for x in ("rr", "rre_deg", "rte_m", "translation_bias_m", "rte_median_m")}
        print(f"{k:11s} RR {100 * m['rr']:5.1f} %  RRE {m['rre_deg']:.3f} deg  RTE {100 * m['rte_m']:.1f} cm  "
              f"bias {100 * m['translation_bias_m']:+.1f} cm")
    if along:
        A, R = np.concatenate(along), np.concatenate(ranges)
        rows = []
        for lo, hi in zip(RANGE_EDGES_M[:-1], RANGE_EDGES_M[1:]):
            sel = (R >= lo) & (R < hi)
            if sel.any():
                rows.append({"range_m": [lo, None if np.isinf(hi) else hi], "correspondences": int(sel.sum()),
                             "along_motion_residual_m": float(A[sel].mean())})
                print(f"LGR inliers, source range {lo:g}-{hi:g} m: {int(sel.sum())}, along-motion residual "
                      f"{100 * A[sel].mean():+.1f} cm")
        out["inlier_residual_by_range"] = rows
        out["inlier_residual_m"] = float(A.mean())
    with open(a.json, "w") as fh:
        json.dump(with_provenance(out, provenance(device="cpu")), fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

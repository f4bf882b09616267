#!/usr/bin/env python3
"""Gap suite of engine v2: where a motion prior fails and the network must re-localise.

From a KITTI-layout sequence with ground truth (e.g. ``rdmnet simulate`` output at 10 Hz), build streams with:
  * ``gap``: 1-2 s of scans removed at the sharpest turns (the vehicle turns while nothing arrives);
  * ``jump_forward``: at a turn, every later stamp moves 100 s forward (with the scans of a 1 s gap removed);
  * ``restart``: mid-drive the stamps restart from the first stamp (a restarted driver), scans of 1 s removed.
Each stream is run through the default engine (GICP tracking + the shipped network), the engine with GICP only and
KISS-ICP. For every gap the error is that of the relative pose from the last scan before the gap to the scan
``--after`` scans after it (default 5), against ground truth: "recovered" means within 0.5 m / 1 deg.

    python tools/bench_gaps.py SEQ [SEQ ...] --json gaps.json [--gaps 4] [--methods rdmnet icp kiss-icp]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from rdmnet_core.evaluation import pose_error
from rdmnet_core.geometry import inverse
from rdmnet_core.odometry import OdometryConfig, OdometryEngine
from rdmnet_core.registration import RegistrarConfig, make_registrar
from rdmnet_core.sources.kitti import KittiSource
from rdmnet_core.types import Scan
from scipy.spatial.transform import Rotation


def turn_indices(poses: np.ndarray, count: int, window: int, margin: int) -> list:
    """Indices where the yaw over the next ``window`` scans is largest, at least 2 windows apart."""
    yaw = np.array([Rotation.from_matrix((inverse(poses[i]) @ poses[min(i + window, len(poses) - 1)])[:3, :3])
                    .magnitude() for i in range(len(poses))])
    order = np.argsort(-yaw)
    out = []
    for i in order:
        if i < margin or i + window + margin >= len(poses):
            continue
        if all(abs(i - j) > 2 * window + margin for j in out):
            out.append(int(i))
        if len(out) == count:
            break
    return sorted(out)


def build_stream(scans, kind: str, starts: list, gap_scans: int):
    """(stream of Scans, [(index before gap, index after gap)] in the original numbering)."""
    removed, events = set(), []
    for s in starts:
        removed.update(range(s + 1, s + 1 + gap_scans))
        events.append((s, s + 1 + gap_scans))
    out, shift = [], 0
    first = scans[0].stamp_ns
    for i, sc in enumerate(scans):
        if i in removed:
            continue
        for s, after in events:
            if i == after:
                if kind == "jump_forward":
                    shift += 100 * 10**9
                elif kind == "restart":
                    shift = first - sc.stamp_ns  # stamps restart from the first one
        out.append((i, Scan(sc.stamp_ns + shift, sc.points, frame_id=sc.frame_id, index=i)))
    return out, events


def run_method(method: str, stream, registrar_cache: dict):
    poses = {}
    t0 = time.process_time()
    if method == "kiss-icp":
        from rdmnet_core.peers import KissIcpOdometry

        odo = KissIcpOdometry()
        for i, sc in stream:
            poses[i] = odo.process(sc)
    else:
        if method not in registrar_cache:
            registrar_cache[method] = make_registrar(RegistrarConfig(kind=method, device="cpu"))
        eng = OdometryEngine(OdometryConfig(), registrar_cache[method])
        for i, sc in stream:
            res = eng.process(sc)
            if res.estimate is not None:
                poses[i] = res.estimate.pose
    return poses, time.process_time() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--kinds", nargs="+", default=["gap", "jump_forward", "restart"])
    ap.add_argument("--methods", nargs="+", default=["rdmnet", "icp", "kiss-icp"])
    ap.add_argument("--gaps", type=int, default=4, help="gaps per stream (at the sharpest turns)")
    ap.add_argument("--gap-s", type=float, nargs="+", default=[1.0, 2.0], help="gap lengths, cycled over gaps")
    ap.add_argument("--after", type=int, default=5, help="scans after the gap at which the error is measured")
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    rows, cache = [], {}
    for path in a.sequences:
        src = KittiSource(path)
        scans = list(src)
        gt = src.ground_truth.poses
        period = np.median(np.diff([s.stamp_ns for s in scans])) * 1e-9
        for kind in a.kinds:
            for g, gap_s in enumerate(a.gap_s):
                gap_scans = max(1, int(round(gap_s / period)))
                starts = turn_indices(gt, a.gaps, gap_scans, a.after + 3)
                stream, events = build_stream(scans, kind, starts, gap_scans)
                for method in a.methods:
                    poses, cpu = run_method(method, stream, cache)
                    for before, after in events:
                        k = after + a.after
                        ok = before in poses and k in poses
                        if ok:
                            rre, rte = pose_error(inverse(poses[before]) @ poses[k], inverse(gt[before]) @ gt[k])
                        else:
                            rre, rte = float("nan"), float("nan")
                        turn = float(np.degrees(Rotation.from_matrix(
                            (inverse(gt[before]) @ gt[after])[:3, :3]).magnitude()))
                        row = dict(sequence=path, kind=kind, gap_s=gap_s, method=method, before=before, after=after,
                                   turn_deg=turn, rte_m=rte, rre_deg=rre,
                                   recovered=bool(ok and rte <= 0.5 and rre <= 1.0), cpu_s=cpu)
                        rows.append(row)
                        print(json.dumps(row), flush=True)
    summary = {}
    for method in a.methods:
        mine = [r for r in rows if r["method"] == method]
        summary[method] = {"gaps": len(mine), "recovered": sum(r["recovered"] for r in mine),
                           "recovered_pct": 100.0 * sum(r["recovered"] for r in mine) / max(1, len(mine)),
                           "median_rte_m": float(np.nanmedian([r["rte_m"] for r in mine])) if mine else None,
                           "median_rre_deg": float(np.nanmedian([r["rre_deg"] for r in mine])) if mine else None}
    print(json.dumps(summary, indent=1))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"command": " ".join(sys.argv), "summary": summary, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""Tracking CPU per scan, the default engine against KISS-ICP, side by side in one process on one thread (issue #31:
"tracking CPU per HDL-64E scan at most KISS-ICP's on the same machine").

    OMP_NUM_THREADS=1 python tools/bench_tracking_cpu.py SEQUENCE [SEQUENCE ...] [--scans 150] [--json out.json]

SEQUENCE: a KITTI-layout folder, e.g. ``rdmnet simulate --output sim --scans 300 --motion-distortion`` (10 Hz
HDL-64E) or real scans (``python $RDMNET_SHARED/data/kitti00_keyframes_000-099/expand.py real00``).

The engine is the default configuration with its network jobs taken out (``OdometryEngine.process`` of every scan:
preprocessing, deskewing, GICP tracking, keyframe promotion with its full-resolution edge); the network's keyframe
edges run in their own process in the node and are measured by ``tools/bench_cpu_budget.py``. ``--live``: the
engine as the node runs it (``edge_mode: async``, ``process`` then ``run_deferred`` timed), where a keyframe's
full-resolution edge goes with the network's edge job onto its worker (run there, after the scan's timing, the
network's own part taken out): the tracking thread's CPU; without ``--live`` all of it is on the one thread.
KISS-ICP 1.3.0 runs its defaults (``rdmnet_core.peers.KissIcpOdometry``, deskewing when the scans carry time) with
one thread. Each scan goes to both, alternately, so that the load of a shared machine hits both alike. CPU seconds
are the process's (``time.process_time``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np


def stats(ms: List[float]) -> Dict[str, float]:
    a = np.asarray(ms, dtype=np.float64)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "mean_ms": float(a.mean()),
            "max_ms": float(a.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--scans", type=int, default=150, help="scans of each sequence (default 150)")
    ap.add_argument("--live", action="store_true", help="edge_mode async: the tracking thread's share")
    ap.add_argument("--json", default="")
    a = ap.parse_args()

    import torch

    from rdmnet_core.network_jobs import EdgeCandidates
    from rdmnet_core.odometry import OdometryEngine
    from rdmnet_core.peers import KissIcpConfig, KissIcpOdometry, kiss_icp_version
    from rdmnet_core.provenance import provenance, with_provenance
    from rdmnet_core.registration import make_registrar, make_tracker
    from rdmnet_core.settings import NodeSettings
    from rdmnet_core.sources import open_source
    from rdmnet_core.threads import limit_blas_threads

    torch.set_num_threads(1)
    limit_blas_threads(1)
    settings = NodeSettings()
    odom = dataclasses.replace(settings.odometry, edge_mode="async" if a.live else "sync")
    rows = []
    for seq in a.sequences:
        engine = OdometryEngine(odom, make_registrar(settings.registrar), tracker=make_tracker(settings.registrar))
        if engine._jobs is not None:  # tracking alone: a keyframe edge by the network is not tracking work
            if a.live:  # (the full-resolution edge of the job stays: it is what moved off the tracking thread)
                engine._jobs._edge = lambda *args, **kwargs: EdgeCandidates(())
            else:
                engine._jobs.edge = lambda *args, **kwargs: EdgeCandidates(())
        scans = []
        for scan in open_source(seq):
            scans.append(scan)
            if len(scans) >= a.scans:
                break
        timed = scans[0].time is not None  # per-point time: both deskew (as in rdmnet compare)
        kiss = KissIcpOdometry(KissIcpConfig(deskew=bool(timed), max_num_threads=1))
        ours_ms, kiss_ms = [], []
        for scan in scans:
            c0 = time.process_time()
            engine.process(scan)
            engine.run_deferred()  # (sync: nothing; live: submits the keyframe's edge job, its last step)
            ours_ms.append(1e3 * (time.process_time() - c0))
            if a.live:
                engine.drain()  # the worker's edge job, outside the timing (as on the node's other core)
            c0 = time.process_time()
            kiss.process(scan)
            kiss_ms.append(1e3 * (time.process_time() - c0))
        ours, theirs = stats(ours_ms[1:]), stats(kiss_ms[1:])  # the first scan only initialises both
        row = {"sequence": str(seq), "scans": len(scans), "points_median": int(np.median([len(s) for s in scans])),
               "default_tracking": ours, "kiss_icp": theirs,
               "ratio_median": ours["median_ms"] / theirs["median_ms"], "ratio_mean": ours["mean_ms"] / theirs["mean_ms"],
               "keyframes": engine.stats["keyframes"], "mode": "live (edge_mode async)" if a.live else "sync",
               "full_resolution_edges": engine.stats["edges"]["full_resolution"]}
        engine.close()
        rows.append(row)
        print(f"{seq}: {len(scans)} scans, default tracking median {ours['median_ms']:.1f} ms (p95 "
              f"{ours['p95_ms']:.1f}, mean {ours['mean_ms']:.1f}), KISS-ICP median {theirs['median_ms']:.1f} ms "
              f"(p95 {theirs['p95_ms']:.1f}, mean {theirs['mean_ms']:.1f}): x{row['ratio_median']:.2f} median, "
              f"x{row['ratio_mean']:.2f} mean", flush=True)
    if a.json:
        out = {"kiss_icp_version": kiss_icp_version(), "rows": rows}
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(with_provenance(out, provenance(threads=1)), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

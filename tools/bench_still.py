#!/usr/bin/env python3
"""Standing still for 15 s on real scans (issue #31): the still sequences of rdmnet_core.sources.still (norlab
outdoors, the indoor Velodyne scan) written as KITTI folders and run by ``rdmnet compare``'s library side beside
KISS-ICP and GenZ-ICP; besides its table, the worst pose of every run (the target: every pose within 2 cm and
0.2 deg of the start) and the engine's keyframes.

    RDMNET_SHARED=../shared .venv/bin/python tools/bench_still.py --work /tmp/still_work [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from rdmnet_core.benchmarks.compare import CompareRequest, format_table, run_compare
from rdmnet_core.evaluation import pose_error
from rdmnet_core.sinks.pose_files import read_tum_poses
from rdmnet_core.sources.still import STILL_SETS, StillConfig, StillSource, write_still_sequence


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("still_work"), help="sequences and per-run poses")
    ap.add_argument("--sets", nargs="+", default=sorted(STILL_SETS), choices=sorted(STILL_SETS))
    ap.add_argument("--methods", nargs="+", default=["rdmnet", "kiss-icp", "genz-icp"])
    ap.add_argument("--scans", type=int, default=150)
    ap.add_argument("--shared", default=None, help="the shared data folder (default $RDMNET_SHARED)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows (with worst poses) here")
    args = ap.parse_args(argv)
    sequences = []
    for which in args.sets:
        src = StillSource.from_shared(which, StillConfig(scans=args.scans), shared=args.shared)
        path = write_still_sequence(src, args.work / f"still-{which}-{args.scans}", overwrite=True)
        sequences.append((f"still-{which}-{args.scans}", str(path)))
    rows = run_compare(CompareRequest(methods=args.methods, sims=[], sequences=sequences, real=False,
                                      shared=args.shared, work_dir=args.work))
    print(format_table(rows, markdown=True))
    print("| sequence | method | worst pose cm / deg | keyframes |\n|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['sequence']} | {r['label']} | failed | - |")
            continue
        _, poses = read_tum_poses(r["poses"])
        err = np.array([pose_error(p, np.eye(4)) for p in poses])  # (rot deg, trans m); truth: the identity
        r["worst_cm"], r["worst_deg"] = float(100 * err[:, 1].max()), float(err[:, 0].max())
        print(f"| {r['sequence']} | {r['label']} | {r['worst_cm']:.2f} / {r['worst_deg']:.3f} | "
              f"{r.get('keyframes', '-')} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

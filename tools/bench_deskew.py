"""Cost of deskewing one scan: median over 20 runs of point_times (azimuth and field) + deskew, 120k points.

    .venv/bin/python tools/bench_deskew.py [--points 120000] [--runs 20] [--kitti FILE.bin]

Uses a real KITTI HDL-64E scan when one is found (../shared/data/kitti_09_frames_0010-0014), tiled / cut to
--points; else uniform random points. Also prints the largest deviation from the per-point 4x4 SE(3) exponential
(``rdmnet_core.odometry.se3_exp``) on a sample, for a 25 m/s, 30 deg/s twist.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from rdmnet_core.deskew import DeskewConfig, deskew, sweep_timing
from rdmnet_core.types import Scan

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RDMNET_SHARED", REPO.parent / "shared"))


def _points(n: int, path) -> np.ndarray:
    f = Path(path) if path else SHARED / "data/kitti_09_frames_0010-0014/velodyne/000010.bin"
    if f.is_file():
        p = np.fromfile(f, np.float32).reshape(-1, 4)[:, :3]
        return np.resize(p, (n, 3)).astype(np.float32)
    return np.random.default_rng(0).uniform(-50, 50, (n, 3)).astype(np.float32)


def _median_ms(fn, runs: int):
    """(median CPU ms of this process, median wall ms): CPU time is what the code costs on a core of its own;
    wall time also counts other jobs on a shared machine."""
    fn()
    cpu, wall = [], []
    for _ in range(runs):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return 1e3 * float(np.median(cpu)), 1e3 * float(np.median(wall))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--kitti", default=None)
    ap.add_argument("--blas-threads", type=int, default=1, help="numpy OpenBLAS threads, as the engine's processes "
                    "run it (rdmnet_core/threads.py; 0: the library default)")
    ap.add_argument("--json", default="", help="write the figures (with provenance) here")
    a = ap.parse_args()
    from rdmnet_core.threads import limit_blas_threads

    limit_blas_threads(a.blas_threads)
    pts = _points(a.points, a.kitti)
    twist = np.array([25.0, 0.3, 0.1, 0.01, -0.02, np.radians(30.0)])
    cfg = DeskewConfig()
    scan_az = Scan(0, pts)
    t_az = sweep_timing(scan_az, cfg)
    scan_f = Scan(0, pts, time=t_az.times.copy())
    ms_az_t = _median_ms(lambda: sweep_timing(scan_az, cfg), a.runs)
    ms_f_t = _median_ms(lambda: sweep_timing(scan_f, cfg), a.runs)
    ms_d = _median_ms(lambda: deskew(pts, t_az.times, twist), a.runs)
    ms_total = _median_ms(lambda: deskew(pts, sweep_timing(scan_az, cfg).times, twist), a.runs)
    print(f"{len(pts)} points, median of {a.runs} runs, CPU ms / wall ms:")
    stages = (("azimuth times", ms_az_t), ("field times", ms_f_t), ("deskew", ms_d),
              ("azimuth times + deskew", ms_total))
    for name, (c, w) in stages:
        print(f"  {name:24s} {c:6.2f} / {w:6.2f}")
    if a.json:
        import json

        from rdmnet_core.provenance import provenance, with_provenance

        result = {"points": len(pts), "runs": a.runs, "blas_threads": a.blas_threads,
                  "median_ms": {name: {"cpu": c, "wall": w} for name, (c, w) in stages}}
        with open(a.json, "w") as fh:
            json.dump(with_provenance(result, provenance(threads=a.blas_threads)), fh, indent=1)
    from rdmnet_core.odometry import se3_exp
    idx = np.random.default_rng(1).choice(len(pts), 2000, replace=False)
    out = deskew(pts, t_az.times, twist)
    ref = np.stack([(se3_exp(t * twist) @ np.r_[p.astype(np.float64), 1.0])[:3]
                    for p, t in zip(pts[idx], t_az.times[idx])])
    print(f"  max |deskew - per-point 4x4 exp| = {np.abs(out[idx] - ref).max() * 1e3:.4f} mm "
          f"(float32 points; max range {np.linalg.norm(pts, axis=1).max():.0f} m)")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Write a copy of a KITTI odometry folder with the HDL-64E elevation correction applied to every scan.

    python tools/kitti_elevation_correction.py SRC DST [--degrees 0.22]

The KITTI HDL-64E scans carry an intrinsic-calibration error: every beam's elevation is about 0.22 deg too low,
so flat ground comes out as a shallow cone (Deschaud, "IMLS-SLAM", ICRA 2018, which found the value; CT-ICP uses
it as well). Each point is rotated by ``--degrees`` about the horizontal axis perpendicular to its own direction
(its elevation grows, its azimuth and range stay). DST gets the corrected ``velodyne/*.bin``, copies of the other
files and a marker file, ``elevation_correction.txt``, so that peers which correct KITTI scans themselves (MAD-ICP's
kitti preset) do not correct them twice; SRC is only read, and an existing DST is refused. This is a benchmark
input, applied to every method alike (docs/benchmarks.md); the product does not apply it on its own.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from rdmnet_core.peers import ELEVATION_CORRECTION_MARKER


def corrected(points: np.ndarray, degrees: float) -> np.ndarray:
    """``points`` (N, >=3; extra columns kept) with each xyz rotated up by ``degrees`` in its own vertical plane."""
    out = points.copy()
    p = points[:, :3].astype(np.float64)
    horizontal = np.hypot(p[:, 0], p[:, 1])
    r = np.linalg.norm(p, axis=1)
    ok = horizontal > 0
    elevation = np.arctan2(p[:, 2], horizontal) + np.radians(degrees)
    scale = np.where(ok, r * np.cos(elevation) / np.where(ok, horizontal, 1.0), 1.0)
    out[:, 0] = p[:, 0] * scale
    out[:, 1] = p[:, 1] * scale
    out[:, 2] = np.where(ok, r * np.sin(elevation), p[:, 2])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path, help="KITTI odometry folder (velodyne/*.bin, float32 x y z [intensity])")
    ap.add_argument("dst", type=Path, help="the corrected copy (must not exist)")
    ap.add_argument("--degrees", type=float, default=0.22, help="elevation added to every point (default 0.22)")
    ap.add_argument("--columns", type=int, default=0, help="floats per point (default: 4, or 3 if 4 does not divide)")
    args = ap.parse_args(argv)
    if args.dst.exists():
        print(f"{args.dst} exists: refusing to overwrite it", file=sys.stderr)
        return 2
    bins = sorted((args.src / "velodyne").glob("*.bin"))
    if not bins:
        print(f"no velodyne/*.bin in {args.src}", file=sys.stderr)
        return 2
    tmp = args.dst.with_name(args.dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(args.src, tmp, ignore=shutil.ignore_patterns("*.bin"))
    for b in bins:
        raw = np.fromfile(b, np.float32)
        cols = args.columns or (4 if raw.size % 4 == 0 else 3)
        pts = corrected(raw.reshape(-1, cols), args.degrees).astype(np.float32)
        pts.tofile(tmp / "velodyne" / b.name)
    # The marker tells peers with their own KITTI correction (MAD-ICP's kitti preset) not to apply it again.
    (tmp / ELEVATION_CORRECTION_MARKER).write_text(
        f"velodyne/*.bin: elevation +{args.degrees} deg (tools/kitti_elevation_correction.py, from {args.src})\n")
    tmp.rename(args.dst)
    print(f"{len(bins)} scans corrected by {args.degrees} deg -> {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""LocalMapTracker (rdmnet_core.tracking) vs KISS-ICP, side by side on real data, one thread each.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_tracker.py [--kitti-count 0] [--still-repeats 20] [--ratio-sweep]

KITTI: all 100 real seq 00 scans of kitti00_keyframes_000-099 (expanded to a temporary KITTI folder; ~1.8 m
apart), drift (rdmnet_core.evaluation.trajectory_metrics), end error, median CPU ms per scan (process time).
Still: norlab_standstill_14scans (a robot standing still outdoors; points within 2 m, its body, dropped for both)
and one velodyne_indoor_pair scan repeated with 1.5 cm Gaussian noise: the largest distance / angle from the start.
Both trackers use their constant-velocity prediction. "norlab raw" feeds the tracker the scans with the body (its
default derived min range must drop it). --ratio-sweep: KITTI drift of the tracker at 0.8-1.2 x voxel_range_ratio.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rdmnet_core.evaluation import pose_error, trajectory_metrics
from rdmnet_core.peers import KissIcpConfig, KissIcpOdometry
from rdmnet_core.pointcloud2 import read_fields, read_pcd
from rdmnet_core.sources import open_source
from rdmnet_core.tracking import LocalMapTracker, LocalMapTrackerConfig
from rdmnet_core.types import Scan

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RDMNET_SHARED", REPO.parent / "shared"))


class Ours:
    def __init__(self, **overrides) -> None:
        self.tracker = LocalMapTracker(LocalMapTrackerConfig(**overrides))

    def process(self, scan: Scan) -> np.ndarray:
        res = self.tracker.register(scan.points)
        self.tracker.update(scan.points, res.pose)
        return res.pose


def run(odom, scans):
    poses, cpu = [], []
    for scan in scans:
        t0 = time.process_time()
        poses.append(np.array(odom.process(scan)))
        cpu.append(time.process_time() - t0)
    return np.array(poses), 1000.0 * float(np.median(cpu))


def still_scans(args):
    norlab = sorted((SHARED / "data/norlab_standstill_14scans/velodyne").glob("*.bin"))
    body = [np.fromfile(f, np.float32).reshape(-1, 4)[:, :3] for f in norlab]
    body = [p[np.linalg.norm(p, axis=1) > 2.0] for p in body]
    msg = read_pcd(sorted((SHARED / "data/velodyne_indoor_pair").glob("*.pcd"))[0])
    f = read_fields(msg, ["x", "y", "z"])
    indoor = np.stack([f["x"], f["y"], f["z"]], 1).astype(np.float64)
    indoor = indoor[np.isfinite(indoor).all(1) & (np.linalg.norm(indoor, axis=1) > 0.3)]
    rng = np.random.default_rng(0)
    noisy = [indoor + rng.normal(0, 0.015, indoor.shape) for _ in range(args.still_repeats)]
    raw = [np.fromfile(f, np.float32).reshape(-1, 4)[:, :3] for f in norlab]
    return {"norlab": [Scan(i, p) for i, p in enumerate(body)], "norlab raw": [Scan(i, p) for i, p in enumerate(raw)],
            "indoor x noise": [Scan(i, p) for i, p in
                                                                                   enumerate(noisy)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kitti-count", type=int, default=0, help="scans (0 = all 100)")
    ap.add_argument("--still-repeats", type=int, default=20)
    ap.add_argument("--ratio-sweep", action="store_true", help="KITTI drift at 0.8-1.2 x voxel_range_ratio")
    args = ap.parse_args()
    peers = {"LocalMapTracker": lambda: Ours(), "KISS-ICP": lambda: KissIcpOdometry(KissIcpConfig(max_num_threads=1))}
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, str(SHARED / "data/kitti00_keyframes_000-099/expand.py"), tmp,
                        "--count", str(args.kitti_count)], check=True, capture_output=True)
        source = open_source(tmp)
        scans = list(source)
        gt = source.ground_truth
        print(f"KITTI seq 00, {len(scans)} real scans, {trajectory_metrics(gt.stamps_ns, gt.poses, gt.stamps_ns, gt.poses)['path_length_m']:.0f} m")
        print(f"{'':16s} {'drift %':>8s} {'deg/100m':>9s} {'end m':>7s} {'end deg':>8s} {'CPU ms/scan':>12s}")
        for name, make in peers.items():
            poses, ms = run(make(), scans)
            m = trajectory_metrics(gt.stamps_ns, poses, gt.stamps_ns, gt.poses)
            d = m.get("kitti_drift") or {"trans_percent": float("nan"), "rot_deg_per_100m": float("nan")}
            print(f"{name:16s} {d['trans_percent']:8.3f} {d['rot_deg_per_100m']:9.3f} "
                  f"{m['end_pose_error']['trans_m']:7.2f} {m['end_pose_error']['rot_deg']:8.2f} {ms:12.1f}")
        if args.ratio_sweep:
            base = LocalMapTrackerConfig().voxel_range_ratio
            for f in (0.8, 0.9, 0.95, 1.05, 1.1, 1.2):
                poses, ms = run(Ours(voxel_range_ratio=base * f), scans)
                d = trajectory_metrics(gt.stamps_ns, poses, gt.stamps_ns, gt.poses)["kitti_drift"]
                print(f"  ratio x{f:4.2f} {d['trans_percent']:8.3f} {d['rot_deg_per_100m']:9.3f}")
    for label, scans in still_scans(args).items():
        print(f"still: {label}, {len(scans)} scans")
        for name, make in peers.items():
            if label == "norlab raw" and name != "LocalMapTracker":
                continue  # KISS-ICP has no derived min range: its body-free row is "norlab"
            poses, ms = run(make(), scans)
            errs = np.array([pose_error(p, poses[0]) for p in poses])  # (rot deg, trans m)
            print(f"  {name:16s} max {100 * errs[:, 1].max():6.2f} cm {errs[:, 0].max():6.3f} deg, "
                  f"CPU {ms:6.1f} ms/scan")


if __name__ == "__main__":
    main()

"""Drift with and without deskewing: simulated HDL-64E / OS1-64 drives with motion distortion, and real KITTI seq 00.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_deskew_drift.py --scans 120 --output results/deskew_drift.json
        [--sensors hdl64 os1-64] [--speeds 10 25] [--no-kiss] [--kitti00 DIR]

Simulated drives: the KITTI 01 path (highway) re-timed to a constant speed (``--speeds``; the simulator's --speed
only applies to generated paths, so the path's poses are re-parameterised by arc length here), 10 Hz, ``--scans``
scans from ``--start-index``; each drive is simulated twice with the same seed: instantaneous sweeps, and with
``--motion-distortion`` (each column from its own pose, per-point time field, stamp = head facing forward).

Runs per drive (KITTI drift over 100 m+ segments, lidar frame, against the exact ground truth):
  undistorted           the engine with GICP (--registrar icp) on instantaneous sweeps (the target),
  distorted             the same engine on the distorted sweeps, no deskewing,
  distorted+deskew      the engine with rdmnet_core.deskew applied before it (this script's wrapper: each scan
                        deskewed with the twist of the engine's previous estimate, constant velocity),
  kiss-*                KISS-ICP (1 thread) on the same three inputs, its own deskewing for the last.
``--kitti00 DIR``: a KITTI folder written by ../shared/data/kitti00_keyframes_000-099/expand.py (no time field):
the engine with GICP, azimuth-derived deskewing vs none.

Measured (2-core VM shared with a training job; engine 1f1657a, GICP; KISS-ICP 1.3.0, 1 thread; 110 scans from
KITTI 01 pose 0, seed 101; KITTI drift t_err % / r_err deg per 100 m; 10 m/s = 109 m, one 100 m segment;
25 m/s = 272 m, 10 segments):

    drive        undistorted   distorted     +deskew        +deskew w/o bootstrap  KISS undist / dist / +its deskew
    hdl64 10     0.068/0.050   0.814/0.540   0.086/0.071    0.173/0.124            0.212 / 0.810 / 0.534
    hdl64 25     0.081/0.084   1.245/0.668   0.124/0.086    0.379/0.223            0.146 / 0.865 / 1.626
    os1-64 10    0.009/0.061   1.109/0.987   0.073/0.078    0.211/0.179            0.599 / 1.376 / 0.686
    os1-64 25    0.026/0.050   1.720/0.981   0.162/0.103    0.333/0.186            0.171 / 1.183 / 1.661
    KITTI seq 00 (100 real scans, 174 m, 4 segments): none 0.848/1.180 (ATE 0.200 m), azimuth deskew 0.887/1.194
    (ATE 0.148 m).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

from rdmnet_core.deskew import DeskewConfig
from rdmnet_core.evaluation import trajectory_metrics
from rdmnet_core.odometry import OdometryConfig, OdometryEngine
from rdmnet_core.registration import RegistrarConfig, make_registrar
from rdmnet_core.types import Scan


def _engine(deskew) -> OdometryEngine:
    return OdometryEngine(OdometryConfig(deskew=deskew), make_registrar(RegistrarConfig(kind="icp")))


def _drift(stamps, poses, gt_stamps, gt_poses) -> Dict[str, float]:
    m = trajectory_metrics(np.asarray(stamps, np.int64), np.stack(poses), gt_stamps, gt_poses)
    d = m.get("kitti_drift") or {}
    return {"trans_percent": d.get("trans_percent"), "rot_deg_per_100m": d.get("rot_deg_per_100m"),
            "segments": d.get("segments"), "ate_rmse_m": (m.get("ate") or {}).get("rmse_m"),
            "path_m": m.get("path_length_m"), "poses": m.get("matched_poses")}


def run_engine(scans: List[Scan], gt_stamps, gt_poses, deskew) -> Dict[str, float]:
    """The engine with GICP and its own deskewing configured by ``deskew`` (a DeskewConfig, or False for none)."""
    eng = _engine(deskew)
    stamps, poses = [], []
    c0 = time.process_time()
    for s in scans:
        res = eng.process(s)
        if res.estimate is not None:
            stamps.append(res.estimate.stamp_ns)
            poses.append(res.estimate.pose)
    out = _drift(stamps, poses, gt_stamps, gt_poses)
    out["cpu_s_per_scan"] = (time.process_time() - c0) / len(scans)
    out["degraded"] = eng.stats["degraded"]
    out["deskew"] = eng.deskew_stats.as_dict()
    return out


def run_kiss(scans: List[Scan], gt_stamps, gt_poses, deskew: bool) -> Dict[str, float]:
    from rdmnet_core.peers import KissIcpConfig, KissIcpOdometry

    kiss = KissIcpOdometry(KissIcpConfig(deskew=deskew, max_num_threads=1))
    c0 = time.process_time()
    poses = [kiss.process(s) for s in scans]
    out = _drift([s.stamp_ns for s in scans], poses, gt_stamps, gt_poses)
    out["cpu_s_per_scan"] = (time.process_time() - c0) / len(scans)
    return out


def simulate(sensor_name: str, speed: float, num: int, start: int, seed: int, distortion: bool):
    from rdmnet_core.sim.sensors import get_sensor
    from rdmnet_core.sim.simulator import Simulator
    from rdmnet_core.sim.trajectory import Trajectory, make_trajectory

    base = make_trajectory("kitti-01", 0)
    s = base.arc_length()
    keep = np.concatenate([[True], np.diff(s) > 1e-3])  # strictly increasing arc length
    s0 = s[keep][start]
    traj = Trajectory((s[keep] - s0) / speed, base.poses[keep], f"kitti-01@{speed:g}m/s")
    times = np.arange(num) * 0.1
    span_m = (0.0, times[-1] * speed)
    idx = np.flatnonzero((traj.times >= -1.0) & (traj.times * speed <= span_m[1] + speed))
    sim = Simulator(traj, get_sensor(sensor_name), seed=seed, motion_distortion=distortion,
                    scene_span=(int(idx[0]), int(idx[-1])))
    scans, gt = [], []
    for k, t in enumerate(times):
        ss = sim.scan_at(float(t), index=k)
        scans.append(ss.scan)
        gt.append(ss.pose)
    stamps = np.array([sc.stamp_ns for sc in scans], np.int64)
    return scans, stamps, np.stack(gt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=120)
    ap.add_argument("--sensors", nargs="+", default=["hdl64", "os1-64"])
    ap.add_argument("--speeds", nargs="+", type=float, default=[10.0, 25.0])
    ap.add_argument("--start-index", type=int, default=0, help="first KITTI 01 pose of the drive")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--no-kiss", action="store_true")
    ap.add_argument("--kitti00", default=None)
    ap.add_argument("--output", default=None)
    ap.add_argument("--only", nargs="+", default=None, help="run labels to run (e.g. 'distorted+deskew')")
    a = ap.parse_args()
    results: Dict[str, Dict] = {}

    from rdmnet_core.provenance import provenance

    results["provenance"] = provenance(threads=1)

    def save():
        if a.output:
            Path(a.output).parent.mkdir(parents=True, exist_ok=True)
            Path(a.output).write_text(json.dumps(results, indent=1))

    def show(key, r):
        def f(v, fmt="6.3f"):
            return "   n/a" if v is None else format(v, fmt)
        print(f"{key:42s} t_err {f(r['trans_percent'])} %  r_err {f(r['rot_deg_per_100m'])} deg/100m"
              f"  ATE {f(r['ate_rmse_m'])} m  ({r['cpu_s_per_scan'] * 1e3:.0f} ms CPU/scan)", flush=True)

    for sensor in a.sensors:
        for speed in a.speeds:
            name = f"{sensor}@{speed:g}m/s"
            need_und = not a.only or any("undistorted" in o for o in a.only)
            und, st_u, gt_u = simulate(sensor, speed, a.scans, a.start_index, a.seed, False) if need_und \
                else (None, None, None)
            dis, st_d, gt_d = simulate(sensor, speed, a.scans, a.start_index, a.seed, True)
            # undistorted sweeps are marked motion-compensated by the simulator: the default does not deskew them
            runs = {"undistorted": lambda: run_engine(und, st_u, gt_u, DeskewConfig()),
                    "distorted": lambda: run_engine(dis, st_d, gt_d, False),
                    "distorted+deskew": lambda: run_engine(dis, st_d, gt_d, DeskewConfig()),
                    "distorted+deskew+refine": lambda: run_engine(dis, st_d, gt_d, DeskewConfig(refine=True))}
            if not a.no_kiss:
                runs.update({"kiss undistorted": lambda: run_kiss(und, st_u, gt_u, False),
                             "kiss distorted": lambda: run_kiss(dis, st_d, gt_d, False),
                             "kiss distorted+deskew": lambda: run_kiss(dis, st_d, gt_d, True)})
            for label, fn in runs.items():
                if a.only and label not in a.only:
                    continue
                r = fn()
                results[f"{name} {label}"] = r
                show(f"{name} {label}", r)
                save()
            del und, dis

    if a.kitti00:
        from rdmnet_core.sources.kitti import KittiSource

        src = KittiSource(a.kitti00)
        scans = list(src)
        gt = src.ground_truth
        for label, cfg in (("none", False), ("azimuth deskew", DeskewConfig(time_source="azimuth")),
                           ("azimuth deskew+refine", DeskewConfig(time_source="azimuth", refine=True))):
            if a.only and f"kitti00 {label}" not in a.only:
                continue
            r = run_engine(scans, gt.stamps_ns, gt.poses, cfg)
            results[f"kitti00 {label}"] = r
            show(f"kitti00 {label}", r)
            save()
    save()


if __name__ == "__main__":
    main()

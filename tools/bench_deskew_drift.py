"""Drift with and without deskewing: simulated HDL-64E / OS1-64 drives with motion distortion, and real KITTI seq 00.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_deskew_drift.py --scans 110 --output results/deskew_drift.json
        [--sensors hdl64 os1-64] [--speeds 10 25] [--no-kiss] [--kitti00 DIR]

Simulated drives: the KITTI 01 path (highway) re-timed to a constant speed (``--speeds``; the simulator's --speed
only applies to generated paths, so the path's poses are re-parameterised by arc length here), 10 Hz, ``--scans``
scans from ``--start-index``; each drive is simulated twice with the same seed: instantaneous sweeps, and with
``--motion-distortion`` (each column from its own pose, per-point time field, stamp = head facing forward).

Runs per drive (KITTI drift over 100 m+ segments, lidar frame, against the exact ground truth):
  undistorted              the engine with GICP (--registrar icp) on instantaneous sweeps (the target),
  distorted                the same engine on the distorted sweeps, no deskewing,
  distorted+deskew         the engine's own deskewing, constant velocity only (``deskew.refine: false``),
  distorted+deskew+refine  the same, each sweep deskewed again with its own tracked motion (``deskew.refine``),
  kiss-*                   KISS-ICP (1 thread) on the same three inputs, its own deskewing for the last.
``--seeds A B ...``: each drive simulated with every seed (other scenes on the same path); the result keys are then
``SENSOR@SPEEDm/s:sSEED LABEL`` and the README table adds the mean over the seeds (drift is noisy on a 110-scan
drive with ten 100 m segments).
``--smooth-path SIGMA_M``: the path smoothed first (rdmnet_core.sim.trajectory.Trajectory.smoothed): linear
interpolation of the 10 Hz GT samples makes the rotation rate jump at every sample, inside the sweeps.
``--oracle``: the engine (deskewing off) on sweeps deskewed with the simulator's own motion: ``oracle exact
deskew`` (each point with its column's pose: the floor) and ``oracle true twist`` (one true twist per sweep: the
best any constant-velocity deskewing can do).
``--kitti00 DIR``: a KITTI folder written by ../shared/data/kitti00_keyframes_000-099/expand.py (no time field):
the engine with GICP, azimuth-derived deskewing (with and without refinement) vs none.

Results (one process per sensor, the two run in parallel): docs/results/deskew_drift_{10,25}_{hdl64,os1}.json and
deskew_smooth_25_{hdl64,os1}.json, the README's "Motion compensation" tables (``rdmnet report``; the commands are
beside them).
"""
from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

from rdmnet_core.deskew import DeskewConfig, deskew_scan
from rdmnet_core.evaluation import trajectory_metrics
from rdmnet_core.odometry import OdometryConfig, OdometryEngine
from rdmnet_core.registration import RegistrarConfig, make_registrar, make_tracker
from rdmnet_core.tables import fmt
from rdmnet_core.types import Scan


def _engine(deskew, kind: str = "icp") -> OdometryEngine:
    """The engine with GICP (``kind`` icp) or the default (``rdmnet``: GICP tracking, the shipped network on the
    keyframe edges and for recovery, edges arbitrated synchronously as in replay)."""
    if kind == "icp":
        return OdometryEngine(OdometryConfig(deskew=deskew), make_registrar(RegistrarConfig(kind="icp")))
    import torch

    torch.set_num_threads(1)
    cfg = RegistrarConfig(kind=kind, device="cpu")
    cfg.limit_threads(1)
    return OdometryEngine(OdometryConfig(deskew=deskew), make_registrar(cfg), tracker=make_tracker(cfg))


def _drift(stamps, poses, gt_stamps, gt_poses) -> Dict[str, float]:
    m = trajectory_metrics(np.asarray(stamps, np.int64), np.stack(poses), gt_stamps, gt_poses)
    d = m.get("kitti_drift") or {}
    return {"trans_percent": d.get("trans_percent"), "rot_deg_per_100m": d.get("rot_deg_per_100m"),
            "segments": d.get("segments"), "ate_rmse_m": (m.get("ate") or {}).get("rmse_m"),
            "path_m": m.get("path_length_m"), "poses": m.get("matched_poses")}


def run_engine(scans: List[Scan], gt_stamps, gt_poses, deskew, kind: str = "icp") -> Dict[str, float]:
    """The engine (registrar ``kind``, see :func:`_engine`) and its own deskewing configured by ``deskew`` (a
    DeskewConfig, or False for none)."""
    eng = _engine(deskew, kind)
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
    poses, stamps = [], []
    for s in scans:
        poses.append(kiss.process(s))
        stamps.append(kiss.last_stamp_ns)  # with its deskewing: the sweep's last point (KISS-ICP 1.x)
    out = _drift(stamps, poses, gt_stamps, gt_poses)
    out["cpu_s_per_scan"] = (time.process_time() - c0) / len(scans)
    return out


def simulate(sensor_name: str, speed: float, num: int, start: int, seed: int, distortion: bool,
             smooth_m: float = 0.0, with_simulator: bool = False):
    """``num`` scans at 10 Hz along the KITTI 01 path re-timed to ``speed``: (scans, stamps, ground truth) and,
    with ``with_simulator``, the Simulator too (its per-column poses feed the oracle runs). ``smooth_m`` > 0:
    the path smoothed over that many metres first (Trajectory.smoothed: no rotation-rate steps at the GT samples)."""
    from rdmnet_core.sim.sensors import get_sensor
    from rdmnet_core.sim.simulator import Simulator
    from rdmnet_core.sim.trajectory import Trajectory, make_trajectory

    base = make_trajectory("kitti-01", 0)
    if smooth_m > 0:
        base = base.smoothed(smooth_m)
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
    return (scans, stamps, np.stack(gt), sim) if with_simulator else (scans, stamps, np.stack(gt))


def oracle_scans(scans: List[Scan], sim, exact: bool) -> List[Scan]:
    """The distorted sweeps deskewed with the simulator's own motion, marked motion-compensated: ``exact`` moves
    every point with the pose its column fired from (the floor of any deskewing); else one twist per sweep, the
    true mean motion over the sweep (the best a constant-velocity deskewing can do)."""
    import dataclasses

    from rdmnet_core.geometry import inverse
    from rdmnet_core.odometry import se3_log

    sensor = sim.sensor
    C, P = sensor.num_columns, sensor.period
    col_t = sensor.column_times()
    out = []
    for sc in scans:
        t = (sc.stamp_ns - sim.stamp0_ns) * 1e-9
        ref_inv = inverse(sim.trajectory.interpolate([t])[0])
        if exact:
            col = np.clip(np.rint((sc.time.astype(np.float64) + 0.5 * P) * C / P - 0.5).astype(int), 0, C - 1)
            rel = np.einsum("ij,njk->nik", ref_inv, sim.sweep_poses(t)[col])
            p = sc.points.astype(np.float64)
            pts = np.einsum("nij,nj->ni", rel[:, :3, :3], p) + rel[:, :3, 3]
            moved = dataclasses.replace(sc, points=pts.astype(np.float32))
        else:
            A, B = sim.trajectory.interpolate([t + col_t[0], t + col_t[-1]])
            twist = se3_log(inverse(A) @ B) / (col_t[-1] - col_t[0])
            moved, _ = deskew_scan(sc, twist, DeskewConfig(time_source="field", reference="middle"))
        out.append(dataclasses.replace(moved, time=None, motion_compensated=True))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=120)
    ap.add_argument("--sensors", nargs="+", default=["hdl64", "os1-64"])
    ap.add_argument("--speeds", nargs="+", type=float, default=[10.0, 25.0])
    ap.add_argument("--start-index", type=int, default=0, help="first KITTI 01 pose of the drive")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--seeds", type=int, nargs="+", default=None,
                    help="several scene seeds per drive (keys SENSOR@SPEEDm/s:sSEED); overrides --seed")
    ap.add_argument("--no-kiss", action="store_true")
    ap.add_argument("--smooth-path", type=float, default=0.0, metavar="SIGMA_M",
                    help="smooth the KITTI 01 path over SIGMA_M metres first (0: the GT samples, linearly "
                         "interpolated)")
    ap.add_argument("--oracle", action="store_true",
                    help="also run the engine on sweeps deskewed with the simulator's own motion (exact per "
                         "column, and the true twist per sweep)")
    ap.add_argument("--registrar", choices=["icp", "rdmnet"], default="icp",
                    help="the engine's registrar: icp (the engine with GICP) or rdmnet (the default: GICP tracking "
                         "and the network on the keyframe edges); rdmnet names the drives SENSOR+default@...")
    ap.add_argument("--kitti00", default=None)
    ap.add_argument("--output", default=None)
    ap.add_argument("--only", nargs="+", default=None, help="run labels to run (e.g. 'distorted+deskew')")
    a = ap.parse_args()
    drive = functools.partial(run_engine, kind=a.registrar)  # the simulated drives; kitti00 keeps the GICP engine
    results: Dict[str, Dict] = {}

    from rdmnet_core.provenance import provenance

    results["provenance"] = provenance(threads=1)

    def save():
        if a.output:
            Path(a.output).parent.mkdir(parents=True, exist_ok=True)
            Path(a.output).write_text(json.dumps(results, indent=1))

    def show(key, r):
        def f(v):
            return fmt(v, "6.3f", missing="   n/a")
        print(f"{key:42s} t_err {f(r['trans_percent'])} %  r_err {f(r['rot_deg_per_100m'])} deg/100m"
              f"  ATE {f(r['ate_rmse_m'])} m  ({r['cpu_s_per_scan'] * 1e3:.0f} ms CPU/scan)", flush=True)

    seeds = a.seeds or [a.seed]
    for sensor, speed, seed in [(se, sp, sd) for se in a.sensors for sp in a.speeds for sd in seeds]:
        tag = "+default" if a.registrar == "rdmnet" else ""
        name = f"{sensor}{tag}@{speed:g}m/s" + (f":s{seed}" if a.seeds else "")
        need_und = not a.only or any("undistorted" in o for o in a.only)
        und, st_u, gt_u = simulate(sensor, speed, a.scans, a.start_index, seed, False, a.smooth_path) \
            if need_und else (None, None, None)
        dis, st_d, gt_d, sim = simulate(sensor, speed, a.scans, a.start_index, seed, True, a.smooth_path,
                                        with_simulator=True)
        # undistorted sweeps are marked motion-compensated by the simulator: the default does not deskew them
        runs = {"undistorted": lambda: drive(und, st_u, gt_u, DeskewConfig()),
                "distorted": lambda: drive(dis, st_d, gt_d, False),
                "distorted+deskew": lambda: drive(dis, st_d, gt_d, DeskewConfig(refine=False)),
                "distorted+deskew+refine": lambda: drive(dis, st_d, gt_d, DeskewConfig(refine=True))}
        if a.oracle:
            runs.update({"oracle exact deskew": lambda: drive(oracle_scans(dis, sim, True), st_d, gt_d, False),
                         "oracle true twist": lambda: drive(oracle_scans(dis, sim, False), st_d, gt_d, False)})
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
        del und, dis, sim

    if a.kitti00:
        from rdmnet_core.sources.kitti import KittiSource

        src = KittiSource(a.kitti00)
        scans = list(src)
        gt = src.ground_truth
        for label, cfg in (("none", False), ("azimuth deskew", DeskewConfig(time_source="azimuth", refine=False)),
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

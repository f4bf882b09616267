"""One method over one sequence, timed and measured, and its trajectory metrics: the library side of ``rdmnet compare``.

:func:`run_method` measures in the process it runs in; ``rdmnet compare`` starts it in a fresh subprocess per
(sequence, method) (``python -m rdmnet_core.comparison SPEC`` through :func:`rdmnet_core.resources.run_worker`), so
that one method's peak memory (``VmHWM``) is not hidden by another's and a crash is one row with its error.
"""
from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from .resources import peak_rss_mb


def _device_name(device: str) -> str:
    if device.startswith("cuda"):
        import torch

        idx = torch.device(device).index or 0
        return f"{device} ({torch.cuda.get_device_name(idx)})"
    import platform

    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def run_method(spec: Dict[str, Any]) -> Dict[str, Any]:
    """Run one method over one sequence (in this process); write TUM poses to ``spec['poses']``; return timings."""
    from .sinks.pose_files import write_tum_poses
    from .sources import open_source
    from .threads import limit_blas_threads

    method = spec["method"]
    threads = int(spec.get("threads") or 0)
    limit_blas_threads(1)  # every method alike: the CPU per scan is the method's, not OpenBLAS's spinning workers
    source = open_source(spec["source"], gt_topic=spec.get("gt_topic"))
    info: Dict[str, Any] = {"method": method, "threads": threads}
    if method == "kiss-icp":
        from .peers import KissIcpConfig, KissIcpOdometry, kiss_icp_version

        kiss = KissIcpOdometry(KissIcpConfig(max_num_threads=threads))
        step = kiss.process
        info["version"] = kiss_icp_version()
        info["device"] = _device_name("cpu")
        engine = None
    elif method == "genz-icp":
        from .peers import GenZIcpOdometry, genz_icp_version

        genz = GenZIcpOdometry()
        step = genz.process
        info["version"] = genz_icp_version()
        info["device"] = _device_name("cpu")
        engine = None
    elif method == "mad-icp":
        from .peers import MadIcpConfig, MadIcpOdometry, kitti_beam_error_expected, mad_icp_version

        # Its KITTI configuration; its beam-angle correction only where the scans carry KITTI's beam error.
        correct = kitti_beam_error_expected(spec["source"])
        step = MadIcpOdometry(MadIcpConfig(num_threads=threads, apply_correction=correct)).process
        info["version"] = mad_icp_version()
        info["apply_correction"] = correct
        info["device"] = _device_name("cpu")
        engine = None
    else:
        from .odometry import OdometryEngine
        from .settings import load_engine_config
        from .registration import make_registrar, make_tracker

        odom_cfg, reg_cfg = load_engine_config(spec.get("config"))
        reg_cfg.kind = method
        if spec.get("checkpoint"):
            reg_cfg.checkpoint = spec["checkpoint"]
        reg_cfg.device = spec.get("device") or "auto"
        if threads:
            reg_cfg.limit_threads(threads)
            if method == "rdmnet":
                import torch

                torch.set_num_threads(threads)
        registrar = make_registrar(reg_cfg)
        engine = OdometryEngine(odom_cfg, registrar, tracker=make_tracker(reg_cfg))
        device = str(getattr(getattr(registrar, "base", registrar), "device", "cpu"))  # refinement wraps it
        info["device"] = _device_name(device)
        info["checkpoint"] = reg_cfg.checkpoint or ("(shipped default)" if method == "rdmnet" else None)
        info["refine"] = reg_cfg.refines

        T_bl = engine.extrinsic_base_lidar
        T_lb = np.linalg.inv(T_bl)

        def step(scan):
            res = engine.process(scan)
            # Ground truth is the LiDAR's motion (as KISS-ICP's poses): undo a configured base_link extrinsic.
            return None if res.estimate is None else T_lb @ res.estimate.pose @ T_bl

    baseline = peak_rss_mb()
    stamps: List[int] = []
    poses: List[np.ndarray] = []
    busy = cpu = 0.0
    max_scans = spec.get("max_scans")
    n_in = 0
    for scan in source:
        if max_scans and n_in >= max_scans:
            break
        n_in += 1
        t0, c0 = time.perf_counter(), time.process_time()
        pose = step(scan)
        busy += time.perf_counter() - t0
        cpu += time.process_time() - c0
        if pose is not None:
            stamps.append(scan.stamp_ns)
            poses.append(pose)
    write_tum_poses(spec["poses"], np.asarray(stamps, np.int64), np.asarray(poses).reshape(-1, 4, 4))
    info.update({"scans_in": n_in, "estimates": len(poses), "seconds": busy,
                 "ms_per_scan": 1e3 * busy / max(1, n_in), "cpu_ms_per_scan": 1e3 * cpu / max(1, n_in),
                 "scans_per_s": n_in / busy if busy > 0 else float("nan"),
                 "peak_rss_mb": peak_rss_mb(), "baseline_rss_mb": baseline,
                 "source_skipped": len(source.skipped)})
    if engine is not None:
        st = engine.stats
        info.update({"degraded": int(st["degraded"]), "engine_skipped": int(st["skipped_total"]),
                     "keyframes": int(st["keyframes"])})
    return info


def evaluate_run(poses_path: Path, source_path: str, gt_topic: Optional[str] = None) -> Dict[str, Any]:
    from .evaluation import trajectory_metrics
    from .sinks.pose_files import read_tum_poses
    from .sources import open_source

    gt = open_source(source_path, gt_topic=gt_topic).ground_truth
    if gt is None:
        return {"note": "sequence has no ground truth"}
    stamps, poses = read_tum_poses(poses_path)
    return trajectory_metrics(stamps, poses, gt.stamps_ns, gt.poses)


if __name__ == "__main__":  # worker entry: python -m rdmnet_core.comparison '<spec json>'
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    print(json.dumps(run_method(json.loads(sys.argv[1]))))

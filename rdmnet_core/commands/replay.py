"""``rdmnet replay SOURCE --output DIR``: offline odometry over a bag or KITTI folder, every scan, no drops.

DIR receives:
  poses_kitti.txt, poses_tum.txt  one line per registered scan: T_odom_base, relative to the first scan (the LiDAR
                                  frame when no extrinsic is set)
  odometry.mcap                   nav_msgs/Odometry on /rdmnet/odometry (rosbag2 mcap, message definitions embedded)
  registrations.csv               per scan: status, keyframe, inliers, confidence, scan-to-keyframe transform
  config.yaml                     the effective configuration (engine, registrar, replay options)
  summary.json                    counts, skips with their reasons, degraded estimates, timings
  metrics.json                    against ground truth when the source has it: ATE, RPE, KITTI drift, pair metrics
  trajectory.png                  estimate (and ground truth) top view
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np

LOG = logging.getLogger("rdmnet.replay")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", type=Path, help="rosbag2 directory / .db3 / .mcap, ROS 1 .bag, or KITTI folder")
    p.add_argument("--output", "-o", type=Path, required=True, help="results folder (created; must be empty)")
    p.add_argument("--topic", help="PointCloud2 topic (default: the only / most frequent one)")
    p.add_argument("--gt-topic", help="nav_msgs/Odometry ground-truth topic of a bag")
    p.add_argument("--config", help="YAML with 'odometry:' and 'registrar:' sections (default: config/odometry.yaml)")
    p.add_argument("--registrar", choices=("rdmnet", "icp"), help="registration method (default from config: rdmnet)")
    p.add_argument("--checkpoint", help="RDMNet weights (.pth / .pth.tar); default: the shipped model")
    p.add_argument("--device", help="torch device for RDMNet: auto, cpu, cuda, cuda:N")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="GICP refinement seeded by the registrar (default from config)")
    p.add_argument("--extrinsic", help="T_base_lidar: 'x y z roll pitch yaw', 'x y z qx qy qz qw' or 16 row-major "
                                       "numbers (spaces or commas), or a YAML file holding such a list")
    p.add_argument("--keyframe-distance", type=float, help="override odometry.keyframe_distance (m)")
    p.add_argument("--max-scans", type=int, help="stop after this many scans")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def parse_extrinsic_arg(text: Optional[str]) -> Optional[list]:
    if not text:
        return None
    path = Path(text)
    if path.is_file():
        import yaml

        data = yaml.safe_load(path.read_text())
        if isinstance(data, dict):
            data = data.get("extrinsic_base_lidar", data.get("extrinsic"))
        values = [float(v) for v in np.asarray(data, dtype=np.float64).ravel()]
    else:
        try:
            values = [float(v) for v in text.replace(",", " ").split()]
        except ValueError as exc:
            raise ValueError(f"--extrinsic: {text!r} is neither a file nor a list of numbers") from exc
    from ..odometry import parse_extrinsic

    parse_extrinsic(values)  # validate now, with a clear message
    return values


def _effective_config(args):
    from ..odometry import OdometryConfig, load_engine_config

    odom_cfg, reg_cfg = load_engine_config(args.config)
    if args.registrar:
        reg_cfg.kind = args.registrar
    if args.checkpoint:
        reg_cfg.checkpoint = args.checkpoint
    if args.device:
        reg_cfg.device = args.device
    if args.refine is not None:
        reg_cfg.refine.enabled = bool(args.refine)
    ext = parse_extrinsic_arg(args.extrinsic)
    fields: Dict[str, Any] = {}
    if ext is not None:
        fields["extrinsic_base_lidar"] = tuple(ext)
    if args.keyframe_distance is not None:
        fields["keyframe_distance"] = float(args.keyframe_distance)
    if fields:
        import dataclasses

        odom_cfg = OdometryConfig(**{**dataclasses.asdict(odom_cfg), **fields})
    return odom_cfg, reg_cfg


def _json_safe(obj):
    """NaN / inf -> None: strict JSON for every consumer (Python's default writes the invalid token NaN)."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _move_bag_file(bag_dir: Path, target: Path) -> None:
    """A rosbag2 writer makes a directory; a single self-describing .mcap file is what the results folder holds."""
    files = sorted(bag_dir.glob("*.mcap"))
    if len(files) == 1:
        files[0].replace(target)
        shutil.rmtree(bag_dir)


def _metrics(out: Path, source, extrinsic: np.ndarray, frame_id: str) -> Optional[Dict[str, Any]]:
    from ..evaluation import interpolate_poses, pair_metrics, trajectory_metrics
    from ..geometry import inverse
    from ..pipeline import read_registration_log
    from ..sinks.pose_files import read_tum_poses

    gt = source.ground_truth
    stamps, poses = read_tum_poses(out / "poses_tum.txt")
    if gt is None or len(gt) == 0 or len(stamps) == 0:
        return None
    # Compare in the frame the ground truth describes: the LiDAR (KITTI, or a bag's GT whose child frame is the
    # cloud frame) or else the base frame of the estimate.
    in_lidar = gt.frame in ("lidar", frame_id) or np.allclose(extrinsic, np.eye(4))
    if in_lidar:
        poses = inverse(extrinsic)[None] @ poses @ extrinsic[None]
    metrics: Dict[str, Any] = {"frame": "lidar" if in_lidar else "base", "ground_truth_frame": gt.frame}
    metrics["trajectory"] = trajectory_metrics(stamps, poses, gt.stamps_ns, gt.poses)
    log = read_registration_log(out / "registrations.csv")
    if in_lidar and log["has_registration"].any():
        ok_s, gt_s = interpolate_poses(gt.stamps_ns, gt.poses, log["stamp_ns"])
        ok_k, gt_k = interpolate_poses(gt.stamps_ns, gt.poses, log["keyframe_stamp_ns"])
        ok = ok_s & ok_k & log["has_registration"] & (log["keyframe_stamp_ns"] >= 0)
        rel_gt = np.linalg.inv(gt_k[ok]) @ gt_s[ok]
        reg: Dict[str, Any] = {"note": "every scan-to-keyframe registration, accepted or not, against the "
                                       "ground-truth relative pose (LiDAR frame)",
                               "final": pair_metrics(log["transform"][ok], rel_gt)}
        seeds = log["seed"][ok]
        has_seed = np.isfinite(seeds).all(axis=(1, 2))
        if has_seed.any():
            reg["unrefined"] = pair_metrics(seeds[has_seed], rel_gt[has_seed])
            reg["refined"] = pair_metrics(log["transform"][ok][has_seed], rel_gt[has_seed])
        metrics["registration"] = reg
    return metrics


def main(args) -> int:
    from ..config_io import dump_yaml, to_dict
    from ..odometry import OdometryEngine
    from ..pipeline import RegistrationLogSink, run
    from ..registrars import make_registrar
    from ..sinks.bag_writer import BagOdometrySink
    from ..sinks.plot import plot_trajectory
    from ..sinks.pose_files import KittiPoseSink, TumPoseSink, read_tum_poses
    from ..sources import SourceError, open_source

    out: Path = args.output
    if out.exists() and any(out.iterdir()):
        LOG.error("output folder %s exists and is not empty; choose a new one", out)
        return 2
    try:
        odom_cfg, reg_cfg = _effective_config(args)
    except (ValueError, FileNotFoundError) as exc:
        LOG.error("configuration: %s", exc)
        return 2
    try:
        source = open_source(args.source, topic=args.topic, gt_topic=args.gt_topic)
    except (SourceError, FileNotFoundError, ValueError) as exc:
        LOG.error("cannot open %s: %s", args.source, exc)
        return 2
    try:
        registrar = make_registrar(reg_cfg)
    except (FileNotFoundError, ValueError, RuntimeError, ImportError) as exc:
        LOG.error("cannot build the %s registrar: %s%s", reg_cfg.kind, exc,
                  " (try --registrar icp for the classical baseline)" if reg_cfg.kind == "rdmnet" else "")
        return 2
    engine = OdometryEngine(odom_cfg, registrar)
    out.mkdir(parents=True, exist_ok=True)
    dump_yaml({"odometry": to_dict(odom_cfg), "registrar": to_dict(reg_cfg),
               "replay": {"source": str(args.source), "topic": args.topic, "gt_topic": args.gt_topic,
                          "max_scans": args.max_scans}}, out / "config.yaml")

    sinks = [KittiPoseSink(out / "poses_kitti.txt"), TumPoseSink(out / "poses_tum.txt"),
             BagOdometrySink(out / "odometry"), RegistrationLogSink(out / "registrations.csv")]

    LOG.info("replaying %s with the %s registrar%s", source.name, reg_cfg.kind,
             " + GICP refinement" if reg_cfg.refines else "")
    summary = run(source, engine, sinks, progress=not args.no_progress, max_scans=args.max_scans)
    _move_bag_file(out / "odometry", out / "odometry.mcap")

    result = summary.to_dict()
    result.update({"registrar": reg_cfg.kind, "refine": reg_cfg.refines, "engine_stats": engine.stats,
                   "outputs": sorted(p.name for p in out.iterdir())})
    for skip in summary.skipped:
        LOG.info("skipped scan %d (stamp %d) at %s: %s", skip["index"], skip["stamp_ns"], skip["stage"],
                 skip["reason"])
    for err in summary.source_errors:
        LOG.warning("source: %s", err)

    metrics = _metrics(out, source, engine.extrinsic_base_lidar, summary.frame_id)
    if metrics is not None:
        (out / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=1, allow_nan=False))
        traj = metrics["trajectory"]
        if "ate" in traj:
            LOG.info("ATE %.3f m, end-pose error %.3f m / %.3f deg over %.1f m", traj["ate"]["rmse_m"],
                     traj["end_pose_error"]["trans_m"], traj["end_pose_error"]["rot_deg"], traj["path_length_m"])
    elif source.ground_truth is None:
        LOG.info("source has no ground truth: metrics.json not written")

    stamps, poses = read_tum_poses(out / "poses_tum.txt")
    gt_plot = None
    if source.ground_truth is not None and len(stamps):
        from ..evaluation import interpolate_poses

        valid, gt_at = interpolate_poses(source.ground_truth.stamps_ns, source.ground_truth.poses, stamps)
        if valid.all():
            T = engine.extrinsic_base_lidar
            gt_at = T[None] @ gt_at @ np.linalg.inv(T)[None] if metrics and metrics["frame"] == "lidar" else gt_at
            gt_plot = np.linalg.inv(gt_at[0])[None] @ gt_at
        else:
            gt_plot = source.ground_truth.poses
    from ..pipeline import read_registration_log

    log = read_registration_log(out / "registrations.csv") if stamps.size else None
    degraded = keyframes = None
    if log is not None and len(log["stamp_ns"]) == len(stamps):
        degraded, keyframes = log["status"] == "degraded", log["is_keyframe"]
    plot_trajectory(out / "trajectory.png", poses, gt_plot, degraded=degraded, keyframes=keyframes,
                    title=f"{Path(str(args.source)).name}: {reg_cfg.kind}{' + refine' if reg_cfg.refines else ''}")
    result["outputs"] = sorted(p.name for p in out.iterdir()) + ["summary.json"]
    (out / "summary.json").write_text(json.dumps(_json_safe(result), indent=1, default=str, allow_nan=False))
    LOG.info("%d scans in, %d registered (%d degraded), %d skipped; results in %s", summary.scans_in,
             summary.registered, summary.degraded, summary.skipped_total, out)
    return 0 if summary.registered > 0 else 1


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser()
    add_arguments(p)
    sys.exit(main(p.parse_args()))

"""One offline replay as a library call: ``run_replay(source, output_dir, odom_cfg, reg_cfg)``.

This is what ``rdmnet replay`` runs (the command adds only its argument checks, log reporting and exit status) and
what ``rdmnet batch`` runs for every log, in a local worker process or a Ray task, so a log's results folder is the
same whichever of them produced it. See :mod:`rdmnet_core.commands.replay` for the files of a results folder.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import numpy as np

LOG = logging.getLogger("rdmnet.replay")


# Exit status of `rdmnet replay`. Anything but 0 means the results folder does not cover every scan of the source.
EXIT_OK = 0  # every scan of the source registered, no damage reported
EXIT_NOTHING_REGISTERED = 1  # the source was read but no scan could be registered
EXIT_USAGE = 2  # bad arguments / configuration, output folder not empty, source or registrar cannot be opened
EXIT_DATA_LOST = 4  # results written, but data was lost: scans skipped (with reasons in summary.json) or the
#                     recording is damaged (truncated / undecodable: summary.json "source_errors")
EXIT_INTERRUPTED = 130  # Ctrl-C: results so far are written
EXIT_CODES = {EXIT_OK: "every scan registered", EXIT_NOTHING_REGISTERED: "no scan registered",
              EXIT_USAGE: "usage, configuration, output folder, source or registrar error (nothing run)",
              EXIT_DATA_LOST: "results written, but scans were skipped or the recording is truncated / damaged "
                              "(see summary.json: skipped, source_errors)",
              EXIT_INTERRUPTED: "interrupted (Ctrl-C); partial results written"}


def exit_status(summary) -> int:
    """The exit status of a finished replay (EXIT_CODES)."""
    if summary.interrupted:
        return EXIT_INTERRUPTED
    if summary.registered == 0:
        return EXIT_NOTHING_REGISTERED
    if summary.skipped_total or summary.source_errors:
        return EXIT_DATA_LOST
    return EXIT_OK


class ReplayError(RuntimeError):
    """The replay could not start (output folder in use, source cannot be opened, registrar cannot be built).

    ``stage`` says which: ``"output"``, ``"source"`` or ``"registrar"``. Nothing was written to the output folder.
    """

    def __init__(self, message: str, stage: str) -> None:
        super().__init__(message)
        self.stage = stage


@dataclass
class ReplayResult:
    output: Path
    summary: Any  # pipeline.RunSummary
    result: Dict[str, Any]  # what summary.json holds
    metrics: Optional[Dict[str, Any]]  # what metrics.json holds (None when the source has no ground truth)
    has_ground_truth: bool


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """The source and engine options of ``rdmnet replay`` (also taken by ``rdmnet batch``, applied to every log)."""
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
    from .odometry import parse_extrinsic

    parse_extrinsic(values)  # validate now, with a clear message
    return values


def effective_config(args):
    """(OdometryConfig, RegistrarConfig) from ``--config`` and the overrides of :func:`add_config_arguments`."""
    from .odometry import OdometryConfig
    from .settings import load_engine_config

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
        odom_cfg = OdometryConfig(**{**dataclasses.asdict(odom_cfg), **fields})
    return odom_cfg, reg_cfg


def json_safe(obj):
    """NaN / inf -> None: strict JSON for every consumer (Python's default writes the invalid token NaN)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def move_bag_file(bag_dir: Path, target: Path) -> None:
    """A rosbag2 writer makes a directory; a single self-describing .mcap file is what the results folder holds."""
    files = sorted(bag_dir.glob("*.mcap"))
    if len(files) == 1:
        files[0].replace(target)
        shutil.rmtree(bag_dir)


def replay_metrics(out: Path, source, extrinsic: np.ndarray, frame_id: str) -> Optional[Dict[str, Any]]:
    """metrics.json of a results folder against the source's ground truth (None when it has none)."""
    from .evaluation import interpolate_poses, pair_metrics, trajectory_metrics
    from .geometry import inverse
    from .sinks.registration_log import read_registration_log
    from .sinks.pose_files import read_tum_poses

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


class _CountedSource:
    """The source, calling ``on_scan()`` after each scan it yielded was processed (progress of a batch)."""

    def __init__(self, source, on_scan: Callable[[], None]) -> None:
        self._source = source
        self._on_scan = on_scan

    def __getattr__(self, name):
        return getattr(self._source, name)

    def __iter__(self):
        for scan in self._source:
            yield scan
            self._on_scan()


def run_replay(source_path, output_dir, odom_cfg, reg_cfg, *, topic: Optional[str] = None,
               gt_topic: Optional[str] = None, max_scans: Optional[int] = None, progress: bool = True,
               on_scan: Optional[Callable[[], None]] = None, label: Optional[str] = None) -> ReplayResult:
    """Replay one recording through a fresh engine into the results folder ``output_dir`` (created; must be empty).

    Raises :class:`ReplayError` when it cannot start; a recording damaged part-way is not an error here: its
    readable scans are processed and the damage is listed in ``summary.source_errors`` (the caller decides).
    ``on_scan`` is called once per processed scan; ``label`` names the source in the logs (default: its path).
    """
    from .odometry import OdometryEngine
    from .pipeline import run
    from .registration import make_registrar, make_tracker
    from .settings import EngineSettings, ReplayRecord, to_yaml
    from .sinks.bag_writer import BagOdometrySink
    from .sinks.plot import plot_trajectory
    from .sinks.pose_files import KittiPoseSink, TumPoseSink, read_tum_poses
    from .sinks.registration_log import RegistrationLogSink, read_registration_log
    from .sources import SourceError, open_source

    out = Path(output_dir)
    if out.exists() and any(out.iterdir()):
        raise ReplayError(f"output folder {out} exists and is not empty; choose a new one", "output")
    try:
        source = open_source(source_path, topic=topic, gt_topic=gt_topic)
    except (SourceError, FileNotFoundError, ValueError) as exc:
        raise ReplayError(f"cannot open {label or source_path}: {exc}", "source") from exc
    try:
        registrar = make_registrar(reg_cfg)
    except (FileNotFoundError, ValueError, RuntimeError, ImportError) as exc:
        raise ReplayError(f"cannot build the {reg_cfg.kind} registrar: {exc}"
                          f"{' (try --registrar icp for the classical baseline)' if reg_cfg.kind == 'rdmnet' else ''}",
                          "registrar") from exc
    engine = OdometryEngine(odom_cfg, registrar, tracker=make_tracker(reg_cfg))
    out.mkdir(parents=True, exist_ok=True)
    # The effective tree, in the form `--config` reads back unchanged (test_replay checks the round trip).
    effective = EngineSettings(odometry=odom_cfg, registrar=reg_cfg,
                               replay=ReplayRecord(source=str(source_path), topic=topic, gt_topic=gt_topic,
                                                   max_scans=max_scans))
    (out / "config.yaml").write_text(to_yaml(effective), encoding="utf-8")

    sinks = [KittiPoseSink(out / "poses_kitti.txt"), TumPoseSink(out / "poses_tum.txt"),
             BagOdometrySink(out / "odometry"), RegistrationLogSink(out / "registrations.csv")]

    LOG.info("replaying %s with the %s registrar%s", label or source.name, reg_cfg.kind,
             " + GICP refinement" if reg_cfg.refines else "")
    feed = _CountedSource(source, on_scan) if on_scan is not None else source
    summary = run(feed, engine, sinks, progress=progress, max_scans=max_scans)
    move_bag_file(out / "odometry", out / "odometry.mcap")

    result = summary.to_dict()
    result.update({"registrar": reg_cfg.kind, "refine": reg_cfg.refines, "engine_stats": engine.stats,
                   "outputs": sorted(p.name for p in out.iterdir())})

    metrics = replay_metrics(out, source, engine.extrinsic_base_lidar, summary.frame_id)
    if metrics is not None:
        (out / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=1, allow_nan=False))

    stamps, poses = read_tum_poses(out / "poses_tum.txt")
    gt_plot = None
    if source.ground_truth is not None and len(stamps):
        from .evaluation import interpolate_poses

        valid, gt_at = interpolate_poses(source.ground_truth.stamps_ns, source.ground_truth.poses, stamps)
        if valid.all():
            T = engine.extrinsic_base_lidar
            gt_at = T[None] @ gt_at @ np.linalg.inv(T)[None] if metrics and metrics["frame"] == "lidar" else gt_at
            gt_plot = np.linalg.inv(gt_at[0])[None] @ gt_at
        else:
            gt_plot = source.ground_truth.poses

    log = read_registration_log(out / "registrations.csv") if stamps.size else None
    degraded = keyframes = None
    if log is not None and len(log["stamp_ns"]) == len(stamps):
        degraded, keyframes = log["status"] == "degraded", log["is_keyframe"]
    plot_trajectory(out / "trajectory.png", poses, gt_plot, degraded=degraded, keyframes=keyframes,
                    title=f"{Path(str(source_path)).name}: {reg_cfg.kind}{' + refine' if reg_cfg.refines else ''}")
    result["outputs"] = sorted(p.name for p in out.iterdir()) + ["summary.json"]
    (out / "summary.json").write_text(json.dumps(json_safe(result), indent=1, default=str, allow_nan=False))
    return ReplayResult(output=out, summary=summary, result=result, metrics=metrics,
                        has_ground_truth=source.ground_truth is not None)


__all__ = ["run_replay", "ReplayResult", "ReplayError", "exit_status", "EXIT_CODES", "add_config_arguments", "effective_config",
           "parse_extrinsic_arg", "json_safe", "move_bag_file", "replay_metrics"]

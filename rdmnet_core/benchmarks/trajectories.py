"""Trajectory metrics of an estimate against ground truth: a `rdmnet replay` results folder or a TUM / KITTI pose
file, against a KITTI folder, a bag or a pose file (the library side of ``rdmnet evaluate``).

Metrics (:mod:`rdmnet_core.evaluation`): ATE (RMSE after SE(3) Umeyama alignment), RPE per frame and per 10 m, KITTI
devkit drift (translation % and deg/100 m over 100..800 m segments), end-pose error. Estimates are matched to ground
truth by stamp (interpolated); a KITTI pose file has no stamps, so its rows are taken to be the ground truth's first
rows, in order.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ..tables import fmt
from . import EvaluationInputError

NA = "n/a"  # what the evaluate report prints for a metric that is not defined


@dataclass
class TrajectoryRequest:
    """What ``rdmnet evaluate INPUT`` (without --pairs) scores: ``input`` a results folder of `rdmnet replay` (ground
    truth by default its recorded source) or a pose file (``gt`` needed)."""

    input: Path
    gt: Optional[Path] = None
    gt_topic: Optional[str] = None  # nav_msgs/Odometry topic of a bag ground truth
    gt_calib: Optional[Path] = None  # KITTI calib.txt: a bare KITTI cam0 pose file into the LiDAR frame
    gt_times: Optional[Path] = None  # KITTI times.txt: stamps for a KITTI pose file
    format: str = "auto"  # of the estimate file: auto, tum, kitti
    rpe_delta: float = 10.0  # RPE distance (m)


def detect_pose_format(path: Path) -> str:
    """'tum' (8 values per line) or 'kitti' (12, or 13 with a time column), from the first data line."""
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            n = len(line.replace(",", " ").split())
            if n == 8:
                return "tum"
            if n in (12, 13):
                return "kitti"
            raise EvaluationInputError(f"{path}: first data line has {n} values; expected 8 (TUM) or 12 (KITTI)")
    raise EvaluationInputError(f"{path}: no poses")


def read_estimate(path: Path, fmt: str = "auto") -> Tuple[Optional[np.ndarray], np.ndarray]:
    """(stamps_ns or None for a stamp-less KITTI file, (N,4,4) poses)."""
    from ..sinks.pose_files import parse_kitti_pose_table, read_tum_poses

    fmt = detect_pose_format(path) if fmt == "auto" else fmt
    if fmt == "tum":
        return read_tum_poses(path)
    times, poses = parse_kitti_pose_table(path)
    return (None if times is None else np.round(times * 1e9).astype(np.int64)), poses


def load_ground_truth(gt: Path, gt_topic: Optional[str] = None, calib: Optional[Path] = None,
                      times: Optional[Path] = None):
    """(stamps_ns or None, (N,4,4) poses relative to the first, frame name) of any supported ground truth."""
    from ..geometry import inverse

    if not gt.exists():
        raise EvaluationInputError(f"ground truth {gt} does not exist")
    if gt.is_file() and gt.suffix in (".txt", ".csv", ".tum", ""):
        stamps, poses = read_estimate(gt)
        if times is not None:
            seconds = np.loadtxt(times, dtype=np.float64, ndmin=1)
            if len(seconds) != len(poses):
                raise EvaluationInputError(f"{times}: {len(seconds)} stamps for {len(poses)} poses of {gt}")
            stamps = np.round(seconds * 1e9).astype(np.int64)
        if calib is not None:
            from ..sources.kitti import read_kitti_calib

            Tr = read_kitti_calib(calib).get("Tr")
            if Tr is None:
                raise EvaluationInputError(f"{calib}: no 'Tr:' entry")
            poses = inverse(Tr)[None] @ poses @ Tr[None]
        if len(poses):
            poses = inverse(poses[0])[None] @ poses
        return stamps, poses, "lidar" if calib is not None else "as given"
    from ..sources import open_source

    source = open_source(gt, gt_topic=gt_topic)
    if source.ground_truth is None or len(source.ground_truth) == 0:
        raise EvaluationInputError(f"{gt} has no ground truth" + ("" if gt_topic else
                                   " (a bag needs --gt-topic, a KITTI folder poses.txt + calib.txt)"))
    g = source.ground_truth
    return g.stamps_ns, g.poses, g.frame


def match_by_index(est_stamps, est_poses, gt_stamps, gt_poses):
    """Give stamp-less sides stamps by row index (KITTI files are one pose per scan, in order)."""
    if est_stamps is None or gt_stamps is None:
        if len(est_poses) > len(gt_poses):
            raise EvaluationInputError(f"estimate has {len(est_poses)} poses but the ground truth {len(gt_poses)}; "
                                       "without stamps the rows must correspond one to one")
        if est_stamps is None and gt_stamps is not None:
            est_stamps = gt_stamps[:len(est_poses)]
        elif gt_stamps is None and est_stamps is not None:
            raise EvaluationInputError("the ground truth has no stamps but the estimate has: pass --gt-times "
                                       "times.txt, a TUM ground truth or a KITTI folder")
        else:
            est_stamps = np.arange(len(est_poses), dtype=np.int64) * 100_000_000
            gt_stamps = np.arange(len(gt_poses), dtype=np.int64) * 100_000_000
    return est_stamps, est_poses, gt_stamps, gt_poses


def evaluate_pose_file(path: Path, gt: Path, gt_topic=None, calib=None, fmt="auto",
                       rpe_delta: float = 10.0, times: Optional[Path] = None) -> Dict[str, Any]:
    from ..evaluation import trajectory_metrics

    est_stamps, est_poses = read_estimate(path, fmt)
    if len(est_poses) == 0:
        raise EvaluationInputError(f"{path}: no poses")
    gt_stamps, gt_poses, frame = load_ground_truth(gt, gt_topic, calib, times)
    est_stamps, est_poses, gt_stamps, gt_poses = match_by_index(est_stamps, est_poses, gt_stamps, gt_poses)
    out = {"estimate": str(path), "ground_truth": str(gt), "ground_truth_frame": frame}
    out["trajectory"] = trajectory_metrics(est_stamps, est_poses, gt_stamps, gt_poses, rpe_delta=rpe_delta)
    return out


def evaluate_results_folder(folder: Path, gt: Optional[Path] = None, gt_topic=None,
                            rpe_delta: float = 10.0) -> Dict[str, Any]:
    """Metrics of a `rdmnet replay` folder: trajectory + its scan-to-keyframe registrations (RR, RRE, RTE)."""
    import yaml

    from ..odometry import parse_extrinsic
    from ..sources import open_source
    from ..replay_run import replay_metrics

    cfg_path = folder / "config.yaml"
    if not (folder / "poses_tum.txt").is_file():
        raise EvaluationInputError(f"{folder} is not a results folder of `rdmnet replay` (no poses_tum.txt)")
    cfg = yaml.safe_load(cfg_path.read_text()) if cfg_path.is_file() else {}
    replay = cfg.get("replay") or {}
    if gt is None:
        if not replay.get("source"):
            raise EvaluationInputError(f"{folder}: no recorded source in config.yaml; pass --gt")
        gt = Path(replay["source"])
        gt_topic = gt_topic or replay.get("gt_topic")
    if gt.is_file() and gt.suffix in (".txt", ".tum", ".csv"):
        return evaluate_pose_file(folder / "poses_tum.txt", gt, gt_topic, None, "tum", rpe_delta)
    source = open_source(gt, gt_topic=gt_topic)
    if source.ground_truth is None:
        raise EvaluationInputError(f"{gt} has no ground truth (a bag needs --gt-topic)")
    extrinsic = parse_extrinsic(((cfg.get("odometry") or {}).get("extrinsic_base_lidar")) or None)
    summary_path = folder / "summary.json"
    frame_id = json.loads(summary_path.read_text()).get("frame_id", "") if summary_path.is_file() else ""
    metrics = replay_metrics(folder, source, extrinsic, frame_id)
    if metrics is None:
        raise EvaluationInputError(f"{folder}: nothing to evaluate (no poses or empty ground truth)")
    metrics.update({"estimate": str(folder), "ground_truth": str(gt)})
    return metrics


def evaluate_trajectory(request: TrajectoryRequest) -> Dict[str, Any]:
    """The metrics of ``request.input``: a results folder (with its scan-to-keyframe registrations) or a pose file;
    EvaluationInputError when the inputs cannot be evaluated."""
    path = Path(request.input)
    if path.is_dir() and (path / "poses_tum.txt").is_file():
        return evaluate_results_folder(path, request.gt, request.gt_topic, request.rpe_delta)
    if path.is_dir():
        raise EvaluationInputError(f"{path} is a folder without poses_tum.txt; pass a results folder, "
                                   "a pose file, or --pairs for a sequence")
    if not path.is_file():
        raise EvaluationInputError(f"{path} does not exist")
    if request.gt is None:
        raise EvaluationInputError("a pose file needs --gt")
    return evaluate_pose_file(path, request.gt, request.gt_topic, request.gt_calib, request.format,
                              request.rpe_delta, request.gt_times)


def format_trajectory(m: Dict[str, Any]) -> str:
    lines = [f"matched poses: {m['matched_poses']} of {m['estimated_poses']}"]
    if "note" in m:
        return "\n".join(lines + [m["note"]])
    lines.append(f"path length: {m['path_length_m']:.1f} m")
    a = m["ate"]
    lines.append(f"ATE (SE(3)-aligned): RMSE {a['rmse_m']:.4f} m, mean {a['mean_m']:.4f}, max {a['max_m']:.4f}")
    if m.get("rpe_per_frame"):
        r = m["rpe_per_frame"]
        lines.append(f"RPE per frame: {r['trans_rmse_m']:.4f} m, {r['rot_rmse_deg']:.4f} deg RMSE ({r['pairs']} pairs)")
    if m.get("rpe_per_distance"):
        r = m["rpe_per_distance"]
        lines.append(f"RPE per {r['delta_m']:g} m: {r['trans_rmse_m']:.4f} m, {r['rot_rmse_deg']:.4f} deg RMSE, "
                     f"{r['trans_percent']:.2f} % ({r['pairs']} pairs)")
    d = m.get("kitti_drift")
    if d:
        lines.append(f"KITTI drift: {d['trans_percent']:.3f} % translation, {d['rot_deg_per_100m']:.4f} deg/100 m "
                     f"({d['segments']} segments of 100..800 m)")
    else:
        lines.append(f"KITTI drift: n/a ({m.get('kitti_drift_note', '')})")
    e = m["end_pose_error"]
    lines.append(f"end-pose error: {e['trans_m']:.4f} m, {e['rot_deg']:.4f} deg")
    return "\n".join(lines)


def format_evaluation(result: Dict[str, Any]) -> str:
    """The report of :func:`evaluate_trajectory`: the trajectory, then a results folder's registrations."""
    lines = [format_trajectory(result["trajectory"])]
    reg = result.get("registration")
    if reg:
        for key in ("final", "unrefined", "refined"):
            if key in reg:
                p = reg[key]
                lines.append(f"scan-to-keyframe registrations ({key}): {p['pairs']} pairs, RR "
                             f"{100 * p.get('rr', float('nan')):.2f} %, RRE {fmt(p.get('rre_mean_deg'), '.3f', NA)} "
                             f"deg, RTE {fmt(p.get('rte_mean_m'), '.3f', NA)} m")
    return "\n".join(lines)


__all__ = ["EvaluationInputError", "TrajectoryRequest", "detect_pose_format", "read_estimate", "load_ground_truth",
           "match_by_index", "evaluate_pose_file", "evaluate_results_folder", "evaluate_trajectory",
           "format_trajectory", "format_evaluation"]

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

Exit status (also in ``rdmnet replay --help``): see EXIT_CODES.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

# The replay itself is a library call (rdmnet batch runs the same one per log); the old names stay importable.
from ..replay_run import (EXIT_CODES, EXIT_DATA_LOST, EXIT_INTERRUPTED, EXIT_NOTHING_REGISTERED,  # noqa: F401
                          EXIT_OK, EXIT_USAGE, ReplayError, add_config_arguments, effective_config, exit_status,
                          json_safe as _json_safe, move_bag_file as _move_bag_file, parse_extrinsic_arg,
                          replay_metrics as _metrics, run_replay)

LOG = logging.getLogger("rdmnet.replay")

EPILOG = "exit status:\n" + "\n".join(f"  {code:<4} {text}" for code, text in EXIT_CODES.items()) + \
    "\n  (3 from `rdmnet` itself: an incomplete installation)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", type=Path, help="rosbag2 directory / .db3 / .mcap, ROS 1 .bag, or KITTI folder")
    p.add_argument("--output", "-o", type=Path, required=True, help="results folder (created; must be empty)")
    add_config_arguments(p)  # --topic, --gt-topic, --config, --registrar, ... --max-scans
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


_effective_config = effective_config


def main(args) -> int:
    out: Path = args.output
    if out.exists() and any(out.iterdir()):
        LOG.error("output folder %s exists and is not empty; choose a new one", out)
        return EXIT_USAGE
    try:
        odom_cfg, reg_cfg = _effective_config(args)
    except (ValueError, FileNotFoundError) as exc:
        LOG.error("configuration: %s", exc)
        return EXIT_USAGE
    from ..threads import limit_blas_threads

    limit_blas_threads(1)  # the engine's numpy math is small: spinning OpenBLAS workers only cost CPU
    try:
        run = run_replay(args.source, out, odom_cfg, reg_cfg, topic=args.topic, gt_topic=args.gt_topic,
                         max_scans=args.max_scans, progress=not args.no_progress)
    except ReplayError as exc:
        LOG.error("%s", exc)
        return EXIT_USAGE
    summary, metrics = run.summary, run.metrics

    for skip in summary.skipped:
        LOG.info("skipped scan %d (stamp %d) at %s: %s", skip["index"], skip["stamp_ns"], skip["stage"],
                 skip["reason"])
    for err in summary.source_errors:
        LOG.warning("source: %s", err)
    for note in summary.source_warnings:
        LOG.warning("source: %s", note)

    if metrics is not None:
        traj = metrics["trajectory"]
        if "ate" in traj:
            LOG.info("ATE %.3f m, end-pose error %.3f m / %.3f deg over %.1f m", traj["ate"]["rmse_m"],
                     traj["end_pose_error"]["trans_m"], traj["end_pose_error"]["rot_deg"], traj["path_length_m"])
    elif not run.has_ground_truth:
        LOG.info("source has no ground truth: metrics.json not written")
    LOG.info("%d scans in, %d registered (%d degraded), %d skipped; results in %s", summary.scans_in,
             summary.registered, summary.degraded, summary.skipped_total, out)
    code = exit_status(summary)
    if code == EXIT_DATA_LOST:
        LOG.warning("data lost: %d scans skipped%s; exit status %d", summary.skipped_total,
                    f", recording damaged ({len(summary.source_errors)} errors)" if summary.source_errors else "",
                    code)
    return code


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser()
    add_arguments(p)
    sys.exit(main(p.parse_args()))

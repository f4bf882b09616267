"""``rdmnet evaluate``: metrics against ground truth, for a results folder, a pose file or a registration set.

Examples::

    rdmnet evaluate results/seq09                         # a `rdmnet replay` folder: GT from its recorded source
    rdmnet evaluate poses_tum.txt --gt /data/kitti/09     # a TUM / KITTI pose file against a KITTI folder or bag
    rdmnet evaluate est_kitti.txt --gt 09.txt --gt-calib calib.txt   # against a bare KITTI cam0 pose file
    rdmnet evaluate /data/kitti/08 --pairs --registrar rdmnet --checkpoint model.pth   # RR/RRE/RTE/IR/FMR

Trajectory metrics (:mod:`rdmnet_core.evaluation`): ATE (RMSE after SE(3) Umeyama alignment), RPE per frame and per
10 m, KITTI devkit drift (translation % and deg/100 m over 100..800 m segments), end-pose error. Estimates are
matched to ground truth by stamp (interpolated); a KITTI pose file has no stamps, so its rows are taken to be the
ground truth's first rows, in order.

Registration sets (``--pairs``): scan pairs of the sequence chosen by the FCGF / RDMNet KITTI rule (``--pair-distance``
10 m) or every ``--pair-gap`` frames, each registered by the chosen registrar with no initial guess (the paper's
protocol), scored with :mod:`rdmnet_core.pair_metrics`: RR (RRE < 5 deg and RTE < 2 m), RRE / RTE over the
successful pairs, IR at ``--ir-radius`` (0.6 m) and FMR (IR >= 5 %). ``--all-pairs`` takes every (i, j > i) pair of a
short sequence instead; ``--refine`` GICP-refines each estimate and reports the model-only figures beside the refined
ones (IR / FMR are of the network's correspondences either way). ``--direction`` registers the earlier scan onto the
later one (``forward``, the official pairs), the later onto the earlier (``reverse``: what an odometry engine does when
it registers a new scan onto an older keyframe) or each pair both ways (``both``: the set's figures over all
registrations, and each direction's apart). ``--gt-icp`` scores against the benchmark's pair ground truth: the
recorded poses refined by point-to-point ICP of the raw scans (0.5 m, RDMNet's setting); KITTI's GPS/INS poses alone
are off by a median 15 cm on 8-10 m pairs, more than the accuracy being measured. It is the default for real
recordings; simulated sequences (a ``simulation.yaml`` beside the scans) are scored against their exact poses, and
``--gt-recorded`` scores any sequence against its poses as recorded.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from ..benchmarks import EvaluationInputError
from ..benchmarks.pairs import PairSetRequest, format_pairs, run_pair_set
from ..benchmarks.trajectories import TrajectoryRequest, evaluate_trajectory, format_evaluation

LOG = logging.getLogger("rdmnet.evaluate")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, help="results folder of `rdmnet replay`, a TUM / KITTI pose file, or (with "
                                            "--pairs) a sequence with ground truth")
    p.add_argument("--gt", type=Path, help="ground truth: KITTI folder, bag (with --gt-topic), TUM file, or KITTI "
                                           "pose file (default for a results folder: its recorded source)")
    p.add_argument("--gt-topic", help="nav_msgs/Odometry ground-truth topic of a bag")
    p.add_argument("--gt-calib", type=Path, help="KITTI calib.txt: moves a bare KITTI cam0 pose file to the LiDAR "
                                                 "frame (Tr velodyne -> cam0)")
    p.add_argument("--gt-times", type=Path, help="KITTI times.txt (seconds per row) giving a KITTI pose file stamps")
    p.add_argument("--format", choices=("auto", "tum", "kitti"), default="auto", help="estimate file format")
    p.add_argument("--rpe-delta", type=float, default=10.0, help="RPE distance (m, default 10)")
    p.add_argument("--json", type=Path, help="write all metrics to this JSON file")
    g = p.add_argument_group("registration sets (--pairs)")
    g.add_argument("--pairs", action="store_true", help="register pairs of INPUT's scans and score them")
    g.add_argument("--pair-distance", type=float, default=10.0, help="KITTI pair rule distance (m, default 10)")
    g.add_argument("--pair-gap", type=int, help="instead: pair every frame i with i + GAP")
    g.add_argument("--all-pairs", action="store_true",
                   help="instead: every (i, j > i) pair of a short sequence (e.g. the 5 real KITTI frames)")
    g.add_argument("--refine", action="store_true",
                   help="also GICP-refine each estimate; reports model-only and refined metrics side by side")
    g.add_argument("--direction", choices=("forward", "reverse", "both"), default="forward",
                   help="forward: earlier scan onto the later (official); reverse: later onto earlier; both")
    gt = g.add_mutually_exclusive_group()
    gt.add_argument("--gt-icp", dest="gt_mode", action="store_const", const="icp", default="auto",
                    help="ground truth of each pair refined by ICP of the raw scans (the KITTI benchmark's protocol; "
                         "default for real recordings)")
    gt.add_argument("--gt-recorded", dest="gt_mode", action="store_const", const="recorded",
                    help="the poses as recorded (default for simulations, whose ground truth is exact)")
    g.add_argument("--per-pair", action="store_true", help="print RRE / RTE of every pair")
    g.add_argument("--max-pairs", type=int, help="at most this many pairs")
    g.add_argument("--registrar", choices=("rdmnet", "icp"), default="rdmnet", help="registrar (default rdmnet)")
    g.add_argument("--checkpoint", help="RDMNet weights (default: the shipped model)")
    g.add_argument("--device", default="auto", help="torch device for RDMNet")
    g.add_argument("--ir-radius", type=float, default=0.6, help="inlier radius of IR (m, default 0.6 as RDMNet)")
    g.add_argument("--topic", help="PointCloud2 topic of a bag INPUT")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def pair_request(args) -> PairSetRequest:
    return PairSetRequest(args.input, topic=args.topic, gt_topic=args.gt_topic, pair_distance=args.pair_distance,
                          pair_gap=args.pair_gap, all_pairs=args.all_pairs, max_pairs=args.max_pairs,
                          refine=args.refine, direction=args.direction, gt_mode=args.gt_mode, registrar=args.registrar,
                          checkpoint=args.checkpoint, device=args.device, ir_radius=args.ir_radius,
                          progress=not args.no_progress)


def trajectory_request(args) -> TrajectoryRequest:
    return TrajectoryRequest(args.input, gt=args.gt, gt_topic=args.gt_topic, gt_calib=args.gt_calib,
                             gt_times=args.gt_times, format=args.format, rpe_delta=args.rpe_delta)


def main(args) -> int:
    try:
        if args.pairs:
            result = run_pair_set(pair_request(args))
            print(format_pairs(result, per_pair=args.per_pair))
        else:
            result = evaluate_trajectory(trajectory_request(args))
            print(format_evaluation(result))
    except (EvaluationInputError, ValueError, FileNotFoundError, RuntimeError, ImportError) as exc:
        LOG.error("%s", exc)
        return 2
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, default=str))
        print(f"metrics written to {args.json}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(prog="rdmnet evaluate")
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))

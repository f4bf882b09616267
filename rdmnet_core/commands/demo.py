"""``rdmnet demo``: the out-of-the-box run on a fresh install.

Simulates a short HDL-64E drive (exact ground truth, nothing to download), replays it through the odometry engine
exactly as ``rdmnet replay`` does, and prints the trajectory metrics. The results folder is a normal replay folder
(poses, config, mcap, metrics, plot) next to the simulated sequence.

The registrar is RDMNet with the shipped default weights, refined by GICP as configured by default. A checkout
without the weights file says so and falls back to the GICP registrar, so that the first run still shows real
odometry.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path

LOG = logging.getLogger("rdmnet.demo")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--output", "-o", type=Path, default=Path("results/demo"),
                   help="results folder (default results/demo); holds sequence/ and odometry/, replaced on a rerun")
    p.add_argument("--scans", type=int, default=40, help="number of simulated scans at 10 Hz (default 40)")
    p.add_argument("--sensor", default="hdl64", choices=("hdl64", "vlp16", "os1-64"), help="sensor preset")
    p.add_argument("--trajectory", default="loop",
                   help="simulated path: loop, straight, or kitti-00..kitti-10 when the KITTI pose files are at hand")
    p.add_argument("--seed", type=int, default=7, help="scene seed")
    p.add_argument("--registrar", choices=("auto", "rdmnet", "icp"), default="auto",
                   help="auto: RDMNet when a trained default is shipped, otherwise GICP (default)")
    p.add_argument("--device", default="auto", help="torch device for RDMNet: auto, cpu, cuda")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def choose_registrar(requested: str) -> str:
    if requested != "auto":
        return requested
    from ..checkpoints import CheckpointError, default_checkpoint_path

    try:
        default_checkpoint_path()
        return "rdmnet"
    except CheckpointError as exc:
        LOG.warning("no trained RDMNet default is shipped with this install (%s); the demo runs the GICP "
                    "registrar instead. Pass --registrar rdmnet with a checkpoint to `rdmnet replay` to use yours.",
                    exc)
        return "icp"


def main(args) -> int:
    from ..cli import main as rdmnet

    out: Path = args.output
    sequence, odometry = out / "sequence", out / "odometry"
    if odometry.exists() and any(odometry.iterdir()):
        if not (odometry / "summary.json").is_file():
            LOG.error("%s holds files that are not an earlier demo's results; choose another --output", odometry)
            return 2
        LOG.info("replacing the earlier demo results in %s", odometry)
        shutil.rmtree(odometry)
    progress = ["--no-progress"] if args.no_progress else []
    rc = rdmnet(["simulate", "--output", str(sequence), "--scans", str(args.scans), "--sensor", args.sensor,
                 "--trajectory", args.trajectory, "--seed", str(args.seed), "--overwrite", *progress])
    if rc:
        return rc
    kind = choose_registrar(args.registrar)
    rc = rdmnet(["replay", str(sequence), "--output", str(odometry), "--registrar", kind,
                 "--device", args.device, *progress])
    if rc:
        return rc
    metrics_path = odometry / "metrics.json"
    if not metrics_path.is_file():
        LOG.error("replay wrote no metrics.json in %s", odometry)
        return 1
    metrics = json.loads(metrics_path.read_text())
    print(f"\nrdmnet demo: {args.scans} simulated {args.sensor} scans, registrar {kind}")
    print(json.dumps(metrics, indent=2)[:4000])
    print(f"\nresults: {odometry}  (poses_kitti.txt, poses_tum.txt, odometry.mcap, metrics.json, trajectory.png)")
    return 0

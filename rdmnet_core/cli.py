"""The ``rdmnet`` command: one sub-command per job, each a thin shell over a library module.

Every sub-command lives in its own module exposing ``add_arguments(parser)`` and ``main(args) -> int``; the
modules are imported only when their command runs, so ``rdmnet --help`` stays fast (no torch import).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys
from typing import List, Optional

# name -> (module, one-line help). ``play`` needs rclpy, so it lives on the ROS side.
COMMANDS = {
    "demo": ("rdmnet_core.commands.demo", "run the out-of-the-box odometry demo on the shipped model"),
    "replay": ("rdmnet_core.commands.replay", "run odometry over a bag or KITTI folder and write a results folder"),
    "play": ("rdmnet_ros.play", "publish a bag's PointCloud2 (and /clock) into the ROS graph"),
    "simulate": ("rdmnet_core.commands.simulate", "simulate a LiDAR sequence with exact ground truth"),
    "train": ("rdmnet_core.commands.train", "train RDMNet on KITTI-layout or simulated sequences"),
    "export": ("rdmnet_core.commands.export", "turn a training snapshot into a deployable model file"),
    "evaluate": ("rdmnet_core.commands.evaluate", "trajectory and registration metrics against ground truth"),
    "benchmark": ("rdmnet_core.commands.benchmark", "latency / memory benchmarks of the network"),
    "compare": ("rdmnet_core.commands.compare", "benchmark against KISS-ICP on the same sequences; scaling sweeps"),
}


def _available_commands():
    """Commands whose module is installed (some arrive with later features)."""
    found = {}
    for name, (module, help_text) in COMMANDS.items():
        spec = importlib.util.find_spec(module.rsplit(".", 1)[0])
        if spec is None:
            continue
        try:
            if importlib.util.find_spec(module) is None:
                continue
        except ModuleNotFoundError:
            continue
        found[name] = (module, help_text)
    return found


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rdmnet",
        description="RDMNet LiDAR odometry: learned registration of ~10 m keyframe pairs, chained into odometry.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in _available_commands().items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="[%(levelname)s] %(name)s: %(message)s",
    )
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    return int(importlib.import_module(args._module).main(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``rdmnet`` command: one sub-command per job, each a thin shell over a library module.

Every sub-command lives in its own module exposing ``add_arguments(parser)`` and ``main(args) -> int`` (and
optionally ``EPILOG``, shown at the end of its ``--help``). Every module of the table is imported to build the parser
(they import torch lazily, so ``rdmnet --help`` stays fast); one that is absent or fails to import is a broken
install: ``rdmnet`` then prints which command and why, and exits 3, instead of hiding the command.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import List, Optional

# name -> (module, one-line help). ``play`` needs rclpy, so it lives on the ROS side.
COMMANDS = {
    "demo": ("rdmnet_core.commands.demo", "run the out-of-the-box odometry demo on the shipped model"),
    "replay": ("rdmnet_core.commands.replay", "run odometry over a bag or KITTI folder and write a results folder"),
    "batch": ("rdmnet_core.commands.batch", "replay many logs (bags, KITTI folders) locally or on a Ray cluster"),
    "play": ("rdmnet_ros.play", "publish a bag's PointCloud2 (and /clock) into the ROS graph"),
    "simulate": ("rdmnet_core.commands.simulate", "simulate a LiDAR sequence with exact ground truth"),
    "train": ("rdmnet_core.commands.train", "train RDMNet on KITTI-layout or simulated sequences"),
    "export": ("rdmnet_core.commands.export", "turn a training snapshot into a deployable model file"),
    "calibrate": ("rdmnet_core.commands.calibrate", "fit the network's confidence on held-out pairs, store it"),
    "info": ("rdmnet_core.commands.info", "print a model file's architecture, provenance and calibration"),
    "evaluate": ("rdmnet_core.commands.evaluate", "trajectory and registration metrics against ground truth"),
    "benchmark": ("rdmnet_core.commands.benchmark", "latency / memory benchmarks of the network"),
    "compare": ("rdmnet_core.commands.compare", "benchmark against KISS-ICP on the same sequences; scaling sweeps"),
    "config": ("rdmnet_core.commands.config", "print the configuration defaults or a file's effective tree"),
    "report": ("rdmnet_core.commands.report", "regenerate the README / BENCHMARKS tables from docs/results/*.json"),
}


class CommandModuleError(ImportError):
    """A command listed in COMMANDS whose module is absent or cannot be imported: a broken install, never hidden."""


def _command_module(name: str, module: str):
    """The module of command ``name``; :class:`CommandModuleError` naming the command when it cannot be imported.
    Every command of the table ships with the package, so an absent one means a broken install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise CommandModuleError(f"rdmnet command {name!r}: its module {module} cannot be imported ({exc}); the "
                                 f"installation is incomplete, reinstall the package") from exc


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rdmnet",
        description="RDMNet LiDAR odometry: learned registration of ~10 m keyframe pairs, chained into odometry.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.set_defaults(_module=module)
        mod = _command_module(name, module)
        p.epilog = getattr(mod, "EPILOG", None)
        mod.add_arguments(p)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    try:
        parser = build_parser()
    except CommandModuleError as exc:
        print(f"rdmnet: {exc}", file=sys.stderr)
        return 3
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="[%(levelname)s] %(name)s: %(message)s",
    )
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from .provenance import set_command

    set_command(["rdmnet"] + list(sys.argv[1:] if argv is None else argv))  # what result files say produced them
    return int(importlib.import_module(args._module).main(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

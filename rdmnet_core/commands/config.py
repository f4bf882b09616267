"""``rdmnet config``: the configuration tree's defaults, or the effective tree of a file, as YAML.

    rdmnet config                               the engine defaults (= config/odometry.yaml)
    rdmnet config --node                        the node's ROS parameters file (= config/rdmnet_ros.yaml)
    rdmnet config --effective my.yaml           my.yaml validated and completed with the defaults
    rdmnet config --node --effective p.yaml     the same for a node params file (rdmnet_node: ros__parameters:)
    rdmnet config --write config                regenerate both shipped files in that folder
"""
from __future__ import annotations

import argparse
import logging
import sys
import warnings
from pathlib import Path

LOG = logging.getLogger("rdmnet.config")

EPILOG = """exit status:
  0    printed (or written)
  2    the file is missing, not YAML, or has an unknown key or a value of the wrong type (the message names it)"""

ENGINE_FILE = "odometry.yaml"
NODE_FILE = "rdmnet_ros.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--node", action="store_true", help="the ROS node's tree (its parameters) instead of the engine's")
    p.add_argument("--effective", metavar="CONFIG.yaml",
                   help="print this file's effective tree: its values, validated, and the defaults of the rest")
    p.add_argument("--write", metavar="DIR", help=f"write {ENGINE_FILE} and {NODE_FILE} (the defaults) into DIR")


def _node_section(data):
    """A ROS params file holds the tree under <node>: ros__parameters:; a plain tree is taken as it is."""
    if isinstance(data, dict) and len(data) == 1:
        (inner,) = data.values()
        if isinstance(inner, dict) and list(inner) == ["ros__parameters"]:
            return inner["ros__parameters"]
    return data


def main(args: argparse.Namespace) -> int:
    from ..config_io import load_yaml
    from ..settings import EngineSettings, NodeSettings, engine_yaml, node_yaml, settings_from_dict, to_yaml

    if args.write:
        folder = Path(args.write)
        if not folder.is_dir():
            print(f"rdmnet config: --write {folder}: not a folder", file=sys.stderr)
            return 2
        (folder / ENGINE_FILE).write_text(engine_yaml(), encoding="utf-8")
        (folder / NODE_FILE).write_text(node_yaml(), encoding="utf-8")
        LOG.info("wrote %s and %s", folder / ENGINE_FILE, folder / NODE_FILE)
        return 0
    if not args.effective:
        sys.stdout.write(node_yaml() if args.node else engine_yaml())
        return 0
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DeprecationWarning)
            data = load_yaml(args.effective)
            if args.node:
                tree = settings_from_dict(NodeSettings, _node_section(data), where=args.effective)
            else:
                tree = settings_from_dict(EngineSettings, data, where=args.effective)
    except (OSError, ValueError, TypeError) as exc:  # ConfigTypeError is both; yaml errors are ValueErrors
        print(f"rdmnet config: {exc}", file=sys.stderr)
        return 2
    for w in caught:
        print(f"rdmnet config: warning: {w.message}", file=sys.stderr)
    sys.stdout.write(node_yaml(tree) if args.node else to_yaml(tree))
    return 0

"""Where the package's own files live: YAML configs and the shipped default model.

Configs are ROS-style ``share/rdmnet_ros/config`` data files. They are found, in order, in the ament index (colcon
workspace / full ROS install), in ``<sys.prefix>/share/rdmnet_ros`` (pip install into a venv) and in the source
checkout (editable install, tests).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import List

PACKAGE = "rdmnet_ros"
_SOURCE_ROOT = Path(__file__).resolve().parents[1]


def share_dirs() -> List[Path]:
    dirs: List[Path] = []
    try:  # optional: only on a ROS install
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory(PACKAGE)))
    except Exception:  # noqa: BLE001 - not a ROS install, or package not in the index
        pass
    dirs.append(Path(sys.prefix) / "share" / PACKAGE)
    dirs.append(_SOURCE_ROOT)
    return dirs


def config_path(name: str) -> Path:
    """Absolute path of ``config/<name>``; raises FileNotFoundError listing the places searched."""
    if os.path.isabs(name) or os.path.exists(name):
        return Path(name)
    searched = []
    for d in share_dirs():
        p = d / "config" / name
        searched.append(str(p))
        if p.is_file():
            return p
    raise FileNotFoundError(f"config {name!r} not found; searched: {searched}")


def weights_dir() -> Path:
    """Folder of the shipped model weights (package data of rdmnet_core)."""
    return Path(__file__).resolve().parent / "weights"

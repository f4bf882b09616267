"""Scan sources: everything that yields :class:`~rdmnet_core.types.Scan` (bags, KITTI folders).

``open_source(path)`` picks the reader from what the path is; every source streams (bounded memory), records
undecodable scans in ``skipped`` and damaged storage in ``errors`` (see :mod:`rdmnet_core.sources.base`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from .base import GroundTruth, ScanSource, SkippedScan, SourceError
from .bag import DEFAULT_GT_TOPIC, BagSource, TopicSelectionError, read_odometry_topic, select_pointcloud_topic
from .kitti import KittiSource, is_kitti_folder
from .recordings import BagOpenError, RecordingReadError


def open_source(path, topic: Optional[str] = None, gt_topic: Optional[str] = None) -> ScanSource:
    """KittiSource for a folder with ``velodyne/``, BagSource for a rosbag2 directory, .db3, .mcap or .bag.

    ``topic`` / ``gt_topic`` apply to bags only (a KITTI folder has neither; passing one is an error).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such source: {path}")
    if path.is_dir() and is_kitti_folder(path):
        if topic or gt_topic:
            raise SourceError(f"{path} is a KITTI folder: --topic / --gt-topic do not apply")
        return KittiSource(path)
    return BagSource(path, topic=topic, gt_topic=gt_topic)


__all__ = ["open_source", "ScanSource", "SkippedScan", "GroundTruth", "SourceError", "BagSource", "KittiSource",
           "BagOpenError", "RecordingReadError", "TopicSelectionError", "read_odometry_topic",
           "select_pointcloud_topic", "DEFAULT_GT_TOPIC"]

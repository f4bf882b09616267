"""Scans from the PointCloud2 topic of a bag (rosbag2 sqlite3 / mcap, ROS 1), streamed one message at a time.

Stamps: the header stamp of each cloud (what a live node sees); a zero header stamp (some drivers) falls back to
the bag's log time so the trajectory keeps a usable time axis.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Dict, Iterator, List, Optional

import numpy as np

from ..geometry import from_quaternion_xyzw
from ..types import Scan
from .base import GroundTruth, ScanSource, SkippedScan, SourceError
from .recordings import POINTCLOUD2, BagOpenError, RecordingReadError, TopicInfo, open_recording

LOG = logging.getLogger(__name__)

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_WITH_COV_STAMPED)
# Ground truth is picked up without being asked for only under this name (what write_pointcloud_bag writes).
DEFAULT_GT_TOPIC = "/ground_truth"


class TopicSelectionError(SourceError):
    """No usable topic, or the choice is ambiguous; ``topics`` maps every topic of the bag to its type."""

    def __init__(self, message: str, topics: Dict[str, TopicInfo]) -> None:
        listing = "\n".join(
            f"  {name}  [{info.msgtype}, {info.count if info.count is not None else '?'} msgs]"
            for name, info in sorted(topics.items())) or "  (no topics)"
        super().__init__(f"{message}\ntopics in the bag:\n{listing}")
        self.topics: Dict[str, str] = {name: info.msgtype for name, info in topics.items()}


def select_pointcloud_topic(topics: Dict[str, TopicInfo], topic: Optional[str] = None) -> str:
    """The explicit ``topic`` (checked) or the single PointCloud2 topic; TopicSelectionError otherwise."""
    if topic is not None:
        if topic not in topics:
            raise TopicSelectionError(f"topic {topic!r} is not in the bag", topics)
        if topics[topic].msgtype != POINTCLOUD2:
            raise TopicSelectionError(f"topic {topic!r} has type {topics[topic].msgtype}, expected {POINTCLOUD2}",
                                      topics)
        return topic
    clouds = sorted(name for name, info in topics.items() if info.msgtype == POINTCLOUD2)
    if not clouds:
        raise TopicSelectionError(f"no {POINTCLOUD2} topic in the bag (raw packet topics must be decoded into "
                                  "point clouds by the driver first)", topics)
    if len(clouds) > 1:
        raise TopicSelectionError(f"{len(clouds)} {POINTCLOUD2} topics {clouds}: choose one with --topic",
                                  topics)
    return clouds[0]


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose_matrix(pose) -> np.ndarray:
    p, q = pose.position, pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    norm = np.linalg.norm(quat)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"invalid orientation quaternion {quat}")
    return from_quaternion_xyzw(quat / norm, np.array([p.x, p.y, p.z], dtype=np.float64))


def _until_data_ends(stream: Iterator, errors: List[str], what: str, strict: bool = False,
                     log: bool = False) -> Iterator:
    """The items of a Recording.messages stream until its data ends early (truncated or corrupt bag).

    The RecordingReadError is appended to ``errors`` (with the count read so far) and ends the stream; ``log``
    logs it at once, ``strict`` raises it after recording it.
    """
    count = 0
    try:
        for item in stream:
            yield item
            count += 1
    except RecordingReadError as exc:
        errors.append(f"{exc} (after {count} {what})")
        if log:
            LOG.error("%s", errors[-1])
        if strict:
            raise


class BagSource(ScanSource):
    """PointCloud2 scans of one topic of a bag.

    Construction opens the bag once to choose the topic (raises BagOpenError / TopicSelectionError) and, with
    ``gt_topic`` (or a ``/ground_truth`` pose topic present in the bag), loads the ground truth. Iteration reopens
    the bag and streams. Undecodable clouds go to ``skipped``; damaged storage ends the iteration after the
    readable scans with the reason in ``errors`` (``strict=True`` raises RecordingReadError there instead).
    """

    def __init__(self, path, topic: Optional[str] = None, gt_topic: Optional[str] = None, *,
                 strict: bool = False) -> None:
        self.path = Path(path)
        super().__init__(self.path.name)
        self.strict = strict
        with open_recording(self.path) as rec:
            self.kind = rec.kind
            self.topics: Dict[str, TopicInfo] = dict(rec.topics)
            self.topic = select_pointcloud_topic(rec.topics, topic)
            self.num_scans = rec.topics[self.topic].count
            self.warnings = list(rec.warnings) + list(rec.open_errors)
        if gt_topic is None and self.topics.get(DEFAULT_GT_TOPIC, None) is not None \
                and self.topics[DEFAULT_GT_TOPIC].msgtype in POSE_TYPES:
            gt_topic = DEFAULT_GT_TOPIC
        self.gt_topic = gt_topic
        if gt_topic is not None:
            if gt_topic not in self.topics or self.topics[gt_topic].msgtype not in POSE_TYPES:
                raise TopicSelectionError(f"ground-truth topic {gt_topic!r} is missing or not one of {POSE_TYPES}",
                                          self.topics)
            gt_errors: List[str] = []
            self.ground_truth = read_odometry_topic(self.path, gt_topic, errors=gt_errors)
            self.warnings.extend(gt_errors)
        LOG.info("%s: %s, topic %s (%s scans)%s", self.path, self.kind, self.topic,
                 self.num_scans if self.num_scans is not None else "?",
                 f", ground truth {gt_topic} ({len(self.ground_truth)} poses)" if self.ground_truth else "")

    def _skip(self, index: int, stamp_ns: int, reason: str) -> None:
        self.skipped.append(SkippedScan(index, stamp_ns, reason))
        LOG.warning("%s: skipping message %d of %s (stamp %d): %s", self.name, index, self.topic, stamp_ns, reason)

    def _iter_scans(self) -> Iterator[Scan]:
        from ..pointcloud2 import PointCloud2Error, decode_pointcloud2

        with open_recording(self.path) as rec:
            self.errors.extend(rec.open_errors)
            index = -1
            for index, (_, log_ns, raw) in enumerate(
                    _until_data_ends(rec.messages([self.topic]), self.errors, f"messages of {self.topic}",
                                     strict=self.strict, log=True)):
                try:
                    msg = rec.deserialize(raw, POINTCLOUD2)
                except Exception as exc:  # noqa: BLE001 - rosbags raises several types for bad payloads
                    self._skip(index, log_ns, f"cannot deserialize: {type(exc).__name__}: {exc}")
                    continue
                try:
                    scan = decode_pointcloud2(msg, index)
                except PointCloud2Error as exc:
                    header_ns = _stamp_ns(msg.header) if hasattr(msg, "header") else 0
                    self._skip(index, header_ns or log_ns, f"{type(exc).__name__}: {exc}")
                    continue
                if scan.stamp_ns == 0:
                    scan = dataclasses.replace(scan, stamp_ns=log_ns)
                yield scan
        if self.num_scans is not None and index + 1 != self.num_scans and not self.errors:
            note = f"{self.topic}: read {index + 1} messages, the index announced {self.num_scans}"
            if note not in self.warnings:
                self.warnings.append(note)
            LOG.warning(note)


def read_odometry_topic(bag_path, topic: str, *, errors: Optional[List[str]] = None) -> GroundTruth:
    """Poses of a nav_msgs/Odometry, geometry_msgs/PoseStamped or PoseWithCovarianceStamped topic.

    Returned relative to the first pose, sorted by stamp (header stamp; log time when it is zero); ``frame`` is
    the Odometry child frame (else the header frame). Unreadable messages and early data ends are reported in
    ``errors`` when a list is given; otherwise they raise RecordingReadError (ground truth must not be partial
    without anyone knowing).
    """
    problems: List[str] = []
    stamps: List[int] = []
    poses: List[np.ndarray] = []
    frame = ""
    with open_recording(bag_path) as rec:
        problems.extend(rec.open_errors)
        if topic not in rec.topics:
            raise TopicSelectionError(f"topic {topic!r} is not in the bag", rec.topics)
        msgtype = rec.topics[topic].msgtype
        if msgtype not in POSE_TYPES:
            raise TopicSelectionError(f"topic {topic!r} has type {msgtype}, expected one of {POSE_TYPES}",
                                      rec.topics)
        for index, (_, log_ns, raw) in enumerate(_until_data_ends(rec.messages([topic]), problems,
                                                                  f"poses of {topic}")):
            try:
                msg = rec.deserialize(raw, msgtype)
                pose = msg.pose.pose if msgtype in (ODOMETRY, POSE_WITH_COV_STAMPED) else msg.pose
                T = _pose_matrix(pose)
            except Exception as exc:  # noqa: BLE001
                problems.append(f"{topic}: pose message {index} unreadable: {type(exc).__name__}: {exc}")
                continue
            stamp = _stamp_ns(msg.header) or log_ns
            frame = frame or (getattr(msg, "child_frame_id", "") or msg.header.frame_id)
            stamps.append(stamp)
            poses.append(T)
    if problems:
        for p in problems:
            LOG.warning("%s", p)
        if errors is None:
            raise RecordingReadError("; ".join(problems))
        errors.extend(problems)
    if not poses:
        raise SourceError(f"{bag_path}: topic {topic} holds no readable pose")
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
    return GroundTruth.from_absolute(np.asarray(stamps, dtype=np.int64)[order], np.stack(poses)[order], frame or "unknown")


__all__ = ["BagSource", "BagOpenError", "TopicSelectionError", "read_odometry_topic", "select_pointcloud_topic",
           "DEFAULT_GT_TOPIC"]

"""Bag access for ``rdmnet play``: which PointCloud2 topic to play, and its messages as ROS 2 CDR bytes.

Messages are published as ROS 2 CDR bytes re-serialized from the recorded message (ROS 1 bags included), so every
field, stamp and frame id reaches the node exactly as recorded; the point data is never re-encoded.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional, Tuple

LOG = logging.getLogger("rdmnet.play")  # the player's logger: one name for every part of ``rdmnet play``
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


class PlayError(RuntimeError):
    """The bag cannot be played as asked (missing, unreadable, no or ambiguous PointCloud2 topic)."""


@dataclass
class RawMessage:
    topic: str
    log_ns: int  # receive time recorded in the bag
    data: bytes  # CDR serialization, ready for Publisher.publish(bytes)


# ----------------------------------------------------------------------------------------------- bag access
# Bags are opened with rdmnet_core's reader (rosbag2 sqlite3/mcap folders, bare .db3/.mcap, ROS 1 .bag, and
# recovery of recordings cut off mid-write), then re-serialized as ROS 2 CDR for the publisher.
def list_topics(path: Path) -> List[Tuple[str, str]]:
    """(topic, message type) pairs of a bag."""
    from rdmnet_core.sources.recordings import open_recording

    with open_recording(path) as rec:
        return sorted((t.name, t.msgtype) for t in rec.topics.values())


def iter_raw_messages(path: Path, topic: str, errors: Optional[List[str]] = None) -> Iterator[RawMessage]:
    """Stream the messages of ``topic`` in storage order as ROS 2 CDR bytes; memory stays bounded.

    A recording that ends early (truncated file) ends the stream after the last readable message; the reason is
    appended to ``errors`` and logged.
    """
    from rosbags.typesys import Stores, get_typestore

    from rdmnet_core.sources.recordings import RecordingReadError, open_recording

    store = get_typestore(Stores.ROS2_JAZZY)
    with open_recording(path) as rec:
        msgtype = rec.topics[topic].msgtype
        try:
            for name, log_ns, raw in rec.messages([topic]):
                msg = rec.deserialize(raw, msgtype)
                yield RawMessage(name, int(log_ns), bytes(store.serialize_cdr(msg, POINTCLOUD2)))
        except RecordingReadError as err:
            LOG.warning("%s", err)
            if errors is not None:
                errors.append(str(err))


def count_messages(path: Path, topic: str) -> Optional[int]:
    """Number of messages on ``topic`` when the bag's index says so (for the progress bar)."""
    from rdmnet_core.sources.recordings import open_recording

    with open_recording(path) as rec:
        info = rec.topics.get(topic)
        return None if info is None else info.count


def choose_topic(path: Path, topic: Optional[str]) -> str:
    """``topic`` if the bag has it as PointCloud2, else the bag's only PointCloud2 topic."""
    if not Path(path).exists():
        raise PlayError(f"bag not found: {path}")
    try:
        topics = list_topics(Path(path))
    except Exception as err:  # BagOpenError and friends: one typed error for the CLI
        raise PlayError(f"cannot read bag: {err}") from err
    clouds = [t for t, typ in topics if typ == POINTCLOUD2]
    if topic is not None:
        types = dict(topics)
        if topic not in types:
            raise PlayError(f"{path}: no topic {topic!r}; topics: {[t for t, _ in topics]}")
        if types[topic] != POINTCLOUD2:
            raise PlayError(f"{path}: topic {topic!r} is {types[topic]}, not {POINTCLOUD2}")
        return topic
    if len(clouds) != 1:
        raise PlayError(
            f"{path}: {'no' if not clouds else 'several'} PointCloud2 topics {clouds}; choose one with --topic"
        )
    return clouds[0]


"""Opening bag files: one small interface over rosbags' readers and two recovery readers for damaged files.

A :class:`Recording` lists its topics and streams raw messages of chosen topics one at a time, in the order they
are stored. Normal bags are read by ``rosbags.highlevel.AnyReader`` (rosbag2 directories with sqlite3 or mcap
storage, bare ``.db3`` / ``.mcap`` files, ROS 1 ``.bag``). rosbags refuses files it cannot index at open time, which
is exactly what a recorder killed mid-write leaves behind, so two recovery readers take over:

* mcap without a valid footer/summary: the file is read sequentially with the ``mcap`` package's StreamReader
  until the first incomplete record;
* sqlite3 whose header claims more pages than the file holds: SQLite is served the file through a read-only VFS
  that marks the header's page count stale (SQLite then trusts the file size), and rows are read in storage order
  until the first page that is missing.

Both recovery readers record why they were needed in ``open_errors``; the point where the data ends is raised as
:class:`RecordingReadError` from :meth:`Recording.messages`, after every readable message.
"""
from __future__ import annotations

import abc
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, Iterator, List, Optional, Tuple

from .base import SourceError

LOG = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


class BagOpenError(SourceError):
    """The path is not a readable bag (missing, unknown format, garbage, unrecoverable damage)."""


class RecordingReadError(SourceError):
    """Reading stopped before the end of the recording (truncated or corrupt data)."""


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str
    count: Optional[int]  # None when the storage does not say


def _typestore_for(ros1: bool):
    """Default type definitions for bags that carry none: ROS 1 Noetic for .bag, ROS 2 Jazzy otherwise."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)


def _store_with(definitions: Iterable[Tuple[str, str, str]]):
    """ROS 2 Jazzy typestore extended (or overridden) by definitions found in the file: (type, encoding, text)."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    types = dict(_typestore_for(False).fielddefs)
    for name, encoding, text in definitions:
        if not text:
            continue
        try:
            if encoding == "ros2idl":
                sep = "=" * 80 + "\n"
                parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
                for part in parts:
                    types.update(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
            else:
                types.update(get_types_from_msg(text, name))
        except Exception as exc:  # noqa: BLE001 - an unparsable custom definition must not hide the others
            LOG.warning("cannot parse the embedded definition of %s (%s); messages of it will be skipped", name, exc)
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


class Recording(abc.ABC):
    """An open bag. Use as a context manager; :meth:`messages` is a generator (bounded memory)."""

    kind: str = ""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.topics: Dict[str, TopicInfo] = {}
        self.open_errors: List[str] = []
        self.warnings: List[str] = []

    @abc.abstractmethod
    def messages(self, topics: Iterable[str]) -> Iterator[Tuple[str, int, object]]:
        """(topic, log time ns, raw payload) in storage order; raises RecordingReadError where data ends early."""

    @abc.abstractmethod
    def deserialize(self, raw: object, msgtype: str) -> object:
        """Message object (rosbags dataclass) from a raw payload; raises on undecodable data."""

    def close(self) -> None:
        pass

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _RosbagsRecording(Recording):
    def __init__(self, path: Path, storage_paths: List[Path]) -> None:
        super().__init__(path)
        from rosbags.highlevel import AnyReader

        ros1 = all(p.suffix == ".bag" for p in storage_paths)
        self.kind = "rosbag1" if ros1 else f"rosbag2 ({_storage_name(storage_paths)})"
        self._reader = AnyReader(storage_paths, default_typestore=_typestore_for(ros1))
        self._reader.open()
        try:
            for name, info in self._reader.topics.items():
                msgtype = info.msgtype or "<several types>"
                self.topics[name] = TopicInfo(name, msgtype, info.msgcount)
        except BaseException:
            self._reader.close()
            raise

    def messages(self, topics: Iterable[str]) -> Iterator[Tuple[str, int, object]]:
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        try:
            for conn, stamp, raw in self._reader.messages(connections=conns):
                yield conn.topic, int(stamp), (conn.msgtype, raw)
        except Exception as exc:  # noqa: BLE001 - any storage-level failure ends the stream, after what was read
            raise RecordingReadError(f"{self.path}: reading stopped: {type(exc).__name__}: {exc}") from exc

    def deserialize(self, raw: object, msgtype: str) -> object:
        conn_type, data = raw
        return self._reader.deserialize(data, conn_type)

    def close(self) -> None:
        if self._reader.stack is not None:
            self._reader.close()


def _storage_name(paths: List[Path]) -> str:
    if all(p.suffix == ".mcap" for p in paths):
        return "mcap"
    if all(p.suffix == ".db3" for p in paths):
        return "sqlite3"
    if paths and paths[0].is_dir():
        meta = paths[0] / "metadata.yaml"
        text = meta.read_text(errors="replace") if meta.exists() else ""
        for name in ("mcap", "sqlite3"):
            if f"storage_identifier: {name}" in text:
                return name
    return "directory"


class _CdrRecovery(Recording):
    """Base of the recovery readers: payloads are (message type, CDR bytes), decoded with the bag's own
    message definitions (``self._store``, built by the subclass)."""

    def deserialize(self, raw: object, msgtype: str) -> object:
        conn_type, data = raw
        return self._store.deserialize_cdr(data, conn_type)


class _McapRecovery(_CdrRecovery):
    """Sequential reader for mcap files without a usable footer/summary (recording interrupted)."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(path)
        self.kind = "rosbag2 (mcap, recovery)"
        self.open_errors.append(f"{path}: mcap has no valid footer/index ({reason}); read sequentially in recovery mode")
        schemas: Dict[int, object] = {}
        channels: Dict[int, object] = {}
        counts: Dict[int, int] = {}
        self._end_error: Optional[str] = None
        # One pre-pass learns topics, types and message counts and finds where the data ends.
        try:
            for record in self._records():
                kind = type(record).__name__
                if kind == "Schema":
                    schemas[record.id] = record
                elif kind == "Channel":
                    channels[record.id] = record
                elif kind == "Message":
                    counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
        except Exception as exc:  # noqa: BLE001 - the end of the readable data
            self._end_error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        if not channels:
            raise BagOpenError(f"{path}: not a readable mcap file ({reason}; no channel could be recovered"
                               f"{': ' + self._end_error if self._end_error else ''})")
        self._channels = {cid: (ch.topic, schemas[ch.schema_id].name if ch.schema_id in schemas else "")
                          for cid, ch in channels.items()}
        per_topic: Dict[str, List[int]] = {}
        for cid, (topic, msgtype) in self._channels.items():
            per_topic.setdefault(topic, []).append(cid)
        for topic, cids in per_topic.items():
            types = {self._channels[c][1] for c in cids}
            self.topics[topic] = TopicInfo(topic, types.pop() if len(types) == 1 else "<several types>",
                                           sum(counts.get(c, 0) for c in cids))
        self._store = _store_with((s.name, s.encoding, s.data.decode("utf-8", "replace")) for s in schemas.values())

    def _records(self):
        from mcap.stream_reader import StreamReader

        with open(self.path, "rb") as fh:
            # A size limit turns a garbage length field into an error instead of a giant allocation.
            yield from StreamReader(fh, validate_crcs=True, record_size_limit=1 << 31).records

    def messages(self, topics: Iterable[str]) -> Iterator[Tuple[str, int, object]]:
        wanted = set(topics)
        try:
            for record in self._records():
                if type(record).__name__ == "Message":
                    topic, msgtype = self._channels.get(record.channel_id, ("", ""))
                    if topic in wanted:
                        yield topic, int(record.log_time), (msgtype, record.data)
        except Exception as exc:  # noqa: BLE001
            raise RecordingReadError(f"{self.path}: mcap data ends early (truncated or corrupt): "
                                     f"{type(exc).__name__}: {exc}") from exc


_VFS_LOCK = threading.Lock()
_VFS_NAME = "rdmnet-stale-pagecount"
_VFS = None


def _stale_pagecount_vfs() -> str:
    """Register (once) a read-only SQLite VFS that invalidates the header's page count (bytes 92-95).

    SQLite trusts the in-header database size only while the 'version-valid-for' number equals the change
    counter; a mismatch makes it use the file size instead, which is what a truncated file needs.
    """
    global _VFS
    import apsw

    class _File(apsw.VFSFile):
        def xRead(self, amount, offset):  # noqa: N802 - apsw API
            data = super().xRead(amount, offset)
            if offset <= 92 < offset + len(data):
                patched = bytearray(data)
                patched[92 - offset: 96 - offset] = b"\xff\xff\xff\xff"
                data = bytes(patched)
            return data

    class _Vfs(apsw.VFS):
        def __init__(self) -> None:
            super().__init__(_VFS_NAME, "")

        def xOpen(self, name, flags):  # noqa: N802 - apsw API
            return _File("", name, flags)

    with _VFS_LOCK:
        if _VFS is None:
            _VFS = _Vfs()
    return _VFS_NAME


class _Sqlite3Recovery(_CdrRecovery):
    """Row-order reader for sqlite3 bags whose tail is missing."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(path)
        try:
            import apsw  # a dependency of rosbags >= 0.11; the stdlib sqlite3 module cannot host a VFS
        except ImportError as exc:
            raise BagOpenError(f"{path}: sqlite3 bag is damaged ({reason}); recovery needs the apsw package") from exc

        self.kind = "rosbag2 (sqlite3, recovery)"
        self.open_errors.append(f"{path}: sqlite3 bag is damaged ({reason}); read in storage order in recovery mode")
        try:
            self._db = apsw.Connection(f"file:{path}?immutable=1", vfs=_stale_pagecount_vfs(),
                                       flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
            rows = list(self._db.execute("SELECT id, name, type FROM topics"))
        except Exception as exc:  # noqa: BLE001
            raise BagOpenError(f"{path}: not a readable rosbag2 sqlite3 file ({reason}; recovery failed: {exc})") from exc
        self._topic_of = {int(tid): (name, msgtype) for tid, name, msgtype in rows}
        counts: Dict[int, int] = {}
        try:  # cheap pass: topic ids only (no blobs), stops where the pages end
            for (tid,) in self._db.execute("SELECT topic_id FROM messages ORDER BY id"):
                counts[tid] = counts.get(tid, 0) + 1
        except Exception:  # noqa: BLE001 - the end of the readable data, reported by messages()
            pass
        for tid, (name, msgtype) in self._topic_of.items():
            self.topics[name] = TopicInfo(name, msgtype, counts.get(tid, 0))
        try:
            defs = [(t, e, d) for t, e, d in self._db.execute(
                "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")]
        except Exception:  # noqa: BLE001 - older schema without definitions table
            defs = []
        self._store = _store_with(defs)

    def messages(self, topics: Iterable[str]) -> Iterator[Tuple[str, int, object]]:
        ids = [tid for tid, (name, _) in self._topic_of.items() if name in set(topics)]
        if not ids:
            return
        query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({','.join('?' * len(ids))}) ORDER BY id"
        try:
            for tid, stamp, data in self._db.execute(query, ids):
                name, msgtype = self._topic_of[tid]
                yield name, int(stamp), (msgtype, data)
        except Exception as exc:  # noqa: BLE001
            raise RecordingReadError(f"{self.path}: sqlite3 data ends early (truncated or corrupt): "
                                     f"{type(exc).__name__}: {exc}") from exc

    def close(self) -> None:
        self._db.close()


def _storage_files(directory: Path) -> List[Path]:
    return sorted(p for p in directory.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())


def open_recording(path) -> Recording:
    """Open a bag for reading: rosbag2 directory, ``.db3``, ``.mcap`` or ROS 1 ``.bag``.

    Raises BagOpenError (FileNotFoundError for a missing path) with the reason when nothing can be read.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag not found: {path}")
    if path.name == "metadata.yaml":  # a common way to point at a rosbag2 directory
        path = path.parent
    if path.is_dir():
        files = _storage_files(path)
        if (path / "metadata.yaml").exists():
            try:
                return _RosbagsRecording(path, [path])
            except Exception as exc:  # noqa: BLE001 - metadata unusable; the storage files may still be fine
                if not files:
                    raise BagOpenError(f"{path}: cannot open rosbag2 directory: {exc}") from exc
                note = f"{path}: rosbag2 directory did not open ({exc}); reading its storage file(s) directly"
        elif files:
            note = f"{path} has no metadata.yaml; reading the storage file(s) directly"
        else:
            raise BagOpenError(f"{path}: neither a rosbag2 directory (no metadata.yaml, no .db3/.mcap) "
                               "nor a KITTI folder (no velodyne/)")
        if len({f.suffix for f in files}) > 1:
            raise BagOpenError(f"{path}: mixes storage formats {sorted({f.suffix for f in files})}")
        LOG.warning(note)
        if len(files) == 1:
            rec = open_recording(files[0])
        else:
            rec = _open_files(files)
        rec.warnings.insert(0, note)
        return rec
    if path.suffix not in (".mcap", ".db3", ".bag"):
        raise BagOpenError(f"{path}: unknown bag format {path.suffix!r} (expected a rosbag2 directory, .db3, .mcap "
                           "or .bag)")
    try:
        return _open_files([path])
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types; the recovery readers decide
        reason = f"{type(exc).__name__}: {exc}"
        if path.suffix == ".mcap":
            return _McapRecovery(path, reason)
        if path.suffix == ".db3" and "malformed" in str(exc):
            return _Sqlite3Recovery(path, reason)
        if path.suffix == ".bag":
            with open(path, "rb") as fh:
                if fh.read(13) != b"#ROSBAG V2.0\n":
                    raise BagOpenError(f"{path}: not a ROS 1 bag (no '#ROSBAG V2.0' header)") from exc
            raise BagOpenError(f"{path}: cannot open ROS 1 bag ({reason}); if the recording was interrupted, "
                               "`rosbag reindex` it first") from exc
        raise BagOpenError(f"{path}: cannot open bag ({reason})") from exc


def _open_files(files: List[Path]) -> Recording:
    return _RosbagsRecording(files[0] if len(files) == 1 else files[0].parent, files)

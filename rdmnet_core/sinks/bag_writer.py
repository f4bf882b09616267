"""Writing rosbag2 recordings (mcap by default) of odometry results and point clouds, without ROS installed.

Messages are built as rosbags dataclasses of the ROS 2 Jazzy typestore and serialised to CDR, with the message
definitions embedded, so ``ros2 bag play``, Foxglove and the ``mcap`` tools read the output as any other bag.
The log time of every message is its header stamp: replaying the bag reproduces the timing of the input scans.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Iterable, Optional, Tuple

import numpy as np

from ..geometry import quaternion_xyzw
from ..types import OdometryEstimate, Scan

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
STORAGES = ("mcap", "sqlite3")


class OdometryBagWriter:
    """rosbag2 writer for Odometry, PoseStamped, PointCloud2 and ground-truth Odometry messages.

    ``path`` is the bag directory to create (it must not exist). Topics are added on first use. Use as a context
    manager; on an exception the bag is still closed so everything written so far stays readable.
    """

    def __init__(self, path, storage: str = "mcap") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"output bag {self.path} exists already; choose a new path")
        self.storage = storage
        self._store = get_typestore(Stores.ROS2_JAZZY)
        self._types = self._store.types
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        self._connections: Dict[Tuple[str, str], object] = {}
        self.counts: Dict[str, int] = {}
        self._open = False

    # -- lifecycle ---------------------------------------------------------------------------------------------
    def open(self) -> "OdometryBagWriter":
        if not self._open:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer.open()
            self._open = True
        return self

    def close(self) -> None:
        if self._open:
            self._writer.close()
            self._open = False

    def __enter__(self) -> "OdometryBagWriter":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- message builders --------------------------------------------------------------------------------------
    def _time(self, stamp_ns: int):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self._types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)

    def _header(self, stamp_ns: int, frame_id: str):
        return self._types["std_msgs/msg/Header"](stamp=self._time(stamp_ns), frame_id=frame_id)

    def _pose(self, T: np.ndarray):
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"pose must be a finite 4x4 matrix, got shape {T.shape}")
        t = self._types
        q = quaternion_xyzw(T[:3, :3])
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        )

    def _vector3(self, v) -> object:
        return self._types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def _odometry(self, stamp_ns, pose, twist, pose_cov, twist_cov, frame_id, child_frame_id):
        t = self._types
        twist = np.zeros(6) if twist is None else np.asarray(twist, dtype=np.float64).reshape(6)
        return t[ODOMETRY](
            header=self._header(stamp_ns, frame_id),
            child_frame_id=child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=self._pose(pose), covariance=np.asarray(pose_cov, dtype=np.float64).reshape(36).copy()),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=self._vector3(twist[:3]), angular=self._vector3(twist[3:])),
                covariance=np.asarray(twist_cov, dtype=np.float64).reshape(36).copy()),
        )

    def _write(self, topic: str, msgtype: str, stamp_ns: int, msg) -> None:
        if not self._open:
            self.open()
        key = (topic, msgtype)
        conn = self._connections.get(key)
        if conn is None:
            if any(t == topic for t, _ in self._connections):
                raise ValueError(f"topic {topic} already carries another message type")
            conn = self._writer.add_connection(topic, msgtype, typestore=self._store)
            self._connections[key] = conn
        self._writer.write(conn, int(stamp_ns), self._store.serialize_cdr(msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    # -- public writers ----------------------------------------------------------------------------------------
    def write_odometry(self, topic: str, est: OdometryEstimate, odom_frame: str = "odom",
                       base_frame: str = "base_link") -> None:
        """nav_msgs/Odometry of one estimate (pose T_odom_base, twist in the base frame, 6x6 covariances)."""
        self._write(topic, ODOMETRY, est.stamp_ns, self._odometry(
            est.stamp_ns, est.pose, est.twist, est.pose_covariance, est.twist_covariance, odom_frame, base_frame))

    def write_pose_stamped(self, topic: str, stamp_ns: int, pose: np.ndarray, frame_id: str) -> None:
        msg = self._types[POSE_STAMPED](header=self._header(stamp_ns, frame_id), pose=self._pose(pose))
        self._write(topic, POSE_STAMPED, stamp_ns, msg)

    def write_pointcloud(self, topic: str, scan: Scan, *, with_intensity: bool = True, with_time: bool = True) -> None:
        """sensor_msgs/PointCloud2 of a scan (layout from :func:`rdmnet_core.pointcloud2.encode_pointcloud2`)."""
        from ..pointcloud2 import encode_pointcloud2

        body = encode_pointcloud2(scan, with_intensity=with_intensity, with_time=with_time)
        t = self._types
        msg = t[POINTCLOUD2](
            header=self._header(scan.stamp_ns, scan.frame_id),
            height=int(body.height), width=int(body.width),
            fields=[t["sensor_msgs/msg/PointField"](name=f.name, offset=int(f.offset), datatype=int(f.datatype),
                                                    count=int(f.count)) for f in body.fields],
            is_bigendian=bool(body.is_bigendian), point_step=int(body.point_step), row_step=int(body.row_step),
            data=np.frombuffer(body.data, dtype=np.uint8), is_dense=bool(body.is_dense),
        )
        self._write(topic, POINTCLOUD2, scan.stamp_ns, msg)

    def write_ground_truth(self, topic: str, stamp_ns: int, pose: np.ndarray, frame_id: str,
                           child_frame_id: str) -> None:
        """Reference pose as nav_msgs/Odometry (zero twist, zero covariance: exact by definition)."""
        self._write(topic, ODOMETRY, stamp_ns, self._odometry(
            stamp_ns, pose, None, np.zeros((6, 6)), np.zeros((6, 6)), frame_id, child_frame_id))


class BagOdometrySink:
    """Pipeline sink (``write(estimate)`` / ``close()``) writing Odometry (and optionally PoseStamped) to a bag."""

    def __init__(self, path, odom_topic: str = "/rdmnet/odometry", pose_topic: Optional[str] = None,
                 odom_frame: str = "odom", base_frame: str = "base_link", storage: str = "mcap") -> None:
        self.writer = OdometryBagWriter(path, storage=storage).open()
        self.odom_topic, self.pose_topic = odom_topic, pose_topic
        self.odom_frame, self.base_frame = odom_frame, base_frame

    def write(self, estimate: OdometryEstimate) -> None:
        self.writer.write_odometry(self.odom_topic, estimate, self.odom_frame, self.base_frame)
        if self.pose_topic:
            self.writer.write_pose_stamped(self.pose_topic, estimate.stamp_ns, estimate.pose, self.odom_frame)

    def close(self) -> None:
        self.writer.close()


def write_pointcloud_bag(path, scans: Iterable[Scan], topic: str = "/points", storage: str = "mcap",
                         gt=None, *, gt_topic: str = "/ground_truth", gt_frame: str = "world") -> Path:
    """Bag of PointCloud2 messages from scans (any iterable, consumed lazily), for tests, the simulator and demos.

    ``storage``: "mcap" or "sqlite3" (rosbag2 directory at ``path``), or "ros1" (a ROS 1 ``.bag`` file at
    ``path``; clouds only).

    ``gt``: optional ground truth written as nav_msgs/Odometry on ``gt_topic`` (``/ground_truth`` is picked up by
    BagSource automatically): a GroundTruth, or a (stamps_ns, poses) pair, with one pose per stamp; the child frame
    is the first scan's frame id. Returns the bag directory.
    """
    if gt is not None:  # checked before anything is written
        stamps, poses = (gt.stamps_ns, gt.poses) if hasattr(gt, "poses") else gt
        stamps = np.asarray(stamps, dtype=np.int64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(stamps) != len(poses):
            raise ValueError(f"ground truth: {len(stamps)} stamps for {len(poses)} poses")
    if storage == "ros1":
        if gt is not None:
            raise ValueError("ground truth is written to rosbag2 outputs only (storage 'mcap' or 'sqlite3')")
        return _write_ros1_pointcloud_bag(Path(path), scans, topic)
    with OdometryBagWriter(path, storage=storage) as writer:
        child = ""
        for scan in scans:
            child = child or scan.frame_id
            writer.write_pointcloud(topic, scan)
        if gt is not None:
            for s, T in zip(stamps, poses):
                writer.write_ground_truth(gt_topic, int(s), T, gt_frame, child or "lidar")
    return Path(path)


def _write_ros1_pointcloud_bag(path: Path, scans: Iterable[Scan], topic: str) -> Path:
    """ROS 1 bag of PointCloud2 (Noetic definitions), the format of most public LiDAR datasets."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from ..pointcloud2 import encode_pointcloud2

    if path.suffix != ".bag":
        raise ValueError(f"a ROS 1 bag path must end in .bag, got {path}")
    if path.exists():
        raise FileExistsError(f"output bag {path} exists already; choose a new path")
    store = get_typestore(Stores.ROS1_NOETIC)
    t = store.types
    msgtype = "sensor_msgs/msg/PointCloud2"
    with Writer(path) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        for seq, scan in enumerate(scans):
            body = encode_pointcloud2(scan)
            sec, nsec = divmod(int(scan.stamp_ns), 1_000_000_000)
            msg = t[msgtype](
                header=t["std_msgs/msg/Header"](seq=seq, stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                                frame_id=scan.frame_id),
                height=int(body.height), width=int(body.width),
                fields=[t["sensor_msgs/msg/PointField"](name=f.name, offset=int(f.offset), datatype=int(f.datatype),
                                                        count=int(f.count)) for f in body.fields],
                is_bigendian=bool(body.is_bigendian), point_step=int(body.point_step), row_step=int(body.row_step),
                data=np.frombuffer(body.data, dtype=np.uint8), is_dense=bool(body.is_dense),
            )
            writer.write(conn, int(scan.stamp_ns), store.serialize_ros1(msg, msgtype))
    return path

"""rclpy message <-> rdmnet_core types. Only imported where ROS 2 Python messages exist.

The PointCloud2 layout logic lives in :mod:`rdmnet_core.pointcloud2` (ROS-free, shared with the bag sources);
this module only moves values between rclpy message objects and numpy.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from rdmnet_core.geometry import from_quaternion_xyzw, quaternion_xyzw
from rdmnet_core.pointcloud2 import decode_pointcloud2, decode_pointcloud2_stats, encode_pointcloud2
from rdmnet_core.types import OdometryEstimate, Scan

_NS = 1_000_000_000
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (exact)."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time (nanosec in [0, 1e9), as ROS normalises it)."""
    sec, nanosec = divmod(int(ns), _NS)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(f"stamp {ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return Time(sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def pointcloud2_to_scan(msg: PointCloud2, index: int = -1) -> Scan:
    """Decode any driver layout; NaN/Inf points removed (see rdmnet_core.pointcloud2)."""
    return decode_pointcloud2(msg, index)


def pointcloud2_to_scan_stats(msg: PointCloud2, index: int = -1):
    """(Scan, DecodeStats): as :func:`pointcloud2_to_scan`, plus raw and non-finite point counts."""
    return decode_pointcloud2_stats(msg, index)


def scan_to_pointcloud2(scan: Scan, *, with_intensity: bool = True, with_time: bool = True) -> PointCloud2:
    """Packed little-endian x, y, z float32 [, intensity] [, t seconds float32] [, ring uint16]; stamp = scan stamp."""
    body = encode_pointcloud2(scan, with_intensity=with_intensity, with_time=with_time)
    msg = PointCloud2()
    msg.header = make_header(scan.stamp_ns, scan.frame_id)
    msg.height = body.height
    msg.width = body.width
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in body.fields]
    msg.is_bigendian = body.is_bigendian
    msg.point_step = body.point_step
    msg.row_step = body.row_step
    msg.data = body.data  # bytes: rclpy copies it into its array.array('B') in one go
    msg.is_dense = body.is_dense
    return msg


def pose_to_msg(T: np.ndarray) -> Pose:
    """4x4 rigid transform -> geometry_msgs/Pose (quaternion x, y, z, w with w >= 0)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose must be 4x4, got shape {T.shape}")
    q = quaternion_xyzw(T[:3, :3])
    x, y, z = (float(v) for v in T[:3, 3])
    return Pose(
        position=Point(x=x, y=y, z=z),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def msg_to_pose(msg: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4 float64 (the quaternion is normalised; a zero quaternion is an error)."""
    q = np.array([msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"Pose orientation {q.tolist()} is not a valid quaternion")
    return from_quaternion_xyzw(q / norm, np.array([msg.position.x, msg.position.y, msg.position.z]))


def pose_stamped_msg(stamp_ns: int, T: np.ndarray, frame_id: str) -> PoseStamped:
    return PoseStamped(header=make_header(stamp_ns, frame_id), pose=pose_to_msg(T))


def _covariance36(cov: np.ndarray, what: str) -> np.ndarray:
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (6, 6):
        raise ValueError(f"{what} covariance must be 6x6, got shape {cov.shape}")
    return np.ascontiguousarray(cov).reshape(36)  # row-major, (x, y, z, rot_x, rot_y, rot_z) as in ROS


def odometry_to_msg(est: OdometryEstimate, odom_frame: str, base_frame: str) -> Odometry:
    """nav_msgs/Odometry: pose of ``base_frame`` in ``odom_frame`` at the scan stamp; twist in ``base_frame``."""
    msg = Odometry()
    msg.header = make_header(est.stamp_ns, odom_frame)
    msg.child_frame_id = base_frame
    msg.pose.pose = pose_to_msg(est.pose)
    msg.pose.covariance = _covariance36(est.pose_covariance, "pose")
    twist = np.asarray(est.twist, dtype=np.float64).reshape(6)
    msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = (float(v) for v in twist[:3])
    msg.twist.twist.angular.x, msg.twist.twist.angular.y, msg.twist.twist.angular.z = (float(v) for v in twist[3:])
    msg.twist.covariance = _covariance36(est.twist_covariance, "twist")
    return msg


__all__ = [
    "stamp_to_ns", "ns_to_stamp", "make_header", "pointcloud2_to_scan", "pointcloud2_to_scan_stats",
    "scan_to_pointcloud2", "pose_to_msg", "msg_to_pose", "pose_stamped_msg", "odometry_to_msg",
]

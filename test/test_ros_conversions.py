"""rdmnet_ros.conversions with real rclpy message objects (no DDS needed), on real scans."""
import numpy as np
import pytest

from conftest import require_module

require_module("rclpy")  # the '.[ros]' install provides it: missing in CI is a failure, not a skip

from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import Pose  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from rdmnet_core.geometry import exp_se3_vector  # noqa: E402
from rdmnet_core.pointcloud2 import FLOAT32, UINT16, UINT32, LayoutError  # noqa: E402
from rdmnet_core.types import EstimateStatus, OdometryEstimate, Scan  # noqa: E402
from rdmnet_ros import conversions as conv  # noqa: E402

STAMP_NS = 1_317_000_000_987_654_321


@pytest.fixture(scope="module")
def kitti_scan(kitti09):
    raw = np.fromfile(kitti09 / "velodyne" / "000011.bin", dtype=np.float32).reshape(-1, 4)
    azimuth = np.arctan2(raw[:, 1], raw[:, 0])
    t = (np.pi - azimuth) / (2 * np.pi) * 0.1
    ring = np.arange(len(raw)) % 64
    return Scan(STAMP_NS, raw[:, :3], intensity=raw[:, 3], time=t, ring=ring, frame_id="velodyne", index=11)


def test_scan_pointcloud2_round_trip_through_cdr(kitti_scan):
    """Scan -> rclpy PointCloud2 -> CDR bytes (what DDS and rosbag2 carry) -> PointCloud2 -> Scan."""
    msg = conv.scan_to_pointcloud2(kitti_scan)
    assert isinstance(msg, PointCloud2)
    assert conv.stamp_to_ns(msg.header.stamp) == STAMP_NS and msg.header.frame_id == "velodyne"
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "time", "ring"]
    assert msg.point_step * msg.width == msg.row_step == len(msg.data)
    back_msg = deserialize_message(serialize_message(msg), PointCloud2)
    scan, stats = conv.pointcloud2_to_scan_stats(back_msg, index=11)
    assert (stats.num_raw, stats.num_nonfinite) == (len(kitti_scan), 0)
    np.testing.assert_array_equal(scan.points, kitti_scan.points)
    np.testing.assert_array_equal(scan.intensity, kitti_scan.intensity)
    np.testing.assert_array_equal(scan.ring, kitti_scan.ring)
    np.testing.assert_array_equal(scan.time, kitti_scan.time.astype(np.float32))  # float32 on the wire
    assert (scan.stamp_ns, scan.frame_id, scan.index) == (STAMP_NS, "velodyne", 11)


def test_pointcloud2_from_an_ouster_style_message(kitti_scan):
    """An rclpy message in the Ouster layout (padding, uint32 ns times, organized 16 x N) decodes to the scan."""
    n = (len(kitti_scan) // 16) * 16
    rec = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"],
                    "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
                    "offsets": [0, 4, 8, 16, 20, 26], "itemsize": 48})
    arr = np.zeros(n, rec)
    for i, c in enumerate("xyz"):
        arr[c] = kitti_scan.points[:n, i]
    arr["intensity"] = kitti_scan.intensity[:n]
    t_ns = np.round(kitti_scan.time[:n] * 1e9).astype(np.uint32)
    arr["t"] = t_ns
    arr["ring"] = kitti_scan.ring[:n]
    msg = PointCloud2()
    msg.header.stamp = conv.ns_to_stamp(STAMP_NS)
    msg.header.frame_id = "os_sensor"
    msg.height, msg.width = 16, n // 16
    msg.fields = [PointField(name=nm, offset=off, datatype=dt, count=1) for nm, off, dt in
                  [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 16, FLOAT32),
                   ("t", 20, UINT32), ("ring", 26, UINT16)]]
    msg.point_step, msg.row_step = 48, 48 * (n // 16)
    msg.data = arr.tobytes()
    scan = conv.pointcloud2_to_scan(msg)
    np.testing.assert_array_equal(scan.points, kitti_scan.points[:n])
    np.testing.assert_array_equal(scan.time, t_ns * 1e-9)
    assert scan.frame_id == "os_sensor"
    msg.row_step -= 1
    with pytest.raises(LayoutError):
        conv.pointcloud2_to_scan(msg)


def test_empty_scan_message():
    msg = conv.scan_to_pointcloud2(Scan(5, np.zeros((0, 3))))
    assert (msg.width, msg.height, len(msg.data)) == (0, 1, 0)
    assert len(conv.pointcloud2_to_scan(msg)) == 0


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, STAMP_NS, -1, -1_500_000_000])
def test_stamp_round_trip(ns):
    stamp = conv.ns_to_stamp(ns)
    assert isinstance(stamp, Time) and 0 <= stamp.nanosec < 1_000_000_000
    assert conv.stamp_to_ns(stamp) == ns


def test_stamp_out_of_range():
    with pytest.raises(ValueError, match="int32"):
        conv.ns_to_stamp(2**31 * 1_000_000_000)


def _poses():
    rng = np.random.default_rng(3)
    poses = [np.eye(4), exp_se3_vector(np.array([1.0, -2.0, 0.5, 0.0, 0.0, np.pi]))]  # 180 deg yaw: w = 0 edge
    poses += [exp_se3_vector(np.concatenate([rng.normal(0, 50, 3), rng.normal(0, 1.5, 3)])) for _ in range(20)]
    return poses


def test_pose_round_trip():
    for T in _poses():
        msg = conv.pose_to_msg(T)
        assert isinstance(msg, Pose) and msg.orientation.w >= 0
        q = [msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w]
        assert abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(conv.msg_to_pose(msg), T, atol=1e-12)
    with pytest.raises(ValueError, match="4x4"):
        conv.pose_to_msg(np.eye(3))
    with pytest.raises(ValueError, match="quaternion"):
        bad = Pose()
        bad.orientation.w = 0.0  # ROS 2 defaults to the identity (w = 1): make it the all-zero quaternion
        conv.msg_to_pose(bad)


def test_odometry_message():
    T = _poses()[5]
    pose_cov = np.arange(36, dtype=np.float64).reshape(6, 6)  # asymmetric on purpose: checks row-major order
    twist_cov = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    est = OdometryEstimate(stamp_ns=STAMP_NS, pose=T, twist=np.array([10.0, 0.1, 0.0, 0.0, 0.0, 0.2]),
                           pose_covariance=pose_cov, twist_covariance=twist_cov, status=EstimateStatus.OK)
    msg = conv.odometry_to_msg(est, "odom", "base_link")
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    assert conv.stamp_to_ns(msg.header.stamp) == STAMP_NS
    np.testing.assert_allclose(conv.msg_to_pose(msg.pose.pose), T, atol=1e-12)
    assert msg.pose.covariance[1] == pose_cov[0, 1] and msg.pose.covariance[6] == pose_cov[1, 0]
    np.testing.assert_array_equal(np.asarray(msg.pose.covariance).reshape(6, 6), pose_cov)
    np.testing.assert_array_equal(np.asarray(msg.twist.covariance).reshape(6, 6), twist_cov)
    tw = msg.twist.twist
    assert [tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z] == [
        10.0, 0.1, 0.0, 0.0, 0.0, 0.2]
    serialize_message(msg)  # a valid message for the wire
    est.pose_covariance = np.eye(3)
    with pytest.raises(ValueError, match="pose covariance must be 6x6"):
        conv.odometry_to_msg(est, "odom", "base_link")


def test_pose_stamped():
    T = _poses()[7]
    msg = conv.pose_stamped_msg(STAMP_NS, T, "map")
    assert msg.header.frame_id == "map" and conv.stamp_to_ns(msg.header.stamp) == STAMP_NS
    np.testing.assert_allclose(conv.msg_to_pose(msg.pose), T, atol=1e-12)

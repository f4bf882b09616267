"""Pose files (KITTI, TUM) and rosbag2 output: formats, round trips, readability by the mcap reference reader."""
import numpy as np
import pytest

from rdmnet_core.geometry import exp_se3_vector, inverse
from rdmnet_core.sinks import (BagOdometrySink, KittiPoseSink, OdometryBagWriter, TumPoseSink, read_kitti_poses,
                               read_tum_poses, write_kitti_poses, write_pointcloud_bag, write_tum_poses)
from rdmnet_core.sinks.pose_files import format_stamp, parse_kitti_pose_table, parse_stamp
from rdmnet_core.sources import open_source, read_odometry_topic
from rdmnet_core.types import EstimateStatus, OdometryEstimate, Scan

T0 = 1_713_492_677_464_078_412  # a real bag's start time (vlp32), ns


def poses(n=7, seed=0):
    rng = np.random.default_rng(seed)
    out = [np.eye(4)]
    for _ in range(n - 1):  # include a rotation past 180 deg of accumulated yaw: quaternion sign flips
        out.append(out[-1] @ exp_se3_vector(np.r_[rng.normal(size=3), rng.normal(scale=0.8, size=3)]))
    return np.stack(out)


def test_kitti_roundtrip_and_layout(tmp_path):
    P = poses()
    path = write_kitti_poses(tmp_path / "est.txt", P)
    table = np.loadtxt(path)  # what evo / the KITTI devkit do
    assert table.shape == (7, 12)
    np.testing.assert_allclose(table.reshape(-1, 3, 4), P[:, :3, :4], atol=1e-8)
    np.testing.assert_allclose(read_kitti_poses(path), P, atol=1e-8)


def test_kitti_13_column_files(tmp_path, shared_data):
    times, P = parse_kitti_pose_table(shared_data / "kitti_odometry_gt_poses" / "09.txt")
    assert P.shape == (1591, 4, 4) and times.shape == (1591,)
    assert times[10] == pytest.approx(1.036104)
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-6)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="expected 12"):
        read_kitti_poses(tmp_path / "bad.txt")


def test_tum_roundtrip_keeps_nanoseconds(tmp_path):
    P = poses()
    stamps = T0 + np.arange(7, dtype=np.int64) * 100_000_001  # odd ns: a float64 second count would lose them
    path = write_tum_poses(tmp_path / "est.tum", stamps, P)
    first = path.read_text().splitlines()[0].split()
    assert len(first) == 8 and first[0] == "1713492677.464078412"
    table = np.loadtxt(path)  # evo reads TUM as 8 float columns
    assert table.shape == (7, 8)
    np.testing.assert_allclose(np.linalg.norm(table[:, 4:], axis=1), 1.0, atol=1e-8)
    assert (table[:, 7] >= 0).all()  # w >= 0 convention
    got_stamps, got = read_tum_poses(path)
    np.testing.assert_array_equal(got_stamps, stamps)
    np.testing.assert_allclose(got, P, atol=1e-7)


def test_stamp_text_conversion():
    for ns in (0, 1, 999_999_999, 1_000_000_000, T0, -1_500_000_000):
        assert parse_stamp(format_stamp(ns)) == ns
    assert parse_stamp("12.5") == 12_500_000_000
    assert parse_stamp("1.0371e+00") == 1_037_100_000
    assert parse_stamp("3.0000000005") == 3_000_000_001  # half-up beyond ns


def test_tum_reader_errors(tmp_path):
    (tmp_path / "a.tum").write_text("# comment\n1.0 0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="expected 8 values"):
        read_tum_poses(tmp_path / "a.tum")
    (tmp_path / "b.tum").write_text("1.0 0 0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="zero quaternion"):
        read_tum_poses(tmp_path / "b.tum")
    with pytest.raises(ValueError, match="non-finite"):
        write_kitti_poses(tmp_path / "c.txt", np.full((1, 4, 4), np.nan))


def test_streaming_sinks_equal_batch_writers(tmp_path):
    P = poses()
    stamps = T0 + np.arange(7, dtype=np.int64) * 100_000_000
    with KittiPoseSink(tmp_path / "k.txt") as k, TumPoseSink(tmp_path / "t.tum") as t:
        for s, T in zip(stamps, P):
            est = OdometryEstimate(stamp_ns=int(s), pose=T)
            k.write(est)
            t.write(est)
        # flushed per line: readable before close (an interrupted run keeps its poses)
        assert len(read_kitti_poses(tmp_path / "k.txt")) == 7
    assert (tmp_path / "k.txt").read_text() == write_kitti_poses(tmp_path / "k2.txt", P).read_text()
    assert (tmp_path / "t.tum").read_text() == write_tum_poses(tmp_path / "t2.tum", stamps, P).read_text()


# --------------------------------------------------------------------------------------------------------------
# Bags
# --------------------------------------------------------------------------------------------------------------
def _estimates(P):
    out = []
    for i, T in enumerate(P):
        cov = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003]) * (i + 1)
        out.append(OdometryEstimate(stamp_ns=T0 + i * 100_000_000, pose=T,
                                    twist=np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.05 * i]),
                                    pose_covariance=cov, twist_covariance=cov * 2,
                                    status=EstimateStatus.OK, scan_index=i))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_odometry_bag_reads_back(tmp_path, storage):
    P = poses(5)
    ests = _estimates(P)
    rng = np.random.default_rng(3)
    scans = [Scan(stamp_ns=e.stamp_ns, points=rng.normal(size=(300, 3)), intensity=rng.random(300).astype(np.float32),
                  frame_id="velodyne") for e in ests]
    bag = tmp_path / "out"
    with OdometryBagWriter(bag, storage=storage) as w:
        for e, s in zip(ests, scans):
            w.write_odometry("/rdmnet/odometry", e, "odom", "base_link")
            w.write_pose_stamped("/rdmnet/pose", e.stamp_ns, e.pose, "odom")
            w.write_pointcloud("/rdmnet/cloud", s)
            w.write_ground_truth("/ground_truth", e.stamp_ns, e.pose, "world", "base_link")
    assert w.counts == {"/rdmnet/odometry": 5, "/rdmnet/pose": 5, "/rdmnet/cloud": 5, "/ground_truth": 5}
    rel = inverse(P[0])[None] @ P
    for topic in ("/rdmnet/odometry", "/rdmnet/pose", "/ground_truth"):
        gt = read_odometry_topic(bag, topic)
        np.testing.assert_array_equal(gt.stamps_ns, [e.stamp_ns for e in ests])
        np.testing.assert_allclose(gt.poses, rel, atol=1e-9)
    src = open_source(bag)
    assert src.topic == "/rdmnet/cloud" and src.ground_truth is not None
    for got, want in zip(src, scans):
        assert got.stamp_ns == want.stamp_ns and got.frame_id == "velodyne"
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.intensity, want.intensity)
    with pytest.raises(FileExistsError):
        OdometryBagWriter(bag)


def test_output_is_a_standard_mcap(tmp_path):
    """The mcap reference reader sees a ros2 profile, ros2msg schemas, cdr messages with the right content."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    P = poses(4)
    ests = _estimates(P)
    sink = BagOdometrySink(tmp_path / "run", odom_topic="/odom", pose_topic="/pose", base_frame="base_link")
    for e in ests:
        sink.write(e)
    sink.close()
    files = list((tmp_path / "run").glob("*.mcap"))
    assert len(files) == 1
    store = get_typestore(Stores.ROS2_JAZZY)
    with open(files[0], "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {ch.topic: ch.message_encoding for ch in summary.channels.values()} == {"/odom": "cdr", "/pose": "cdr"}
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            "nav_msgs/msg/Odometry": "ros2msg", "geometry_msgs/msg/PoseStamped": "ros2msg"}
        odoms = []
        for schema, channel, message in reader.iter_messages(topics=["/odom"]):
            msg = store.deserialize_cdr(message.data, schema.name)
            assert message.log_time == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            odoms.append(msg)
    assert len(odoms) == 4
    last, e = odoms[-1], ests[-1]
    assert last.header.frame_id == "odom" and last.child_frame_id == "base_link"
    np.testing.assert_allclose([last.pose.pose.position.x, last.pose.pose.position.y, last.pose.pose.position.z],
                               e.pose[:3, 3], atol=1e-12)
    np.testing.assert_allclose(last.pose.covariance.reshape(6, 6), e.pose_covariance)
    np.testing.assert_allclose(last.twist.covariance.reshape(6, 6), e.twist_covariance)
    assert last.twist.twist.linear.x == 1.0 and last.twist.twist.angular.z == pytest.approx(0.15)


def test_write_pointcloud_bag_with_ground_truth_object(tmp_path):
    from rdmnet_core.sources import GroundTruth

    P = poses(3)
    stamps = T0 + np.arange(3, dtype=np.int64) * 100_000_000
    scans = [Scan(stamp_ns=int(s), points=np.full((4, 3), float(i)), frame_id="lidar") for i, s in enumerate(stamps)]
    bag = write_pointcloud_bag(tmp_path / "sim", iter(scans), gt=GroundTruth(stamps, P), storage="sqlite3")
    src = open_source(bag)
    assert [len(s) for s in src] == [4, 4, 4]
    assert src.ground_truth.frame == "lidar"
    np.testing.assert_allclose(src.ground_truth.poses, inverse(P[0])[None] @ P, atol=1e-9)
    with pytest.raises(ValueError, match="stamps for"):
        write_pointcloud_bag(tmp_path / "bad", scans, gt=(stamps[:2], P))
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="rosbag2 outputs only"):
        write_pointcloud_bag(tmp_path / "r.bag", scans, gt=(stamps, P), storage="ros1")

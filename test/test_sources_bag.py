"""BagSource / read_odometry_topic: real packet bags, generated rosbag2 (mcap, sqlite3) and ROS 1 bags, damage."""
import inspect
import logging
import shutil
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from rdmnet_core.geometry import exp_se3_vector, inverse
from rdmnet_core.pointcloud2 import encode_pointcloud2
from rdmnet_core.sinks.bag_writer import OdometryBagWriter, write_pointcloud_bag
from rdmnet_core.sources import (BagOpenError, BagSource, RecordingReadError, TopicSelectionError, open_source,
                                 read_odometry_topic)
from rdmnet_core.types import OdometryEstimate, Scan

T0 = 1_700_000_000_123_456_789  # absolute ROS time: float seconds would lose the last digits


def make_scans(n, num_points=2000, seed=0):
    rng = np.random.default_rng(seed)
    return [Scan(stamp_ns=T0 + i * 100_000_000, points=rng.normal(scale=10.0, size=(num_points, 3)),
                 intensity=rng.random(num_points).astype(np.float32),
                 time=np.linspace(0.0, 0.099, num_points), frame_id="velodyne", index=i) for i in range(n)]


def trajectory(n):
    return np.stack([exp_se3_vector(np.array([1.0 * i, 0.1 * i, 0.0, 0.0, 0.0, 0.02 * i])) for i in range(n)])


def assert_same_scan(got, want):
    assert got.stamp_ns == want.stamp_ns
    assert got.frame_id == want.frame_id
    np.testing.assert_array_equal(got.points, want.points)
    np.testing.assert_array_equal(got.intensity, want.intensity)
    np.testing.assert_allclose(got.time, want.time, atol=1e-7)  # float32 field on the wire


def storage_file(bag_dir: Path) -> Path:
    return next(p for p in bag_dir.iterdir() if p.suffix in (".mcap", ".db3"))


# --------------------------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_rosbag2_roundtrip_directory_and_bare_file(tmp_path, storage):
    scans = make_scans(6)
    poses = trajectory(6)
    bag = write_pointcloud_bag(tmp_path / "bag", scans, storage=storage,
                               gt=(np.array([s.stamp_ns for s in scans]), poses))
    for target in (bag, storage_file(bag)):
        src = open_source(target)
        assert isinstance(src, BagSource)
        assert src.topic == "/points" and src.num_scans == 6 and len(src) == 6
        got = list(src)
        assert [s.index for s in got] == list(range(6))
        for g, w in zip(got, scans):
            assert_same_scan(g, w)
        assert src.skipped == [] and src.errors == []
        # /ground_truth is picked up without being named; poses come back relative to the first.
        gt = src.ground_truth
        assert gt is not None and gt.frame == "velodyne"
        np.testing.assert_array_equal(gt.stamps_ns, [s.stamp_ns for s in scans])
        np.testing.assert_allclose(gt.poses, inverse(poses[0])[None] @ poses, atol=1e-9)
        # re-iterable: a second pass gives the same scans
        assert [s.stamp_ns for s in src] == [s.stamp_ns for s in scans]
    assert open_source(bag / "metadata.yaml").num_scans == 6


def test_ros1_bag_roundtrip(tmp_path):
    scans = make_scans(4)
    bag = write_pointcloud_bag(tmp_path / "run.bag", scans, storage="ros1")
    src = open_source(bag)
    assert src.kind == "rosbag1" and src.num_scans == 4
    for g, w in zip(src, scans):
        assert_same_scan(g, w)


def _write_raw(path, items, storage="mcap"):
    """rosbags writer with full control of payloads and log times: [(topic, msgtype, log_ns, msg or bytes)]."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    conns = {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3) as w:
        for topic, msgtype, log_ns, msg in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            data = msg if isinstance(msg, bytes) else store.serialize_cdr(msg, msgtype)
            w.write(conns[topic], log_ns, data)
    return path


def _cloud_msg(scan, stamp_ns=None, **overrides):
    from rosbags.typesys import Stores, get_typestore

    t = get_typestore(Stores.ROS2_JAZZY).types
    body = encode_pointcloud2(scan)
    stamp = scan.stamp_ns if stamp_ns is None else stamp_ns
    fields = dict(
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
                                        frame_id=scan.frame_id),
        height=body.height, width=body.width,
        fields=[t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                for f in body.fields],
        is_bigendian=False, point_step=body.point_step, row_step=body.row_step,
        data=np.frombuffer(body.data, np.uint8), is_dense=True)
    fields.update(overrides)
    return t["sensor_msgs/msg/PointCloud2"](**fields)


def test_zero_header_stamp_falls_back_to_log_time(tmp_path):
    scans = make_scans(2)
    bag = _write_raw(tmp_path / "b", [("/points", "sensor_msgs/msg/PointCloud2", T0 + 5, _cloud_msg(scans[0], 0)),
                                       ("/points", "sensor_msgs/msg/PointCloud2", T0 + 9, _cloud_msg(scans[1]))])
    got = list(open_source(bag))
    assert [s.stamp_ns for s in got] == [T0 + 5, scans[1].stamp_ns]  # header stamp wins when set


def test_undecodable_messages_are_counted_skips(tmp_path, caplog):
    scans = make_scans(4)
    no_xyz = _cloud_msg(scans[1], fields=[])  # no x/y/z fields
    short = _cloud_msg(scans[2], data=np.zeros(10, np.uint8))  # fewer bytes than width * point_step
    bag = _write_raw(tmp_path / "b", [
        ("/points", "sensor_msgs/msg/PointCloud2", T0 + 1, _cloud_msg(scans[0])),
        ("/points", "sensor_msgs/msg/PointCloud2", T0 + 2, no_xyz),
        ("/points", "sensor_msgs/msg/PointCloud2", T0 + 3, short),
        ("/points", "sensor_msgs/msg/PointCloud2", T0 + 4, b"\x00\x01\x00\x00garbage"),  # not even CDR
        ("/points", "sensor_msgs/msg/PointCloud2", T0 + 5, _cloud_msg(scans[3])),
    ])
    src = open_source(bag)
    with caplog.at_level(logging.WARNING):
        got = list(src)
    assert [s.index for s in got] == [0, 4]
    assert_same_scan(got[1], scans[3])
    assert [s.index for s in src.skipped] == [1, 2, 3]
    # header stamp where the message deserialises, log time otherwise
    assert [s.stamp_ns for s in src.skipped] == [scans[1].stamp_ns, scans[2].stamp_ns, T0 + 4]
    assert src.skipped[0].reason.startswith("MissingFieldError")
    assert src.skipped[1].reason.startswith("LayoutError")
    assert "deserialize" in src.skipped[2].reason
    assert sum("skipping message" in r.message for r in caplog.records) == 3
    assert src.errors == []


# --------------------------------------------------------------------------------------------------------------
# Topic selection
# --------------------------------------------------------------------------------------------------------------
def test_topic_selection(tmp_path):
    scans = make_scans(3)
    est = OdometryEstimate(stamp_ns=T0, pose=np.eye(4))
    bag = tmp_path / "two"
    with OdometryBagWriter(bag) as w:
        for s in scans:
            w.write_pointcloud("/front/points", s)
        w.write_pointcloud("/rear/points", scans[0])
        w.write_odometry("/odom", est)
    with pytest.raises(TopicSelectionError) as err:
        open_source(bag)
    text = str(err.value)
    assert "/front/points" in text and "/rear/points" in text and "--topic" in text and "/odom" in text
    src = open_source(bag, topic="/front/points")
    assert src.num_scans == 3 and len(list(src)) == 3
    with pytest.raises(TopicSelectionError, match="not in the bag"):
        open_source(bag, topic="/nope")
    with pytest.raises(TopicSelectionError, match="nav_msgs/msg/Odometry, expected sensor_msgs/msg/PointCloud2"):
        open_source(bag, topic="/odom")
    with pytest.raises(TopicSelectionError, match="ground-truth topic"):
        open_source(bag, topic="/front/points", gt_topic="/rear/points")


PACKET_BAGS = {"vlp16": ("/velodyne_packets", "velodyne_msgs/msg/VelodyneScan"),
               "vlp32": ("/sensing/lidar/front/velodyne_packets", "velodyne_msgs/msg/VelodyneScan"),
               "xt32": ("/pandar_packets", "pandar_msgs/msg/PandarScan"),
               "qt128": ("/pandar_packets", "pandar_msgs/msg/PandarScan")}


@pytest.mark.parametrize("sensor", sorted(PACKET_BAGS))
def test_real_packet_bags_list_their_topics(shared_data, sensor):
    """Real driver bags with custom packet types (not in any typestore): a clear error, not a crash."""
    root = shared_data / "ros2_bags_raw_packets" / sensor
    bag_dir = next(p for p in root.iterdir() if p.is_dir())
    topic, msgtype = PACKET_BAGS[sensor]
    for target in (bag_dir, storage_file(bag_dir)):  # qt128's metadata.yaml has an empty storage id
        with pytest.raises(TopicSelectionError) as err:
            open_source(target)
        assert err.value.topics == {topic: msgtype}
        assert f"{topic}  [{msgtype}" in str(err.value) and "no sensor_msgs/msg/PointCloud2" in str(err.value)
        with pytest.raises(TopicSelectionError, match=f"has type {msgtype}"):
            open_source(target, topic=topic)


# --------------------------------------------------------------------------------------------------------------
# Damage
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_bag_yields_readable_prefix_then_error(tmp_path, storage, keep):
    scans = make_scans(12, num_points=15000)  # ~0.4 MB per cloud: several chunks / overflow pages
    bag = write_pointcloud_bag(tmp_path / "full", scans, storage=storage)
    damaged = tmp_path / "damaged"
    shutil.copytree(bag, damaged)
    f = storage_file(damaged)
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * keep)])
    for target in (damaged, f):
        src = open_source(target)
        got = list(src)  # must end, not raise and not hang
        # at least the messages that lie wholly before the cut minus one chunk / page run survive
        assert len(got) >= int(12 * keep) - 4 and len(got) < 12
        for g in got:
            assert_same_scan(g, scans[g.index])
        assert [g.index for g in got] == list(range(len(got)))
        assert "recovery mode" in src.errors[0]
        assert "ends early" in src.errors[-1] and f"after {len(got)} messages" in src.errors[-1]
        # the recovery pre-pass counts what is really there (sqlite: rows whose blob may still be cut off)
        assert len(got) <= src.num_scans <= len(got) + 1
        strict = BagSource(target, strict=True)
        it = iter(strict)
        for _ in range(len(got)):
            next(it)
        with pytest.raises(RecordingReadError):
            next(it)


def test_truncated_ros1_bag_asks_for_reindex(tmp_path):
    """ROS 1 bags are read through their index only; a damaged one is refused with the standard remedy."""
    bag = write_pointcloud_bag(tmp_path / "run.bag", make_scans(6, num_points=15000), storage="ros1")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    with pytest.raises(BagOpenError, match="rosbag reindex"):
        open_source(cut)


@pytest.mark.parametrize("suffix", [".mcap", ".db3", ".bag"])
def test_garbage_files_raise_clear_errors(tmp_path, suffix):
    f = tmp_path / f"garbage{suffix}"
    f.write_bytes(np.random.default_rng(1).bytes(50_000))
    with pytest.raises(BagOpenError, match=str(f.name)):
        open_source(f)


def test_unknown_paths(tmp_path):
    with pytest.raises(FileNotFoundError):
        open_source(tmp_path / "missing.mcap")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagOpenError, match="unknown bag format"):
        open_source(tmp_path / "notes.txt")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(BagOpenError, match="neither a rosbag2 directory"):
        open_source(tmp_path / "empty_dir")


# --------------------------------------------------------------------------------------------------------------
# Streaming
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_10k_message_bag_streams_in_bounded_memory(tmp_path, storage):
    base = np.random.default_rng(2).normal(size=(128, 3)).astype(np.float32)

    def scans():  # generated lazily: the writer must not need the list either
        for i in range(10_000):
            yield Scan(stamp_ns=T0 + i * 100_000_000, points=base + np.float32(i), frame_id="l", index=i)

    bag = write_pointcloud_bag(tmp_path / "big", scans(), storage=storage)
    size = sum(f.stat().st_size for f in bag.iterdir())
    src = open_source(bag)
    it = iter(src)
    assert inspect.isgenerator(it)
    tracemalloc.start()
    try:
        count = 0
        last = None
        for scan in it:
            count += 1
            last = scan
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == 10_000 and last.stamp_ns == T0 + 9999 * 100_000_000
    np.testing.assert_array_equal(last.points, base + np.float32(9999))
    # the whole bag is ~17-21 MB; streaming keeps at most about one 1 MiB mcap chunk (+ its decoded copy)
    assert size > 15e6
    assert peak < 6e6, f"peak {peak / 1e6:.1f} MB while streaming a {size / 1e6:.1f} MB bag"


# --------------------------------------------------------------------------------------------------------------
# Pose topics
# --------------------------------------------------------------------------------------------------------------
def test_read_odometry_and_pose_topics(tmp_path):
    poses = trajectory(5)
    stamps = [T0 + i * 50_000_000 for i in range(5)]
    bag = tmp_path / "poses"
    with OdometryBagWriter(bag, storage="sqlite3") as w:
        for s, T in zip(stamps, poses):
            w.write_odometry("/odom", OdometryEstimate(stamp_ns=s, pose=T), "odom", "base_link")
            w.write_pose_stamped("/pose", s, T, "map")
    rel = inverse(poses[0])[None] @ poses
    odom = read_odometry_topic(bag, "/odom")
    np.testing.assert_array_equal(odom.stamps_ns, stamps)
    np.testing.assert_allclose(odom.poses, rel, atol=1e-9)
    assert odom.frame == "base_link"
    pose = read_odometry_topic(bag, "/pose")
    np.testing.assert_allclose(pose.poses, rel, atol=1e-9)
    np.testing.assert_allclose(odom.relative(1, 3), inverse(poses[1]) @ poses[3], atol=1e-9)
    assert odom.index_of(stamps[2] + 400_000) == 2 and odom.index_of(stamps[2] + 20_000_000) is None
    with pytest.raises(TopicSelectionError, match="expected one of"):
        write_pointcloud_bag(tmp_path / "pc", make_scans(1))
        read_odometry_topic(tmp_path / "pc", "/points")


def test_ground_truth_interpolation():
    from rdmnet_core.geometry import rotation_angle
    from rdmnet_core.sources import GroundTruth

    stamps = T0 + np.array([0, 100, 200, 500], dtype=np.int64) * 1_000_000
    P = np.stack([exp_se3_vector(np.array([2.0 * k, 0, 0, 0, 0, 0.4 * k])) for k in range(4)])
    gt = GroundTruth.from_absolute(stamps, P)
    query = T0 + np.array([0, 50, 100, 150, 350, -1, 600], dtype=np.int64) * 1_000_000
    out, valid = gt.interpolate(query, max_gap_ns=150_000_000)
    assert valid.tolist() == [True, True, True, True, False, False, False]  # 200->500 gap too long; outside
    np.testing.assert_allclose(out[0], gt.poses[0], atol=1e-12)
    np.testing.assert_allclose(out[2], gt.poses[1], atol=1e-12)  # exact at a stamp
    np.testing.assert_allclose(out[1][:3, 3], [1.0, 0, 0], atol=1e-12)
    assert np.degrees(rotation_angle(out[1][:3, :3])) == pytest.approx(np.degrees(0.2))
    np.testing.assert_allclose(out[3], exp_se3_vector(np.array([3.0, 0, 0, 0, 0, 0.6])), atol=1e-12)
    np.testing.assert_array_equal(out[~valid], np.tile(np.eye(4), (3, 1, 1)))

"""PointCloud2 decoding/encoding on real scans laid out as real drivers publish them.

Messages are built independently of the decoder: every field is written into a byte buffer by slicing
(no structured dtype), padding bytes are filled with 0xFF (a NaN pattern for floats, so reading padding would show),
and each test compares the decoded values with the real scan values it started from.
"""
import time as _time
from types import SimpleNamespace as NS

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from rdmnet_core import pointcloud2 as pc2
from rdmnet_core.pointcloud2 import (
    FLOAT32, FLOAT64, INT8, INT16, INT32, UINT8, UINT16, UINT32,
    LayoutError, MissingFieldError, PointCloud2Error, UnsupportedDatatypeError,
    decode_pointcloud2, decode_pointcloud2_stats, encode_pointcloud2, read_fields, read_pcd,
)
from rdmnet_core.types import Scan

STAMP_NS = 1_700_000_000_123_456_789  # a realistic epoch stamp: exercises float64 precision of absolute times
SWEEP_S = 0.1  # 10 Hz spinning LiDAR
NP = {INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2", INT32: "i4", UINT32: "u4", FLOAT32: "f4", FLOAT64: "f8"}


# ------------------------------------------------------------------------------------------------ real data
@pytest.fixture(scope="module")
def kitti_scan(kitti09):
    """KITTI seq 09 frame 10 (HDL-64E): x, y, z, intensity float32, plus a per-point time from the azimuth
    (the HDL-64E fires in azimuth order over one 0.1 s revolution) and a ring from the elevation."""
    raw = np.fromfile(kitti09 / "velodyne" / "000010.bin", dtype=np.float32).reshape(-1, 4)
    xyz = raw[:, :3]
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    t = ((np.pi - azimuth) / (2 * np.pi) * SWEEP_S).astype(np.float64)
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    ring = np.clip(np.round((elevation + 24.9) / 26.9 * 63), 0, 63).astype(np.int64)
    return dict(xyz=xyz.copy(), intensity=raw[:, 3].copy(), t=t, ring=ring)


@pytest.fixture(scope="module")
def nuscenes_scan(shared_data):
    """nuScenes LIDAR_TOP sweep (HDL-32E): x, y, z, intensity, ring as float32 (the dataset's own ring)."""
    folder = shared_data / "nuscenes_kitti_single_sweeps"
    raw = np.fromfile(next(folder.glob("*LIDAR_TOP*.pcd.bin")), dtype=np.float32).reshape(-1, 5)
    return dict(xyz=raw[:, :3].copy(), intensity=raw[:, 3].copy(), ring=raw[:, 4].astype(np.int64))


# ------------------------------------------------------------------------------------------------ builders
def build_msg(columns, layout, point_step, *, height=1, row_step=None, bigendian=False, stamp_ns=STAMP_NS,
              frame_id="lidar", fill=0xFF):
    """A duck-typed PointCloud2 whose bytes are written field by field. layout: [(name, offset, datatype)]."""
    n = len(next(iter(columns.values())))
    assert n % height == 0
    width = n // height
    row_step = width * point_step if row_step is None else row_step
    buf = np.full(height * row_step, fill, dtype=np.uint8)
    points = buf.reshape(height, row_step)[:, : width * point_step].reshape(height, width, point_step)
    order = ">" if bigendian else "<"
    for name, offset, datatype in layout:
        dt = np.dtype(order + NP[datatype])
        values = np.asarray(columns[name]).astype(dt).reshape(height, width)
        points[:, :, offset: offset + dt.itemsize] = values.view(np.uint8).reshape(height, width, dt.itemsize)
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return NS(
        header=NS(stamp=NS(sec=sec, nanosec=nsec), frame_id=frame_id),
        height=height, width=width,
        fields=[NS(name=nm, offset=off, datatype=dt, count=1) for nm, off, dt in layout],
        is_bigendian=bigendian, point_step=point_step, row_step=row_step, data=buf.tobytes(), is_dense=False,
    )


# Real driver layouts: (name, offset, datatype), point_step.
VELODYNE_ROS2 = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32),
                  ("ring", 16, UINT16), ("time", 18, FLOAT32)], 22)
VELODYNE_PCL = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 16, FLOAT32),
                 ("ring", 20, UINT16), ("time", 24, FLOAT32)], 32)
OUSTER = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 16, FLOAT32), ("t", 20, UINT32),
           ("reflectivity", 24, UINT16), ("ring", 26, UINT16), ("ambient", 28, UINT16), ("range", 32, UINT32)], 48)
OUSTER_U8RING = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("t", 20, UINT32),
                  ("reflectivity", 24, UINT16), ("ring", 26, UINT8), ("ambient", 28, UINT16),
                  ("range", 32, UINT32)], 48)
HESAI = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32),
          ("timestamp", 16, FLOAT64), ("ring", 24, UINT16)], 32)
LIVOX = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32), ("tag", 16, UINT8),
          ("line", 17, UINT8), ("timestamp", 18, FLOAT64)], 26)


def assert_same_points(scan, xyz, intensity=None, ring=None):
    np.testing.assert_array_equal(scan.points, xyz.astype(np.float32))
    if intensity is not None:
        np.testing.assert_array_equal(scan.intensity, intensity.astype(np.float32))
    if ring is not None:
        np.testing.assert_array_equal(scan.ring, ring)


# ------------------------------------------------------------------------------------------------ layouts
@pytest.mark.parametrize("layout", [VELODYNE_ROS2, VELODYNE_PCL], ids=["point_step22", "pcl_padded32"])
def test_velodyne_layouts(kitti_scan, layout):
    k = kitti_scan
    cols = dict(x=k["xyz"][:, 0], y=k["xyz"][:, 1], z=k["xyz"][:, 2], intensity=k["intensity"], ring=k["ring"],
                time=k["t"])
    scan, stats = decode_pointcloud2_stats(build_msg(cols, *layout), index=7)
    assert (stats.num_raw, stats.num_nonfinite) == (len(k["xyz"]), 0)
    assert (stats.time_field, stats.time_mode, stats.ring_field) == ("time", "relative_s", "ring")
    assert_same_points(scan, k["xyz"], k["intensity"], k["ring"])
    np.testing.assert_array_equal(scan.time, k["t"].astype(np.float32).astype(np.float64))
    assert scan.stamp_ns == STAMP_NS and scan.frame_id == "lidar" and scan.index == 7
    assert scan.time.dtype == np.float64 and scan.points.dtype == np.float32


@pytest.mark.parametrize("layout", [OUSTER, OUSTER_U8RING], ids=["ouster_ros", "ouster_legacy_u8_ring"])
def test_ouster_organized_64x1024(kitti_scan, layout):
    """Ouster: organized 64 rows x 1024 columns, t in uint32 ns, reflectivity as intensity when no intensity."""
    k = kitti_scan
    n = 64 * 1024
    xyz = k["xyz"][:n]
    t_ns = np.round(k["t"][:n] * 1e9).astype(np.uint32)
    refl = np.clip(k["intensity"][:n] * 1000, 0, 65535).astype(np.uint16)
    cols = dict(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], intensity=k["intensity"][:n], t=t_ns, reflectivity=refl,
                ring=np.repeat(np.arange(64), 1024), ambient=np.full(n, 7),
                range=(np.linalg.norm(xyz, axis=1) * 1000).astype(np.uint32))
    msg = build_msg(cols, *layout, height=64)
    assert (msg.height, msg.width) == (64, 1024)
    scan, stats = decode_pointcloud2_stats(msg)
    assert stats.time_mode == "relative_ns" and stats.time_field == "t"
    expected_intensity = k["intensity"][:n] if layout is OUSTER else refl
    assert stats.intensity_field == ("intensity" if layout is OUSTER else "reflectivity")
    assert_same_points(scan, xyz, expected_intensity, np.repeat(np.arange(64), 1024))
    np.testing.assert_array_equal(scan.time, t_ns.astype(np.float64) * 1e-9)
    # read_fields exposes the remaining channels untouched, in row-major order.
    extra = read_fields(msg, ["range", "ambient"])
    np.testing.assert_array_equal(extra["range"], cols["range"])
    assert extra["range"].shape == (n,) and (extra["ambient"] == 7).all()


def test_organized_with_padded_rows(nuscenes_scan):
    """row_step > width * point_step (row alignment): the row padding must be skipped."""
    s = nuscenes_scan
    n = (len(s["xyz"]) // 32) * 32
    xyz = s["xyz"][:n]
    cols = dict(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], intensity=s["intensity"][:n], ring=s["ring"][:n],
                time=np.zeros(n))
    layout, ps = VELODYNE_ROS2
    width = n // 32
    msg = build_msg(cols, layout, ps, height=32, row_step=width * ps + 13)
    scan = decode_pointcloud2(msg)
    assert_same_points(scan, xyz, s["intensity"][:n], s["ring"][:n])


def test_hesai_absolute_seconds(nuscenes_scan):
    """HesaiLidar_ROS_2.0: float64 absolute epoch seconds -> offsets relative to the header stamp."""
    s = nuscenes_scan
    n = len(s["xyz"])
    offsets = np.linspace(-0.05, 0.05, n)
    abs_s = STAMP_NS * 1e-9 + offsets
    cols = dict(x=s["xyz"][:, 0], y=s["xyz"][:, 1], z=s["xyz"][:, 2], intensity=s["intensity"], timestamp=abs_s,
                ring=s["ring"])
    scan, stats = decode_pointcloud2_stats(build_msg(cols, *HESAI))
    assert stats.time_mode == "absolute_s"
    assert_same_points(scan, s["xyz"], s["intensity"], s["ring"])
    # float64 epoch seconds resolve ~0.24 us at 1.7e9 s: 1 us is the honest tolerance.
    np.testing.assert_allclose(scan.time, offsets, atol=1e-6, rtol=0)


def test_livox_absolute_nanoseconds_float64(nuscenes_scan):
    """livox_ros_driver2 (PointCloud2 format 0): float64 timestamp in absolute ns, line as ring, tag ignored."""
    s = nuscenes_scan
    n = len(s["xyz"])
    offsets = np.linspace(0.0, 0.1, n)
    abs_ns = STAMP_NS + offsets * 1e9
    line = s["ring"] % 6
    cols = dict(x=s["xyz"][:, 0], y=s["xyz"][:, 1], z=s["xyz"][:, 2], intensity=s["intensity"], tag=np.zeros(n),
                line=line, timestamp=abs_ns)
    scan, stats = decode_pointcloud2_stats(build_msg(cols, *LIVOX))
    assert (stats.time_mode, stats.ring_field) == ("absolute_ns", "line")
    assert_same_points(scan, s["xyz"], s["intensity"], line)
    np.testing.assert_allclose(scan.time, offsets, atol=1e-6, rtol=0)  # float64 ns resolve 256 ns at 1.7e18


def test_big_endian(kitti_scan):
    k = kitti_scan
    cols = dict(x=k["xyz"][:, 0], y=k["xyz"][:, 1], z=k["xyz"][:, 2], intensity=k["intensity"], ring=k["ring"],
                time=k["t"])
    msg = build_msg(cols, *VELODYNE_ROS2, bigendian=True)
    scan = decode_pointcloud2(msg)
    assert_same_points(scan, k["xyz"], k["intensity"], k["ring"])
    # The same bytes read as little-endian are garbage: the flag really is honoured.
    msg.is_bigendian = False
    assert not np.array_equal(decode_pointcloud2(msg).points, scan.points)


def test_float64_xyz_and_int_types(nuscenes_scan):
    s = nuscenes_scan
    xyz64 = s["xyz"].astype(np.float64)
    cols = dict(x=xyz64[:, 0], y=xyz64[:, 1], z=xyz64[:, 2], i=np.clip(s["intensity"], 0, 255), ring=s["ring"],
                time_offset=np.arange(len(xyz64)) * 1000)
    layout = [("ring", 0, INT8), ("x", 1, FLOAT64), ("y", 9, FLOAT64), ("z", 17, FLOAT64), ("i", 25, UINT8),
              ("time_offset", 28, INT32)]
    scan, stats = decode_pointcloud2_stats(build_msg(cols, layout, 36))
    assert (stats.intensity_field, stats.time_mode) == ("i", "relative_ns")
    assert_same_points(scan, s["xyz"], np.clip(s["intensity"], 0, 255).astype(np.uint8), s["ring"])
    np.testing.assert_allclose(scan.time, np.arange(len(xyz64)) * 1e-6, rtol=1e-12)


def test_int16_xyz(nuscenes_scan):
    """Integer coordinates (e.g. quantised exports) are read as metres in their own integer values."""
    xyz = np.round(nuscenes_scan["xyz"]).astype(np.int16)
    cols = dict(z=xyz[:, 2], y=xyz[:, 1], x=xyz[:, 0])
    scan = decode_pointcloud2(build_msg(cols, [("z", 0, INT16), ("y", 2, INT16), ("x", 4, INT16)], 8))
    np.testing.assert_array_equal(scan.points, xyz.astype(np.float32))
    assert scan.intensity is None and scan.time is None and scan.ring is None


def test_count_greater_than_one_takes_first_element(kitti_scan):
    k = kitti_scan
    n = 1000
    xyz = k["xyz"][:n]
    # x, y, z at 0/4/8 and an "intensity" field of count 3 (e.g. rgb-like triplets): first element is used.
    layout = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32)]
    cols = dict(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], intensity=k["intensity"][:n])
    msg = build_msg(cols, layout, 24)
    msg.fields[3].count = 3
    scan = decode_pointcloud2(msg)
    np.testing.assert_array_equal(scan.intensity, k["intensity"][:n])
    assert read_fields(msg, ["intensity"])["intensity"].shape == (n, 3)


# ------------------------------------------------------------------------------------------------ real PCDs
def test_nebula_vlp16_reference_pcd(shared_data):
    """Autoware nebula's decoded VLP-16 frame (PointXYZIRCAEDT, point_step 32): intensity uint8, channel as ring,
    time_stamp uint32 ns. The file's own azimuth/elevation/distance fields must agree with the decoded x, y, z."""
    msg = read_pcd(next((shared_data / "ros2_bags_raw_packets" / "vlp16").glob("*.pcd")), stamp_ns=STAMP_NS)
    assert msg.point_step == 32 and msg.width == 14831
    scan, stats = decode_pointcloud2_stats(msg)
    assert (stats.intensity_field, stats.ring_field, stats.time_field, stats.time_mode) == (
        "intensity", "channel", "time_stamp", "relative_ns")
    assert len(scan) == stats.num_raw == 14831
    raw = read_fields(msg, ["distance", "elevation", "time_stamp", "channel"])
    p = scan.points.astype(np.float64)
    # Distances are quantised to the VLP-16's 2 mm; elevations are the fixed beam angles.
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), raw["distance"], atol=2e-3)
    np.testing.assert_allclose(p[:, 2] / np.linalg.norm(p, axis=1), raw["elevation"], atol=1e-3)
    np.testing.assert_array_equal(scan.ring, raw["channel"])
    assert scan.ring.max() <= 15
    np.testing.assert_array_equal(scan.time, raw["time_stamp"] * 1e-9)
    assert 0 <= scan.time.min() and scan.time.max() < SWEEP_S


@pytest.mark.parametrize("sensor", ["vlp32", "xt32", "qt128"])
def test_reference_pcds_xyz(shared_data, sensor):
    path = next((shared_data / "ros2_bags_raw_packets" / sensor).glob("*.pcd"))
    msg = read_pcd(path)
    scan = decode_pointcloud2(msg)
    expected = np.frombuffer(path.read_bytes()[-msg.width * 12:], dtype="<f4").reshape(-1, 3)
    finite = np.isfinite(expected).all(axis=1)
    np.testing.assert_array_equal(scan.points, expected[finite])
    r = np.linalg.norm(scan.points, axis=1)
    assert 0 < np.median(r) < 30  # indoor recordings, max range 14-24 m


# ------------------------------------------------------------------------------------------------ NaN / empty
def test_nonfinite_points_removed_with_their_fields(kitti_scan):
    k = kitti_scan
    n = len(k["xyz"])
    rng = np.random.default_rng(0)
    xyz = k["xyz"].copy()
    bad = rng.choice(n, size=n // 20, replace=False)
    xyz[bad[0::3], 0] = np.nan
    xyz[bad[1::3], 1] = -np.inf
    xyz[bad[2::3], 2] = np.inf
    t = k["t"].copy()
    bad_t = rng.choice(np.setdiff1d(np.arange(n), bad), size=10, replace=False)
    t[bad_t] = np.nan  # a point without a usable time cannot be deskewed: dropped and counted too
    cols = dict(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], intensity=k["intensity"], ring=k["ring"], time=t)
    scan, stats = decode_pointcloud2_stats(build_msg(cols, *VELODYNE_PCL))
    keep = np.ones(n, bool)
    keep[bad] = False
    keep[bad_t] = False
    assert stats.num_raw == n and stats.num_nonfinite == len(bad) + 10 == n - len(scan)
    assert_same_points(scan, k["xyz"][keep], k["intensity"][keep], k["ring"][keep])
    np.testing.assert_array_equal(scan.time, k["t"][keep].astype(np.float32))


def test_float64_beyond_float32_range_is_nonfinite():
    cols = dict(x=np.array([1.0, 1e300]), y=np.array([2.0, 0.0]), z=np.array([3.0, 0.0]))
    layout = [("x", 0, FLOAT64), ("y", 8, FLOAT64), ("z", 16, FLOAT64)]
    scan, stats = decode_pointcloud2_stats(build_msg(cols, layout, 24))
    assert stats.num_nonfinite == 1 and scan.points.tolist() == [[1.0, 2.0, 3.0]]


def test_empty_and_all_nan_clouds(kitti_scan):
    layout, ps = VELODYNE_ROS2
    empty = build_msg({n: np.zeros(0) for n, _, _ in layout}, layout, ps)
    scan, stats = decode_pointcloud2_stats(empty)
    assert len(scan) == 0 and (stats.num_raw, stats.num_nonfinite) == (0, 0)
    assert scan.points.shape == (0, 3) and scan.time.shape == (0,) and scan.stamp_ns == STAMP_NS

    n = 5000
    cols = {name: np.full(n, np.nan) for name, _, _ in layout}
    cols["ring"] = np.zeros(n)
    scan, stats = decode_pointcloud2_stats(build_msg(cols, layout, ps))
    assert len(scan) == 0 and (stats.num_raw, stats.num_nonfinite) == (n, n)
    assert scan.ring.shape == (0,)


# ------------------------------------------------------------------------------------------------ errors
@pytest.fixture
def small_msg(kitti_scan):
    k = kitti_scan
    cols = dict(x=k["xyz"][:100, 0], y=k["xyz"][:100, 1], z=k["xyz"][:100, 2], intensity=k["intensity"][:100],
                ring=k["ring"][:100], time=k["t"][:100])
    return build_msg(cols, *VELODYNE_ROS2)


def test_missing_field_error(small_msg):
    small_msg.fields = [f for f in small_msg.fields if f.name != "z"]
    with pytest.raises(MissingFieldError, match=r"\['z'\].*'intensity'"):
        decode_pointcloud2(small_msg)
    with pytest.raises(MissingFieldError, match="range"):
        read_fields(small_msg, ["range"])


def test_layout_errors_name_the_values(small_msg):
    msg = NS(**vars(small_msg))
    msg.row_step = 2000
    with pytest.raises(LayoutError, match=r"row_step=2000 < width\*point_step=100\*22=2200"):
        decode_pointcloud2(msg)
    msg = NS(**vars(small_msg))
    msg.data = msg.data[:-1]  # truncated message
    with pytest.raises(LayoutError, match=r"2199 bytes, expected row_step\*height=2200\*1=2200"):
        decode_pointcloud2(msg)
    msg = NS(**vars(small_msg))
    msg.height = 2  # width*height disagrees with the data
    with pytest.raises(LayoutError, match=r"2200 bytes, expected row_step\*height=2200\*2=4400"):
        decode_pointcloud2(msg)
    msg = NS(**vars(small_msg))
    msg.fields = list(msg.fields)
    msg.fields[5] = NS(name="time", offset=20, datatype=FLOAT32, count=1)  # ends at 24 > point_step 22
    with pytest.raises(LayoutError, match=r"'time'.*ends at byte 24 beyond point_step=22"):
        decode_pointcloud2(msg)
    msg = NS(**vars(small_msg))
    msg.point_step = 0
    with pytest.raises(LayoutError, match="point_step=0"):
        decode_pointcloud2(msg)
    msg = NS(**vars(small_msg))
    msg.data = [0, 256, 3]
    with pytest.raises(LayoutError, match="bytes 0..255"):
        decode_pointcloud2(msg)
    assert issubclass(LayoutError, PointCloud2Error) and issubclass(PointCloud2Error, ValueError)


@pytest.mark.parametrize("datatype", [0, 9])
def test_unsupported_datatype(small_msg, datatype):
    small_msg.fields[3] = NS(name="intensity", offset=12, datatype=datatype, count=1)
    with pytest.raises(UnsupportedDatatypeError, match=f"'intensity' has datatype {datatype}"):
        decode_pointcloud2(small_msg)


# ------------------------------------------------------------------------------------------------ data types
@pytest.mark.parametrize("kind", ["bytes", "bytearray", "memoryview", "array", "numpy", "list"])
def test_data_buffer_kinds(small_msg, kind):
    import array

    raw = small_msg.data
    small_msg.data = {
        "bytes": lambda: raw, "bytearray": lambda: bytearray(raw), "memoryview": lambda: memoryview(raw),
        "array": lambda: array.array("B", raw), "numpy": lambda: np.frombuffer(raw, np.uint8).copy(),
        "list": lambda: list(raw),
    }[kind]()
    ref = decode_pointcloud2(NS(**{**vars(small_msg), "data": raw}))
    scan = decode_pointcloud2(small_msg)
    np.testing.assert_array_equal(scan.points, ref.points)
    np.testing.assert_array_equal(scan.time, ref.time)


# ------------------------------------------------------------------------------------------------ time heuristic
def test_time_heuristic_cases():
    stamp = 100_000_000_000  # 100 s of a simulation clock
    v = np.array([100.0, 100.05, 100.1])
    off, mode = pc2.time_offsets(v, FLOAT64, stamp)
    assert mode == "absolute_s"
    np.testing.assert_allclose(off, [0.0, 0.05, 0.1], atol=1e-12)
    off, mode = pc2.time_offsets(np.array([-0.1, -0.05, 0.0]), FLOAT32, stamp)  # stamped at the sweep end
    assert mode == "relative_s" and off.tolist() == [-0.1, -0.05, 0.0]
    off, mode = pc2.time_offsets(np.array([0.0, 0.05]), FLOAT32, 0)
    assert mode == "relative_s"
    off, mode = pc2.time_offsets(np.array([5, 100_000_000], dtype=np.uint32), UINT32, STAMP_NS)
    assert mode == "relative_ns" and off.tolist() == [5e-9, 0.1]


# ------------------------------------------------------------------------------------------------ rosbags + encode
def test_rosbags_cdr_round_trip(kitti_scan):
    """A rosbags-typed PointCloud2, serialised to CDR as in a bag and deserialised (numpy uint8 data)."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    scan = Scan(STAMP_NS, kitti_scan["xyz"], intensity=kitti_scan["intensity"], time=kitti_scan["t"],
                ring=kitti_scan["ring"], frame_id="velodyne")
    body = encode_pointcloud2(scan)
    sec, nsec = divmod(body.stamp_ns, 1_000_000_000)
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=body.frame_id),
        height=body.height, width=body.width,
        fields=[T["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                for f in body.fields],
        is_bigendian=body.is_bigendian, point_step=body.point_step, row_step=body.row_step,
        data=np.frombuffer(body.data, np.uint8), is_dense=body.is_dense,
    )
    back = ts.deserialize_cdr(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"), "sensor_msgs/msg/PointCloud2")
    out = decode_pointcloud2(back, index=3)
    assert out.stamp_ns == STAMP_NS and out.frame_id == "velodyne" and out.index == 3
    assert_same_points(out, scan.points, scan.intensity, scan.ring)
    np.testing.assert_array_equal(out.time, scan.time.astype(np.float32))


def test_encode_layout_and_round_trip(nuscenes_scan):
    s = nuscenes_scan
    t = np.linspace(0, SWEEP_S, len(s["xyz"]))
    scan = Scan(STAMP_NS, s["xyz"], intensity=s["intensity"], time=t, ring=s["ring"], frame_id="lidar_top")
    body = encode_pointcloud2(scan)
    assert [(f.name, f.offset, f.datatype) for f in body.fields] == [
        ("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32), ("time", 16, FLOAT32),
        ("ring", 20, UINT16)]
    assert (body.height, body.width, body.point_step, body.row_step) == (1, len(scan), 22, 22 * len(scan))
    assert body.is_dense and not body.is_bigendian and len(body.data) == body.row_step
    out, stats = decode_pointcloud2_stats(body)
    assert stats.num_nonfinite == 0 and stats.time_mode == "relative_s"
    assert_same_points(out, scan.points, scan.intensity, scan.ring)
    np.testing.assert_array_equal(out.time, t.astype(np.float32))
    assert out.stamp_ns == STAMP_NS and out.frame_id == "lidar_top"

    bare = encode_pointcloud2(scan, with_intensity=False, with_time=False)
    assert [f.name for f in bare.fields] == ["x", "y", "z", "ring"] and bare.point_step == 14
    assert decode_pointcloud2(bare).intensity is None

    with pytest.raises(PointCloud2Error, match="uint16"):
        encode_pointcloud2(Scan(0, np.zeros((1, 3)), ring=np.array([-1])))


def test_decode_is_vectorised(kitti09):
    """~500k points (4 real HDL-64E sweeps) in a padded 32-byte layout decode in well under a second: no
    per-point Python work (a per-point loop takes several seconds at this size)."""
    raws = [np.fromfile(f, np.float32).reshape(-1, 4) for f in sorted((kitti09 / "velodyne").glob("*.bin"))[:4]]
    raw = np.concatenate(raws)
    cols = dict(x=raw[:, 0], y=raw[:, 1], z=raw[:, 2], intensity=raw[:, 3], ring=np.zeros(len(raw)),
                time=np.zeros(len(raw)))
    msg = build_msg(cols, *VELODYNE_PCL)
    decode_pointcloud2(msg)  # warm-up
    t0 = _time.perf_counter()
    scan = decode_pointcloud2(msg)
    elapsed = _time.perf_counter() - t0
    assert len(scan) == len(raw)
    assert elapsed < 0.5, f"decoding {len(raw)} points took {elapsed:.3f} s"

"""Deskewing (rdmnet_core.deskew): SE(3) convention, time sources, reference instants, against the simulator's
motion distortion and on a real KITTI HDL-64E scan."""
from dataclasses import replace
from types import SimpleNamespace as NS

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rdmnet_core.deskew import DeskewConfig, DeskewStats, deskew, deskew_scan, point_times, sweep_timing
from rdmnet_core.odometry import se3_exp
from rdmnet_core.pointcloud2 import FLOAT32, FLOAT64, UINT32, decode_pointcloud2
from rdmnet_core.types import Scan

PERIOD = 0.1


def _cloud(n=5000, seed=0):
    return np.random.default_rng(seed).uniform(-40, 40, (n, 3)).astype(np.float32)


# ------------------------------------------------------------------------------------------------ (a), (b) SE(3)
def test_zero_twist_is_identity():
    p = _cloud()
    t = np.random.default_rng(1).uniform(-0.05, 0.05, len(p))
    np.testing.assert_array_equal(deskew(p, t, np.zeros(6)), p)
    np.testing.assert_array_equal(deskew(p, np.zeros(len(p)), np.array([20.0, 1, 0, 0.1, 0.2, 0.5])), p)


def test_exp_convention_hand_computed():
    """Sensor driving forward at 1 m/s while yawing left at 1 rad/s; a point 10 m ahead measured 0.1 s after the
    reference time. In the reference frame the sensor then sat at (sin 0.1, 1 - cos 0.1) (a unit-radius arc) turned
    by 0.1 rad, so the point is at R(0.1) (10, 0, 0) + (sin 0.1, 1 - cos 0.1, 0)."""
    twist = np.array([1.0, 0, 0, 0, 0, 1.0])
    a = 0.1
    expected = np.array([10 * np.cos(a) + np.sin(a), 10 * np.sin(a) + 1 - np.cos(a), 0.0])
    out = deskew(np.array([[10.0, 0, 0]], np.float32), np.array([a]), twist)[0]
    np.testing.assert_allclose(out, expected, atol=2e-6)
    # Pure translation: a point measured later (sensor further forward) lies further ahead in the reference frame.
    out = deskew(np.array([[10.0, 0, 0]], np.float32), np.array([0.05]), np.array([20.0, 0, 0, 0, 0, 0]))[0]
    np.testing.assert_allclose(out, [11.0, 0, 0], atol=1e-6)
    # Any twist, any time: the engine's 4x4 exponential (se3_exp) applied point by point.
    rng = np.random.default_rng(2)
    p, t = _cloud(2000), rng.uniform(-0.1, 0.1, 2000)
    xi = np.array([25.0, -0.5, 0.3, 0.05, -0.04, np.radians(40)])
    ref = np.stack([(se3_exp(ti * xi) @ np.r_[pi.astype(np.float64), 1.0])[:3] for pi, ti in zip(p, t)])
    assert np.abs(deskew(p, t, xi) - ref).max() < 5e-5  # float32 points up to 69 m; measured 1.6e-5


# ------------------------------------------------------------------------------------------------ (c) simulator
def test_simulated_distortion_removed_with_ground_truth_twist():
    """A sweep driven at 20 m/s, 0.5 m/s sideways, 34 deg/s yaw (a constant body twist), simulated with and without
    --motion-distortion, same seed and scene. The distorted sweep deskewed with that twist lies on the undistorted
    surfaces: 90th-percentile point-to-plane distance measured 0.048 m (raw 0.195 m, twist with the wrong sign
    0.346 m); the rest is the sampling of different rays on edges. Azimuth-derived times equal the simulator's
    own per-point times (defaults: clockwise, sweep from 180 deg, stamp facing forward)."""
    from rdmnet_core.sim.sensors import get_sensor
    from rdmnet_core.sim.simulator import Simulator
    from rdmnet_core.sim.trajectory import Trajectory

    xi = np.array([20.0, 0.5, 0.0, 0.0, 0.0, 0.6])
    ts = np.arange(-1.0, 1.0001, 0.01)
    traj = Trajectory(ts, np.stack([se3_exp(t * xi) for t in ts]), "constant-twist")
    sensor = replace(get_sensor("hdl64"), range_noise_std=0.0, range_bias_std=0.0, elevation_bias_std_deg=0.0)
    ref = Simulator(traj, sensor, seed=3).scan_at(0.0, 0).scan.points  # full resolution, instantaneous
    dis = Simulator(traj, sensor.reduced(2, 2), seed=3, motion_distortion=True).scan_at(0.0, 0).scan

    timing = sweep_timing(dis, DeskewConfig())
    assert timing.source == "field" and abs(timing.reference_offset_s) < 1e-6
    az = sweep_timing(Scan(dis.stamp_ns, dis.points), DeskewConfig())
    assert az.source == "azimuth" and az.reference_offset_s == 0.0
    np.testing.assert_allclose(az.times, dis.time, atol=1e-6)

    tree = cKDTree(ref)
    _, nb = tree.query(ref, k=8)
    q = ref[nb] - ref[nb].mean(1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]

    def p90(points):
        _, i = tree.query(points)
        return float(np.percentile(np.abs(np.einsum("ij,ij->i", points - ref[i], normals[i])), 90))

    raw, fixed, wrong = (p90(deskew(dis.points, timing.times, tw)) for tw in (np.zeros(6), xi, -xi))
    assert raw > 0.15
    assert fixed < 0.08 and fixed < 0.4 * raw
    assert wrong > raw
    out, _ = deskew_scan(dis, xi, DeskewConfig())
    assert out.time is None and out.stamp_ns == dis.stamp_ns
    np.testing.assert_array_equal(out.points, deskew(dis.points, timing.times, xi))


# ------------------------------------------------------------------------------------------------ (d) real KITTI
@pytest.fixture(scope="module")
def kitti_points(kitti09):
    return np.fromfile(kitti09 / "velodyne" / "000010.bin", np.float32).reshape(-1, 4)[:, :3].copy()


@pytest.mark.parametrize("reference,lo,hi,offset", [("middle", -0.05, 0.05, 0.0), ("start", 0.0, 0.1, -0.05),
                                                    ("end", -0.1, 0.0, 0.05)])
def test_azimuth_times_on_kitti_scan(kitti_points, reference, lo, hi, offset):
    scan = Scan(0, kitti_points)
    times, source = point_times(scan, DeskewConfig(reference=reference))
    assert source == "azimuth" and times.dtype == np.float64 and times.shape == (len(scan),)
    assert lo - 1e-6 <= times.min() and times.max() <= hi + 1e-6
    assert times.max() - times.min() > 0.099  # a full revolution of points
    timing = sweep_timing(scan, DeskewConfig(reference=reference))
    assert timing.reference_offset_s == pytest.approx(offset)  # stamp = head facing forward = mid-sweep
    # Clockwise: time grows as the azimuth (counter-clockwise from x) falls, from 180 deg round to -180 deg.
    az = np.arctan2(kitti_points[:, 1], kitti_points[:, 0])
    order = np.argsort(az, kind="stable")
    assert np.all(np.diff(times[order]) <= 1e-7)
    forward = np.abs(az) < np.radians(1)
    assert np.abs(times[forward] + timing.reference_offset_s).max() < 0.1 / 360 * 1.01
    # Counter-clockwise from 0 deg: the opposite order, seam in front.
    ccw, _ = point_times(scan, DeskewConfig(rotation="ccw", start_angle_deg=0.0, reference="start"))
    turned = np.mod(az, 2 * np.pi)
    assert np.all(np.diff(ccw[np.argsort(turned, kind="stable")]) >= -1e-7)


# ------------------------------------------------------------------------------------------------ (e) time fields
def _msg(points, name, values, datatype, stamp_ns):
    """A duck-typed PointCloud2: x, y, z float32 and one time field."""
    dt = {FLOAT32: "<f4", FLOAT64: "<f8", UINT32: "<u4"}[datatype]
    rec = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (name, dt)])
    rec["x"], rec["y"], rec["z"], rec[name] = points[:, 0], points[:, 1], points[:, 2], values
    sec, nsec = divmod(stamp_ns, 10**9)
    return NS(header=NS(stamp=NS(sec=sec, nanosec=nsec), frame_id="lidar"), height=1, width=len(points),
              fields=[NS(name=n, offset=rec.dtype.fields[n][1], datatype=d, count=1)
                      for n, d in (("x", FLOAT32), ("y", FLOAT32), ("z", FLOAT32), (name, datatype))],
              is_bigendian=False, point_step=rec.dtype.itemsize, row_step=rec.nbytes, data=rec.tobytes(),
              is_dense=True)


STAMP = 1_700_000_000_123_456_789


@pytest.mark.parametrize("driver,name,datatype,values,offset", [
    # Ouster: uint32 ns since the stamp, stamp = first column -> middle is 50 ms after the stamp.
    ("ouster t ns", "t", UINT32, lambda f: np.round(f * 1e8), 0.05),
    # velodyne_driver: float32 s before the stamp, stamp = last packet.
    ("velodyne time s", "time", FLOAT32, lambda f: f * 0.1 - 0.1, -0.05),
    # Hesai: float64 absolute epoch seconds, stamp = mid-sweep.
    ("hesai absolute s", "timestamp", FLOAT64, lambda f: STAMP * 1e-9 + f * 0.1 - 0.05, 0.0),
    # Livox driver2: float64 absolute epoch ns, stamp = start.
    ("livox absolute ns", "timestamp", FLOAT64, lambda f: STAMP + f * 1e8, 0.05),
])
def test_field_times_units_and_stamp_position(kitti_points, driver, name, datatype, values, offset):
    pts = kitti_points[:20000]
    frac = np.linspace(0.0, 1.0, len(pts))
    scan = decode_pointcloud2(_msg(pts, name, values(frac), datatype, STAMP))
    assert scan.time is not None
    for reference, ref_frac in (("start", 0.0), ("middle", 0.5), ("end", 1.0)):
        timing = sweep_timing(scan, DeskewConfig(reference=reference))
        assert timing.source == "field", driver
        tol = 2e-6 if name != "timestamp" else 2e-5  # float64 epoch seconds: ~0.2 us resolution
        assert timing.reference_offset_s == pytest.approx(offset + (ref_frac - 0.5) * 0.1, abs=tol)
        np.testing.assert_allclose(timing.times, (frac - ref_frac) * 0.1, atol=tol)
        assert timing.reference_offset_ns == round(timing.reference_offset_s * 1e9)


def test_time_source_choice_and_stats(kitti_points):
    pts = kitti_points[:5000]
    zeros = Scan(0, pts, time=np.zeros(len(pts)))  # a driver writing a constant time field
    good = Scan(0, pts, time=np.linspace(0, 0.1, len(pts)))
    assert point_times(zeros, DeskewConfig())[1] == "azimuth"
    assert "constant field" in sweep_timing(zeros, DeskewConfig()).detail
    assert point_times(zeros, DeskewConfig(time_source="field"))[1] == "off"
    assert point_times(good, DeskewConfig(time_source="azimuth"))[1] == "azimuth"
    assert point_times(good, DeskewConfig(enabled=False)) == (None, "off")
    assert point_times(good, DeskewConfig(time_source="off")) == (None, "off")
    assert point_times(Scan(0, np.zeros((0, 3))), DeskewConfig())[1] == "off"
    same, timing = deskew_scan(good, np.ones(6), DeskewConfig(enabled=False))
    assert same is good and timing.source == "off"

    stats = DeskewStats(DeskewConfig())
    for s in (good, zeros, zeros):
        stats.update(sweep_timing(s, stats.config), 0.002)
    stats.update(sweep_timing(good, DeskewConfig(enabled=False)))
    d = stats.as_dict()
    assert d["scans_by_source"] == {"field": 1, "azimuth": 2, "off": 1}
    assert d["reference"] == "middle" and d["last_source"] == "off"
    assert stats.diagnostic_values()["deskew scans (azimuth)"] == "2"
    stats.reset()
    assert sum(stats.as_dict()["scans_by_source"].values()) == 0


@pytest.mark.parametrize("kwargs", [dict(time_source="stamp"), dict(reference="begin"), dict(rotation="left"),
                                    dict(sweep_period=0.0), dict(sweep_period=float("nan")),
                                    dict(min_field_span=1.0, max_field_span=0.5)])
def test_config_validation(kwargs):
    with pytest.raises(ValueError):
        DeskewConfig(**kwargs)


def test_input_validation():
    with pytest.raises(ValueError):
        deskew(np.zeros((4, 2), np.float32), np.zeros(4), np.zeros(6))
    with pytest.raises(ValueError):
        deskew(np.zeros((4, 3), np.float32), np.zeros(3), np.zeros(6))
    with pytest.raises(ValueError):
        deskew(np.zeros((4, 3), np.float32), np.zeros(4), np.full(6, np.nan))
    assert deskew(np.zeros((0, 3), np.float32), np.zeros(0), np.ones(6)).shape == (0, 3)


@pytest.mark.parametrize("rate", ["last_step", "smoothed", "auto"])
def test_engine_turns_the_sweep_with_the_last_steps_rotation(rate):
    """rotation_rate last_step: the angular velocity of the constant-velocity deskewing is the last tracked step's
    (the smoothed prior lags a turn by about a step); the translation stays the smoothed prior's; with no step
    known (first scans, after a gap) the smoothed prior's. auto: last_step for scans up to
    last_step_max_interval apart (10 Hz), smoothed for scans further apart (1 Hz, one step spans a bend)."""
    from rdmnet_core.odometry import OdometryConfig, OdometryEngine, _Motion
    from rdmnet_core.registration import RegistrarConfig, make_registrar

    eng = OdometryEngine(OdometryConfig(deskew=DeskewConfig(rotation_rate=rate)),
                         make_registrar(RegistrarConfig(kind="icp")))
    smoothed = np.array([10.0, 0.1, 0.0, 0.0, 0.01, 0.2])
    m = _Motion(stamp_ns=0, pose=np.eye(4), covariance=np.eye(6), base_pose=np.eye(4), velocity=smoothed,
                velocity_known=True, step_rate=np.array([0.0, 0.02, 0.5]))
    last = np.r_[smoothed[:3], 0.0, 0.02, 0.5]
    for dt in (0.1, 1.0):
        expect = last if rate == "last_step" or (rate == "auto" and dt <= 0.2) else smoothed
        np.testing.assert_array_equal(eng._deskew_twist(m, dt), expect)
    m.step_rate = None
    np.testing.assert_array_equal(eng._deskew_twist(m, 0.1), smoothed)
    with pytest.raises(ValueError, match="rotation_rate"):
        DeskewConfig(rotation_rate="latest")

"""Deskewing (rdmnet_core.deskew): SE(3) convention, time sources, reference instants, against the simulator's
motion distortion and on a real KITTI HDL-64E scan."""
import logging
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


@pytest.mark.parametrize("reference,lo,hi,offset", [("stamp", -0.05, 0.05, 0.0), ("middle", -0.05, 0.05, 0.0),
                                                    ("start", 0.0, 0.1, -0.05), ("end", -0.1, 0.0, 0.05)])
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
    # reference stamp (the default): the decoded times as they are, the stamp kept whatever the driver convention.
    timing = sweep_timing(scan, DeskewConfig())
    assert timing.source == "field" and timing.reference_offset_ns == 0 and not timing.untrusted_field
    np.testing.assert_array_equal(timing.times, scan.time)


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
    assert d["reference"] == "stamp" and d["last_source"] == "off" and d["untrusted_time_field"] == 0
    assert stats.diagnostic_values()["deskew scans (azimuth)"] == "2"
    stats.reset()
    assert sum(stats.as_dict()["scans_by_source"].values()) == 0


# ------------------------------------------------------------------------------------------------ (f) output stamps
@pytest.fixture(scope="module")
def kitti_sweeps(kitti09):
    """The first three kitti09 scans (real HDL-64E geometry), stamped with times.txt on an epoch base."""
    times = [float(t) for t in (kitti09 / "times.txt").read_text().split()]
    out = []
    for k, frame in enumerate((kitti09 / "frames.txt").read_text().split()[:3]):
        pts = np.fromfile(kitti09 / "velodyne" / f"{frame}.bin", np.float32).reshape(-1, 4)[:, :3].copy()
        out.append((STAMP + int(round(times[k] * 1e9)), pts))
    return out


def _turn_fraction(points):
    """Fraction [0, 1) of a clockwise turn starting behind the sensor at which the head sees each point."""
    return np.mod(np.pi - np.arctan2(points[:, 1], points[:, 0]), 2 * np.pi) / (2 * np.pi)


def _engine(**deskew):
    from rdmnet_core.odometry import OdometryConfig, OdometryEngine
    from rdmnet_core.registration import GicpConfig, GicpRegistrar

    return OdometryEngine(OdometryConfig(pose_history=10, deskew=DeskewConfig(**deskew)), GicpRegistrar(GicpConfig()))


@pytest.mark.parametrize("reference", [None, "middle"])
def test_engine_output_stamp_with_ouster_time_field(kitti_sweeps, reference):
    """Ouster-like clouds (uint32 ``t``, ns since the stamp, 0-99 ms: the stamp is the first column). By default
    (reference stamp) every estimate, the trajectory and the keyframe carry the cloud's stamp exactly, so
    exact-time sync and TF at the cloud stamp find them; ``reference: middle`` still moves them to mid-sweep
    (+49.5 ms), as before."""
    eng = _engine(**({} if reference is None else {"reference": reference}))
    stamps = []
    for i, (stamp, pts) in enumerate(kitti_sweeps):
        scan = decode_pointcloud2(_msg(pts, "t", np.round(_turn_fraction(pts) * 99e6), UINT32, stamp), index=i)
        assert scan.time.min() < 1e-3 and scan.time.max() > 0.098  # a whole turn of real points
        mid_ms = 1e3 * (scan.time.min() + scan.time.max()) / 2
        assert mid_ms == pytest.approx(49.5, abs=0.5)
        offset_ms = 0.0 if reference is None else mid_ms
        est = eng.process(scan).estimate
        assert est is not None, i
        stamps.append(est.stamp_ns)
        assert abs(est.stamp_ns - stamp - offset_ms * 1e6) <= 1e3, (i, est.stamp_ns - stamp)  # within 1 us
        assert est.keyframe_stamp_ns == stamps[0] or est.scan_index == 0
    if reference is None:
        assert stamps == [s for s, _ in kitti_sweeps]  # exact, to the ns
    np.testing.assert_array_equal(eng.trajectory()[0], stamps)
    d = eng.stats["deskew"]
    assert d["scans_by_source"]["field"] == 3 and d["untrusted_time_field"] == 0
    assert d["reference_offset_s"] == pytest.approx(offset_ms * 1e-3, abs=1e-6)  # the last scan's


def test_time_field_on_another_clock_is_not_trusted(kitti_sweeps, caplog):
    """A float ``t`` in seconds since sensor boot (3600.0-3600.1 s): not epoch-sized and not near the stamp, so the
    decoder reads it as an offset from the stamp, an hour away. Not trusted: deskewed from the azimuth instead, the
    stamp kept, every scan counted (summary.json, diagnostics), one warning for the stream."""
    eng = _engine()
    with caplog.at_level(logging.WARNING, logger="rdmnet_core.deskew"):
        for i, (stamp, pts) in enumerate(kitti_sweeps):
            boot = 3600.0 + _turn_fraction(pts) * 0.1
            scan = decode_pointcloud2(_msg(pts, "t", boot, FLOAT64, stamp), index=i)
            # read as relative seconds (the frames lack a few points right behind the car: not exactly 3600.0)
            assert scan.time.min() == pytest.approx(3600.0, abs=1e-3) and scan.time.max() < 3600.1
            est = eng.process(scan).estimate
            assert est is not None and est.stamp_ns == stamp, i
    d = eng.stats["deskew"]
    assert d["untrusted_time_field"] == 3 and d["scans_by_source"] == {"field": 0, "azimuth": 3, "off": 0}
    assert "another clock" in d["last_detail"]
    assert eng.deskew_stats.diagnostic_values()["deskew scans with untrusted time field"] == "3"
    warned = [r for r in caplog.records if r.name == "rdmnet_core.deskew" and r.levelno == logging.WARNING]
    assert len(warned) == 1 and "time field ignored" in warned[0].getMessage()


@pytest.mark.parametrize("lo,hi,trusted", [
    (0.0, 0.099, True),      # Ouster: stamp at the sweep start
    (-0.1, 0.0, True),       # velodyne_driver: stamp at the last packet
    (-0.15, -0.05, True),    # stamp 50 ms after the sweep (driver latency): within one period
    (0.15, 0.25, False),     # sweep starting 150 ms after the stamp
    (-0.35, -0.25, False),
    (3600.0, 3600.1, False),  # seconds since sensor boot, read as offsets
])
def test_time_field_trust_bound(kitti_points, lo, hi, trusted):
    scan = Scan(STAMP, kitti_points[:5000], time=np.linspace(lo, hi, 5000))
    timing = sweep_timing(scan, DeskewConfig())
    assert timing.untrusted_field is (not trusted) and timing.reference_offset_s == 0.0
    assert timing.source == ("field" if trusted else "azimuth")
    only_field = sweep_timing(scan, DeskewConfig(time_source="field", reference="middle"))
    assert only_field.source == ("field" if trusted else "off") and only_field.untrusted_field is (not trusted)
    assert only_field.reference_offset_s == (pytest.approx((lo + hi) / 2) if trusted else 0.0)
    # The bound is the configured period: at 2 Hz (0.5 s) only the hour-away sweep is out.
    assert sweep_timing(scan, DeskewConfig(sweep_period=0.5)).untrusted_field is (lo > 1.0)


def test_absolute_times_on_a_disagreeing_clock_are_not_trusted(kitti_points):
    """Hesai-like float64 epoch seconds from a sensor clock 5 s behind the header's: the decoder subtracts the stamp
    (absolute seconds), the sweep then lies 5 s before the stamp: not trusted, the stamp is not moved 5 s."""
    pts = kitti_points[:5000]
    f = np.linspace(0.0, 1.0, len(pts))
    scan = decode_pointcloud2(_msg(pts, "timestamp", STAMP * 1e-9 - 5.0 + f * 0.1 - 0.05, FLOAT64, STAMP))
    assert scan.time.max() == pytest.approx(-4.95, abs=1e-4)
    for reference in ("stamp", "middle"):
        timing = sweep_timing(scan, DeskewConfig(reference=reference))
        assert timing.untrusted_field and timing.source == "azimuth"
        assert timing.reference_offset_s == pytest.approx(0.0, abs=1e-12)  # KITTI-like azimuth: stamp = mid-sweep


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

"""Standing still for 15 s on real scans (issue #31): the still source (rdmnet_core.sources.still) and the default
engine on it, outdoors (the norlab robot's 14 real scans) and indoors (a real Velodyne scan, median range 4 m)."""
import numpy as np
import pytest

from rdmnet_core.config_io import ConfigError
from rdmnet_core.evaluation import pose_error
from rdmnet_core.odometry import OdometryConfig, OdometryEngine
from rdmnet_core.registration import make_registrar, make_tracker
from rdmnet_core.registration.factory import RegistrarConfig
from rdmnet_core.sources import open_source
from rdmnet_core.sources.still import StillConfig, StillSource, add_sensor_noise, forth_and_back, \
    load_base_scans, write_still_sequence
from rdmnet_core.tracking import tracker_scale
from rdmnet_core.types import EstimateStatus, Scan


def _source(shared_data, which, **kw):
    return StillSource.from_shared(which, StillConfig(**kw), shared=str(shared_data.parent))


def test_still_source_noise_order_and_truth(shared_data, tmp_path):
    src = _source(shared_data, "norlab", scans=30, seed=3)
    assert list(forth_and_back(4, 9)) == [0, 1, 2, 3, 2, 1, 0, 1, 2]  # real neighbours only, no 3 -> 0 jump
    assert list(src.order[12:16]) == [12, 13, 12, 11]
    assert np.allclose(np.diff(src.stamps_ns), 100_000_000) and np.allclose(src.ground_truth.poses, np.eye(4))
    scans = list(src)
    base = src.base[0][:, :3].astype(np.float64)
    s = scans[0]
    # the first scan is base scan 0 less ~3 % of its points, each moved along its own ray by ~1.5 cm
    assert 0.02 < 1.0 - len(s.points) / len(base) < 0.04
    _, keep = add_sensor_noise(src.base[0], np.random.default_rng(3), 0.015, 0.03)  # the same draws
    kept = base[keep]
    r0, r1 = np.linalg.norm(kept, axis=1), np.linalg.norm(s.points.astype(np.float64), axis=1)
    ok = r0 > 0
    assert 0.013 < np.std(r1[ok] - r0[ok]) < 0.017
    unit = kept[ok] / r0[ok, None]
    off_ray = s.points[ok] - unit * (unit * s.points[ok]).sum(1, keepdims=True)
    assert np.abs(off_ray).max() < 1e-3  # along the ray only (float32 rounding at up to 195 m)
    assert not np.array_equal(scans[0].points[:100], list(src)[1].points[:100])  # fresh noise per scan
    assert np.array_equal(list(src)[0].points, s.points)  # the same seed: the same sequence
    # written as a KITTI folder it reads back the same, with identity ground truth
    out = write_still_sequence(_source(shared_data, "indoor", scans=3), tmp_path / "still")
    back = list(open_source(out))
    again = list(_source(shared_data, "indoor", scans=3))
    assert len(back) == 3 and np.array_equal(back[2].points, again[2].points)
    assert np.allclose(open_source(out).ground_truth.poses, np.eye(4))
    assert write_still_sequence(_source(shared_data, "indoor", scans=3), out) == out  # identical: kept
    with pytest.raises(FileExistsError):
        write_still_sequence(_source(shared_data, "indoor", scans=4), out)
    with pytest.raises(ConfigError):
        StillConfig(dropout=1.0)
    with pytest.raises(ConfigError):
        StillConfig(range_sigma=float("nan"))


def _max_offset(estimates):
    errs = np.array([pose_error(e.pose, np.eye(4)) for e in estimates])  # (rot deg, trans m) from the truth
    return errs[:, 1].max(), errs[:, 0].max()


@pytest.mark.parametrize("tracker", ["local_map", "keyframe"])
@pytest.mark.parametrize("which", ["norlab", "indoor"])
def test_engine_stands_still_for_15_s(shared_data, which, tracker):
    """The issue's target: 150 scans at 10 Hz, every pose within 2 cm / 0.2 deg of the start, no keyframe beyond
    the first, no recovery; with the default tracker (local_map) and the keyframe one. Measured before the still
    state and the scale (keyframe tracker): norlab 2.37 cm, a network recovery (the second scan); indoor
    1.60 cm / 0.154 deg, the same recovery. Both trackers take the second scan for a still start, not a recovery."""
    src = _source(shared_data, which)
    reg = RegistrarConfig()  # the default: the shipped network, GICP tracking
    eng = OdometryEngine(OdometryConfig(tracker=tracker), make_registrar(reg), tracker=make_tracker(reg))
    est = [eng.process(s).estimate for s in src]
    trans, rot = _max_offset(est)
    # measured: keyframe norlab 1.51 cm / 0.044 deg (the recording itself jitters ~1 cm), indoor 0.22 cm /
    # 0.014 deg (0.38 cm / 0.033 deg at the linear rule's 0.67 x); local_map norlab 1.79 cm / 0.051 deg (1.45 cm
    # with fine map voxels of 0.2 x, before b0a843c; 1.98 cm when still scans were refined at the coarser resolution
    # of the source point budget), indoor 0.10 / 0.006 (0.18 / 0.007 with 0.2 x)
    assert trans < 0.02 and rot < 0.2, (trans, rot)
    if tracker == "local_map" and which == "norlab":
        assert trans < 0.019, trans  # 0.1 cm above the measured: a regression to the budget's cloud (1.98 cm) fails it
    s = eng.stats
    assert s["keyframes"] == 1 and sum(e.is_keyframe for e in est) == 1
    assert s["recoveries"]["attempted"] == 0 and s["degraded"] == 0 and s["keyframe_resets"] == 0
    assert s["pose_sources"] == {"init": 1, "tracking": len(est) - 1}
    assert s["still_scans"] >= len(est) - 1 - OdometryConfig().still_window
    if tracker == "local_map":
        return
    if which == "indoor":  # scale from the 4 m median range: (4 / 6) ** 2, 0.45 x the street's sizes
        assert 0.4 < eng._keyframe.scale < 0.5 and eng._tracker.config.max_correspondence_distance < 0.5
    else:  # outdoors (20.6 m): the KITTI sizes as they were
        assert eng._keyframe.scale == 1.0 and eng._tracker.config.max_correspondence_distance == 1.0
    eng.reset()  # the tracker's own sizes come back
    assert eng._tracker.config.max_correspondence_distance == 1.0


@pytest.mark.parametrize("tracker", ["local_map", "keyframe"])
def test_indoor_pair_registers(shared_data, tracker):
    """The real indoor pair (0.49 m apart) through the engine with GICP: each tracker lands within 3 cm / 0.5 deg
    of small_gicp's fine estimate (keyframe, scaled: measured 1.7 cm / 0.26 deg at 0.45 x, 1.7 cm / 0.34 deg at
    0.67 x; KITTI sizes: 4.3 cm / 0.71 deg; local_map: 0.7 cm / 0.29 deg)."""
    folder = shared_data / "velodyne_indoor_pair"
    T = np.loadtxt(folder / "T_target_source_small_gicp.txt")  # an estimate, not ground truth
    base = load_base_scans(folder)
    eng = OdometryEngine(OdometryConfig(tracker=tracker), make_registrar(RegistrarConfig(kind="icp")))
    est = [eng.process(Scan(stamp_ns=i * 100_000_000, points=b[:, :3], index=i, motion_compensated=True)).estimate
           for i, b in enumerate(base)]
    rot, trans = pose_error(est[1].pose, T)
    assert trans < 0.03 and rot < 0.5, (trans, rot)
    assert est[1].status == EstimateStatus.OK and eng.stats["registered"] == 1
    if tracker == "keyframe":
        assert eng._keyframe.scale < 0.75
    else:  # the local map's keyframe GICP (full-resolution edges) follows the scene by the same rule
        r = np.linalg.norm(base[0][:, :3].astype(np.float64), axis=1)
        s = max((np.median(r[r >= 0.3]) / 6.0) ** 2, 0.25)
        icp = RegistrarConfig().icp
        assert 0.25 <= s < 0.6  # median range 3.8-4 m
        c = eng._tracker.config
        assert c.downsampling_resolution == pytest.approx(icp.downsampling_resolution * s)
        assert c.max_correspondence_distance == pytest.approx(icp.max_correspondence_distance * s)
        assert c.source_resolution == pytest.approx(icp.source_resolution * s)


def test_still_settings_are_checked():
    with pytest.raises(ValueError, match="still_window"):
        OdometryConfig(still_window=1)
    with pytest.raises(ConfigError):
        OdometryConfig(min_scale=0.0)
    with pytest.raises(ConfigError):
        OdometryConfig(scale_reference_range=-1.0)
    with pytest.raises(ConfigError):
        OdometryConfig(scale_exponent=0.5)  # a small scene would shrink less than its range


def test_tracker_scale_square_below_the_street_with_a_floor():
    """The default rule (issue #31 indoor sweep): 1 from the 6 m reference up (every real KITTI scan), the square
    of median / reference below it (a 4.08 m room: 0.46 x), never below 0.25 (the 1.6 m corridor)."""
    c = OdometryConfig()
    scale = lambda m: tracker_scale(m, c.scale_reference_range, c.min_scale, c.scale_exponent)  # noqa: E731
    assert scale(6.5) == 1.0 and scale(9.8) == 1.0 and scale(6.0) == 1.0
    assert scale(4.08) == pytest.approx((4.08 / 6.0) ** 2) and 0.45 < scale(4.08) < 0.47
    assert scale(1.62) == 0.25 and scale(0.01) == 0.25
    assert tracker_scale(3.0, 6.0, 0.1) == pytest.approx(0.5)  # exponent 1: the linear rule
    with pytest.raises(ValueError, match="exponent"):
        tracker_scale(3.0, 6.0, 0.1, float("nan"))

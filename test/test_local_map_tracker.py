"""rdmnet_core.tracking.LocalMapTracker on real data: still sensors stay still, KITTI drift is bounded (issue #31)."""
import numpy as np
import pytest

from rdmnet_core.config_io import ConfigError
from rdmnet_core.evaluation import pose_error, trajectory_metrics
from rdmnet_core.pointcloud2 import read_fields, read_pcd
from rdmnet_core.sources import open_source
from rdmnet_core.tracking import LocalMapTracker, LocalMapTrackerConfig


def _track(tracker, clouds):
    results = []
    for pts in clouds:
        res = tracker.register(pts)
        tracker.update(pts, res.pose)
        results.append(res)
    return results


def _max_offsets(results):
    errs = np.array([pose_error(r.pose, results[0].pose) for r in results])  # (rot deg, trans m)
    return errs[:, 1].max(), errs[:, 0].max()


def test_still_outdoor_norlab_default_config(shared_data):
    files = sorted((shared_data / "norlab_standstill_14scans" / "velodyne").glob("*.bin"))
    clouds = [np.fromfile(f, np.float32).reshape(-1, 4)[:, :3] for f in files]
    tracker = LocalMapTracker()  # defaults: body, voxels and refinement all derived from the scan
    results = _track(tracker, clouds)
    trans, rot = _max_offsets(results)
    # measured 1.59 cm, 0.050 deg (with fine voxels of 0.2 x: 1.42 cm); the coarse 4 m voxels alone 3.6 cm
    # (refine_voxel_ratio 0)
    assert trans < 0.02 and rot < 0.2, (trans, rot)
    # the robot's body (~10 % of the points, within ~2 m) is dropped by the derived min range (0.1 x 20.6 m)
    assert 1.8 < tracker.sizes.min_range < 2.5
    assert tracker.stats.dropped_points >= 0.08 * sum(len(c) for c in clouds)
    assert tracker.stats.refined >= len(clouds) - 2 and all(r.refined for r in results[1:])
    assert results[-1].still and tracker.still
    assert tracker.stats.still_updates_skipped >= len(clouds) - 2 * tracker.config.still_window
    assert all(r.converged for r in results)
    # the point budget (max_source_points) coarsens the moving scans' cloud (0.56 m here, ~12k points), but a scan
    # that moved less than the still bound is refined at the fine resolution (0.4 m, ~15.5k points): in the 15 s
    # still engine test 1.45 cm worst against 1.98 cm with the budget's cloud
    fine = tracker.sizes.refine_voxel_size * tracker.config.refine_source_ratio
    assert tracker.sizes.source_resolution > 1.2 * fine
    assert tracker._cached[3].size() > 1.2 * tracker._cached[1].size()


def _indoor_points(shared_data):
    msg = read_pcd(sorted((shared_data / "velodyne_indoor_pair").glob("*.pcd"))[0])
    f = read_fields(msg, ["x", "y", "z"])
    return np.stack([f["x"], f["y"], f["z"]], 1).astype(np.float64)


def test_still_indoor_repeated_with_noise_default_config(shared_data):
    pts = _indoor_points(shared_data)  # includes invalid (0, 0, 0) returns: min_range drops them
    rng = np.random.default_rng(7)
    clouds = [pts + rng.normal(0.0, 0.015, pts.shape) for _ in range(20)]
    tracker = LocalMapTracker()
    results = _track(tracker, clouds)
    trans, rot = _max_offsets(results)
    assert trans < 0.0025 and rot < 0.05, (trans, rot)  # measured 0.10 cm, 0.011 deg (unrefined 0.32 cm, 0.024)
    assert tracker.still and sum(r.still for r in results) >= 20 - tracker.config.still_window
    # scale-adaptive: the indoor map is far finer than the street's (~3 m)
    assert tracker.sizes.voxel_size < 1.5 and tracker.sizes.still_translation < 0.03
    assert tracker.stats.dropped_points > 0


def test_kitti00_drift_against_ground_truth(kitti00):
    source = open_source(kitti00(0, 0))  # all 100 real scans, 174 m, ~1.8 m apart
    scans = list(source)
    tracker = LocalMapTracker()
    results = _track(tracker, [s.points for s in scans])
    gt = source.ground_truth
    poses = np.array([r.pose for r in results])
    m = trajectory_metrics(gt.stamps_ns, poses, gt.stamps_ns, gt.poses)
    # measured 1.11 % / 1.14 deg per 100 m (refining every scan; only while slow: 0.79 % / 1.22, but a 10 m RPE of
    # 2.80 % against 2.14 %: the recorded poses' own error dominates this 174 m stretch); KISS-ICP on the same scans
    # 0.87 % / 1.07, end 1.9 m. The bound: 1.35 x KISS-ICP's
    assert m["kitti_drift"]["trans_percent"] < 1.2
    assert m["kitti_drift"]["rot_deg_per_100m"] < 2.0
    assert m["end_pose_error"]["trans_m"] < 2.5
    assert not any(r.still for r in results)  # a car at ~8 m/s is never still
    assert 2.5 < tracker.sizes.voxel_size < 3.5  # derived from the street's 9.7 m median range
    # every scan refined on the fine map (0.15 x the 3.1 m voxels)
    assert tracker.stats.refined >= len(results) - 2
    assert tracker.fine_map.voxel_size == pytest.approx(0.15 * tracker.sizes.voxel_size)
    assert tracker.stats.dropped_points == 0  # the derived 0.97 m min range drops nothing of a street
    assert sum(r.converged for r in results) >= len(results) - 2


def test_kitti09_relative_poses(kitti09):
    source = open_source(kitti09)
    scans = list(source)
    results = _track(LocalMapTracker(), [s.points for s in scans])
    gt = source.ground_truth
    for i in range(1, len(scans)):
        rel_est = np.linalg.inv(results[i - 1].pose) @ results[i].pose
        rot, trans = pose_error(rel_est, gt.relative(i - 1, i))
        assert trans < 0.1 and rot < 0.2, (i, trans, rot)


def test_config_ranges_and_bad_input(kitti09):
    with pytest.raises(ConfigError):
        LocalMapTrackerConfig(voxel_size=-1.0)
    with pytest.raises(ConfigError):
        LocalMapTrackerConfig(still_window=1)
    with pytest.raises(ValueError):
        LocalMapTrackerConfig(min_voxel_size=2.0, max_voxel_size=1.0)
    with pytest.raises(ConfigError):
        LocalMapTrackerConfig(min_range_ratio=0.9)  # would drop the scene itself
    with pytest.raises(ConfigError):
        LocalMapTrackerConfig(refine_voxel_ratio=1.5)
    tracker = LocalMapTracker()
    with pytest.raises(ValueError):
        tracker.register(np.zeros((10, 2)))
    pts = next(iter(open_source(kitti09))).points.astype(np.float64)
    first = tracker.register(pts)
    tracker.update(pts, first.pose)
    with pytest.raises(ValueError):
        tracker.register(pts, initial_guess=np.full((4, 4), np.nan))
    # a scan of NaNs and near points only: skipped, counted, pose = the guess, never a crash
    bad = np.vstack([np.full((50, 3), np.nan), np.zeros((50, 3))])
    res = tracker.register(bad, initial_guess=np.eye(4))
    assert not res.converged and "valid points" in res.reason and np.allclose(res.pose, np.eye(4))
    assert tracker.stats.skipped_scans == 1 and tracker.stats.dropped_points >= 100
    assert tracker.update(bad, np.eye(4)) is False
    tracker.reset()
    assert tracker.sizes is None and tracker.map is None

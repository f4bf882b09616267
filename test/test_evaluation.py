"""Trajectory metrics: analytic cases, an independent loop implementation of the KITTI devkit on real KITTI
ground-truth trajectories, and pose interpolation."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rdmnet_core.evaluation import (ate, interpolate_poses, kitti_drift, match_trajectories, pair_metrics,
                                    path_distances, pose_error, rpe_per_distance, rpe_per_frame,
                                    trajectory_metrics, umeyama_alignment)
from rdmnet_core.geometry import inverse, make_transform


def straight(n=1201, step=1.0):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return poses


def random_rigid(rng):
    return make_transform(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 10, 3))


@pytest.fixture(scope="module")
def kitti_gt(shared_data):
    """Seq 07 official ground truth (1101 poses, ~695 m, loops and turns), as 4x4 poses + stamps."""
    table = np.loadtxt(shared_data / "kitti_odometry_gt_poses" / "07.txt")
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :4] = table[:, 1:].reshape(-1, 3, 4)
    return (table[:, 0] * 1e9).astype(np.int64), poses


def devkit_reference(est, gt, lengths=(100, 200, 300, 400, 500, 600, 700, 800), step=10):
    """Plain-loop transcription of the KITTI devkit's calcSequenceErrors (evaluate_odometry.cpp) semantics."""
    dist = [0.0]
    for i in range(1, len(gt)):
        dist.append(dist[-1] + np.linalg.norm(gt[i][:3, 3] - gt[i - 1][:3, 3]))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), step):
        for length in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            err = np.linalg.inv(delta_est) @ delta_gt
            d = 0.5 * (np.trace(err[:3, :3]) - 1.0)
            r_errs.append(np.arccos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(err[:3, 3]) / length)
    return 100 * np.mean(t_errs), np.degrees(np.mean(r_errs)) * 100, len(t_errs)


def drifted(gt, scale=1.01, yaw_per_m=np.radians(0.01), seed=0):
    """An estimate built by chaining the ground truth's relative motions with a scale error, a yaw drift
    proportional to distance and small noise (what a drifting odometry does)."""
    rng = np.random.default_rng(seed)
    est = [np.eye(4)]
    for a, b in zip(gt[:-1], gt[1:]):
        rel = inverse(a) @ b
        d = np.linalg.norm(rel[:3, 3])
        noise = Rotation.from_rotvec(rng.normal(0, 1e-4, 3)).as_matrix()
        bias = Rotation.from_euler("y", yaw_per_m * d).as_matrix()  # KITTI cam0: y is down, the yaw axis
        U, _, Vt = np.linalg.svd(rel[:3, :3])  # the 7-digit GT is orthonormal to 1e-7 only: keep the chain rigid
        rel = make_transform(U @ Vt @ bias @ noise, rel[:3, 3] * scale)
        est.append(est[-1] @ rel)
    return np.stack(est)


def test_umeyama_recovers_a_rigid_transform():
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 20, (200, 3))
    T = random_rigid(rng)
    moved = pts @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(umeyama_alignment(pts, moved), T, atol=1e-9)


def test_ate_is_invariant_to_a_global_transform_and_measures_noise():
    rng = np.random.default_rng(2)
    gt = straight(500, 0.5)
    gt[:, 1, 3] = 5 * np.sin(np.arange(500) / 40)
    T = random_rigid(rng)
    est = T[None] @ gt
    assert ate(est, gt)["rmse_m"] < 1e-9
    noisy = est.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.1, (500, 3))
    # 3-D noise of 0.1 m per axis: RMSE ~ 0.1 * sqrt(3) (alignment absorbs a little of it).
    assert abs(ate(noisy, gt)["rmse_m"] - 0.1 * np.sqrt(3)) < 0.02


def test_rpe_per_frame_and_per_distance_analytic():
    gt = straight(101, 1.0)
    est = gt.copy()
    est[:, 0, 3] *= 1.05  # 5 % scale error: 5 cm per 1 m step, 0.5 m per 10 m
    rpe = rpe_per_frame(est, gt)
    assert rpe["pairs"] == 100 and np.isclose(rpe["trans_rmse_m"], 0.05) and rpe["rot_rmse_deg"] < 1e-9
    rpd = rpe_per_distance(est, gt, 10.0)
    assert np.isclose(rpd["trans_rmse_m"], 0.5) and np.isclose(rpd["trans_percent"], 5.0)
    assert rpd["pairs"] == 91
    assert rpe_per_distance(est, gt, 1000.0) is None


def test_kitti_drift_analytic_straight_line():
    gt = straight(1201, 1.0)
    est = gt.copy()
    est[:, 0, 3] *= 1.02
    d = kitti_drift(est, gt)
    assert np.isclose(d["trans_percent"], 2.0, rtol=0.02) and d["rot_deg_per_100m"] < 1e-6
    # Segment counts: every 10th frame as start, a segment of L needs a frame with dist > start + L.
    assert d["per_length"]["800"]["segments"] == len(range(0, 1200 - 800, 10))
    assert kitti_drift(straight(50), straight(50)) is None


def test_kitti_drift_matches_devkit_loop_on_real_trajectory(kitti_gt):
    _, gt = kitti_gt
    est = drifted(gt)
    ref_t, ref_r, ref_n = devkit_reference(est, gt)
    d = kitti_drift(est, gt)
    assert d["segments"] == ref_n and ref_n > 300
    assert np.isclose(d["trans_percent"], ref_t, rtol=1e-9)
    assert np.isclose(d["rot_deg_per_100m"], ref_r, rtol=1e-6, atol=1e-9)
    # The injected drift shows with the expected size: ~1 % scale, 1 deg per 100 m of yaw.
    assert 0.8 < d["trans_percent"] < 3.0 and 0.9 < d["rot_deg_per_100m"] < 1.1
    assert kitti_drift(gt, gt)["trans_percent"] < 1e-6


def test_trajectory_metrics_on_real_trajectory(kitti_gt):
    stamps, gt = kitti_gt
    est = drifted(gt, scale=1.0, yaw_per_m=0.0)
    m = trajectory_metrics(stamps, est, stamps, gt)
    assert m["matched_poses"] == len(gt)
    assert 690 < m["path_length_m"] < 700
    assert m["ate"]["rmse_m"] < 5.0 and m["kitti_drift"]["segments"] > 300
    exact = trajectory_metrics(stamps, gt, stamps, gt)
    assert exact["ate"]["rmse_m"] < 1e-6 and exact["end_pose_error"]["trans_m"] < 1e-6
    assert exact["rpe_per_frame"]["trans_rmse_m"] < 1e-6
    short = trajectory_metrics(stamps[:20], gt[:20], stamps, gt)
    assert short["kitti_drift"] is None and "kitti_drift_note" in short


def test_small_rotation_errors_survive_seven_digit_matrices():
    """KITTI's 3x4 text poses are orthonormal to ~1e-7 only; a 0.02 deg error must not read as 0."""
    R = Rotation.from_euler("z", 0.02, degrees=True).as_matrix()
    T = make_transform(np.round(R @ Rotation.from_euler("x", 5, degrees=True).as_matrix(), 7), [0, 0, 0])
    G = make_transform(np.round(Rotation.from_euler("x", 5, degrees=True).as_matrix(), 7), [0, 0, 0])
    assert abs(pose_error(T, G)[0] - 0.02) < 1e-3


def test_interpolation_and_matching():
    stamps = np.array([0, 100, 200], np.int64) * 1_000_000
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1, :3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    poses[1, 0, 3] = 1.0
    poses[2, :3, :3] = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    poses[2, 0, 3] = 2.0
    q = np.array([50, 100, 150, 250, -10], np.int64) * 1_000_000
    valid, out = interpolate_poses(stamps, poses, q)
    assert valid.tolist() == [True, True, True, False, False]
    assert np.isclose(out[0, 0, 3], 0.5)
    assert np.isclose(np.degrees(Rotation.from_matrix(out[2, :3, :3]).magnitude()), 15.0)
    valid_gap, _ = interpolate_poses(stamps, poses, q, max_gap_ns=50_000_000)
    assert valid_gap.tolist() == [False, True, False, False, False]  # exact hits stay valid
    s, e, g = match_trajectories(q[:3], out[:3], stamps, poses)
    np.testing.assert_allclose(e[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g, e, atol=1e-9)


def test_pair_metrics_recall_thresholds():
    gt = np.tile(np.eye(4), (4, 1, 1))
    est = gt.copy()
    est[1, 0, 3] = 1.9  # inside RTE < 2 m
    est[2, 0, 3] = 2.1  # outside
    est[3, :3, :3] = Rotation.from_euler("z", 6, degrees=True).as_matrix()  # RRE > 5 deg
    m = pair_metrics(est, gt)
    assert m["pairs"] == 4 and np.isclose(m["rr"], 0.5)
    assert np.isclose(m["rte_max_m"], 2.1) and np.isclose(m["rre_max_deg"], 6.0)


def test_path_distances():
    np.testing.assert_allclose(path_distances(straight(4, 2.0)), [0, 2, 4, 6])

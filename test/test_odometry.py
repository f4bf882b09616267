"""OdometryEngine on real KITTI seq 09 frames (official ground truth) and on a synthetic ring drive.

Accuracy uses the classical small_gicp registrar ("any registrar that implements the same interface"): no trained
RDMNet exists yet. The network itself is exercised for mechanics with the golden random-weight checkpoint.
"""
import dataclasses

import numpy as np
import pytest

from rdmnet_core.evaluation import pose_error
from rdmnet_core.geometry import inverse, make_transform
from rdmnet_core.odometry import (DEG_CONFIDENCE, DEG_ERROR, DEG_FAILED, DEG_INLIERS, DEG_PRIOR, DEG_SPEED,
                                  SKIP_EMPTY, SKIP_NON_FINITE, SKIP_STAMP, SKIP_TOO_FEW, OdometryConfig,
                                  OdometryEngine, parse_extrinsic, se3_exp, se3_log,
                                  voxel_downsample)
from rdmnet_core.registration import GicpConfig, GicpRegistrar, RegistrarConfig, make_registrar
from rdmnet_core.settings import load_engine_config
from rdmnet_core.soak import RingScene, ring_ground_truth, synthetic_scans
from rdmnet_core.types import EstimateStatus, FailureReason, Scan
from scipy.spatial.transform import Rotation


# ----------------------------------------------------------------------------------------------- KITTI fixtures
@pytest.fixture(scope="module")
def kitti(kitti09):
    """Scans 10..14 and the official ground truth in the LiDAR frame, relative to frame 10."""
    Tr = np.eye(4)
    Tr[:3] = np.array((kitti09 / "calib.txt").read_text().split()[1:], float).reshape(3, 4)
    P = [np.vstack([np.array(line.split(), float).reshape(3, 4), [0, 0, 0, 1]])
         for line in (kitti09 / "poses.txt").read_text().splitlines()]
    gt = np.stack([inverse(Tr) @ inverse(P[0]) @ p @ Tr for p in P])
    times = [float(t) for t in (kitti09 / "times.txt").read_text().split()]
    scans = []
    for k, frame in enumerate((kitti09 / "frames.txt").read_text().split()):
        pts = np.fromfile(kitti09 / "velodyne" / f"{frame}.bin", np.float32).reshape(-1, 4)[:, :3]
        # KITTI odometry scans are distributed motion-compensated (KittiSource marks them so too).
        scans.append(Scan(int(round(times[k] * 1e9)), pts, frame_id="velodyne", index=k, motion_compensated=True))
    return scans, gt


def icp_engine(**overrides):
    return OdometryEngine(OdometryConfig(**overrides), GicpRegistrar(GicpConfig()))


def run_all(engine, scans):
    return [engine.process(s) for s in scans]


# ----------------------------------------------------------------------------------------------- accuracy
def test_kitti_accuracy_against_official_ground_truth(kitti):
    scans, gt = kitti
    results = run_all(icp_engine(), scans)
    ests = [r.estimate for r in results]
    assert [e.status for e in ests] == [EstimateStatus.INITIALIZING] + [EstimateStatus.OK] * 4
    assert [e.is_keyframe for e in ests] == [True, False, False, False, False]  # 1.6 m << 10 m
    for e, g in zip(ests, gt):
        rre, rte = pose_error(e.pose, g)
        # KISS-ICP reaches 8.6 cm / 0.127 deg at the end of these 4 frames (../shared/design/MEASUREMENTS.md).
        assert rte < 0.05 and rre < 0.2, (e.scan_index, rte, rre)
    # Twist: ~3.9 m/s forward (0.39-0.43 m per 0.1 s) in the base frame, small lateral/vertical components.
    v = ests[-1].twist
    gt_speed = np.linalg.norm(gt[-1][:3, 3] - gt[-2][:3, 3]) / ((scans[-1].stamp_ns - scans[-2].stamp_ns) * 1e-9)
    assert abs(v[0] - gt_speed) < 0.3 and abs(v[1]) < 0.3 and abs(v[2]) < 0.3


def test_kitti_keyframe_chain(kitti):
    """With 0.5 m keyframes every scan is promoted (lookahead) and poses chain through the keyframes."""
    scans, gt = kitti
    engine = icp_engine(keyframe_distance=0.5)
    ests = [r.estimate for r in run_all(engine, scans)]
    # 0.39 m steps: the second scan is promoted because the next one would be 0.78 m (> 0.5 m) from it.
    assert all(e.is_keyframe for e in ests)
    assert engine.stats["keyframes"] == 5
    np.testing.assert_allclose(engine.keyframe_poses(), np.stack([e.pose for e in ests]))
    rre, rte = pose_error(ests[-1].pose, gt[-1])
    assert rte < 0.086 and rre < 0.2  # chained error stays within KISS-ICP's figure


def test_determinism(kitti):
    scans, _ = kitti
    a = [r.estimate for r in run_all(icp_engine(), scans)]
    b = [r.estimate for r in run_all(icp_engine(), scans)]
    for x, y in zip(a, b):
        assert np.array_equal(x.pose, y.pose) and np.array_equal(x.twist, y.twist)
        assert np.array_equal(x.pose_covariance, y.pose_covariance) and x.status == y.status


def test_reset_starts_a_new_trajectory(kitti):
    scans, _ = kitti
    engine = icp_engine()
    first = [r.estimate.pose for r in run_all(engine, scans[:3])]
    engine.reset()
    assert engine.stats["processed"] == 0
    again = [r.estimate.pose for r in run_all(engine, scans[:3])]
    for p, q in zip(first, again):
        assert np.array_equal(p, q)


def test_extrinsic_conjugation(kitti):
    """Poses are T_bl * T_lidar * inv(T_bl) relative to the first scan; twists and covariances follow."""
    scans, _ = kitti
    T_bl = make_transform(Rotation.from_euler("xyz", [0.02, -0.05, 1.2]).as_matrix(), [1.1, -0.3, 1.7])
    lidar = [r.estimate for r in run_all(icp_engine(), scans)]
    base = [r.estimate for r in run_all(OdometryEngine(OdometryConfig(), GicpRegistrar(), T_bl), scans)]
    for e_l, e_b in zip(lidar, base):
        np.testing.assert_allclose(e_b.pose, T_bl @ e_l.pose @ inverse(T_bl), atol=1e-9)
        assert np.isclose(np.linalg.norm(e_b.twist[3:]), np.linalg.norm(e_l.twist[3:]), atol=1e-9)
    # The same transform given through the config (x y z qx qy qz qw).
    q = Rotation.from_matrix(T_bl[:3, :3]).as_quat()
    cfg = OdometryConfig(extrinsic_base_lidar=tuple(T_bl[:3, 3]) + tuple(q))
    base2 = [r.estimate for r in run_all(OdometryEngine(cfg, GicpRegistrar()), scans[:2])]
    np.testing.assert_allclose(base2[1].pose, base[1].pose, atol=1e-9)


def test_covariance_grows_along_the_chain_and_is_symmetric(kitti):
    scans, _ = kitti
    ests = [r.estimate for r in run_all(icp_engine(keyframe_distance=0.5), scans)]
    traces = [np.trace(e.pose_covariance[:3, :3]) for e in ests]
    assert all(b > a for a, b in zip(traces, traces[1:]))
    for e in ests:
        np.testing.assert_allclose(e.pose_covariance, e.pose_covariance.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(e.pose_covariance) > 0)


# ----------------------------------------------------------------------------------------------- failures
# The faults below are injected into the registrar, which tracks only with the keyframe tracker (KF); the default
# local-map tracker gets the same faults in test_engine_v2.py (fault_local_map).
KF = "keyframe"

class FaultyRegistrar:
    """The real GICP registrar with faults injected on chosen calls (failure injection, not a mock)."""

    def __init__(self, faults):
        self.inner = GicpRegistrar()
        self.faults = faults  # call number -> kind
        self.calls = 0

    def register(self, src, ref, initial_guess=None):
        self.calls += 1
        reg = self.inner.register(src, ref, initial_guess=initial_guess)
        kind = self.faults.get(self.calls)
        if kind == "fail":
            return dataclasses.replace(reg, success=False, failure=FailureReason.TOO_FEW_INLIERS,
                                       message="injected failure")
        if kind == "inliers":
            return dataclasses.replace(reg, num_inliers=3)
        if kind == "confidence":
            return dataclasses.replace(reg, confidence=0.01)
        if kind == "jump":  # a confident 2 m / 6 deg wrong answer: plausible speed, implausible vs the prior
            bad = make_transform(Rotation.from_euler("z", 6, degrees=True).as_matrix(), [2.0, 0, 0])
            return dataclasses.replace(reg, transform=reg.transform @ bad)
        if kind == "raise":
            raise RuntimeError("injected registrar crash")
        return reg


@pytest.mark.parametrize("kind,reason", [("fail", DEG_FAILED), ("inliers", DEG_INLIERS),
                                         ("confidence", DEG_CONFIDENCE), ("jump", DEG_PRIOR),
                                         ("raise", DEG_ERROR)])
def test_degraded_keeps_prior_then_recovers(kitti, kind, reason):
    scans, gt = kitti
    engine = OdometryEngine(OdometryConfig(min_confidence=0.2, tracker=KF), FaultyRegistrar({3: kind}))  # call 3 = scan 3
    ests = [r.estimate for r in run_all(engine, scans)]
    assert [e.status for e in ests] == [EstimateStatus.INITIALIZING, EstimateStatus.OK, EstimateStatus.OK,
                                        EstimateStatus.DEGRADED, EstimateStatus.OK]
    bad = ests[3]
    assert reason in bad.message and not bad.is_keyframe
    # The prior: constant body velocity (the 0 -> 1 and 1 -> 2 deltas, smoothed 0.5 / 0.5) over the stamp delta.
    dt = np.diff([s.stamp_ns * 1e-9 for s in scans])
    v01 = se3_log(inverse(ests[0].pose) @ ests[1].pose) / dt[0]
    v12 = se3_log(inverse(ests[1].pose) @ ests[2].pose) / dt[1]
    v = 0.5 * v01 + 0.5 * v12
    np.testing.assert_allclose(bad.pose, ests[2].pose @ se3_exp(v * dt[2]), atol=1e-9)
    # No jump: the degraded step is the prior's step, and the prior is still near the truth.
    assert pose_error(bad.pose, gt[3])[1] < 0.05
    assert np.trace(bad.pose_covariance) > 10 * np.trace(ests[2].pose_covariance)
    # Recovery: the next scan registers normally, with its usual accuracy and covariance.
    assert pose_error(ests[4].pose, gt[4])[1] < 0.05
    assert np.trace(ests[4].pose_covariance) < np.trace(bad.pose_covariance)
    s = engine.stats
    assert s["degraded"] == 1 and s["degraded_reasons"] == {reason: 1} and s["registered"] == 3


def test_implausible_speed_before_the_prior_is_known(kitti):
    """The first registration has no velocity prior yet; a 2 m jump in 0.1 s (> max_speed 15 m/s) is caught."""
    scans, _ = kitti
    engine = OdometryEngine(OdometryConfig(max_speed=15.0, tracker=KF), FaultyRegistrar({1: "jump"}))
    ests = [r.estimate for r in run_all(engine, scans[:3])]
    assert ests[1].status == EstimateStatus.DEGRADED and DEG_SPEED in ests[1].message
    np.testing.assert_allclose(ests[1].pose, np.eye(4), atol=1e-12)  # prior: standing still
    assert ests[2].status == EstimateStatus.OK


def test_long_degradation_reanchors_keyframe_and_recovers():
    """A registrar that fails for 40 scans (40 m at 10 m/s): poses follow the prior, the keyframe is re-anchored
    once it is 1.5 x keyframe_distance behind, and tracking resumes with accurate poses afterwards."""
    n = 90
    scene = RingScene()
    gt = ring_ground_truth(n, scene=scene)
    engine = OdometryEngine(OdometryConfig(tracker=KF), FaultyRegistrar({k: "fail" for k in range(20, 60)}))
    ests = [engine.process(s).estimate for s in synthetic_scans(n, scene=scene)]
    status = [e.status for e in ests]
    assert status[20:60] == [EstimateStatus.DEGRADED] * 40
    assert all(s == EstimateStatus.OK for s in status[60:])
    assert engine.stats["keyframe_resets"] >= 1
    # Poses never jump: every step stays close to the true 1 m step.
    steps = np.linalg.norm(np.diff(np.stack([e.pose[:3, 3] for e in ests]), axis=0), axis=1)
    assert np.all(np.abs(steps[1:] - 1.0) < 0.1), steps
    # On a curve the constant-velocity prior drifts slowly; after recovery the error stays bounded.
    errs = [pose_error(e.pose, g)[1] for e, g in zip(ests, gt)]
    assert max(errs[:20]) < 0.1 and max(errs) < 1.0


# ----------------------------------------------------------------------------------------------- bad input
def test_skip_reasons(kitti):
    scans, _ = kitti
    engine = icp_engine()
    s0, s1, s2 = scans[:3]
    nan = Scan(s1.stamp_ns, np.full((1000, 3), np.nan, np.float32), index=90)
    cases = [
        (s0, None),
        (Scan(s0.stamp_ns + 1000, np.zeros((0, 3), np.float32), index=91), SKIP_EMPTY),
        (nan, SKIP_NON_FINITE),
        (Scan(s1.stamp_ns, s1.points[:20], index=92), SKIP_TOO_FEW),  # 20 points < min_points
        (s1, None),
        (s0, SKIP_STAMP),  # going backwards
        (Scan(s1.stamp_ns, s1.points, index=93), SKIP_STAMP),  # duplicate stamp
        (s2, None),
    ]
    for scan, expected in cases:
        r = engine.process(scan)
        assert r.skipped_reason == expected, (scan.index, r.skipped_reason)
        assert r.skipped == (expected is not None)
    s = engine.stats
    assert s["skipped"] == {SKIP_EMPTY: 1, SKIP_NON_FINITE: 1, SKIP_TOO_FEW: 1, SKIP_STAMP: 2}
    assert s["skipped_total"] == 5 and s["processed"] == 3 and s["registered"] == 2


def test_partially_non_finite_scan_is_used(kitti):
    scans, gt = kitti
    pts = scans[1].points.copy()
    pts[::7] = np.nan
    engine = icp_engine()
    engine.process(scans[0])
    est = engine.process(Scan(scans[1].stamp_ns, pts, index=1)).estimate
    assert est.status == EstimateStatus.OK and pose_error(est.pose, gt[1])[1] < 0.05


# ----------------------------------------------------------------------------------------------- memory / keyframes
def test_bounded_memory_and_keyframe_spacing():
    cfg = OdometryConfig(keyframe_distance=5.0, keyframe_buffer_size=2, keyframe_history=4, pose_history=10)
    engine = OdometryEngine(cfg, GicpRegistrar(GicpConfig(downsampling_resolution=0.5)))
    n = 200  # 200 m of driving, ~40 keyframes
    ests = []
    for s in synthetic_scans(n):
        ests.append(engine.process(s).estimate)
        assert len(engine.keyframe_buffer) <= 2
    assert engine.stats["keyframes"] > 30
    assert len(engine.keyframe_poses()) == 4 and len(engine.trajectory()[0]) == 10
    np.testing.assert_array_equal(engine.trajectory()[1][-1], ests[-1].pose)
    # Lookahead: no registered pair is longer than keyframe_distance (up to the prior's prediction error; without
    # lookahead pairs would reach 6 m with these 1 m steps), keyframes are 4-5 m apart.
    kf_pose = ests[0].pose
    pair = []
    for e in ests[1:]:
        pair.append(np.linalg.norm((inverse(kf_pose) @ e.pose)[:3, 3]))
        if e.is_keyframe:
            kf_pose = e.pose
    assert max(pair) <= 5.1 and max(pair) > 4.5
    kf = np.stack([e.pose[:3, 3] for e in ests if e.is_keyframe])
    gaps = np.linalg.norm(np.diff(kf, axis=0), axis=1)
    assert np.all((gaps > 3.9) & (gaps <= 5.1)), gaps


# ----------------------------------------------------------------------------------------------- helpers / config
def test_se3_log_exp_and_twist_of_constant_motion():
    xi = np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.5])  # driving 10 m/s forward while turning 0.5 rad/s
    T = se3_exp(xi * 0.1)
    np.testing.assert_allclose(se3_log(T) / 0.1, xi, atol=1e-9)
    assert abs(T[1, 3]) > 0.02  # the chord has a lateral component; the body twist does not
    for v in (np.array([0.3, -0.2, 0.1, 1.0, 2.0, -0.5]), np.array([1e-3, 0, 0, 1e-9, 0, 0])):
        np.testing.assert_allclose(se3_log(se3_exp(v)), v, atol=1e-9)


def test_parse_extrinsic_forms():
    T = make_transform(Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_matrix(), [1, 2, 3])
    np.testing.assert_allclose(parse_extrinsic([1, 2, 3, 0.1, 0.2, 0.3]), T, atol=1e-12)
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    np.testing.assert_allclose(parse_extrinsic([1, 2, 3, *q]), T, atol=1e-12)
    np.testing.assert_allclose(parse_extrinsic(T.ravel()), T)
    np.testing.assert_array_equal(parse_extrinsic([]), np.eye(4))
    with pytest.raises(ValueError):
        parse_extrinsic([1, 2, 3, 0, 0, 0, 2])  # not a unit quaternion
    with pytest.raises(ValueError):
        parse_extrinsic(np.eye(4).ravel() * 2)
    with pytest.raises(ValueError):
        parse_extrinsic([1, 2, 3])


def test_voxel_downsample_barycentres():
    pts = np.array([[0.01, 0.01, 0.01], [0.09, 0.09, 0.09], [0.25, 0.0, 0.0]], np.float32)
    out = voxel_downsample(pts, 0.2)
    np.testing.assert_allclose(out, [[0.05, 0.05, 0.05], [0.25, 0.0, 0.0]], atol=1e-7)


def test_shipped_config_equals_code_defaults():
    odom, reg = load_engine_config()
    assert odom == OdometryConfig()
    assert reg == RegistrarConfig()


def test_config_rejects_unknown_keys(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("odometry:\n  keyframe_distanse: 5\n")
    with pytest.raises(ValueError, match="keyframe_distanse"):
        load_engine_config(str(p))
    with pytest.raises(ValueError):
        RegistrarConfig(kind="ndt")
    with pytest.raises(ValueError):
        OdometryConfig(prior_mode="magic")


# ----------------------------------------------------------------------------------------------- refinement
def test_refinement_recovers_a_perturbed_seed(kitti):
    """A registrar whose answer is off by 0.3 m / 1 deg (the scale of learned-registration errors) is pulled back
    by the GICP refiner; both answers are kept (seed_transform)."""
    scans, gt = kitti
    from rdmnet_core.registration import Refiner, RefinedRegistrar, RefineConfig

    class Perturbed:  # the real GICP answer, then deliberately spoiled
        is_learned = False

        def __init__(self):
            self.inner = GicpRegistrar()

        def register(self, src, ref, initial_guess=None):
            reg = self.inner.register(src, ref, initial_guess=initial_guess)
            err = make_transform(Rotation.from_euler("z", 1.0, degrees=True).as_matrix(), [0.3, 0.1, 0.0])
            return dataclasses.replace(reg, transform=reg.transform @ err)

    engine = OdometryEngine(OdometryConfig(tracker=KF), RefinedRegistrar(Perturbed(), Refiner(RefineConfig(enabled=True))))
    ests = [r.estimate for r in run_all(engine, scans)]
    for e, g in zip(ests[1:], gt[1:]):
        seed_pose = e.registration.seed_transform  # keyframe is scan 0 (identity)
        assert pose_error(seed_pose, g)[1] > 0.25
        assert pose_error(e.pose, g)[1] < 0.05


# ----------------------------------------------------------------------------------------------- the network
def test_engine_runs_the_rdmnet_registrar(kitti, shipped_model):
    """The engine with the shipped (trained) default network, refinement off, on real KITTI 09 frames 10 -> 11
    (0.4 m apart): the second scan (no velocity yet) is the network's to register prior-free, so its pose comes from
    the network's recovery (GICP alone would track it: pose_source "tracking", no recovery), and the network's own
    answer (before the recovery's GICP check) is within the measured model-only error of this pair (README per-pair
    table, pair 0-1: 14.8 cm / 0.14 deg) x ~2. Measured here: 1.1 cm / 0.03 deg."""
    from rdmnet_core.odometry import SRC_RECOVERY
    from rdmnet_core.registration import RefineConfig

    scans, gt = kitti
    registrar = make_registrar(RegistrarConfig(kind="rdmnet", checkpoint=str(shipped_model), device="cpu",
                                               refine=RefineConfig(enabled=False)))
    engine = OdometryEngine(OdometryConfig(), registrar)
    e0 = engine.process(scans[0]).estimate
    e1 = engine.process(scans[1]).estimate
    assert e0.status == EstimateStatus.INITIALIZING
    assert e1.status == EstimateStatus.OK, e1.message
    assert e1.registration is not None and e1.registration.num_inliers >= 10
    assert e1.pose_source == SRC_RECOVERY, e1.pose_source
    rec = engine.stats["recoveries"]
    assert (rec["attempted"], rec["succeeded"], rec["failed"]) == (1, 1, 0), rec
    # The recovery's answer is GICP from the network's: seed_transform is the network's own (scan -> scan 0).
    assert e1.registration.seed_transform is not None
    rot_deg, trans_m = pose_error(e1.registration.seed_transform, gt[1])
    assert trans_m < 0.30 and rot_deg < 0.30, (trans_m, rot_deg)
    rot_deg, trans_m = pose_error(e1.pose, gt[1])
    assert trans_m < 0.30 and rot_deg < 0.30, (trans_m, rot_deg)


def test_a_wrong_frozen_velocity_is_dropped_after_the_keyframe_sits_on_the_prior():
    """A velocity three times the true 1 m step (a bad first estimate): every answer is then implausible against
    the prior, and the degraded scans keep that velocity frozen. Once the keyframe has been re-anchored on the
    prior (degraded_reanchor_after scans) the prior is dropped: GICP alone tracks again, re-measures the velocity,
    and the steps are the true ones; without that the engine stays degraded to the end."""
    n = 40
    scene = RingScene()
    engine = icp_engine()
    scans = list(synthetic_scans(n, scene=scene))
    ests = [engine.process(s).estimate for s in scans[:10]]
    engine._motion.velocity = 3.0 * engine._motion.velocity
    ests += [engine.process(s).estimate for s in scans[10:]]
    status = [e.status for e in ests]
    reanchor = engine.config.degraded_reanchor_after
    assert status[10:10 + reanchor] == [EstimateStatus.DEGRADED] * reanchor
    assert all(s == EstimateStatus.OK for s in status[10 + reanchor + 1:])
    assert engine.stats["prior_dropped"] >= 1
    steps = np.linalg.norm(np.diff(np.stack([e.pose[:3, 3] for e in ests]), axis=0), axis=1)
    assert np.all(np.abs(steps[10 + reanchor + 1:] - 1.0) < 0.1), steps  # the ring test above: within 0.1 m

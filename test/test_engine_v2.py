"""Engine v2 on real KITTI seq 00 scans (official ground truth): GICP tracking, network keyframe edges with
arbitration by the shared measure of fit, network recovery over gaps and stamp jumps, gating bounded at any dt.

Faults are injected into the real registrars (the real small_gicp and the shipped network run underneath); nothing
here is a mock. The scans are ~1.8 m / 0.25 s apart (174 m in all); keyframes every 10 m as in the product.
"""
import dataclasses

import numpy as np
import pytest

from rdmnet_core.evaluation import pose_error
from rdmnet_core.fit import FitConfig, ReferenceFit
from rdmnet_core.geometry import inverse, make_transform
from rdmnet_core.network_jobs import NETWORK_DOWN
from rdmnet_core.odometry import (DEG_GAP, DEG_PRIOR, DEG_STAMP_JUMP, SRC_EDGE, SRC_RECOVERY, SRC_TRACKING,
                                  OdometryConfig, OdometryEngine, voxel_downsample)
from rdmnet_core.registration import GicpConfig, GicpRegistrar, RefineConfig, Refiner, RefinedRegistrar
from rdmnet_core.sources.kitti import KittiSource
from rdmnet_core.types import EstimateStatus, Scan
from scipy.spatial.transform import Rotation


@pytest.fixture(scope="module")
def seq00(kitti00):
    """The 100 real seq 00 scans as Scans with the LiDAR-frame ground truth (relative to scan 0)."""
    src = KittiSource(kitti00())
    return list(src), src.ground_truth.poses


@pytest.fixture(scope="module")
def network(shipped_model):
    from rdmnet_core.registration import Registrar

    return RefinedRegistrar(Registrar.from_checkpoint(shipped_model, device="cpu"), Refiner(RefineConfig()))


class Faulty:
    """A real registrar whose answers on chosen calls are moved by ``offset`` (a wrong but plausible answer)."""

    def __init__(self, inner, offset, calls):
        self.inner, self.offset, self.calls, self.n = inner, offset, set(calls), 0
        self.is_learned = getattr(inner, "is_learned", False)

    def register(self, src, ref, initial_guess=None):
        self.n += 1
        kw = {} if initial_guess is None else {"initial_guess": initial_guess}
        reg = self.inner.register(src, ref, **kw)
        if self.n in self.calls or "all" in self.calls:
            reg = dataclasses.replace(reg, transform=np.asarray(reg.transform) @ self.offset)
        return reg


def fault_local_map(engine, offset, calls):
    """The engine's real LocalMapTracker with its answers on chosen register() calls moved by ``offset``, as Faulty
    does for a registrar; returns the call counter (a list of one int)."""
    tracker = engine._local_map.tracker
    inner, n = tracker.register, [0]

    def register(points, initial_guess=None):
        n[0] += 1
        res = inner(points, initial_guess)
        if n[0] in calls and res.source_points:
            res.pose = res.pose @ offset
        return res

    tracker.register = register
    return n


def offset(dx=0.0, yaw_deg=0.0):
    return make_transform(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), [dx, 0.0, 0.0])


def run(engine, scans):
    return [engine.process(s).estimate for s in scans]


def errors(ests, gt, idx):
    """Pose error (m, deg) of each estimate against ground truth, both relative to the first scan given."""
    g0, p0 = inverse(gt[idx[0]]), inverse(ests[0].pose)
    out = []
    for e, i in zip(ests, idx):
        rre, rte = pose_error(p0 @ e.pose, g0 @ gt[i])
        out.append((rte, rre))
    return np.array(out)


# ----------------------------------------------------------------------------------------------- fit measure
def test_fit_separates_right_from_wrong_alignments(seq00):
    """The shared measure of fit, on a real ~9 m pair: the true transform beats 0.5 m / 2 deg / 9 m errors."""
    scans, gt = seq00
    a, b = (voxel_downsample(scans[i].points, 0.3) for i in (20, 25))
    fit = ReferenceFit(a, FitConfig())
    T = inverse(gt[20]) @ gt[25]
    good = fit.score(b, T)
    # Measured 0.60; wrong answers 0.48 / 0.44 / 0.26 (module docstring of rdmnet_core.fit).
    assert good > 0.45
    for wrong in (offset(dx=0.5), offset(yaw_deg=2.0), offset(dx=9.0)):
        assert fit.score(b, T @ wrong) < good - 0.04
    assert fit.score(b, np.full((4, 4), np.nan)) == 0.0


# ----------------------------------------------------------------------------------------------- gating
@pytest.mark.parametrize("dt", [0.1, 1.0, 3.0])
def test_prior_tolerance_is_bounded_at_any_dt(dt):
    c = OdometryConfig()
    eng = OdometryEngine(c, GicpRegistrar())
    from rdmnet_core.odometry import _Motion

    m = _Motion(stamp_ns=0, pose=np.eye(4), covariance=np.eye(6), base_pose=np.eye(4), velocity_known=True)
    tol_t, tol_r = eng._prior_tolerance(m, dt)
    assert tol_t <= c.prior_translation_tolerance + c.prior_tolerance_cap_m + 1e-12
    assert tol_r <= c.prior_rotation_tolerance_deg + c.prior_tolerance_cap_deg + 1e-12
    if dt == 0.1:  # the 10 Hz figure is unchanged from the v1 engine: 0.55 m / 2.9 deg
        assert tol_t == pytest.approx(0.55) and tol_r == pytest.approx(2.9)


@pytest.mark.parametrize("dt", [0.1, 1.0, 3.0])
def test_wrong_tracking_answer_is_rejected_at_any_dt(seq00, dt):
    """A 3 m / 15 deg wrong answer on the 4th scan is rejected whatever the stamp spacing (v1 accepted it at 1 s)."""
    scans, gt = seq00
    sel = [Scan(int(1e9 + k * dt * 1e9), scans[i].points, index=k) for k, i in enumerate(range(0, 5))]
    # (no deskewing: these re-stamped scans would be deskewed from the azimuth, and its refinement calls the
    # registrar a second time per scan, which would move the injected fault to another scan)
    eng = OdometryEngine(OdometryConfig(tracker="keyframe", min_gap_s=10.0, deskew=False),
                         Faulty(GicpRegistrar(), offset(3.0, 15.0), [3]))
    ests = run(eng, sel)
    assert ests[3].status == EstimateStatus.DEGRADED and ests[3].degraded_reason == DEG_PRIOR
    assert ests[4].status == EstimateStatus.OK
    # The same fault in the default tracker (the local map's answer for that scan moved alike)
    eng = OdometryEngine(OdometryConfig(min_gap_s=10.0, deskew=False), GicpRegistrar())
    fault_local_map(eng, offset(3.0, 15.0), [4])  # (call 1 seeds the map with the first keyframe)
    ests = run(eng, sel)
    assert ests[3].status == EstimateStatus.DEGRADED and ests[3].degraded_reason == DEG_PRIOR
    assert ests[4].status == EstimateStatus.OK


def test_recovery_confirms_a_tracked_answer_only_the_prior_rejected(seq00, network):
    """A prior far too tight for the real car (5 cm / 0.1 deg, no growth with time) rejects almost every local-map
    answer of the first 8 real seq 00 scans; the network's recovery lands within 5 cm / 0.25 deg of each, so each
    stands as tracked, and the poses are those of the default prior bit for bit (measured on 30 scans too: 28 of 28
    confirmed, equal). Without the confirmation every rejected scan is a recovery's scan-to-scan pose and a forced
    keyframe (measured: up to 4.8 cm off the default on 30 scans)."""
    scans, _ = seq00
    sel = scans[:8]
    tight = dict(prior_translation_tolerance=0.05, prior_rotation_tolerance_deg=0.1, max_acceleration=0.0,
                 max_angular_acceleration_deg=0.0)
    default = OdometryEngine(OdometryConfig(), network)
    base = run(default, sel)
    eng = OdometryEngine(OdometryConfig(**tight), network)
    confirmed = run(eng, sel)
    rec = eng.stats["recoveries"]
    assert rec["confirmed_tracking"] >= 5 and rec["confirmed_tracking"] == rec["succeeded"] - 1  # all but scan 1's
    for e in confirmed[2:]:
        assert e.pose_source == SRC_TRACKING and e.status == EstimateStatus.OK
    assert sum("confirms the tracked answer" in e.message for e in confirmed) == rec["confirmed_tracking"]
    np.testing.assert_array_equal([e.pose for e in confirmed], [e.pose for e in base])
    assert eng.stats["keyframes"] == default.stats["keyframes"]
    off = OdometryEngine(OdometryConfig(**tight, confirm_translation=0.0), network)
    unconfirmed = run(off, sel)
    assert off.stats["recoveries"]["confirmed_tracking"] == 0
    assert sum(e.pose_source == SRC_RECOVERY for e in unconfirmed) >= 5
    assert off.stats["keyframes"] > eng.stats["keyframes"]  # each recovery anchors what follows


def test_recovery_does_not_confirm_a_wrong_tracked_answer(seq00, network):
    """A wrong local-map answer (the 5th scan's moved 0.3 m / 8 deg: speed and inliers pass, only the prior's
    5.6 deg tolerance at these 0.2 s steps rejects it) is not confirmed: the recovery places the scan elsewhere and
    its pose is the recovery's, the right one (measured 11 cm / 0.10 deg from KITTI's pose, as the clean run's 12 cm)."""
    scans, gt = seq00
    sel = scans[:6]
    eng = OdometryEngine(OdometryConfig(), network)
    fault_local_map(eng, offset(0.3, 8.0), [4])  # (call 1 seeds the map with the first keyframe)
    ests = run(eng, sel)
    assert eng.stats["recoveries"]["confirmed_tracking"] == 0
    assert ests[4].pose_source == SRC_RECOVERY and DEG_PRIOR in ests[4].message
    rte, rre = errors(ests, gt, range(6))[4]
    assert rte < 0.15 and rre < 0.5, (rte, rre)  # the right pose, not the faulty one


def keyframe_edge_errors(ests, gt):
    """Translation error (m) of each edge between consecutive keyframes against ground truth."""
    kf = [i for i, e in enumerate(ests) if e.is_keyframe]
    return np.array([pose_error(inverse(ests[a].pose) @ ests[b].pose, inverse(gt[a]) @ gt[b])[1]
                     for a, b in zip(kf[:-1], kf[1:])])


def test_coarse_tracking_chains_full_resolution_keyframe_edges(seq00):
    """Tracking with a 1 m source (cheap enough for the sensor rate) registers each new keyframe's edge again at
    full resolution: the keyframe chain, which is the drift, is as accurate as with full-resolution tracking.
    Real seq 00, first 40 scans (70 m, 9 keyframes). Measured edge errors: full-resolution tracking mean 0.136 m,
    worst 0.29 m; coarse tracking with these edges the same to 1 mm; the coarse edges alone mean 0.173 m, worst
    0.47 m (the bounds: 1 cm on the mean, 5 cm on the worst)."""
    scans, gt = seq00
    sel = scans[:40]
    kf = OdometryConfig(tracker="keyframe")  # (the local map's own edge is the one arbitrated: no full resolution)
    full_tracking = run(OdometryEngine(kf, GicpRegistrar()), sel)
    eng = OdometryEngine(kf, GicpRegistrar(GicpConfig(source_resolution=1.0)))
    coarse_tracking = run(eng, sel)
    assert all(e.status == EstimateStatus.OK for e in coarse_tracking[1:])
    edges = eng.stats["edges"]
    assert edges["full_resolution"] + edges["full_resolution_kept_tracked"] == eng.stats["keyframes"] - 1
    assert edges["full_resolution"] >= eng.stats["keyframes"] - 2
    reference, ours = keyframe_edge_errors(full_tracking, gt), keyframe_edge_errors(coarse_tracking, gt)
    assert ours.mean() <= reference.mean() + 0.01, (ours, reference)
    assert ours.max() <= reference.max() + 0.05, (ours, reference)


def test_live_modes_defer_the_keyframe_edge_until_the_pose_is_out(seq00):
    """Live (async), a new keyframe's full-resolution edge runs after its estimate is returned (``run_deferred``,
    as the node calls it after publishing): the estimate is the tracked one, then the keyframe moves by the
    refinement. The chain ends where the in-line (replay) one does, also when the second step keeps yielding to
    arriving scans and is finished by the next keyframe (the scans in between move with their keyframe)."""
    scans, gt = seq00
    sel = scans[:40]
    tracker = GicpConfig(source_resolution=1.0)
    sync = OdometryEngine(OdometryConfig(), GicpRegistrar(tracker))
    run(sync, sel)
    for yield_to in (None, lambda: True):
        live = OdometryEngine(OdometryConfig(edge_mode="async"), GicpRegistrar(tracker))
        moved = 0
        for sc in sel:
            est = live.process(sc).estimate
            if est.is_keyframe and live.stats["keyframes"] > 1:
                published = est.pose.copy()
                if live.run_deferred(yield_to=yield_to):
                    moved += 1
                    assert not np.array_equal(live.keyframe_poses()[-1], published)
            else:
                live.run_deferred(yield_to=yield_to)
        live.drain()
        assert live.stats["keyframes"] == sync.stats["keyframes"]
        assert live.stats["edges"]["full_resolution"] == sync.stats["edges"]["full_resolution"]
        if yield_to is None:
            assert moved == live.stats["edges"]["full_resolution"]
        rre, rte = pose_error(live.keyframe_poses()[-1], sync.keyframe_poses()[-1])
        assert rte < 0.02 and rre < 0.05, (rte, rre)


def _live(engine, scans):
    """Scans as the node runs them (process, then the deferred keyframe work), each edge done before the next scan
    as at sensor rate (not at this loop's); returns (keyframes moved in run_deferred, stats, keyframe poses)."""
    moved = 0
    try:
        engine.start_workers()
        for sc in scans:
            engine.process(sc)
            moved += engine.run_deferred()
            if engine.stats["pending_jobs"]:
                engine.drain(timeout=300)
        engine.drain(timeout=300)
        return moved, engine.stats, engine.keyframe_poses()
    finally:
        engine.close()


@pytest.mark.parametrize("mode", ["async", "process"])
def test_live_full_resolution_edge_goes_with_the_network_job(seq00, network, mode):
    """Live with the network (the node's modes), a new keyframe's full-resolution edge is not registered on the
    tracking thread: the edge job takes it (its worker thread, or the network's process with the tracker's GICP
    config) and both answers come back together, applied late. Same keyframe poses as the full-resolution edge
    run in run_deferred (the path before, and the one still taken when the job cannot be queued): 40 real seq 00
    scans, 7 edges: measured bit for bit equal in both modes."""
    sel = seq00[0][:40]
    moved, st, poses = _live(OdometryEngine(OdometryConfig(edge_mode=mode), network), sel)
    inline_engine = OdometryEngine(OdometryConfig(edge_mode=mode), network)
    inline_engine._runner._edge_gicp_config = None  # (as when no job can take it: run_deferred registers it)
    moved_inline, st_inline, poses_inline = _live(inline_engine, sel)
    e, ei = st["edges"], st_inline["edges"]
    assert e["skipped_backlog"] == 0 and e[f"skipped_{NETWORK_DOWN}"] == 0
    assert moved == 0 and moved_inline == ei["full_resolution"] >= 5  # the keyframes moved in run_deferred
    assert e["full_resolution"] + e["full_resolution_kept_tracked"] == e["tracking_won"] + e["network_won"], e
    assert (e["full_resolution"], e["full_resolution_kept_tracked"]) == \
        (ei["full_resolution"], ei["full_resolution_kept_tracked"])
    assert e["corrections_applied"] == ei["corrections_applied"] + e["full_resolution"]
    assert st["keyframes"] == st_inline["keyframes"] and poses.shape == poses_inline.shape
    worst = max(pose_error(a, b) for a, b in zip(poses, poses_inline))
    assert worst[0] < 0.01 and worst[1] < 0.001, worst  # deg, m


# ----------------------------------------------------------------------------------------------- stamps
def test_stamp_far_in_the_future_does_not_poison_the_state(seq00):
    """One stamp 1e10 s ahead, then the stream goes on: no runaway pose, no later scan skipped (GICP only)."""
    scans, gt = seq00
    idx = list(range(0, 12))
    sel = [Scan(s.stamp_ns, s.points, index=s.index) for s in (scans[i] for i in idx)]
    sel[6] = Scan(sel[6].stamp_ns + 10**19, sel[6].points, index=6)
    eng = OdometryEngine(OdometryConfig(), GicpRegistrar())
    res = [eng.process(s) for s in sel]
    assert all(r.estimate is not None for r in res), [r.skipped_reason for r in res]
    ests = [r.estimate for r in res]
    err = errors(ests, gt, idx)
    assert err[:, 0].max() < 1.0, err  # bounded: the prior never extrapolates more than max_prior_dt
    assert eng.stats["stamp_jumps"] == {"gap": 1, "back": 1}
    assert err[-1, 0] < 0.5


def test_stream_restarted_recovers_with_the_network(seq00, network):
    """Stamps jump 100 s back mid-drive (a restarted driver): the network re-localises prior-free."""
    scans, gt = seq00
    idx = list(range(30, 40))
    sel = [scans[i] for i in idx]
    sel = sel[:5] + [Scan(s.stamp_ns - 100 * 10**9, s.points, index=s.index) for s in sel[5:]]
    eng = OdometryEngine(OdometryConfig(), network)
    ests = run(eng, sel)
    assert ests[5].pose_source == SRC_RECOVERY and DEG_STAMP_JUMP in ests[5].message
    assert all(e.status != EstimateStatus.DEGRADED for e in ests)
    err = errors(ests, gt, idx)
    assert err[:, 0].max() < 0.5 and err[:, 1].max() < 1.0, err


# ----------------------------------------------------------------------------------------------- gaps
def test_gap_at_a_turn_recovered_by_the_network_not_by_gicp(seq00, network):
    """A 2.4 s gap inside the sharp turn of seq 00 (scans 40 -> 45: 9.0 m and 52 deg of yaw): the prior-seeded
    GICP loses track; the default engine recovers within 0.5 m / 1 deg (the error of the relative pose across the
    gap, from the last scan before it, as the gap suite of tools/bench_gaps.py measures, against its truth for real
    scans: the recorded relative pose refined by ICP of the two raw scans; the recorded one is 1.15 deg off across
    this gap)."""
    from rdmnet_core.pair_metrics import icp_refined_ground_truth

    scans, gt = seq00
    idx = [37, 38, 39, 40, 45, 46, 47]
    turn = np.degrees(Rotation.from_matrix((inverse(gt[40]) @ gt[45])[:3, :3]).magnitude())
    assert turn > 45.0, turn  # the gap really is at a turn
    default = OdometryEngine(OdometryConfig(), network)
    ests = run(default, [scans[i] for i in idx])
    assert ests[4].pose_source == SRC_RECOVERY and DEG_GAP in ests[4].message
    err = np.array([pose_error(inverse(ests[3].pose) @ e.pose,
                               icp_refined_ground_truth(scans[40].points, scans[i].points, inverse(gt[40]) @ gt[i]))
                    for e, i in zip(ests[4:], idx[4:])])[:, ::-1]  # (m, deg) relative to scan 40, before the gap
    assert err[:, 0].max() < 0.5 and err[:, 1].max() < 1.0, err
    gicp = run(OdometryEngine(OdometryConfig(), GicpRegistrar()), [scans[i] for i in idx])
    gicp_err = errors(gicp[3:], gt, idx[3:])
    assert gicp_err[-1, 0] > 2 * err[-1, 0]  # measured: GICP from the prior is metres off after the gap


# ----------------------------------------------------------------------------------------------- arbitration
def test_arbitration_keeps_tracking_when_the_network_edge_is_wrong(seq00, network):
    """Every network answer after the first moved by 2 m: the tracker's edge wins each keyframe and the chain is
    as accurate as tracking alone (GICP's own drift on these scans: ~0.5 m over 28 m)."""
    scans, gt = seq00
    idx = list(range(0, 16))
    wrong_net = RefinedRegistrar(Faulty(network.base, offset(dx=2.0), range(2, 100)), network.refiner)
    eng = OdometryEngine(OdometryConfig(), wrong_net)
    ests = run(eng, [scans[i] for i in idx])
    edges = eng.stats["edges"]
    assert edges["tracking_won"] >= 1 and edges["network_won"] == 0, edges
    assert edges["disagreements"] >= 1  # 2 m apart: reported
    err = errors(ests, gt, idx)
    gicp = errors(run(OdometryEngine(OdometryConfig(), GicpRegistrar()), [scans[i] for i in idx]), gt, idx)
    assert err[-1, 0] < gicp[-1, 0] + 0.05 and err[-1, 1] < gicp[-1, 1] + 0.05, (err[-1], gicp[-1])


def test_arbitration_takes_the_network_edge_when_tracking_is_wrong(seq00, network):
    """The tracker's answer for the keyframe scan is 0.4 m / 1.5 deg off (within the prior tolerance): the
    network's edge fits better, wins, and the keyframe pose is the network's."""
    scans, gt = seq00
    idx = list(range(0, 8))
    tracker = GicpRegistrar()
    # Find the tracker call that produces the first promoted keyframe (the first call of that scan), then fault
    # exactly that call.
    counting = Faulty(GicpRegistrar(), np.eye(4), [])
    kf = OdometryConfig(tracker="keyframe")
    probe = OdometryEngine(kf, network, tracker=counting)
    calls_before, probed = [], []
    for i in idx:
        calls_before.append(counting.n)
        probed.append(probe.process(scans[i]).estimate)
    first_kf = next(k for k, e in enumerate(probed) if e.is_keyframe and e.pose_source in (SRC_TRACKING, SRC_EDGE))
    calls = calls_before[first_kf] + 1
    eng = OdometryEngine(kf, network, tracker=Faulty(tracker, offset(0.4, 1.5), [calls]))
    ests = run(eng, [scans[i] for i in idx])
    assert ests[first_kf].pose_source == SRC_EDGE, (first_kf, ests[first_kf].message)
    assert eng.stats["edges"]["network_won"] >= 1
    err = errors(ests, gt, idx)
    assert err[first_kf, 0] < 0.3 and err[first_kf, 1] < 0.5, err
    assert all(e.pose_source in (SRC_TRACKING, SRC_EDGE, SRC_RECOVERY, "init") for e in ests)


def test_arbitration_takes_the_network_edge_when_the_local_map_is_wrong(seq00, network):
    """The default tracker (local map): its answer for the first keyframe scan (scan 5; the second scan is the
    network's recovery, no velocity yet) 0.4 m / 1.5 deg off: the network's edge fits better and wins. (With the
    full-resolution edge, the default, GICP from the wrong answer already mends it before the arbitration: off
    here, so that the arbitration itself is what is tested.)"""
    scans, gt = seq00
    idx = list(range(0, 8))
    cfg = OdometryConfig(full_resolution_edges=False)
    clean = OdometryEngine(cfg, network)
    n = fault_local_map(clean, np.eye(4), [])
    calls_before, probed = [], []
    for i in idx:
        calls_before.append(n[0])
        probed.append(clean.process(scans[i]).estimate)
    first_kf = next(k for k, e in enumerate(probed) if e.is_keyframe and e.pose_source in (SRC_TRACKING, SRC_EDGE))
    eng = OdometryEngine(cfg, network)
    fault_local_map(eng, offset(0.4, 1.5), [calls_before[first_kf] + 1])
    ests = run(eng, [scans[i] for i in idx])
    assert ests[first_kf].pose_source == SRC_EDGE, (first_kf, ests[first_kf].message)
    assert eng.stats["edges"]["network_won"] >= 1
    err, clean_err = errors(ests, gt, idx), errors(probed, gt, idx)
    assert err[first_kf, 0] < clean_err[first_kf, 0] + 0.1 and err[first_kf, 1] < 0.5, (err, clean_err)


def test_network_every_scan_keeps_the_v1_path(seq00, network):
    """network_every_scan: the network (refined) registers every scan, as the v1 engine did; no keyframe edges."""
    scans, gt = seq00
    idx = list(range(0, 6))
    eng = OdometryEngine(OdometryConfig(network_every_scan=True), network)
    ests = run(eng, [scans[i] for i in idx])
    assert [e.pose_source for e in ests[1:]] == ["network"] * 5
    assert eng.stats["edges"]["network_won"] + eng.stats["edges"]["tracking_won"] == 0
    err = errors(ests, gt, idx)
    assert err[:, 0].max() < 0.3 and err[:, 1].max() < 0.5, err  # refined network on 1.8 m steps


@pytest.mark.parametrize("mode", ["async", "process"])
def test_live_modes_recover_the_gap_late(seq00, network, mode):
    """The node's modes: the scan after the gap cannot wait for the network, so tracking answers it (GICP from the
    gap's seeds) or the prior does; the network's recovery, on a worker thread or in its own process (which loads
    its own copy of the model), finishes later and is applied unless tracking already came back."""
    scans, gt = seq00
    idx = [20, 21, 22, 23, 24, 31, 32, 33]  # 7 scans dropped: 1.75 s, ~12 m
    eng = OdometryEngine(OdometryConfig(edge_mode=mode), network)
    try:
        eng.start_workers()
        ests = [eng.process(scans[i]).estimate for i in idx[:6]]
        assert eng.stats["recoveries"]["attempted"] == 1 and eng.stats["pending_jobs"] >= 1
        eng.drain(timeout=300)
        rec = eng.stats["recoveries"]
        assert rec["succeeded"] + rec["stale"] == 1, rec  # applied, or tracking had come back on its own
        ests += [eng.process(scans[i]).estimate for i in idx[6:]]
    finally:
        eng.close()
    err = errors(ests[4:], gt, idx[4:])  # relative to the last scan before the gap
    assert err[:, 0].max() < 0.5 and err[:, 1].max() < 1.0, err

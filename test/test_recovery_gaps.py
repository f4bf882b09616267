"""Recovery that never leaves a permanent error (issue #30), on real KITTI seq 00 scans with official ground truth.

The gap: the 7 scans between 71 and 79 removed (1.7 s inside the second sharp turn: 80 deg of yaw over ~12 m).
Before global recovery the shipped network's +-35 deg hypotheses failed there, the keyframe was re-anchored on the
prior and the chain kept ~12 m / 80 deg of error for good (measured: 36.9 m / 82 deg at scan 95 with GICP alone).
Errors are those of the pose relative to scan 71, the last before the gap.
"""
import numpy as np
import pytest

from rdmnet_core.evaluation import pose_error
from rdmnet_core.geometry import inverse
from rdmnet_core.odometry import SRC_RECOVERY, OdometryConfig, OdometryEngine
from rdmnet_core.registration import GicpRegistrar
from rdmnet_core.sources.kitti import KittiSource
from rdmnet_core.types import EstimateStatus

BEFORE, AFTER = 71, 79  # the last scan before the gap, the first after it
FIRST = 40


@pytest.fixture(scope="module")
def seq00(kitti00):
    src = KittiSource(kitti00(FIRST, 100 - FIRST))  # scans 40..99 of the shared set, indices relative to 40
    return list(src), src.ground_truth.poses


def _run(config, registrar, scans, idx):
    eng = OdometryEngine(config, registrar)
    ests = [eng.process(scans[i - FIRST]).estimate for i in idx]
    return eng, ests


def _error(ests, idx, gt, i):
    """(m, deg) of scan i's pose relative to the last scan before the gap, against ground truth."""
    b, k = idx.index(BEFORE), idx.index(i)
    rre, rte = pose_error(inverse(ests[b].pose) @ ests[k].pose, inverse(gt[BEFORE - FIRST]) @ gt[i - FIRST])
    return rte, rre


def test_gap_in_the_turn_recovered_globally_at_the_first_scan(seq00, shipped_model):
    """Default engine, shipped network: its hypotheses fail, KISS-Matcher's verified answer is the pose."""
    from rdmnet_core.registration import RefineConfig, RefinedRegistrar, Refiner, Registrar

    scans, gt = seq00
    idx = [68, 69, 70, 71, 79, 80]
    net = RefinedRegistrar(Registrar.from_checkpoint(shipped_model, device="cpu"), Refiner(RefineConfig()))
    eng, ests = _run(OdometryConfig(), net, scans, idx)
    first = ests[idx.index(AFTER)]
    assert first.pose_source == SRC_RECOVERY and "globally (kiss_matcher)" in first.message, first.message
    # KISS-Matcher goes right after the network's first pair (before: after all 4 of them)
    assert "; 1 network pair(s) failed first" in first.message, first.message
    rte, rre = _error(ests, idx, gt, AFTER)
    assert rte < 0.5 and rre < 1.0, (rte, rre)  # measured 0.35 m / 0.75 deg
    g = eng.stats["global_recovery"]
    assert g["attempted"] == g["succeeded"] == 1 and g["won"] == {"kiss_matcher": 1} and 0 < g["cpu_s"] < 30, g
    assert eng.stats["recoveries"]["failed"] == 0  # the network's hypotheses failed inside the same recovery
    ep = eng.stats["heals"]["episodes"]
    assert ep == [{"scan": AFTER - FIRST, "verified_by": "global:kiss_matcher", "after_s": 0.0,
                   "cpu_s": ep[0]["cpu_s"]}]
    assert ep[0]["cpu_s"] >= g["cpu_s"]  # the whole recovery: network hypotheses, then global registration


GAP_IDX = list(range(66, 72)) + list(range(79, 96))
NO_GLOBAL = dict(recovery_global=False)  # global recovery at the first scan forced off: healing must do it


def test_failed_recovery_is_healed_later_and_replay_is_deterministic(seq00):
    """GICP engine without global recovery: scan 79 is degraded, the keyframe re-anchored on the prior at scan 81;
    healing registers that keyframe against the kept pre-gap scan 71 and moves the chain: the end pose (scan 95,
    ~30 m on) is right. Two runs give identical poses (KISS-Matcher's inlier counts vary, its verified answer not)."""
    scans, gt = seq00
    runs = [_run(OdometryConfig(**NO_GLOBAL), GicpRegistrar(), scans, GAP_IDX) for _ in range(2)]
    eng, ests = runs[0]
    assert ests[GAP_IDX.index(AFTER)].status == EstimateStatus.DEGRADED
    assert eng.stats["keyframe_resets"] >= 1
    h = eng.stats["heals"]
    assert h["succeeded"] == 1 and 1 <= h["attempted"] <= 3 and h["pending"] == 0, h
    assert h["episodes"][-1]["verified_by"] == "heal" and h["episodes"][-1]["after_s"] < 2.0, h
    rte, rre = _error(ests, GAP_IDX, gt, GAP_IDX[-1])
    assert rte < 1.0 and rre < 2.0, (rte, rre)  # measured 0.7 m / 0.9 deg
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(ests, runs[1][1]))
    # the same stream without healing keeps the prior's error for good
    _, plain = _run(OdometryConfig(heal_references=0, **NO_GLOBAL), GicpRegistrar(), scans, GAP_IDX)
    rte0, rre0 = _error(plain, GAP_IDX, gt, GAP_IDX[-1])
    assert rte0 > 10.0 and rre0 > 45.0, (rte0, rre0)


def test_global_answer_without_overlap_is_refused(seq00):
    """The engine's global recovery (what recovery and healing call) on scan 90 against scans 40 and 42 from ~70 m
    back (no overlap): KISS-Matcher answers, the verification refuses, no reference is returned."""
    from rdmnet_core.odometry.preprocess import voxel_downsample
    from rdmnet_core.odometry.recovery import GlobalRecovery

    scans, gt = seq00
    assert np.linalg.norm((inverse(gt[42 - FIRST]) @ gt[90 - FIRST])[:3, 3]) > 60
    pts = [voxel_downsample(scans[i - FIRST].points, 0.3) for i in (90, 40, 42)]
    k, res, cost = GlobalRecovery(("kiss_matcher",)).register(pts[0], pts[1:])
    assert k == -1 and not res.valid and res.reason and cost > 0, res
    # the same call on a real overlapping pair (the turn) is accepted: the refusal is the overlap's
    k, res, _ = GlobalRecovery(("kiss_matcher",)).register(voxel_downsample(scans[AFTER - FIRST].points, 0.3),
                                                           [voxel_downsample(scans[BEFORE - FIRST].points, 0.3)])
    assert k == 0 and res.valid, res


def test_network_answer_without_overlap_is_refused_above_the_ground(seq00, shipped_model):
    """Default engine, shipped network, global recovery off (so that the network's pairs alone decide): a stream of
    scans 55, 56 and then 93, 51 m on (no overlap with either). Before the structure check, the network's answer
    for 93 against keyframe 55 (GICP moved it 0.2 m, fit 0.31 >= min_fit 0.2) was the recovered pose, 51 m / 72 deg
    off, and anchored everything after it; its fit was the two ground planes': above the ground it fits < 0.2, and
    it is refused like the global verification refuses such answers."""
    from rdmnet_core.registration import RefineConfig, RefinedRegistrar, Refiner, Registrar

    scans, gt = seq00
    idx = [55, 56, 93]
    assert np.linalg.norm((inverse(gt[56 - FIRST]) @ gt[93 - FIRST])[:3, 3]) > 45  # no overlap with 55 or 56
    net = RefinedRegistrar(Registrar.from_checkpoint(shipped_model, device="cpu"), Refiner(RefineConfig()))
    eng = OdometryEngine(OdometryConfig(**NO_GLOBAL), net)
    last = [eng.process(scans[i - FIRST]).estimate for i in idx][-1]
    assert last.pose_source != SRC_RECOVERY, last.message
    assert "recovery failed" in last.message and "1 refused above the ground" in last.message, last.message
    assert eng.stats["recoveries"]["failed"] == 1, eng.stats["recoveries"]


def test_network_recovery_across_a_gap_still_accepted(seq00, shipped_model):
    """The same engine over the suite's 0.9 s gap in the second turn (scans 73-75 lost): scan 76 is recovered by
    the network's first pair against scan 72, its fit above the ground far over the bound."""
    import re

    from rdmnet_core.pair_metrics import icp_refined_ground_truth
    from rdmnet_core.registration import RefineConfig, RefinedRegistrar, Refiner, Registrar

    scans, gt = seq00
    idx = [70, 71, 72, 76]
    net = RefinedRegistrar(Registrar.from_checkpoint(shipped_model, device="cpu"), Refiner(RefineConfig()))
    eng = OdometryEngine(OdometryConfig(**NO_GLOBAL), net)
    ests = [eng.process(scans[i - FIRST]).estimate for i in idx]
    first = ests[-1]
    # (scan indices of the stream are relative to FIRST)
    assert first.pose_source == SRC_RECOVERY and f"against last scan {72 - FIRST} " in first.message, first.message
    above = float(re.search(r"above ground (\d\.\d+)", first.message).group(1))
    assert above >= 0.4, first.message  # measured 0.535 (the wrong answer of the test above: < 0.2)
    # against the recorded relative pose refined by ICP of the two raw scans, as the hard gap suite scores it
    # (tools/bench_gaps.py icp_truth: the recorded GPS/INS poses are off by up to 1.4 deg on these turn pairs)
    truth = icp_refined_ground_truth(scans[72 - FIRST].points, scans[76 - FIRST].points,
                                     inverse(gt[72 - FIRST]) @ gt[76 - FIRST])
    rre, rte = pose_error(inverse(ests[2].pose) @ first.pose, truth)
    assert rte < 0.5 and rre < 1.0, (rte, rre)  # measured 0.02 m / 0.16 deg (recorded truth: 0.42 m / 0.34 deg)

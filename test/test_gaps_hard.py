"""The hard gap suite of tools/bench_gaps.py (issue #30): its stream kinds, and that its real gaps sit in the turns."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from rdmnet_core.benchmarks.suites import build_stream
from rdmnet_core.types import Scan

REPO = Path(__file__).resolve().parents[1]


def _scans(n=30):
    return [Scan(1_000_000_000 + i * 100_000_000, np.zeros((3, 3), np.float32), index=i) for i in range(n)]


def test_jump_back_moves_later_stamps_back_past_the_restart_threshold():
    scans = _scans()
    stream, events = build_stream(scans, "jump_back", [10], 5)
    st = dict(stream)
    assert events == [(10, 16)] and 11 not in st and 15 not in st
    assert st[10].stamp_ns == scans[10].stamp_ns
    # 5 s back: over the engine's stamp_jump_back_s (1 s), so a restart, not a scan out of order
    assert st[10].stamp_ns - st[16].stamp_ns == 5 * 10**9 - 6 * 10**8
    assert st[29].stamp_ns - st[16].stamp_ns == scans[29].stamp_ns - scans[16].stamp_ns  # in order after it


def test_burst_keeps_one_scan_in_every_keep_every():
    scans = _scans()
    stream, events = build_stream(scans, "burst", [10], 9, keep_every=3)
    assert events == [(10, 20)]  # the event spans the whole burst
    assert [i for i, _ in stream] == list(range(11)) + [13, 16, 19] + list(range(20, 30))
    assert all(s.stamp_ns == scans[i].stamp_ns for i, s in stream)
    with pytest.raises(ValueError, match="keep_every"):
        build_stream(scans, "burst", [10], 9, keep_every=1)
    with pytest.raises(ValueError, match="not one of"):
        build_stream(scans, "jump_sideways", [10], 5)


@pytest.fixture(scope="module")
def bench_gaps():
    spec = importlib.util.spec_from_file_location("bench_gaps", REPO / "tools" / "bench_gaps.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_gaps"] = mod  # dataclasses resolve their module
    spec.loader.exec_module(mod)
    return mod


def test_real_gaps_are_inside_the_turns_of_seq00(bench_gaps, shared_data):
    """Every real seq 00 gap of the suite (a burst: its longest hole) lasts 0.5-3.2 s of stream time and holds
    >= 15 deg of turn (official GT of the shared scans), with scans on both sides for the drive; the KITTI 09 gaps
    drop exactly one frame."""
    folder = shared_data / "kitti00_keyframes_000-099"
    P = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    gt = np.concatenate([P, np.tile([[[0, 0, 0, 1.0]]], (len(P), 1, 1))], 1)
    t = np.loadtxt(folder / "times.txt")
    cases = bench_gaps.hard_cases()
    real = [c for c in cases if c.source == bench_gaps.REAL00 and c.kind != bench_gaps.CONTROL]
    assert len(real) >= 8 and {c.kind for c in real} >= {"gap", "jump_forward", "jump_back", "restart", "burst"}
    turns = []
    for c in real:
        after = c.before + 1 + c.gap_scans
        arrived = [c.before] + [i for i in range(c.before + 1, after) if c.kind == "burst" and
                                (i - c.before) % c.keep_every == 0] + [after]
        assert 0.5 <= max(np.diff(t[arrived])) <= 3.2, c  # a burst: its longest hole
        assert c.before - c.pre >= 0 and after + c.post < len(gt), c
        turns.append(bench_gaps._turn_deg(gt, c.before, after))
    assert min(turns) >= 15 and max(turns) >= 75, turns  # the old suite's gaps held 0.8-3.7 deg
    k09 = [c for c in cases if c.source == bench_gaps.REAL09]
    assert k09 and all(c.gap_scans == 1 and c.before - c.pre == 0 and c.before + 2 <= 4 for c in k09)


def test_simulated_gaps_are_placed_at_the_sharpest_turn(bench_gaps):
    """_place puts an unplaced gap where the turn over it is largest (a synthetic 90 deg bend over scans 40-60)."""
    from scipy.spatial.transform import Rotation

    yaw = np.radians(np.clip(np.arange(100) - 40, 0, 20) * 4.5)
    gt = np.tile(np.eye(4), (100, 1, 1))
    gt[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    case = bench_gaps.GapCase("sim", "gap", 10, pre=10, post=35)
    before = bench_gaps._place(case, gt)
    assert 39 <= before <= 49 and bench_gaps._turn_deg(gt, before, before + 11) == pytest.approx(49.5, abs=0.1)
    with pytest.raises(ValueError, match="hold no"):
        bench_gaps._place(bench_gaps.GapCase("sim", "gap", 60, pre=10, post=35), gt)


def test_real_first_pose_is_scored_against_the_icp_refined_truth_too(bench_gaps, kitti00):
    """Real seq 00 scans 36 -> 43 (the 3.1 s gap in the first turn): the recorded GPS/INS relative pose is off by
    ~1.4 deg from ICP of the raw scans, over the 1 deg target by itself. A pose equal to the ICP-refined truth is a
    recovery against that truth and a miss against the recorded one; both figures are in the row."""
    from rdmnet_core.evaluation import pose_error
    from rdmnet_core.geometry import inverse
    from rdmnet_core.sources.kitti import KittiSource

    src = KittiSource(kitti00(36, 8))  # scans 36..43, indices relative to 36
    scans, gt = list(src), src.ground_truth.poses
    truth = bench_gaps.icp_truth(scans, gt, 0, 7)
    corr_deg, corr_m = pose_error(truth, inverse(gt[0]) @ gt[7])
    assert 1.0 < corr_deg < 2.0 and corr_m < 0.3, (corr_deg, corr_m)  # measured 1.40 deg / 0.17 m
    run = {"published": {0: gt[0], 7: gt[0] @ truth}, "chain": {0: gt[0], 7: gt[0] @ truth},
           "stats": {"heals": {"episodes": [], "cpu_s": 0.0}, "global_recovery": {"cpu_s": 0.0}, "recoveries": {},
                     "keyframe_resets": 0, "stamp_jumps": 0}, "first": {7: ("OK", "recovery", "")}, "cpu_s": 0.0}
    case = bench_gaps.GapCase(bench_gaps.REAL00, "gap", 6, 0)
    row = bench_gaps._score(case, "rdmnet", run, gt, 0, 7, 7, truth)
    assert row["first_truth"] == "icp-refined" and row["recovered_first_icp"] and not row["recovered_first"], row
    assert row["first_rre_icp_deg"] < 1e-6 and row["first_rre_deg"] == pytest.approx(corr_deg, abs=1e-6)
    assert row["gt_icp_correction_deg"] == pytest.approx(corr_deg)
    assert np.allclose(np.reshape(row["first_rel_pose"], (4, 4)), truth, atol=1e-5)
    # a simulated drive's truth is exact: the recorded-truth verdict is its target verdict
    sim = bench_gaps._score(case, "rdmnet", run, gt, 0, 7, 7)
    assert sim["first_truth"] == "simulated" and sim["recovered_first_icp"] == sim["recovered_first"] is False

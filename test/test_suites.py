"""GenZ-ICP peer on real KITTI frames; the gap-stream builders of the hard suite (rdmnet_core.suites)."""
import numpy as np
import pytest

from conftest import require_module
from rdmnet_core.geometry import inverse
from rdmnet_core.benchmarks.suites import HARD_SUITE, build_stream, turn_indices
from rdmnet_core.types import Scan


def test_genz_icp_peer_on_real_kitti_frames(kitti09):
    """GenZ-ICP with its KITTI preset over the five real KITTI 09 frames (1.6 m). Measured here: 3.9 cm / 0.13 deg
    end-pose error; the bound is about 2.5x that."""
    require_module("genz_icp")
    from rdmnet_core.evaluation import pose_error
    from rdmnet_core.peers import GenZIcpOdometry, genz_icp_version
    from rdmnet_core.sources.kitti import KittiSource

    src = KittiSource(kitti09)
    odo = GenZIcpOdometry()
    assert odo.settings["mapping"]["voxel_size"] == 0.6 and odo.settings["data"]["min_range"] == 5.0  # preset
    poses = [odo.process(s) for s in src]
    gt = src.ground_truth.poses
    rre, rte = pose_error(inverse(poses[0]) @ poses[-1], inverse(gt[0]) @ gt[-1])
    assert np.linalg.norm(gt[-1][:3, 3] - gt[0][:3, 3]) > 1.5
    assert rte < 0.10 and rre < 0.35, (rte, rre)
    assert genz_icp_version()


def _yawing_path(n, turn_at, turn_len, total_deg):
    """Poses 1 m apart along x, turning by total_deg over [turn_at, turn_at + turn_len)."""
    from scipy.spatial.transform import Rotation

    poses, yaw, pos = [], 0.0, np.zeros(3)
    for i in range(n):
        if turn_at <= i < turn_at + turn_len:
            yaw += np.radians(total_deg) / turn_len
        pos = pos + Rotation.from_euler("z", yaw).apply([1.0, 0, 0])
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
        T[:3, 3] = pos
        poses.append(T)
    return np.array(poses)


def test_gaps_are_placed_at_the_turns():
    poses = _yawing_path(200, 120, 10, 90.0)
    starts = turn_indices(poses, 1, window=10, margin=5)
    assert len(starts) == 1 and 110 <= starts[0] <= 120  # the gap window overlaps the turn


def test_streams_remove_the_gap_and_shift_or_restart_stamps():
    scans = [Scan(1_000_000_000 + i * 100_000_000, np.zeros((3, 3), np.float32), index=i) for i in range(30)]
    gap, events = build_stream(scans, "gap", [10], 5)
    assert events == [(10, 16)]
    assert [i for i, _ in gap] == list(range(11)) + list(range(16, 30))
    assert all(s.stamp_ns == scans[i].stamp_ns for i, s in gap)
    jump, _ = build_stream(scans, "jump_forward", [10], 5)
    assert dict(jump)[16].stamp_ns == scans[16].stamp_ns + 100 * 10**9
    restart, _ = build_stream(scans, "restart", [10], 5)
    st = dict(restart)
    assert st[16].stamp_ns == scans[0].stamp_ns and st[17].stamp_ns == scans[1].stamp_ns  # restarted stream
    assert st[10].stamp_ns == scans[10].stamp_ns


def test_hard_suite_covers_the_issue_cases():
    args = {s.name: " ".join(s.simulate) for s in HARD_SUITE}
    strides = [int(a.split("--stride ")[1].split()[0]) for a in args.values() if "--stride" in a]
    assert min(strides) >= 4 and max(strides) >= 10  # 1-2.5 Hz logs
    assert any("kitti-01" in a for a in args.values())  # highway
    assert any("vlp16" in a for a in args.values())  # sparse sensor
    gaps = [s for s in HARD_SUITE if s.gaps]
    assert gaps and "restart" in gaps[0].extra["kinds"] and set(gaps[0].extra["gap_s"]) == {1.0, 2.0}


def test_suite_exit_status_is_nonzero_when_one_row_fails(tmp_path, monkeypatch, capsys):
    """`rdmnet compare --suite` on a one-sequence suite (4 simulated VLP-16 scans): the icp row runs, the rdmnet
    row fails (its checkpoint does not exist). Both tables are printed and the suite exits 1 (it used to exit 0
    when any row succeeded)."""
    import argparse
    import json

    from rdmnet_core.benchmarks import suites
    from rdmnet_core.commands import compare

    tiny = [suites.SuiteSequence("tiny_vlp16", "4 scans of the KITTI 00 path, VLP-16",
                                 ["--trajectory", "kitti-00", "--scans", "4", "--sensor", "vlp16", "--seed", "7"])]
    monkeypatch.setitem(suites.SUITES, "tiny", tiny)  # a real suite, just a short one (the hard one takes minutes)
    parser = argparse.ArgumentParser()
    compare.add_arguments(parser)
    args = parser.parse_args(["--suite", "hard", "--methods", "icp", "rdmnet", "--threads", "1",
                              "--checkpoint", str(tmp_path / "missing.pth"), "--work-dir", str(tmp_path / "w"),
                              "--json", str(tmp_path / "suite.json")])
    args.suite = "tiny"
    assert compare.main(args) == 1
    rows = {r["method"]: r for r in json.loads((tmp_path / "suite.json").read_text())["rows"]}
    assert "error" not in rows["icp"] and rows["icp"]["scans_in"] == 4
    assert "missing.pth" in rows["rdmnet"]["error"]
    assert "failed: " in capsys.readouterr().out

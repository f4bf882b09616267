"""`rdmnet demo`: the first command a new user runs must produce real odometry with metrics and a plot."""
import json

from rdmnet_core.cli import main as rdmnet


def test_demo_writes_a_replay_folder_with_accurate_metrics(tmp_path, capsys, shipped_model):
    out = tmp_path / "demo"
    args = ["demo", "--output", str(out), "--scans", "15", "--sensor", "vlp16", "--no-progress"]
    assert rdmnet(args) == 0
    odo = out / "odometry"
    for name in ("poses_kitti.txt", "poses_tum.txt", "config.yaml", "odometry.mcap", "metrics.json",
                 "summary.json", "trajectory.png"):
        assert (odo / name).is_file(), name
    assert len((odo / "poses_tum.txt").read_text().splitlines()) == 15
    metrics = json.loads((odo / "metrics.json").read_text())
    # 15 scans of a simulated VLP-16 at 10 Hz (~11 m) against exact ground truth. Measured: ATE 7.9 mm, end-pose
    # error 1.6 cm / 0.13 deg; bounds about 4x / 3x that (a broken chain is far off). GICP alone is as accurate
    # here (--registrar icp: ATE 8.4 mm, end 2.3 cm / 0.04 deg), so the network's part is checked by its counters.
    assert metrics["trajectory"]["ate"]["rmse_m"] < 0.03
    assert metrics["trajectory"]["end_pose_error"]["trans_m"] < 0.06
    assert metrics["trajectory"]["end_pose_error"]["rot_deg"] < 0.4
    out_text = capsys.readouterr().out
    assert "rdmnet demo" in out_text
    # The shipped default is package data (its absence fails the shipped_model fixture in CI): the demo must run
    # the network (refined), never fall back to GICP, and say so in its results.
    assert "registrar rdmnet" in out_text and "registrar icp" not in out_text
    summary = json.loads((odo / "summary.json").read_text())
    assert summary["registrar"] == "rdmnet" and summary["refine"] is True
    # What the network contributed (the accuracy above GICP tracking reaches alone): the second scan, with no
    # velocity yet, is the network's recovery, and the one keyframe edge of the ~11 m drive was registered by the
    # network and arbitrated (GICP's edge kept: measured tracking_won 1). With --registrar icp there is no recovery
    # and no edge: pose_sources {init 1, tracking 14}, every edge counter 0.
    assert summary["pose_sources"].get("recovery") == 1, summary["pose_sources"]
    assert summary["recoveries"]["succeeded"] == 1, summary["recoveries"]
    edges = summary["edges"]
    assert edges["network_won"] + edges["tracking_won"] >= 1 and edges["network_failed"] == 0, edges
    assert summary["registered"] == 15 and summary["skipped_total"] == 0
    # A rerun replaces the demo's own results instead of failing.
    assert rdmnet(args) == 0


def test_demo_refuses_to_overwrite_foreign_files(tmp_path):
    odo = tmp_path / "demo" / "odometry"
    odo.mkdir(parents=True)
    (odo / "precious.txt").write_text("user data")
    assert rdmnet(["demo", "--output", str(tmp_path / "demo"), "--scans", "3", "--no-progress"]) == 2
    assert (odo / "precious.txt").read_text() == "user data"

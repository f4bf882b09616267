"""`rdmnet demo`: the first command a new user runs must produce real odometry with metrics and a plot."""
import json

from rdmnet_core.cli import main as rdmnet


def test_demo_writes_a_replay_folder_with_accurate_metrics(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--output", str(out), "--scans", "15", "--sensor", "vlp16", "--no-progress"]
    assert rdmnet(args) == 0
    odo = out / "odometry"
    for name in ("poses_kitti.txt", "poses_tum.txt", "config.yaml", "odometry.mcap", "metrics.json",
                 "summary.json", "trajectory.png"):
        assert (odo / name).is_file(), name
    assert len((odo / "poses_tum.txt").read_text().splitlines()) == 15
    metrics = json.loads((odo / "metrics.json").read_text())
    # 15 scans of a simulated VLP-16 at 10 Hz (~12 m): a working pipeline stays within decimetres of the exact
    # ground truth; a broken chain (wrong frame, inverted transform) is metres off.
    assert metrics["trajectory"]["ate"]["rmse_m"] < 0.2
    out_text = capsys.readouterr().out
    assert "rdmnet demo" in out_text
    # With the shipped default present the demo runs the network (refined), not the GICP fallback.
    from rdmnet_core.checkpoints import CheckpointError, default_checkpoint_path

    try:
        default_checkpoint_path()
        assert "registrar rdmnet" in out_text
    except CheckpointError:
        assert "registrar icp" in out_text
    # A rerun replaces the demo's own results instead of failing.
    assert rdmnet(args) == 0


def test_demo_refuses_to_overwrite_foreign_files(tmp_path):
    odo = tmp_path / "demo" / "odometry"
    odo.mkdir(parents=True)
    (odo / "precious.txt").write_text("user data")
    assert rdmnet(["demo", "--output", str(tmp_path / "demo"), "--scans", "3", "--no-progress"]) == 2
    assert (odo / "precious.txt").read_text() == "user data"

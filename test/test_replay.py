"""``rdmnet replay`` end to end on the real KITTI seq 09 frames: from the KITTI folder and from a rosbag2 / ROS 1
bag made of the same scans (with bad messages injected), checking every output file."""
import csv
import json

import numpy as np
import pytest
import yaml

from rdmnet_core.cli import main as cli_main
from rdmnet_core.evaluation import pose_error
from rdmnet_core.settings import load_engine_config
from rdmnet_core.sinks.registration_log import read_registration_log
from rdmnet_core.sinks import read_kitti_poses, read_tum_poses, write_pointcloud_bag
from rdmnet_core.sources import open_source
from rdmnet_core.types import Scan

OUTPUTS = {"poses_kitti.txt", "poses_tum.txt", "odometry.mcap", "registrations.csv", "config.yaml",
           "summary.json", "metrics.json", "trajectory.png"}


def replay(*args):
    return cli_main(["replay", *map(str, args), "--no-progress"])


@pytest.fixture(scope="module")
def kitti_run(kitti09, tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "kitti"
    assert replay(kitti09, "--output", out, "--registrar", "icp") == 0
    return out


def read_odometry_mcap(path):
    """(stamps, poses, frame ids) of the nav_msgs/Odometry messages of a bare .mcap, via rosbags' CDR decoder."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    from rdmnet_core.geometry import from_quaternion_xyzw

    store = get_typestore(Stores.ROS2_JAZZY)
    stamps, poses, frames = [], [], set()
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            assert schema.name == "nav_msgs/msg/Odometry" and channel.topic == "/rdmnet/odometry"
            msg = store.deserialize_cdr(message.data, "nav_msgs/msg/Odometry")
            stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            poses.append(from_quaternion_xyzw([q.x, q.y, q.z, q.w], [p.x, p.y, p.z]))
            frames.add((msg.header.frame_id, msg.child_frame_id))
    return np.array(stamps), np.stack(poses), frames


def test_kitti_folder_every_output(kitti_run, kitti09):
    out = kitti_run
    assert {p.name for p in out.iterdir()} == OUTPUTS
    src = open_source(kitti09)
    gt = src.ground_truth

    kitti = read_kitti_poses(out / "poses_kitti.txt")
    stamps, tum = read_tum_poses(out / "poses_tum.txt")
    assert len(kitti) == 5 and np.array_equal(stamps, gt.stamps_ns)  # one line per scan, the scan stamps
    np.testing.assert_allclose(kitti[0], np.eye(4), atol=1e-9)  # relative to the first scan
    np.testing.assert_allclose(kitti[:, :3, :3], tum[:, :3, :3], atol=1e-7)
    np.testing.assert_allclose(kitti[:, :3, 3], tum[:, :3, 3], atol=1e-8)
    rre, rte = pose_error(kitti[-1], gt.poses[-1])
    assert rte < 0.05 and rre < 0.2

    o_stamps, o_poses, frames = read_odometry_mcap(out / "odometry.mcap")
    assert np.array_equal(o_stamps, stamps) and frames == {("odom", "base_link")}
    np.testing.assert_allclose(o_poses, kitti, atol=1e-7)

    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans_in"] == 5 and summary["registered"] == 5 and summary["skipped_total"] == 0
    assert summary["registrar"] == "icp" and summary["keyframes"] == 1
    assert set(summary["outputs"]) == OUTPUTS

    metrics = json.loads((out / "metrics.json").read_text())
    traj = metrics["trajectory"]
    assert metrics["frame"] == "lidar" and traj["matched_poses"] == 5
    assert np.isclose(traj["end_pose_error"]["trans_m"], rte) and traj["ate"]["rmse_m"] < 0.03
    assert traj["rpe_per_frame"]["pairs"] == 4 and traj["kitti_drift"] is None and "kitti_drift_note" in traj
    reg = metrics["registration"]["final"]
    assert reg["pairs"] == 4 and reg["rr"] == 1.0 and reg["rte_max_m"] < 0.05

    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["registrar"]["kind"] == "icp" and cfg["odometry"]["keyframe_distance"] == 10.0
    odom_cfg, reg_cfg = load_engine_config(str(out / "config.yaml"))
    assert reg_cfg.kind == "icp"  # the effective config is a valid --config for the next run

    log = read_registration_log(out / "registrations.csv")
    assert log["status"].tolist() == ["initializing"] + ["ok"] * 4 and log["has_registration"].sum() == 4

    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_bag_with_bad_messages_gives_the_same_poses(kitti_run, kitti09, tmp_path):
    """The same scans through a rosbag2 mcap, with an empty cloud, an all-NaN cloud and a repeated old stamp
    injected: the good scans give bit-identical poses, every bad one is a counted skip with its reason.

    (The bag writer logs each message at its header stamp and bags are read in log-time order, so the old stamp
    arrives right after the first scan as a duplicate; stamps going backwards mid-stream are covered by
    test_odometry.test_skip_reasons. A KITTI folder says its scans are motion-compensated, a PointCloud2 without a
    time field cannot, so the bag run switches azimuth deskewing off to process the very same clouds.)"""
    src = open_source(kitti09)
    scans = list(src)
    bad_empty = Scan(scans[1].stamp_ns + 10_000_000, np.zeros((0, 3), np.float32), frame_id="velodyne")
    bad_nan = Scan(scans[2].stamp_ns + 10_000_000, np.full((500, 3), np.nan, np.float32), frame_id="velodyne")
    backwards = Scan(scans[0].stamp_ns, scans[0].points, frame_id="velodyne")
    stream = [scans[0], scans[1], bad_empty, scans[2], bad_nan, scans[3], backwards, scans[4]]
    bag = write_pointcloud_bag(tmp_path / "bag", stream, topic="/velodyne_points", gt=src.ground_truth)
    out = tmp_path / "out"
    cfg = tmp_path / "no_deskew.yaml"
    cfg.write_text("odometry:\n  deskew: false\n")
    assert replay(bag, "--output", out, "--registrar", "icp", "--gt-topic", "/ground_truth",
                  "--config", cfg) == 4  # data lost
    assert {p.name for p in out.iterdir()} == OUTPUTS
    np.testing.assert_array_equal(read_kitti_poses(out / "poses_kitti.txt"),
                                  read_kitti_poses(kitti_run / "poses_kitti.txt"))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans_in"] + sum(1 for s in summary["skipped"] if s["stage"] == "source") == 8
    assert summary["registered"] == 5 and summary["skipped_total"] == 3
    reasons = summary["skipped_by_reason"]
    assert reasons.get("stamp_not_increasing") == 1
    assert sum(reasons.values()) == 3  # empty and all-NaN: skipped at decoding or by the engine, never lost
    assert {s["index"] for s in summary["skipped"]} == {1, 3, 5}  # message indices in log-time order
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["trajectory"]["matched_poses"] == 5 and metrics["trajectory"]["end_pose_error"]["trans_m"] < 0.05


@pytest.mark.parametrize("storage", ["ros1", "sqlite3"])
def test_ros1_and_sqlite3_bags(kitti09, tmp_path, storage):
    scans = list(open_source(kitti09))[:3]
    name = "scans.bag" if storage == "ros1" else "scans"
    bag = write_pointcloud_bag(tmp_path / name, scans, topic="/points", storage=storage)
    out = tmp_path / "out"
    assert replay(bag, "--output", out, "--registrar", "icp") == 0
    assert len(read_kitti_poses(out / "poses_kitti.txt")) == 3
    assert not (out / "metrics.json").exists()  # no ground truth in this bag
    assert json.loads((out / "summary.json").read_text())["registered"] == 3


def test_extrinsic(kitti_run, kitti09, tmp_path):
    """--extrinsic conjugates the poses; metrics (in the LiDAR frame of the ground truth) are unchanged."""
    out = tmp_path / "ext"
    ext = "1.2 0.0 1.7 0.0 0.0 0.7071067811865476 0.7071067811865476"  # x y z qx qy qz qw: yaw 90 deg
    assert replay(kitti09, "--output", out, "--registrar", "icp", "--extrinsic", ext) == 0
    from rdmnet_core.odometry import parse_extrinsic

    T = parse_extrinsic([float(v) for v in ext.split()])
    base = read_kitti_poses(out / "poses_kitti.txt")
    lidar = read_kitti_poses(kitti_run / "poses_kitti.txt")
    np.testing.assert_allclose(base, T[None] @ lidar @ np.linalg.inv(T)[None], atol=1e-7)
    assert not np.allclose(base[-1][:3, 3], lidar[-1][:3, 3], atol=0.1)  # the base frame really moved differently
    ref = json.loads((kitti_run / "metrics.json").read_text())["trajectory"]
    got = json.loads((out / "metrics.json").read_text())["trajectory"]
    assert np.isclose(got["end_pose_error"]["trans_m"], ref["end_pose_error"]["trans_m"], atol=1e-6)


def test_refinement_reports_both(kitti09, tmp_path, shipped_model):
    """The default: GICP tracks, the shipped network registers prior-free where there is no prior (the second
    scan: no velocity yet) and its answer is refined by GICP; both answers of each network registration are kept
    and scored against the official ground truth. The icp registrar is never refined."""
    out = tmp_path / "refine"
    assert replay(kitti09, "--output", out) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registrar"] == "rdmnet" and summary["refine"] is True
    assert summary["pose_sources"] == {"init": 1, "recovery": 1, "tracking": 3}, summary["pose_sources"]
    reg = json.loads((out / "metrics.json").read_text())["registration"]
    assert reg["refined"]["pairs"] == 1 and reg["unrefined"]["pairs"] == 1  # the network registrations
    assert reg["refined"]["rte_max_m"] < 0.05  # real KITTI, 0.4 m steps: GICP-level once seeded in the basin
    assert yaml.safe_load((out / "config.yaml").read_text())["registrar"]["refine"]["enabled"] is True
    with open(out / "registrations.csv", newline="") as fh:
        sources = [r["pose_source"] for r in csv.DictReader(fh)]
    log = read_registration_log(out / "registrations.csv")
    network_rows = np.array([s in ("recovery", "network_edge") for s in sources])
    assert np.isfinite(log["seed"][network_rows]).all()
    assert np.isnan(log["seed"][~network_rows]).all()  # tracked by GICP: no separate model answer
    icp = tmp_path / "icp"
    assert replay(kitti09, "--output", icp, "--registrar", "icp", "--refine") == 0
    assert json.loads((icp / "summary.json").read_text())["refine"] is False


def test_bad_invocations(kitti09, tmp_path):
    assert replay(tmp_path / "missing", "--output", tmp_path / "a", "--registrar", "icp") == 2
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("x")
    assert replay(kitti09, "--output", full, "--registrar", "icp") == 2
    assert replay(kitti09, "--output", tmp_path / "b", "--checkpoint", tmp_path / "none.pth") == 2
    assert replay(kitti09, "--output", tmp_path / "c", "--registrar", "icp", "--extrinsic", "1 2") == 2
    assert replay(kitti09, "--output", tmp_path / "d", "--topic", "/points", "--registrar", "icp") == 2
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_max_scans(kitti09, tmp_path):
    out = tmp_path / "m"
    assert replay(kitti09, "--output", out, "--registrar", "icp", "--max-scans", "2") == 0
    assert len(read_kitti_poses(out / "poses_kitti.txt")) == 2
    assert json.loads((out / "metrics.json").read_text())["trajectory"]["matched_poses"] == 2


def test_json_outputs_are_strict():
    """Failed pairs give undefined means: written as null, never as the invalid JSON token NaN."""
    from rdmnet_core.commands.replay import _json_safe
    from rdmnet_core.evaluation import pair_metrics

    bad = np.tile(np.eye(4), (2, 1, 1))
    bad[:, 0, 3] = 50.0
    m = pair_metrics(bad, np.tile(np.eye(4), (2, 1, 1)))
    assert m["rr"] == 0.0 and m["rte_mean_m"] is None
    text = json.dumps(_json_safe({"a": float("nan"), "b": [np.float32(1.5), float("inf")], "c": np.int64(3)}),
                      allow_nan=False)
    assert json.loads(text) == {"a": None, "b": [1.5, None], "c": 3}

"""rdmnet_node end to end over real DDS: the node runs as its own process, a bag of real KITTI scans is played into
it with ``rdmnet play``, and this process subscribes to what the node publishes.

The "icp" registrar (small_gicp, no weights needed) is used so the test runs on any machine; the node, queue,
conversions, engine and publishers are the product path. Each test uses its own ROS_DOMAIN_ID (derived from the
pid) so that parallel test runs on the same host do not see each other.
"""
from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import pytest

from conftest import require_module

rclpy = require_module("rclpy")  # the '.[ros]' install provides it: missing in CI fails

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseArray, PoseStamped  # noqa: E402
from nav_msgs.msg import Odometry, Path as PathMsg  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from rdmnet_core.geometry import inverse, relative_errors  # noqa: E402
from rdmnet_core.odometry import voxel_downsample  # noqa: E402
from rdmnet_core.types import Scan  # noqa: E402
from rdmnet_ros.conversions import msg_to_pose, scan_to_pointcloud2, stamp_to_ns  # noqa: E402
from rdmnet_ros.diagnostics import ERROR, OK, STALE, WARN, LiveHealth, snapshot_values  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PARAMS_FILE = REPO / "config" / "rdmnet_ros.yaml"
_domain_counter = itertools.count()

# Accuracy of the ICP baseline against the official KITTI ground truth on frames 10-14 of sequence 09 (0.4 m and
# ~1 deg per frame, poses relative to frame 10). Measured: <= 2.6 cm / 0.06 deg; the bounds leave room for the
# GT's own error while still catching a wrong frame, a sign flip or a dropped scan (each >= 0.39 m).
MAX_TRANSLATION_ERROR_M = 0.05
MAX_ROTATION_ERROR_DEG = 0.3
# Live node vs `rdmnet replay` on the same bag: the same engine on the same decoded points.
REPLAY_TOLERANCE = 1e-6
# KITTI scans are distributed motion-compensated; in a bag they carry no per-point time, so the node would deskew
# them again from the azimuth (with the default local-map tracker that costs ~10 cm at the third scan). A user
# with compensated clouds switches deskewing off, as here.
COMPENSATED = "odometry.deskew.enabled:=false"


# ---------------------------------------------------------------------------------------------------- helpers
def unique_domain_id() -> int:
    """ROS_DOMAIN_ID in 1..100 (valid for Fast DDS on Linux), different per process and per test."""
    return 1 + (os.getpid() * 7 + next(_domain_counter) * 13) % 100


def ros_env(domain_id: int) -> Dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)  # the product's own defaults, as a user gets them
    return env


def start_node(env: Dict[str, str], log_path: Path, *params: str, registrar: Optional[str] = "icp"
               ) -> subprocess.Popen:
    """rdmnet_node as a process, with the shipped params file plus overrides ``name:=value`` (``registrar=None``:
    the params file's own registrar, the shipped network)."""
    cmd = [sys.executable, "-m", "rdmnet_ros.node", "--ros-args", "--params-file", str(PARAMS_FILE)]
    if registrar:
        cmd += ["-p", f"registrar.kind:={registrar}"]
    for p in params:
        cmd += ["-p", p]
    log = open(log_path, "w")
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=str(REPO))


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> Optional[int]:
    """SIGINT (clean ROS shutdown), then kill if it does not exit."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
            return None
    return proc.returncode


def diag_values(msg: DiagnosticArray) -> Dict[str, str]:
    for status in msg.status:
        if status.name.startswith("rdmnet_node"):
            return {kv.key: kv.value for kv in status.values}
    return {}


class Observer:
    """This process's side of the graph: subscribes to the node's outputs, publishes test clouds."""

    def __init__(self, domain_id: int) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("rdmnet_test_observer", context=self.context)
        self.lock = threading.Lock()
        self.odometry: List[Odometry] = []
        self.paths: List[PathMsg] = []
        self.poses: List[PoseStamped] = []
        self.keyframes: List[PoseArray] = []
        self.diagnostics: List[Dict[str, str]] = []
        self.diag_levels: List[int] = []
        self.diag_stamps: List[int] = []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(Odometry, "/rdmnet/odometry", self._append(self.odometry), 100)
        self.node.create_subscription(PathMsg, "/rdmnet/path", self._append(self.paths), latched)
        self.node.create_subscription(PoseStamped, "/rdmnet/pose", self._append(self.poses), 100)
        self.node.create_subscription(PoseArray, "/rdmnet/keyframes", self._append(self.keyframes), latched)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.cloud_pub = self.node.create_publisher(PointCloud2, "/points", QoSProfile(depth=100))
        self.reset_client = self.node.create_client(Trigger, "/rdmnet/reset")
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _append(self, store):
        def cb(msg):
            with self.lock:
                store.append(msg)
        return cb

    def _on_diag(self, msg: DiagnosticArray) -> None:
        values = diag_values(msg)
        if values:
            with self.lock:
                self.diagnostics.append(values)
                self.diag_levels.append(msg.status[0].level[0])
                self.diag_stamps.append(stamp_to_ns(msg.header.stamp))

    def wait_for(self, predicate, timeout: float, proc: Optional[subprocess.Popen] = None, what: str = "") -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"node exited with {proc.returncode} while waiting for {what}")
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def wait_for_node(self, proc: subprocess.Popen, timeout: float = 30.0) -> None:
        """Until the node's publishers and subscription are discovered (startup + DDS discovery)."""
        self.wait_for(lambda: self.node.count_publishers("/rdmnet/odometry") > 0
                      and self.node.count_subscribers("/points") > 0
                      and self.node.count_publishers("/diagnostics") > 0, timeout, proc, "the node to come up")
        time.sleep(0.5)  # discovery is per direction: give the node's side a moment to match our subscriptions

    def latest_diag(self) -> Dict[str, str]:
        with self.lock:
            return dict(self.diagnostics[-1]) if self.diagnostics else {}

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture(scope="module")
def kitti_bag(tmp_path_factory, kitti09):
    """The 5 real KITTI scans (official GT) as a rosbag2 mcap, written by rdmnet_core's bag writer."""
    from rdmnet_core.sinks.bag_writer import write_pointcloud_bag
    from rdmnet_core.sources import open_source

    source = open_source(kitti09)
    path = write_pointcloud_bag(tmp_path_factory.mktemp("bag") / "kitti09", source, "/points", "mcap",
                                source.ground_truth)
    scans = list(source)
    return path, [s.stamp_ns for s in scans], source.ground_truth


def _play(env, bag: Path, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "rdmnet_core.cli", "play", str(bag), "--no-progress", *args]
    return subprocess.run(cmd, env=env, cwd=str(REPO), capture_output=True, text=True, timeout=timeout)


# ---------------------------------------------------------------------------------------------------- tests
def test_live_node_follows_ground_truth_and_equals_replay(tmp_path, kitti_bag):
    bag, stamps, gt = kitti_bag
    domain = unique_domain_id()
    env = ros_env(domain)
    # On sim time, driven by the player's /clock, as with any recorded data.
    node = start_node(env, tmp_path / "node.log", "use_sim_time:=true", COMPENSATED)
    obs = Observer(domain)
    try:
        obs.wait_for_node(node)
        # Lockstep playback: each scan is published once the node answered the previous one, so none is dropped
        # however slow the machine is; /clock is published too.
        played = _play(env, bag, "--step-on", "/rdmnet/odometry", "--step-timeout", "20")
        assert played.returncode == 0, played.stderr
        assert "5 clouds" in played.stderr and "0 lockstep timeouts" in played.stderr, played.stderr
        obs.wait_for(lambda: len(obs.odometry) >= 5, 20, node, "5 odometry messages")
        obs.wait_for(lambda: obs.diagnostics and obs.diagnostics[-1].get("processed") == "5", 10, node,
                     "diagnostics counting 5 processed scans")
        # Diagnostics are stamped with the node's clock: sim time, i.e. bag time from /clock.
        with obs.lock:
            diag_stamp = obs.diag_stamps[-1]
        assert stamps[0] <= diag_stamp <= stamps[-1]
        # Playing the bag again makes /clock jump back: the node resets and produces the same trajectory again.
        replayed = _play(env, bag, "--step-on", "/rdmnet/odometry", "--step-timeout", "20")
        assert replayed.returncode == 0 and "0 lockstep timeouts" in replayed.stderr, replayed.stderr
        obs.wait_for(lambda: len(obs.odometry) >= 10, 20, node, "5 more odometry messages")
        # rdmnet/path follows within path_period (0.5 s): the restarted trajectory, 5 poses up to the last scan.
        obs.wait_for(lambda: obs.paths and len(obs.paths[-1].poses) == 5
                     and stamp_to_ns(obs.paths[-1].header.stamp) == stamps[-1], 10, node, "the path of the replay")
        # Diagnostics go out on a timer (diagnostics_period), so the last snapshot may predate the last scan.
        obs.wait_for(lambda: obs.diagnostics and obs.diagnostics[-1].get("processed") == "10", 10, node,
                     "diagnostics counting all 10 processed scans")
        assert node.poll() is None, "node died"
    finally:
        rc = stop_process(node)
        obs.close()
    assert rc == 0, f"node did not shut down cleanly on SIGINT (rc={rc}):\n{(tmp_path / 'node.log').read_text()}"

    second = np.stack([msg_to_pose(m.pose.pose) for m in obs.odometry[5:10]])
    odom = obs.odometry[:5]
    assert [stamp_to_ns(m.header.stamp) for m in odom] == stamps  # output stamp = scan stamp
    assert all(m.header.frame_id == "odom" and m.child_frame_id == "base_link" for m in odom)
    poses = np.stack([msg_to_pose(m.pose.pose) for m in odom])
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)  # first scan defines odom
    for k in range(1, 5):
        rre, rte = relative_errors(poses[k], gt.poses[k])
        assert rte < MAX_TRANSLATION_ERROR_M and rre < MAX_ROTATION_ERROR_DEG, (k, rte, rre)
        cov = np.asarray(odom[k].pose.covariance).reshape(6, 6)
        assert np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0), "pose covariance not positive definite"
        # The twist is the body-frame velocity: ~0.4 m per 0.1 s forward along the LiDAR x axis.
        assert 2.0 < odom[k].twist.twist.linear.x < 6.0

    # rdmnet/pose carries the same poses; rdmnet/keyframes the keyframes (only the first scan: 1.6 m << 10 m).
    assert [stamp_to_ns(p.header.stamp) for p in obs.poses[:5]] == stamps
    np.testing.assert_allclose(np.stack([msg_to_pose(p.pose) for p in obs.poses[:5]]), poses, atol=1e-12)
    assert len(obs.keyframes[-1].poses) == 1 and obs.keyframes[-1].header.frame_id == "odom"
    np.testing.assert_allclose(msg_to_pose(obs.keyframes[-1].poses[0]), np.eye(4), atol=1e-12)

    # Path: history of the same poses (after the reset: those of the second playback), stamped like the last one.
    path = obs.paths[-1]
    assert len(path.poses) == 5 and path.header.frame_id == "odom"
    np.testing.assert_allclose(np.stack([msg_to_pose(p.pose) for p in path.poses]), poses, atol=1e-9)

    np.testing.assert_allclose(second, poses, atol=1e-12)
    assert "time jumped back" in (tmp_path / "node.log").read_text()

    diag = obs.latest_diag()
    assert (diag["received"], diag["processed"], diag["dropped"], diag["skipped"]) == ("10", "10", "0", "0")
    assert float(diag["latency_max_ms"]) > 0 and float(diag["input_rate_hz"]) > 0
    # On sim time the last scan's age is measured against /clock, which stands at that scan while lockstepping.
    assert 0.0 <= float(diag["stamp_age_ms"]) < 100.0

    # The same bag through the offline pipeline (`rdmnet replay`): identical poses (deskewing off, as in the node).
    assert diag["deskew refine"] == "off"  # (the node's default, to keep the sensor rate; a diagnostic says so)
    out, live = tmp_path / "replay", tmp_path / "live_settings.yaml"
    live.write_text("odometry:\n  deskew: false\n")
    replay = subprocess.run(
        [sys.executable, "-m", "rdmnet_core.cli", "replay", str(bag), "--output", str(out), "--registrar", "icp",
         "--config", str(live), "--no-progress"], env=env, cwd=str(REPO), capture_output=True, text=True, timeout=60)
    assert replay.returncode == 0, replay.stderr
    from rdmnet_core.sinks.pose_files import read_tum_poses

    replay_stamps, replay_poses = read_tum_poses(out / "poses_tum.txt")
    assert list(replay_stamps) == stamps
    np.testing.assert_allclose(poses, replay_poses, atol=REPLAY_TOLERANCE)


def test_node_with_shipped_defaults_runs_the_network(tmp_path, kitti_bag, kitti09, shipped_model):
    """Out of the box (params file as shipped: registrar rdmnet, the shipped model, GICP refinement): the node
    loads the network, hands it the second scan (no velocity yet) in its own process, gets its answer back, and
    follows the real KITTI ground truth over DDS. GICP tracking alone (registrar icp) follows it as well, so the
    network's part is checked by its counters: with icp there is no recovery at all (recoveries.* all 0)."""
    from rdmnet_core.sources import open_source

    bag, stamps, gt = kitti_bag
    domain = unique_domain_id()
    env = ros_env(domain)
    node = start_node(env, tmp_path / "node.log", "use_sim_time:=true", COMPENSATED, registrar=None)
    obs = Observer(domain)
    try:
        obs.wait_for_node(node)
        played = _play(env, bag, "--step-on", "/rdmnet/odometry", "--step-timeout", "60")
        assert played.returncode == 0 and "0 lockstep timeouts" in played.stderr, played.stderr
        obs.wait_for(lambda: len(obs.odometry) >= 5, 60, node, "5 odometry messages")
        obs.wait_for(lambda: obs.diagnostics and obs.diagnostics[-1].get("processed") == "5", 10, node,
                     "diagnostics counting 5 processed scans")
        diag = obs.latest_diag()
        assert diag["registrar"] == "rdmnet"
        # edge_mode process: the second scan's recovery went to the network's process (tracking answered the scan
        # meanwhile); the 1.6 m drive has no keyframe edge. Its answer is folded in at the next cloud, so clouds
        # with an old stamp (skipped, counted) are sent until the diagnostics show it: found, and GICP from it
        # agreed (succeeded, or stale since tracking had resumed), never failed.
        assert diag["recoveries.attempted"] == "1", diag
        probe = _cloud(stamps[0], voxel_downsample(next(iter(open_source(kitti09))).points, 0.5))

        def recovery_done(d: Dict[str, str]) -> int:
            return sum(int(d.get(f"recoveries.{k}", "0")) for k in ("succeeded", "stale", "failed"))

        deadline = time.monotonic() + 180.0  # the network on the CPU at niceness 19, on a shared machine
        while not recovery_done(obs.latest_diag()) and time.monotonic() < deadline:
            assert node.poll() is None, (tmp_path / "node.log").read_text()
            obs.cloud_pub.publish(probe)
            time.sleep(1.0)
        diag = obs.latest_diag()
        assert int(diag["recoveries.succeeded"]) + int(diag["recoveries.stale"]) == 1, diag
        assert diag["recoveries.failed"] == "0" and diag["errors"] == "0", diag
    finally:
        rc = stop_process(node)
        obs.close()
    assert rc == 0, (tmp_path / "node.log").read_text()
    poses = np.stack([msg_to_pose(m.pose.pose) for m in obs.odometry[:5]])
    for k in range(1, 5):
        rre, rte = relative_errors(poses[k], gt.poses[k])
        assert rte < MAX_TRANSLATION_ERROR_M and rre < MAX_ROTATION_ERROR_DEG, (k, rte, rre)


def _cloud(stamp_ns: int, points: np.ndarray) -> PointCloud2:
    return scan_to_pointcloud2(Scan(stamp_ns=stamp_ns, points=points, frame_id="velodyne"), with_time=False,
                               with_intensity=False)


def _bad_clouds(points: np.ndarray, t0: int):
    """(description, message) of malformed clouds as real drivers and bugs produce them."""
    empty = _cloud(t0 + 1, np.zeros((0, 3), np.float32))
    nan = _cloud(t0 + 2, points[:500])
    nan.data = np.full(500 * 3, np.nan, dtype=np.float32).tobytes()
    no_z = _cloud(t0 + 3, points[:500])
    no_z.fields = [PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
                   PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1)]
    truncated = _cloud(t0 + 4, points[:500])
    truncated.data = bytes(truncated.data)[: len(truncated.data) // 2]  # row_step claims twice the bytes
    return [("empty", empty), ("all_nan", nan), ("missing_z", no_z), ("truncated", truncated)]


def test_node_survives_bad_input_and_reports_every_skip(tmp_path, kitti09):
    from rdmnet_core.sources import open_source

    # Real points, thinned to ~0.5 m voxels so each message stays small (published from this test process).
    scans = list(open_source(kitti09))
    frames = [voxel_downsample(s.points, 0.5) for s in scans[:3]]
    domain = unique_domain_id()
    env = ros_env(domain)
    node = start_node(env, tmp_path / "node.log", "queue_depth:=20", "diagnostics_period:=0.3")
    obs = Observer(domain)
    t = [s.stamp_ns for s in scans]
    try:
        obs.wait_for_node(node)
        sequence = [("good", _cloud(t[0], frames[0]))]
        sequence += _bad_clouds(frames[0], t[0])
        sequence += [("good", _cloud(t[1], frames[1])),
                     ("backwards", _cloud(t[0] - 50_000_000, frames[0])),  # stamp older than the last accepted
                     ("good", _cloud(t[2], frames[2]))]
        for _, msg in sequence:
            obs.cloud_pub.publish(msg)
            time.sleep(0.05)
        obs.wait_for(lambda: obs.diagnostics and obs.diagnostics[-1].get("received") == str(len(sequence))
                     and int(obs.diagnostics[-1]["processed"]) + int(obs.diagnostics[-1]["skipped"])
                     == len(sequence), 30, node, "every cloud accounted for in diagnostics")
        diag = obs.latest_diag()
        assert node.poll() is None, "node died on bad input"
        assert diag["processed"] == "3" and diag["skipped"] == "5" and diag["dropped"] == "0"
        assert diag["skipped.empty_cloud"] == "1"
        assert diag["skipped.all_points_non_finite"] == "1"
        assert diag["skipped.missing_field"] == "1"
        assert diag["skipped.bad_layout"] == "1"
        assert diag["skipped.stamp_not_increasing"] == "1"
        assert diag["errors"] == "0" and diag["registrar"] == "icp"
        obs.wait_for(lambda: len(obs.odometry) >= 3, 10, node, "odometry of the 3 good clouds")
        assert [stamp_to_ns(m.header.stamp) for m in obs.odometry] == t[:3]  # kept publishing through bad input
        assert WARN in obs.diag_levels  # the skips raised the diagnostics level

        # Reset service: the odometry restarts, so an older stamp is accepted again and becomes the new origin.
        assert obs.reset_client.wait_for_service(timeout_sec=10)
        response = obs.reset_client.call_async(Trigger.Request())
        obs.wait_for(lambda: response.done(), 10, node, "the reset response")
        assert response.result().success
        obs.cloud_pub.publish(_cloud(t[0], frames[0]))
        obs.wait_for(lambda: len(obs.odometry) >= 4, 20, node, "odometry after reset")
        after = obs.odometry[3]
        assert stamp_to_ns(after.header.stamp) == t[0]
        np.testing.assert_allclose(msg_to_pose(after.pose.pose), np.eye(4), atol=1e-12)
        # The reset cleared rdmnet/keyframes (an empty array), then the new origin became the only keyframe.
        obs.wait_for(lambda: obs.keyframes and len(obs.keyframes[-1].poses) == 1 and stamp_to_ns(
            obs.keyframes[-1].header.stamp) == t[0], 10, node, "the keyframes after reset")
        assert any(len(k.poses) == 0 for k in obs.keyframes)
    finally:
        rc = stop_process(node)
        obs.close()
    assert rc == 0, (tmp_path / "node.log").read_text()
    log = (tmp_path / "node.log").read_text()
    for reason in ("missing_field", "bad_layout", "non-finite", "stamp_not_increasing"):
        assert reason in log, f"skip reason {reason!r} not logged:\n{log}"


def test_burst_faster_than_inference_drops_oldest_and_counts(tmp_path, kitti_bag):
    bag, stamps, _ = kitti_bag
    domain = unique_domain_id()
    env = ros_env(domain)
    node = start_node(env, tmp_path / "node.log", "queue_depth:=1", "diagnostics_period:=0.3")
    obs = Observer(domain)
    try:
        obs.wait_for_node(node)
        # 5 scans 0.1 s apart played 100x faster: 1 ms apart, far below one ICP registration (~0.2 s).
        played = _play(env, bag, "--rate", "100")
        assert played.returncode == 0, played.stderr

        def settled():
            d = obs.diagnostics[-1] if obs.diagnostics else {}
            return d and int(d["received"]) >= 3 and d["queue_size"] == "0" and \
                int(d["processed"]) + int(d["dropped"]) + int(d["skipped"]) == int(d["received"])
        obs.wait_for(settled, 30, node, "the burst to be processed")
        diag = obs.latest_diag()
        received, processed, dropped = int(diag["received"]), int(diag["processed"]), int(diag["dropped"])
        assert dropped >= 1 and processed >= 1, diag
        assert processed < received
        obs.wait_for(lambda: len(obs.odometry) >= processed, 10, node, "odometry of every processed scan")
        assert len(obs.odometry) == processed
        # Newest first: the last scan of the burst is never the one dropped.
        assert stamp_to_ns(obs.odometry[-1].header.stamp) == stamps[-1]
        assert node.poll() is None
    finally:
        rc = stop_process(node)
        obs.close()
    assert rc == 0, (tmp_path / "node.log").read_text()


# ---------------------------------------------------------------------------------------------------- accounting
def test_live_health_accounting_and_levels():
    h = LiveHealth(queue_depth=2, stale_after_s=5.0)
    snap = h.snapshot()
    assert snap.level == STALE and snap.message == "waiting for point clouds"
    now = time.monotonic()
    for k in range(5):
        h.on_received(now + 0.1 * k)
    h.on_processed(0.2, degraded=False, keyframes=1)
    h.on_processed(0.4, degraded=True, keyframes=1, degraded_reason="too_few_inliers")
    h.on_dropped()
    h.on_skipped("empty_cloud")
    h.on_skipped("empty_cloud")
    snap = h.snapshot(queue_size=0)
    assert snap.received == snap.processed + snap.dropped + snap.skipped_total == 5
    assert snap.level == WARN and "1 scans dropped" in snap.message and "2 scans skipped" in snap.message
    assert abs(snap.input_rate_hz - 10.0) < 1e-6
    assert abs(snap.latency_mean_ms - 300.0) < 1e-9 and abs(snap.latency_max_ms - 400.0) < 1e-9
    values = snapshot_values(snap)
    assert values["skipped.empty_cloud"] == "2" and values["dropped"] == "1" and values["degraded"] == "1"
    assert values["degraded.too_few_inliers"] == "1"
    # The level says what happened since the previous report: nothing new -> OK again.
    h.on_received()
    h.on_processed(0.1, degraded=False, keyframes=1)
    assert h.snapshot().level == OK
    h.on_error("RuntimeError: boom")
    h.on_skipped("error")
    snap = h.snapshot()
    assert snap.level == ERROR and snapshot_values(snap)["last_error"] == "RuntimeError: boom"


# ---------------------------------------------------------------------------------------------------- parameters
def test_parameters_reach_engine_and_registrar():
    """In-process node: typed parameters end up in the engine's and registrar's configs, extrinsic included."""
    from rclpy.parameter import Parameter

    from rdmnet_core.odometry import parse_extrinsic
    from rdmnet_ros.node import RdmnetNode

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=unique_domain_id())
    xyzrpy = [1.2, 0.0, 1.73, 0.0, 0.02, -0.01]
    try:
        node = RdmnetNode(context=context, parameter_overrides=[
            Parameter("registrar.kind", value="icp"),
            Parameter("odometry.extrinsic_base_lidar", value=xyzrpy),
            Parameter("odometry.keyframe_distance", value=5),  # an int where a float is declared: coerced
            Parameter("icp.max_iterations", value=7),  # the deprecated name of registrar.icp.max_iterations
            Parameter("queue_depth", value=3),
            Parameter("input_topic", value="/velodyne_points"),
        ])
        try:
            np.testing.assert_allclose(node.engine.extrinsic_base_lidar, parse_extrinsic(xyzrpy))
            assert node.engine.config.keyframe_distance == 5.0
            assert isinstance(node.engine.config.keyframe_distance, float)
            assert node.engine.registrar.config.max_iterations == 7
            assert node.config.queue_depth == 3 and node.health.queue_depth == 3
            assert node.cloud_sub.topic_name == "/velodyne_points"
            assert node.tf_broadcaster is None  # tf2_ros is not on PyPI; the node says so and goes on
        finally:
            node.destroy_node()
        # Wrong types are refused naming the parameter (float parameters are declared with dynamic typing, so
        # this is the tree's check, not ROS').
        from rdmnet_core.config_io import ConfigTypeError

        for name, value in (("odometry.voxel_size", "0.3m"), ("odometry.extrinsic_base_lidar", 1.0),
                            ("base_to_lidar", ["0", "0", "0", "0", "0", "0"])):  # deprecated name, checked alike
            with pytest.raises(ConfigTypeError, match=r"odometry\.(voxel_size|extrinsic_base_lidar)"):
                RdmnetNode(context=context, parameter_overrides=[Parameter("registrar.kind", value="icp"),
                                                                 Parameter(name, value=value)])
    finally:
        rclpy.try_shutdown(context=context)


def test_transform_message_and_inversion():
    from rdmnet_core.geometry import exp_se3_vector
    from rdmnet_core.types import OdometryEstimate
    from rdmnet_ros.node import transform_msg

    T = exp_se3_vector(np.array([3.0, -1.0, 0.2, 0.01, -0.02, 0.3]))
    est = OdometryEstimate(stamp_ns=1_500_000_123, pose=T)

    def as_matrix(tf):
        from geometry_msgs.msg import Pose

        p = Pose()
        p.position.x, p.position.y, p.position.z = (tf.transform.translation.x, tf.transform.translation.y,
                                                    tf.transform.translation.z)
        p.orientation = tf.transform.rotation
        return msg_to_pose(p)

    tf = transform_msg(est, "odom", "base_link")
    assert (tf.header.frame_id, tf.child_frame_id, stamp_to_ns(tf.header.stamp)) == ("odom", "base_link",
                                                                                      1_500_000_123)
    np.testing.assert_allclose(as_matrix(tf), T, atol=1e-12)
    inv = transform_msg(est, "odom", "base_link", invert=True)
    assert (inv.header.frame_id, inv.child_frame_id) == ("base_link", "odom")
    np.testing.assert_allclose(as_matrix(inv), inverse(T), atol=1e-12)


# ---------------------------------------------------------------------------------------------------- reset, shutdown
@contextlib.contextmanager
def in_process_node(*overrides):
    """An RdmnetNode in this process (parameter ``overrides``), on a DDS domain and rclpy context of its own with
    a spinning executor, and an Observer on that domain: a namespace (node, obs, executor); a test that destroys
    the node itself sets ``node`` to None."""
    from rdmnet_ros.node import RdmnetNode

    domain = unique_domain_id()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    h = types.SimpleNamespace(node=None, obs=None, executor=None)
    try:
        h.node = RdmnetNode(context=context, parameter_overrides=list(overrides))
        h.executor = SingleThreadedExecutor(context=context)
        h.executor.add_node(h.node)
        threading.Thread(target=h.executor.spin, daemon=True).start()
        h.obs = Observer(domain)
        yield h
    finally:
        if h.obs is not None:
            h.obs.close()
        if h.node is not None:
            if h.executor is not None:
                h.executor.shutdown(timeout_sec=2.0)
            h.node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_reset_answers_during_a_long_registration_and_destroy_waits_for_the_scan(kitti09, shipped_model):
    """In-process node with the shipped network in ``edge_mode: sync``: the second scan (no velocity yet) is
    registered by the network prior-free inside the engine, a call of a second or more on a CPU. The reset service,
    called meanwhile over DDS, answers at once (the reset takes effect before the next scan); destroy_node during
    such a registration waits for that scan, then closes the engine, and every scan still queued is counted."""
    from rclpy.parameter import Parameter

    from rdmnet_core.sources import open_source
    from rdmnet_ros.node import SKIP_SHUTDOWN, WORKER_JOIN_TIMEOUT_S

    scans = list(open_source(kitti09))
    frames = [voxel_downsample(s.points, 0.3) for s in scans[:4]]  # what the engine's 0.3 m voxels keep anyway
    t = [s.stamp_ns for s in scans]
    with in_process_node(Parameter("odometry.edge_mode", value="sync"), Parameter("queue_depth", value=5)) as h:
        node, obs, executor = h.node, h.obs, h.executor
        obs.wait_for(lambda: obs.node.count_subscribers("/points") > 0
                     and obs.node.count_publishers("/rdmnet/odometry") > 0, 30, what="the node")
        assert obs.reset_client.wait_for_service(timeout_sec=10)
        time.sleep(0.5)  # discovery in the other direction
        obs.cloud_pub.publish(_cloud(t[0], frames[0]))
        obs.wait_for(lambda: len(obs.odometry) >= 1, 20, what="the first odometry")
        obs.cloud_pub.publish(_cloud(t[1], frames[1]))
        obs.wait_for(lambda: node.health.received == 2, 10, what="the second scan")
        time.sleep(0.3)  # the worker is past decoding and inside the network's registration
        asked = time.monotonic()
        response = obs.reset_client.call_async(Trigger.Request())
        obs.wait_for(lambda: response.done(), 10, what="the reset response")
        answered = time.monotonic() - asked
        with obs.lock:
            published_by_then = len(obs.odometry)
        obs.wait_for(lambda: len(obs.odometry) >= 2, 30, what="the odometry of the scan being registered")
        finished = time.monotonic() - asked
        assert response.result().success
        assert answered < 1.0, answered
        # Answered while the worker was still registering: that scan's odometry came after the answer.
        assert published_by_then == 1 and finished > answered, (answered, finished)
        assert "next one starts the new one" in response.result().message  # and says when the reset happens
        # The reset took effect before the next scan: the first scan's stamp is accepted again, as the origin.
        obs.cloud_pub.publish(_cloud(t[0], frames[0]))
        obs.wait_for(lambda: len(obs.odometry) >= 3, 20, what="odometry after the reset")
        assert stamp_to_ns(obs.odometry[2].header.stamp) == t[0]
        np.testing.assert_allclose(msg_to_pose(obs.odometry[2].pose.pose), np.eye(4), atol=1e-12)
        # /diagnostics says where the network runs and that it is up (edge_mode process: its process's state).
        obs.wait_for(lambda: obs.diagnostics and obs.diagnostics[-1].get("network.state") == "up", 10,
                     what="network.state in the diagnostics")
        assert obs.latest_diag()["network.mode"] == "sync"

        # Shutdown during the same long registration, with two scans queued behind it.
        for k in (1, 2, 3):
            obs.cloud_pub.publish(_cloud(t[k], frames[k]))
            time.sleep(0.05)
        obs.wait_for(lambda: node.health.received == 6, 10, what="three more scans")
        time.sleep(0.3)
        executor.shutdown(timeout_sec=2.0)
        started = time.monotonic()
        node.destroy_node()  # must not raise
        took = time.monotonic() - started
        destroyed, h.node = node, None
        assert not destroyed._worker.is_alive() and took < WORKER_JOIN_TIMEOUT_S, took
        snap = destroyed.health.snapshot()
        assert snap.errors == 0, snap.last_error
        assert snap.received == snap.processed + snap.dropped + snap.skipped_total == 6, snap
        assert snap.skipped.get(SKIP_SHUTDOWN, 0) >= 1 and snap.processed >= 4, snap


def test_keyframes_follow_late_corrections(kitti00, shipped_model):
    """In-process node, the shipped network in ``edge_mode: async`` (a worker thread: no child process to wait
    for): each keyframe edge, full resolution and network, comes back after the keyframe's pose went out and moves
    it late. rdmnet/keyframes then rewrites the moved tail, so the last array published equals the engine's
    corrected keyframe chain (20 real seq 00 scans, ~35 m, 3-4 keyframes), without rebuilding it per keyframe."""
    from rclpy.parameter import Parameter

    from rdmnet_core.sources.kitti import KittiSource

    scans = list(KittiSource(kitti00(0, 20)))
    frames = [voxel_downsample(s.points, 0.3) for s in scans]
    with in_process_node(Parameter("odometry.edge_mode", value="async"),
                         Parameter("odometry.deskew.enabled", value=False)) as h:
        node, obs = h.node, h.obs
        obs.wait_for(lambda: obs.node.count_subscribers("/points") > 0
                     and obs.node.count_publishers("/rdmnet/keyframes") > 0, 30, what="the node")
        time.sleep(0.5)  # discovery in the other direction
        for k, (scan, pts) in enumerate(zip(scans, frames)):
            obs.cloud_pub.publish(_cloud(scan.stamp_ns, pts))
            obs.wait_for(lambda: len(obs.odometry) > k, 60, what=f"the odometry of scan {k}")
            time.sleep(0.3)  # about the sensor's pace: edges finish (and are folded in) while the stream goes on
        with node._engine_lock:
            chain, edges = node.engine.keyframe_poses(), node.engine.stats["edges"]
        assert edges["corrections_applied"] >= 2 and edges["full_resolution"] >= 2, edges
        obs.wait_for(lambda: obs.keyframes and len(obs.keyframes[-1].poses) == len(chain), 10,
                     what="the keyframes")
        published = np.stack([msg_to_pose(p) for p in obs.keyframes[-1].poses])
        np.testing.assert_allclose(published, chain, atol=1e-9)

"""``rdmnet play`` / ``rdmnet_play``: bags into the ROS graph over real DDS, checked message by message against the
scans the bag was written from (real KITTI frames); topic selection errors; lockstep and bag clock."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import require_module

rclpy = require_module("rclpy")  # the '.[ros]' install provides it: missing in CI fails

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from rdmnet_ros import play  # noqa: E402
from rdmnet_ros.conversions import pointcloud2_to_scan, stamp_to_ns  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _domain_id(salt: int) -> int:
    return 1 + (os.getpid() * 11 + salt * 17 + 5) % 100


def _env(domain: int):
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    return env


@pytest.fixture(scope="module")
def kitti_scans(kitti09):
    from rdmnet_core.sources import open_source

    return list(open_source(kitti09))


def _write_bag(path: Path, scans, storage: str) -> Path:
    from rdmnet_core.sinks.bag_writer import write_pointcloud_bag

    return write_pointcloud_bag(path, scans, "/velodyne_points", storage)


class _Listener:
    """Subscribes like the node does (sensor-data QoS, best effort) and records /clock."""

    def __init__(self, domain: int, topic: str) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("rdmnet_test_listener", context=self.context)
        self.lock = threading.Lock()
        self.clouds = []  # (monotonic arrival, msg, latest clock ns at arrival)
        self.clock_ns = []
        self.node.create_subscription(PointCloud2, topic, self._on_cloud, qos_profile_sensor_data)
        self.node.create_subscription(Clock, "/clock", self._on_clock, 100)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_cloud(self, msg) -> None:
        with self.lock:
            self.clouds.append((time.monotonic(), msg, self.clock_ns[-1] if self.clock_ns else None))

    def _on_clock(self, msg) -> None:
        with self.lock:
            self.clock_ns.append(stamp_to_ns(msg.clock))

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.mark.parametrize("storage,salt", [("mcap", 1), ("ros1", 2)])
def test_play_publishes_recorded_clouds_and_clock(tmp_path, kitti_scans, storage, salt):
    bag = _write_bag(tmp_path / ("bag.bag" if storage == "ros1" else "bag"), kitti_scans, storage)
    domain = _domain_id(salt)
    listener = _Listener(domain, "/points")
    rate = 0.5
    try:
        # The console-script entry point (rdmnet_play), remapping the recorded topic onto the node's default.
        cmd = [sys.executable, "-m", "rdmnet_ros.play", str(bag), "--rate", str(rate), "--publish-topic", "/points",
               "--no-progress"]
        done = subprocess.run(cmd, env=_env(domain), cwd=str(REPO), capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        deadline = time.monotonic() + 5
        while len(listener.clouds) < len(kitti_scans) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        listener.close()
    assert len(listener.clouds) == len(kitti_scans), done.stderr
    for (_, msg, _), scan in zip(listener.clouds, kitti_scans):
        got = pointcloud2_to_scan(msg)
        assert got.stamp_ns == scan.stamp_ns and got.frame_id == scan.frame_id
        np.testing.assert_array_equal(got.points, scan.points)  # bit-exact: the cloud is never re-encoded
        np.testing.assert_array_equal(got.intensity, scan.intensity)
    # Pacing: recorded spacing divided by the rate (0.415 s of recording at rate 0.5 -> 0.83 s).
    expected = (kitti_scans[-1].stamp_ns - kitti_scans[0].stamp_ns) * 1e-9 / rate
    span = listener.clouds[-1][0] - listener.clouds[0][0]
    assert 0.8 * expected < span < expected + 1.0, (span, expected)
    # /clock: monotonic bag time from the first to (at least) the last stamp; each cloud arrives at its bag time.
    clock = np.array(listener.clock_ns)
    assert len(clock) > 10 and np.all(np.diff(clock) >= 0)
    assert kitti_scans[0].stamp_ns <= clock[0] < kitti_scans[0].stamp_ns + 30_000_000
    assert clock[-1] == kitti_scans[-1].stamp_ns  # playback ends at the last message's time
    # (Topics are not ordered against each other, so the first cloud may overtake the first /clock message.)
    for (_, msg, clock_at), scan in zip(listener.clouds[1:], kitti_scans[1:]):
        assert clock_at is not None and abs(clock_at - scan.stamp_ns) < 30_000_000  # within 30 ms of bag time


def test_topic_selection_and_bad_paths(tmp_path, kitti_scans):
    from rdmnet_core.sinks.bag_writer import OdometryBagWriter

    bag = tmp_path / "two_lidars"
    with OdometryBagWriter(bag) as writer:
        for scan in kitti_scans[:2]:
            writer.write_pointcloud("/front/points", scan)
            writer.write_pointcloud("/rear/points", scan)
        writer.write_ground_truth("/ground_truth", kitti_scans[0].stamp_ns, np.eye(4), "world", "velodyne")
    with pytest.raises(play.PlayError, match="several PointCloud2 topics"):
        play.choose_topic(bag, None)
    assert play.choose_topic(bag, "/rear/points") == "/rear/points"
    with pytest.raises(play.PlayError, match="not sensor_msgs/msg/PointCloud2"):
        play.choose_topic(bag, "/ground_truth")
    with pytest.raises(play.PlayError, match="no topic '/missing'"):
        play.choose_topic(bag, "/missing")
    with pytest.raises(play.PlayError, match="bag not found"):
        play.choose_topic(tmp_path / "nope", None)
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a bag at all")
    with pytest.raises(play.PlayError, match="cannot read bag"):
        play.choose_topic(garbage, None)
    assert play.count_messages(bag, "/front/points") == 2
    # The CLI reports the error in one line and exits 1 (before touching ROS).
    done = subprocess.run([sys.executable, "-m", "rdmnet_core.cli", "play", str(bag)], env=_env(_domain_id(3)),
                          cwd=str(REPO), capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and "choose one with --topic" in done.stderr


def test_lockstep_waits_for_answers_with_bag_time_stopped(tmp_path, kitti_scans):
    bag = _write_bag(tmp_path / "bag", kitti_scans[:3], "mcap")
    domain = _domain_id(4)
    listener = _Listener(domain, "/velodyne_points")
    try:
        t0 = time.monotonic()
        # Nobody answers on /no_node/odometry: each scan waits the full step timeout.
        cmd = [sys.executable, "-m", "rdmnet_core.cli", "play", str(bag), "--step-on", "/no_node/odometry",
               "--step-timeout", "0.5", "--wait-subscribers", "3", "--rate", "1000", "--no-progress"]
        done = subprocess.run(cmd, env=_env(domain), cwd=str(REPO), capture_output=True, text=True, timeout=60)
        wall = time.monotonic() - t0
    finally:
        listener.close()
    assert done.returncode == 0, done.stderr
    assert "3 lockstep timeouts" in done.stderr
    assert wall > 1.5  # 3 x 0.5 s of waiting, although rate 1000 would play the bag in under a millisecond
    assert len(listener.clouds) == 3
    # Bag time stood still while waiting: /clock never ran past the scan it waited on.
    clock = np.array(listener.clock_ns)
    assert clock.max() <= kitti_scans[2].stamp_ns + 1_000_000 and np.all(np.diff(clock) >= 0)


def test_bag_clock_pause_and_rate():
    clock = play.BagClock(start_ns=1_000_000_000, rate=2.0)
    time.sleep(0.1)
    t1 = clock.now_ns()
    assert 1_150_000_000 < t1 < 1_400_000_000  # ~0.1 s wall at rate 2 -> ~0.2 s of bag time
    clock.pause()
    held = clock.now_ns()
    time.sleep(0.1)
    assert clock.now_ns() == held
    clock.resume()
    time.sleep(0.05)
    assert clock.now_ns() - held < 200_000_000  # the pause did not count
    assert clock.wall_until(held + 2_000_000_000) < 1.0
    with pytest.raises(play.PlayError):
        play.Player(None, "/points", rate=0.0)


def test_ctrl_c_stops_playback_cleanly(tmp_path, kitti_scans):
    import signal

    bag = _write_bag(tmp_path / "bag", kitti_scans[:2], "mcap")
    # Rate 0.01: the second scan would come 10 s after the first; SIGINT once playing ends playback at once.
    cmd = [sys.executable, "-m", "rdmnet_core.cli", "play", str(bag), "--rate", "0.01", "--wait-subscribers", "0",
           "--no-progress"]
    proc = subprocess.Popen(cmd, env=_env(_domain_id(5)), cwd=str(REPO), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    lines = []
    playing = threading.Event()

    def read():
        for line in proc.stderr:
            lines.append(line)
            if "playing" in line:
                playing.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert playing.wait(30), "".join(lines)
        time.sleep(0.5)
        assert proc.poll() is None
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        assert time.monotonic() - t0 < 5
        reader.join(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = "".join(lines)
    assert proc.returncode == 0, err
    assert "interrupted: playback stopped" in err and "Traceback" not in err

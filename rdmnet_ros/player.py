"""Playback for ``rdmnet play``: publishes raw PointCloud2 messages (and /clock) at bag pace, and tunes Fast DDS.

Pacing follows the bag's receive (log) times, scaled by ``--rate``; /clock carries the same bag time, so a node
running with ``use_sim_time:=true`` sees the recorded time line. ``--step-on TOPIC`` makes playback lockstep:
after each cloud the player waits until one more nav_msgs/Odometry arrives on TOPIC (or ``--step-timeout``
passes), and bag time stands still meanwhile. This gives a drop-free run on any CPU (tests, evaluations).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from .bag_reader import PlayError

LOG = logging.getLogger("rdmnet.play")  # the player's logger: one name for every part of ``rdmnet play``
CLOCK_LEAD_S = 0.2  # /clock is published this long before the first message


# ----------------------------------------------------------------------------------------------- playback
class BagClock:
    """Maps wall time to bag time: ``bag = start + rate * (wall - wall0 - paused)``.

    Pausing (while waiting in lockstep mode) stops bag time, so /clock never jumps and stays monotonic.
    """

    def __init__(self, start_ns: int, rate: float) -> None:
        self.start_ns = int(start_ns)
        self.rate = float(rate)
        self._wall0 = time.monotonic()
        self._paused_total = 0.0
        self._paused_at: Optional[float] = None
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            wall = self._paused_at if self._paused_at is not None else time.monotonic()
            return self.start_ns + int((wall - self._wall0 - self._paused_total) * self.rate * 1e9)

    def wall_until(self, bag_ns: int) -> float:
        """Seconds of wall time until bag time reaches ``bag_ns`` (<= 0: due)."""
        return (bag_ns - self.now_ns()) / (self.rate * 1e9)

    def pause(self) -> None:
        with self._lock:
            if self._paused_at is None:
                self._paused_at = time.monotonic()

    def resume(self) -> None:
        with self._lock:
            if self._paused_at is not None:
                self._paused_total += time.monotonic() - self._paused_at
                self._paused_at = None


@dataclass
class PlayStats:
    published: int = 0
    step_timeouts: int = 0  # lockstep waits that ended without an answer (the node skipped or dropped the scan)
    wall_s: float = 0.0


class Player:
    """Publishes raw PointCloud2 messages on ``node`` at bag pace; the node must be spun by another thread."""

    def __init__(
        self,
        node,
        topic: str,
        *,
        rate: float = 1.0,
        publish_clock: bool = True,
        clock_hz: float = 50.0,
        step_on: Optional[str] = None,
        step_timeout: float = 10.0,
    ) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import PointCloud2

        if rate <= 0:
            raise PlayError(f"--rate must be > 0, got {rate}")
        self.node = node
        self.rate = rate
        self.clock_period = 1.0 / clock_hz if publish_clock and clock_hz > 0 else None
        self.step_timeout = step_timeout
        # Reliable publisher: matches reliable and best-effort (sensor-data) subscribers alike.
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        self.cloud_pub = node.create_publisher(PointCloud2, topic, qos)
        self.clock_pub = node.create_publisher(Clock, "/clock", 10) if self.clock_period else None
        self._answers = 0
        self._last_clock_ns = -(2**63)
        self._answer_cv = threading.Condition()
        self.stepping = bool(step_on)
        self.step_on = step_on
        if step_on:
            from nav_msgs.msg import Odometry

            node.create_subscription(Odometry, step_on, self._on_answer, 50)

    def _on_answer(self, _msg) -> None:
        with self._answer_cv:
            self._answers += 1
            self._answer_cv.notify_all()

    def wait_for_subscribers(self, timeout: float) -> bool:
        """DDS discovery takes a moment: wait until someone subscribes to the cloud topic (or ``timeout``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._ready():
                return True
            time.sleep(0.05)
        return self._ready()

    def _ready(self) -> bool:
        # In lockstep mode the answer topic must be matched too, or the first answer is lost to discovery.
        if self.stepping and self.node.count_publishers(self.step_on) == 0:
            return False
        return self.cloud_pub.get_subscription_count() > 0

    def _publish_clock(self, stamp_ns: int) -> None:
        if self.clock_pub is None:
            return
        from rosgraph_msgs.msg import Clock

        # Never backwards, also when a bag's log times are not sorted: nodes treat a jump back as a restart.
        stamp_ns = max(int(stamp_ns), self._last_clock_ns)
        self._last_clock_ns = stamp_ns
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    def _sleep_until(self, clock: BagClock, bag_ns: int, stop: threading.Event) -> None:
        """Sleep until bag time ``bag_ns``, publishing /clock along the way."""
        while not stop.is_set():
            remaining = clock.wall_until(bag_ns)
            if remaining <= 0:
                return
            step = min(remaining, self.clock_period or remaining, 0.1)
            stop.wait(step)
            if self.clock_period:
                self._publish_clock(min(clock.now_ns(), bag_ns))

    def play(self, messages, *, total: Optional[int] = None, stop: Optional[threading.Event] = None,
             progress: bool = True) -> PlayStats:
        from tqdm import tqdm

        stop = stop or threading.Event()
        stats = PlayStats()
        t0 = time.monotonic()
        clock: Optional[BagClock] = None
        bar = tqdm(total=total, unit="scan", desc="play", disable=not progress)
        try:
            for raw in messages:
                if stop.is_set():
                    break
                if clock is None:
                    if self.clock_period:
                        # /clock first: nodes on sim time (e.g. one resetting on a jump back) see the new time
                        # before the first message, which travels on another topic and may otherwise overtake it.
                        self._publish_clock(raw.log_ns)
                        stop.wait(CLOCK_LEAD_S)
                    clock = BagClock(raw.log_ns, self.rate)
                self._sleep_until(clock, raw.log_ns, stop)
                self._publish_clock(raw.log_ns)
                with self._answer_cv:
                    answers_before = self._answers
                self.cloud_pub.publish(raw.data)
                stats.published += 1
                bar.update(1)
                if self.stepping:
                    clock.pause()
                    with self._answer_cv:
                        got = self._answer_cv.wait_for(
                            lambda: self._answers > answers_before or stop.is_set(), timeout=self.step_timeout
                        )
                    if not got:
                        stats.step_timeouts += 1
                        LOG.warning("no odometry within %.1f s after scan %d", self.step_timeout, stats.published)
                    clock.resume()
        finally:
            bar.close()
        stats.wall_s = time.monotonic() - t0
        return stats


# ----------------------------------------------------------------------------------------------- DDS tuning
# A LiDAR cloud is megabytes. Fast DDS (the default RMW) delivers such samples best-effort (the sensor-data QoS
# the node subscribes with) through its shared-memory transport only when the *writer's* segment holds a whole
# sample; with the default 512 KiB segment they are fragmented over UDP and most are lost on a loaded machine
# (measured here: 2 to 3 of 10 2.5 MB clouds arrived). The player is the writer, so it tunes its own process.
FASTDDS_LARGE_DATA_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rdmnet_shm_large</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <port_queue_capacity>64</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>rdmnet_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="rdmnet_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rdmnet_shm_large</transport_id>
        <transport_id>rdmnet_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def tune_dds_for_large_samples(workdir: Optional[Path] = None) -> Optional[Path]:
    """Point Fast DDS of this process at :data:`FASTDDS_LARGE_DATA_PROFILE` (64 MiB shared-memory segment).

    Does nothing (returns None) when the user configured Fast DDS already or runs another RMW. Must run before
    ``rclpy.init``. Returns the profile path.
    """
    import os
    import tempfile

    rmw = os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if not rmw.startswith("rmw_fastrtps") or os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") \
            or os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE"):
        return None
    folder = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="rdmnet_play_"))
    path = folder / "fastdds_large_data.xml"
    path.write_text(FASTDDS_LARGE_DATA_PROFILE, encoding="utf-8")
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(path)
    return path


"""``rdmnet play``: publish a bag's PointCloud2 messages (and /clock) into the ROS graph.

``ros2 bag play`` is not part of a pip install of ROS, so this player lets anyone drive the live node from a
recording. Messages are published as ROS 2 CDR bytes re-serialized from the recorded message (ROS 1 bags included), so
every field, stamp and frame id reaches the node exactly as recorded; the point data is never re-encoded.

Pacing follows the bag's receive (log) times, scaled by ``--rate``; /clock carries the same bag time, so a node
running with ``use_sim_time:=true`` sees the recorded time line. ``--step-on TOPIC`` makes playback lockstep:
after each cloud the player waits until one more nav_msgs/Odometry arrives on TOPIC (or ``--step-timeout``
passes), and bag time stands still meanwhile. This gives a drop-free run on any CPU (tests, evaluations).
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Tuple

LOG = logging.getLogger("rdmnet.play")
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
CLOCK_LEAD_S = 0.2  # /clock is published this long before the first message


class PlayError(RuntimeError):
    """The bag cannot be played as asked (missing, unreadable, no or ambiguous PointCloud2 topic)."""


@dataclass
class RawMessage:
    topic: str
    log_ns: int  # receive time recorded in the bag
    data: bytes  # CDR serialization, ready for Publisher.publish(bytes)


# ----------------------------------------------------------------------------------------------- bag access
# Bags are opened with rdmnet_core's reader (rosbag2 sqlite3/mcap folders, bare .db3/.mcap, ROS 1 .bag, and
# recovery of recordings cut off mid-write), then re-serialized as ROS 2 CDR for the publisher.
def list_topics(path: Path) -> List[Tuple[str, str]]:
    """(topic, message type) pairs of a bag."""
    from rdmnet_core.sources.recordings import open_recording

    with open_recording(path) as rec:
        return sorted((t.name, t.msgtype) for t in rec.topics.values())


def iter_raw_messages(path: Path, topic: str, errors: Optional[List[str]] = None) -> Iterator[RawMessage]:
    """Stream the messages of ``topic`` in storage order as ROS 2 CDR bytes; memory stays bounded.

    A recording that ends early (truncated file) ends the stream after the last readable message; the reason is
    appended to ``errors`` and logged.
    """
    from rosbags.typesys import Stores, get_typestore

    from rdmnet_core.sources.recordings import RecordingReadError, open_recording

    store = get_typestore(Stores.ROS2_JAZZY)
    with open_recording(path) as rec:
        msgtype = rec.topics[topic].msgtype
        try:
            for name, log_ns, raw in rec.messages([topic]):
                msg = rec.deserialize(raw, msgtype)
                yield RawMessage(name, int(log_ns), bytes(store.serialize_cdr(msg, POINTCLOUD2)))
        except RecordingReadError as err:
            LOG.warning("%s", err)
            if errors is not None:
                errors.append(str(err))


def count_messages(path: Path, topic: str) -> Optional[int]:
    """Number of messages on ``topic`` when the bag's index says so (for the progress bar)."""
    from rdmnet_core.sources.recordings import open_recording

    with open_recording(path) as rec:
        info = rec.topics.get(topic)
        return None if info is None else info.count


def choose_topic(path: Path, topic: Optional[str]) -> str:
    """``topic`` if the bag has it as PointCloud2, else the bag's only PointCloud2 topic."""
    if not Path(path).exists():
        raise PlayError(f"bag not found: {path}")
    try:
        topics = list_topics(Path(path))
    except Exception as err:  # BagOpenError and friends: one typed error for the CLI
        raise PlayError(f"cannot read bag: {err}") from err
    clouds = [t for t, typ in topics if typ == POINTCLOUD2]
    if topic is not None:
        types = dict(topics)
        if topic not in types:
            raise PlayError(f"{path}: no topic {topic!r}; topics: {[t for t, _ in topics]}")
        if types[topic] != POINTCLOUD2:
            raise PlayError(f"{path}: topic {topic!r} is {types[topic]}, not {POINTCLOUD2}")
        return topic
    if len(clouds) != 1:
        raise PlayError(
            f"{path}: {'no' if not clouds else 'several'} PointCloud2 topics {clouds}; choose one with --topic"
        )
    return clouds[0]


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


# ----------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="rosbag2 folder (sqlite3 or mcap), .mcap file or ROS 1 .bag")
    parser.add_argument("--topic", default=None,
                        help="PointCloud2 topic to play (default: the bag's only PointCloud2 topic)")
    parser.add_argument("--publish-topic", default=None,
                        help="publish the clouds under this topic instead of the recorded one (e.g. /points)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0 = recorded)")
    parser.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    parser.add_argument("--clock-hz", type=float, default=50.0, help="/clock publication rate (default 50 Hz)")
    parser.add_argument("--wait-subscribers", type=float, default=5.0, metavar="SEC",
                        help="wait up to SEC seconds for a subscriber before the first message (default 5)")
    parser.add_argument("--step-on", default=None, metavar="TOPIC",
                        help="lockstep: after each cloud wait for one nav_msgs/Odometry on TOPIC "
                             "(e.g. /rdmnet/odometry); bag time stands still while waiting")
    parser.add_argument("--step-timeout", type=float, default=10.0, metavar="SEC",
                        help="longest wait per scan in --step-on mode (default 10 s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-dds-tuning", action="store_true",
                        help="keep Fast DDS defaults (by default the player enlarges its shared-memory segment so "
                             "that multi-megabyte clouds reach best-effort subscribers)")


def main(args: argparse.Namespace) -> int:
    try:
        import rclpy  # noqa: F401
    except ImportError as err:
        print(f"rdmnet play needs rclpy (pip install 'rdmnet_ros[ros]' or source a ROS 2 install): {err}",
              file=sys.stderr)
        return 2
    try:
        topic = choose_topic(args.bag, args.topic)
    except PlayError as err:
        print(f"rdmnet play: {err}", file=sys.stderr)
        return 1
    total = count_messages(args.bag, topic)
    profile = None if args.no_dds_tuning else tune_dds_for_large_samples()
    if profile is not None:
        LOG.info("Fast DDS large-sample profile: %s", profile)
    # Ctrl-C / SIGTERM end playback here, in the main thread (KeyboardInterrupt), not inside rclpy: the player then
    # stops publishing before the context goes away, and the ROS objects are torn down in order.
    import signal

    def _interrupt(_signum, _frame):
        raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _session(args, topic, total)
    except KeyboardInterrupt:
        LOG.info("interrupted: playback stopped")
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if profile is not None:
            import shutil

            shutil.rmtree(profile.parent, ignore_errors=True)


def _session(args: argparse.Namespace, topic: str, total: Optional[int]) -> int:
    """One playback: ROS context, node, spinner thread and player, torn down in reverse order whatever happens."""
    import signal

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.Context()
    node = executor = spinner = None
    try:
        rclpy.init(args=getattr(args, "ros_args", None), context=context,
                   signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("rdmnet_play", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        player = Player(
            node, args.publish_topic or topic, rate=args.rate, publish_clock=not args.no_clock,
            clock_hz=args.clock_hz, step_on=args.step_on, step_timeout=args.step_timeout,
        )
        spinner = threading.Thread(target=executor.spin, name="rdmnet_play_spin", daemon=True)
        spinner.start()
        if not player.wait_for_subscribers(args.wait_subscribers):
            LOG.warning("no subscriber on %s after %.1f s; playing anyway", player.cloud_pub.topic_name,
                        args.wait_subscribers)
        LOG.info("playing %s: %s messages on %s at rate %.3g%s", args.bag, total if total is not None else "?",
                 player.cloud_pub.topic_name, args.rate, f", lockstep on {args.step_on}" if args.step_on else "")
        read_errors: List[str] = []
        stats = player.play(iter_raw_messages(args.bag, topic, read_errors), total=total,
                            progress=not args.no_progress)
        LOG.info("published %d clouds in %.2f s (%d lockstep timeouts)", stats.published, stats.wall_s,
                 stats.step_timeouts)
        # Give DDS a moment to deliver the last (large) message before the publisher disappears.
        time.sleep(0.5)
        if read_errors:
            print(f"rdmnet play: recording ended early after {stats.published} messages: {read_errors[0]}",
                  file=sys.stderr)
            return 1
        return 0
    except PlayError as err:
        print(f"rdmnet play: {err}", file=sys.stderr)
        return 1
    finally:
        # A second Ctrl-C must not cut the teardown short; it is bounded by the timeouts below.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        # Stop spinning before the node goes away: a thread still inside rcl at exit aborts the process.
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if spinner is not None and spinner.is_alive():
            spinner.join(timeout=2.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def cli_main(argv: Optional[Sequence[str]] = None) -> int:
    """The ``rdmnet_play`` console script (also ``ros2 run rdmnet_ros rdmnet_play``); accepts ``--ros-args``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args: List[str] = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    parser = argparse.ArgumentParser(prog="rdmnet_play", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    args.ros_args = ["rdmnet_play", *ros_args] if ros_args else None
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] %(name)s: %(message)s")
    return main(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli_main())

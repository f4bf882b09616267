"""``rdmnet play``: publish a bag's PointCloud2 messages (and /clock) into the ROS graph.

``ros2 bag play`` is not part of a pip install of ROS, so this player lets anyone drive the live node from a
recording. This module is the command line and one playback session; the bag reading (messages re-serialized as
ROS 2 CDR, never re-encoded) is :mod:`rdmnet_ros.bag_reader`, the pacing (bag-time /clock, ``--rate``, ``--step-on``
lockstep) and the Fast DDS tuning are :mod:`rdmnet_ros.player`.
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path
from typing import List, Optional, Sequence

# Re-exported: ``rdmnet_ros.play.<name>`` stays the public path (tests, tools) of everything that moved.
from .bag_reader import (POINTCLOUD2, PlayError, RawMessage, choose_topic, count_messages,  # noqa: F401
                         iter_raw_messages, list_topics)
from .player import (CLOCK_LEAD_S, FASTDDS_LARGE_DATA_PROFILE, BagClock, Player, PlayStats,  # noqa: F401
                     tune_dds_for_large_samples)

LOG = logging.getLogger("rdmnet.play")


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

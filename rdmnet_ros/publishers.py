"""Outputs of ``rdmnet_node``: rdmnet/odometry, rdmnet/pose, rdmnet/path, rdmnet/keyframes, TF and /diagnostics.

Every output is stamped with its scan's stamp (the node works unchanged with ``use_sim_time``); the path and the
diagnostics go out on steady-clock timers, the per-scan messages from the worker thread. The methods are a mixin of
:class:`rdmnet_ros.node.RdmnetNode`, which creates the publishers and the state they read.
"""
from __future__ import annotations

from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Path

from rdmnet_core.geometry import inverse
from rdmnet_core.types import OdometryEstimate

from . import conversions
from .diagnostics import add_network_status, diagnostic_array


class OutputsMixin:
    """The publishing half of :class:`rdmnet_ros.node.RdmnetNode` (TF broadcaster, odometry, path, keyframes,
    diagnostics)."""


    def _make_tf_broadcaster(self):
        try:
            from tf2_ros import TransformBroadcaster
        except ImportError:
            self.get_logger().warning(
                "tf2_ros is not importable (not on PyPI): the odom -> base_link transform is NOT broadcast on /tf; "
                "use rdmnet/odometry, or run on a full ROS install for TF"
            )
            return None
        return TransformBroadcaster(self)

    def _publish_path(self) -> None:
        with self._path_lock:
            if not self._path_dirty:
                return
            self._path_dirty = False
            poses = list(self._path)
        path = Path()
        path.header.frame_id = self.config.odom_frame
        if poses:
            path.header.stamp = poses[-1].header.stamp  # the newest scan's stamp, like every other output
        path.poses = poses
        self.path_pub.publish(path)

    def _publish_diagnostics(self) -> None:
        with self._queue_cv:
            queued = len(self._queue)
        snap = self.health.snapshot(queue_size=queued)
        snap.extra["registrar"] = self._registrar_kind
        # The worker's last snapshot of the engine counters: this timer callback never waits for the engine lock
        # (a scan's registration holds it), so the executor is never blocked behind the network.
        stats, deskew = self._engine_snapshot
        # Which path produced the poses, the keyframe-edge arbitration and the recoveries (engine v2).
        for group in ("pose_sources", "edges", "recoveries", "stamp_jumps"):
            for key, count in sorted(stats.get(group, {}).items()):
                snap.extra[f"{group}.{key}"] = str(count)
        snap.extra["keyframe_jobs_pending"] = str(stats.get("pending_jobs", 0))
        add_network_status(snap, stats.get("network", {}))  # network.state etc.; WARN while its process is down
        snap.extra.update(deskew)
        self.diag_pub.publish(
            diagnostic_array(snap, self.get_clock().now().to_msg(), f"{self.get_name()}: odometry",
                             self.config.input_topic)
        )

    def _publish(self, est: OdometryEstimate) -> None:
        cfg = self.config
        odom = conversions.odometry_to_msg(est, cfg.odom_frame, cfg.base_frame)
        pose = conversions.pose_stamped_msg(est.stamp_ns, est.pose, cfg.odom_frame)
        self.odom_pub.publish(odom)
        self.pose_pub.publish(pose)
        with self._path_lock:
            self._path.append(pose)
            self._path_dirty = True
        if est.is_keyframe:  # this scan became a keyframe: its pose is the newest keyframe pose
            self._keyframe_msgs.append(pose.pose)
        moved = self.engine.take_moved_keyframes()
        if moved:
            # A late edge (the network's, or the full-resolution one that came with its job) or a healed gap moved
            # the newest keyframes (odom itself steps once by that correction): that tail is rewritten from the
            # engine's, the whole chain only when more moved than is kept here.
            n = min(moved, len(self._keyframe_msgs))
            if n == len(self._keyframe_msgs):
                self._keyframe_msgs.clear()
                poses = self.engine.keyframe_poses()
            else:
                poses = self.engine.keyframe_poses(last=n)
                for _ in range(n):
                    self._keyframe_msgs.pop()
            self._keyframe_msgs.extend(conversions.pose_stamped_msg(est.stamp_ns, p, cfg.odom_frame).pose
                                       for p in poses)
        if est.is_keyframe or moved:
            self._publish_keyframes(pose.header.stamp)
        if self.tf_broadcaster is not None:
            self.tf_broadcaster.sendTransform(transform_msg(est, cfg.odom_frame, cfg.base_frame, cfg.invert_tf))

    def _publish_keyframes(self, stamp) -> None:
        arr = PoseArray()
        arr.header.stamp = stamp
        arr.header.frame_id = self.config.odom_frame
        arr.poses = list(self._keyframe_msgs)
        self.keyframes_pub.publish(arr)


def transform_msg(est: OdometryEstimate, odom_frame: str, base_frame: str, invert: bool = False):
    """geometry_msgs/TransformStamped of the estimate: odom -> base, or base -> odom (inverse pose) if ``invert``."""
    from geometry_msgs.msg import TransformStamped

    parent, child, T = odom_frame, base_frame, est.pose
    if invert:
        parent, child, T = base_frame, odom_frame, inverse(est.pose)
    p = conversions.pose_to_msg(T)
    tf = TransformStamped()
    tf.header = conversions.make_header(est.stamp_ns, parent)
    tf.child_frame_id = child
    tf.transform.translation.x = p.position.x
    tf.transform.translation.y = p.position.y
    tf.transform.translation.z = p.position.z
    tf.transform.rotation = p.orientation
    return tf

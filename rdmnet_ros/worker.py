"""Scan intake and worker thread of ``rdmnet_node``: subscription -> bounded queue -> worker (decode, engine).

Inference runs on the worker thread, never on the executor: the subscription callback only appends the message
to a queue of ``queue_depth`` entries. When the queue is full the oldest entry is dropped (newest first, so the
node keeps up with the sensor instead of lagging behind it); every drop and every skipped scan (bad cloud, engine
skip with its reason, processing error) is counted and reported on /diagnostics. A reset request or a jump back
of /clock is carried out by the worker between two scans. The methods are a mixin of
:class:`rdmnet_ros.node.RdmnetNode`, which creates the queue, the engine and the state they use.
"""
from __future__ import annotations

import time

from sensor_msgs.msg import PointCloud2

from rdmnet_core.odometry import SKIP_NON_FINITE
from rdmnet_core.pointcloud2 import PointCloud2Error
from rdmnet_core.types import EstimateStatus

from . import conversions

SKIP_RESET = "reset"  # scans queued when a reset was requested (they belong to the trajectory being discarded)


class ScanWorkerMixin:
    """The intake (executor side, never blocks) and worker half of :class:`rdmnet_ros.node.RdmnetNode`."""


    # -- executor side: never blocks -------------------------------------------------------------------------
    def _on_cloud(self, msg: PointCloud2) -> None:
        if self._stop.is_set():  # shutting down: the intake is closed (destroy_node)
            return
        now = time.monotonic()
        self.health.on_received(now)
        with self._queue_cv:
            if len(self._queue) >= self.config.queue_depth:
                self._queue.popleft()
                self.health.on_dropped()
            self._queue.append((msg, now))
            self._queue_cv.notify()

    def _on_reset(self, _request, response):
        # Answers at once: the worker may be inside a registration (a network call of a second or more) and holds
        # the engine until it is done. As for a /clock jump, the worker resets before its next scan; the queued
        # scans belong to the discarded trajectory and are dropped now (counted).
        with self._queue_cv:
            pending = len(self._queue)
            self._queue.clear()
            self._reset_pending.set()
            self._queue_cv.notify()  # an idle worker resets now, not at the next cloud
        for _ in range(pending):
            self.health.on_skipped(SKIP_RESET)
        self.get_logger().info(f"odometry reset requested ({pending} queued scans discarded)")
        response.success = True
        response.message = (f"odometry reset: {pending} queued scans discarded; a scan being registered finishes "
                            "on the old trajectory, the next one starts the new one at the origin")
        return response

    def _on_time_jump(self, jump) -> None:
        # Runs inside the /clock callback and must not block: the worker performs the reset before its next scan.
        self.get_logger().info(f"time jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s: resetting odometry")
        with self._queue_cv:
            self._reset_pending.set()
            self._queue_cv.notify()

    def _reset_engine(self) -> None:
        """On the worker thread, between scans (a reset request or a /clock jump sets ``_reset_pending``)."""
        with self._engine_lock:
            self.engine.reset()
            self._engine_snapshot = (self.engine.stats, self.engine.deskew_stats.diagnostic_values())
            self._keyframe_msgs.clear()
            self._publish_keyframes(self.get_clock().now().to_msg())
        with self._path_lock:
            self._path.clear()
            self._path_dirty = True

    # -- worker side ----------------------------------------------------------------------------------------
    def _work(self) -> None:
        while not self._stop.is_set():
            with self._queue_cv:
                while not self._queue and not self._stop.is_set() and not self._reset_pending.is_set():
                    self._queue_cv.wait(timeout=0.5)
                if self._stop.is_set():
                    return
                item = self._queue.popleft() if self._queue else None
            if self._reset_pending.is_set():
                self._reset_pending.clear()
                try:
                    self._reset_engine()
                except Exception as err:  # noqa: BLE001 - the worker thread must survive
                    self.health.on_error(f"reset: {type(err).__name__}: {err}")
            if item is None:
                continue
            msg, received_at = item
            try:
                self._process(msg, received_at)
            except Exception as err:  # noqa: BLE001 - last line of defence: the worker thread must survive
                self.health.on_error(f"{type(err).__name__}: {err}")
                self._skip("error", f"{type(err).__name__}: {err}", error=True)

    def _scan_waiting(self) -> bool:
        with self._queue_cv:
            return bool(self._queue)

    def _process(self, msg: PointCloud2, received_at: float) -> None:
        log = self.get_logger()
        try:
            scan, stats = conversions.pointcloud2_to_scan_stats(msg)
        except PointCloud2Error as err:
            self._skip(_decode_reason(err), str(err))
            return
        if not self._seen_cloud and len(scan):
            self._seen_cloud = True
            t = self.extrinsic[:3, 3]
            self.get_logger().info(
                f"first cloud: frame {scan.frame_id!r}, {stats.num_raw} points ({stats.num_nonfinite} non-finite), "
                f"fields intensity={stats.intensity_field} time={stats.time_field}; poses are of "
                f"{self.config.base_frame!r}, {self.config.base_frame} -> LiDAR translation "
                f"[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m"
            )
        if len(scan) == 0 and stats.num_nonfinite > 0:
            # Decoding removed every point: say why (the engine would only see an empty cloud).
            self._skip(SKIP_NON_FINITE, f"stamp {scan.stamp_ns} ns: all {stats.num_raw} points non-finite")
            return
        try:
            with self._engine_lock:
                result = self.engine.process(scan)
                est = result.estimate
                if est is not None:
                    self._publish(est)
                moved = self.engine.run_deferred(yield_to=self._scan_waiting)
                if moved and est is not None and self._keyframe_msgs:
                    # The new keyframe's full-resolution edge moved it (centimetres) after its pose went out.
                    self._keyframe_msgs[-1] = conversions.pose_to_msg(self.engine.newest_keyframe_pose())
                    self._publish_keyframes(conversions.ns_to_stamp(est.stamp_ns))
                engine_stats = self.engine.stats
                self._engine_snapshot = (engine_stats, self.engine.deskew_stats.diagnostic_values())
        except Exception as err:  # noqa: BLE001 - one bad scan must not take the node down
            self.health.on_error(f"{type(err).__name__}: {err}")
            self._skip("error", f"stamp {scan.stamp_ns} ns: {type(err).__name__}: {err}", error=True)
            return
        if est is None:
            self._skip(result.skipped_reason or "unknown", f"stamp {scan.stamp_ns} ns, {len(scan)} points")
            return
        now_ns = self.get_clock().now().nanoseconds
        self.health.on_processed(time.monotonic() - received_at, est.status == EstimateStatus.DEGRADED,
                                 int(engine_stats["keyframes"]), degraded_reason=est.degraded_reason,
                                 stamp_age_s=(now_ns - est.stamp_ns) * 1e-9 if now_ns > 0 else None)
        if est.status == EstimateStatus.DEGRADED:
            log.warning(f"degraded estimate at {est.stamp_ns} ns: {est.message}", throttle_duration_sec=1.0)

    def _skip(self, reason: str, detail: str, error: bool = False) -> None:
        """Count a skipped scan; log the first of each reason at once, then one line per reason every 5 s."""
        self.health.on_skipped(reason)
        now = time.monotonic()
        last, suppressed = self._skip_log.get(reason, (-1e9, 0))
        if now - last < 5.0:
            self._skip_log[reason] = (last, suppressed + 1)
            return
        self._skip_log[reason] = (now, 0)
        more = f" (+{suppressed} more since the last report)" if suppressed else ""
        text = f"skipped scan: {reason}: {detail}{more}"
        (self.get_logger().error if error else self.get_logger().warning)(text)


def _decode_reason(err: PointCloud2Error) -> str:
    """Short, stable reason key of a decode failure (diagnostics key ``skipped.<reason>``)."""
    from rdmnet_core import pointcloud2 as pc2

    for cls, key in ((pc2.MissingFieldError, "missing_field"), (pc2.LayoutError, "bad_layout"),
                     (pc2.UnsupportedDatatypeError, "unsupported_datatype")):
        if isinstance(err, cls):
            return key
    return "bad_cloud"

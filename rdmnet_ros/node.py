"""``rdmnet_node``: live LiDAR odometry, a thin rclpy shell around :class:`rdmnet_core.odometry.OdometryEngine`.

Data path: PointCloud2 on ``input_topic`` (sensor-data QoS) -> bounded queue -> worker thread (decode, engine)
-> rdmnet/odometry, rdmnet/pose, rdmnet/path, rdmnet/keyframes, TF ``odom -> base_link`` and /diagnostics.

Inference runs on the worker thread, never on the executor: the subscription callback only appends the message
to a queue of ``queue_depth`` entries. When the queue is full the oldest entry is dropped (newest first, so the
node keeps up with the sensor instead of lagging behind it); every drop and every skipped scan (bad cloud, engine
skip with its reason, processing error) is counted and reported on /diagnostics. Output stamps are the scan
stamps, so the node works unchanged with ``use_sim_time`` and a /clock publisher (e.g. ``rdmnet play``).

Parameters: see ``config/rdmnet_ros.yaml`` (every parameter with its default). They are declared from typed
configs, so the node, ``rdmnet replay`` and the YAML cannot disagree on names or defaults: node-level parameters
are the fields of :class:`NodeConfig`; the registrar's (:class:`rdmnet_core.registrars.RegistrarConfig`) are
top-level (``registrar`` = its kind, ``checkpoint``, ``device``, ``icp.*``, ``refine.*``); the engine's
(:class:`rdmnet_core.odometry.OdometryConfig`) are ``odometry.*``, except its extrinsic, which is the node's
``base_to_lidar``. Unknown parameter names stop the node with a hint instead of being ignored.
"""
from __future__ import annotations

import collections
import dataclasses
import sys
import threading
import time
import typing
from dataclasses import dataclass
from typing import Any, Deque, Dict, List, Optional, Tuple

import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType, JumpThreshold
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from rcl_interfaces.msg import ParameterDescriptor

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from rdmnet_core.config_io import from_dict
from rdmnet_core.deskew import DeskewConfig
from rdmnet_core.geometry import inverse
from rdmnet_core.odometry import SKIP_NON_FINITE, OdometryConfig, OdometryEngine, parse_extrinsic
from rdmnet_core.pointcloud2 import PointCloud2Error
from rdmnet_core.registrars import RegistrarConfig, make_registrar
from rdmnet_core.types import EstimateStatus, OdometryEstimate

from . import conversions
from .diagnostics import LiveHealth, diagnostic_array

NODE_NAME = "rdmnet_node"
# Output topics, relative to the node's namespace (rviz/rdmnet.rviz shows them).
TOPIC_ODOMETRY = "rdmnet/odometry"
TOPIC_POSE = "rdmnet/pose"
TOPIC_PATH = "rdmnet/path"
TOPIC_KEYFRAMES = "rdmnet/keyframes"
TOPIC_DIAGNOSTICS = "/diagnostics"
SERVICE_RESET = "rdmnet/reset"
# Parameters every rclpy node has, or that ROS tools set; not ours to validate.
_ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")


@dataclass
class NodeConfig:
    """Node-level parameters (ROS names = field names)."""

    input_topic: str = "/points"  # sensor_msgs/PointCloud2, subscribed with sensor-data QoS
    odom_frame: str = "odom"  # REP-105 parent of the published pose
    base_frame: str = "base_link"  # REP-105 child: the robot body
    # base_link -> LiDAR extrinsic T_base_lidar: [x, y, z, roll, pitch, yaw] (m, rad, fixed axes XYZ, REP-103),
    # [x, y, z, qx, qy, qz, qw] or 16 row-major numbers.
    base_to_lidar: Tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    publish_tf: bool = True  # broadcast odom -> base_link on /tf (needs tf2_ros)
    invert_tf: bool = False  # broadcast base_link -> odom instead (when another node owns base_link's parent)
    queue_depth: int = 1  # live queue bound; when full the oldest scan is dropped (and counted)
    path_max_poses: int = 10000  # rdmnet/path keeps the latest N poses
    # s between rdmnet/path messages (steady clock; only when the path changed). A 10000-pose Path costs ~75 ms to
    # build and serialize in Python, too much to repeat for every scan.
    path_period: float = 0.5
    diagnostics_period: float = 1.0  # s between /diagnostics messages (wall clock, also under sim time)
    stale_timeout: float = 5.0  # s without input before diagnostics report STALE
    # With use_sim_time: a /clock jump backwards (the bag is played again) resets the odometry, instead of every
    # following scan being skipped as "stamp_not_increasing".
    reset_on_time_jump: bool = True


# ----------------------------------------------------------------------------------------------- parameters
def _param_value(value: Any) -> Any:
    """A dataclass default as a ROS parameter value (tuples -> lists; floats stay floats)."""
    if isinstance(value, tuple):
        return list(value)
    return value


def flatten_config(obj: Any, prefix: str = "") -> Dict[str, Any]:
    """Dataclass instance -> {"prefix.field": value} for ROS parameters; nested dataclasses get dotted names.

    Fields whose value cannot be a ROS parameter (None, empty lists, dicts) are left out: they keep their
    dataclass default.
    """
    out: Dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out.update(flatten_config(value, name + "."))
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, (bool, int, float, str)) for v in value):
            kinds = {type(v) for v in value}
            if kinds == {int, float}:  # ROS arrays are homogeneous
                value = [float(v) for v in value]
            elif len(kinds) > 1:
                continue
            out[name] = list(value)
    return out


def unflatten(values: Dict[str, Any]) -> Dict[str, Any]:
    """{"a.b": 1} -> {"a": {"b": 1}}, the shape :func:`rdmnet_core.config_io.from_dict` takes."""
    out: Dict[str, Any] = {}
    for key, value in values.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


# RegistrarConfig fields are top-level parameters (``registrar`` is its ``kind``: "rdmnet" | "icp"), so the
# user-facing ones read as in the issue: registrar, checkpoint, model_config, device, icp.*, refine.*.
_REGISTRAR_RENAMES = {"kind": "registrar"}


def default_parameters() -> Dict[str, Any]:
    """Every parameter of the node and its default (what config/rdmnet_ros.yaml lists)."""
    params = {k: _param_value(v) for k, v in dataclasses.asdict(NodeConfig()).items()}
    for key, value in flatten_config(RegistrarConfig()).items():
        params[_REGISTRAR_RENAMES.get(key, key)] = value
    # Live: keyframe edges and recoveries run in a child process holding its own copy of the network, so tracking
    # never waits for it, nor for the interpreter lock; deskew refinement (a second GICP per scan) is off, so that
    # tracking keeps the sensor rate on a CPU (replay runs edges in line, deterministic, and refines).
    params.update(flatten_config(OdometryConfig(edge_mode="process", deskew=DeskewConfig(refine=False)),
                                 "odometry."))
    return params


def _is_float_param(default: Any) -> bool:
    return isinstance(default, float) or (isinstance(default, list) and bool(default)
                                          and all(isinstance(v, float) for v in default))


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Value of a float (or float-array) parameter as floats: ``:=5`` and YAML ``5`` arrive as integers.

    Those parameters are declared with dynamic typing so that ROS accepts the integer; anything that is not a
    number is rejected here, naming the parameter. Other parameters are type-checked by ROS itself.
    """
    if not _is_float_param(default):
        return value
    items = value if isinstance(value, (list, tuple)) else [value]
    if isinstance(value, (list, tuple)) != isinstance(default, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
        raise ValueError(f"parameter {name} must be {'a list of numbers' if isinstance(default, list) else 'a number'}"
                         f", got {value!r}")
    return [float(v) for v in items] if isinstance(default, list) else float(value)


# ----------------------------------------------------------------------------------------------- the node
class RdmnetNode(Node):
    """Live odometry node; see the module docstring. ``destroy_node()`` stops the worker thread."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self.config, odom_cfg, reg_cfg = self._declare_parameters()
        cfg = self.config
        if cfg.queue_depth < 1:
            raise ValueError(f"queue_depth must be >= 1, got {cfg.queue_depth}")
        if cfg.path_max_poses < 1:
            raise ValueError(f"path_max_poses must be >= 1, got {cfg.path_max_poses}")
        for name in ("path_period", "diagnostics_period", "stale_timeout"):
            if not getattr(cfg, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(cfg, name)}")
        self.extrinsic = parse_extrinsic(cfg.base_to_lidar)
        self.get_logger().info(f"registrar {reg_cfg.kind!r} (device {reg_cfg.device!r})")
        try:
            registrar = make_registrar(reg_cfg)
        except Exception as err:
            hint = " (set -p checkpoint:=<weights.pth>, or -p registrar:=icp to run without weights)" \
                if reg_cfg.kind == "rdmnet" else ""
            raise RuntimeError(f"cannot create the {reg_cfg.kind!r} registrar: {err}{hint}") from err
        self.engine = OdometryEngine(odom_cfg, registrar, self.extrinsic)
        self.engine.start_workers()  # the network's process loads now, not at the first keyframe
        self._registrar_kind = reg_cfg.kind
        self._engine_lock = threading.Lock()

        self.health = LiveHealth(cfg.queue_depth, stale_after_s=cfg.stale_timeout)
        self._queue: Deque[Tuple[PointCloud2, float]] = collections.deque()
        self._queue_cv = threading.Condition()
        self._stop = threading.Event()
        self._path: Deque[PoseStamped] = collections.deque(maxlen=cfg.path_max_poses)
        self._path_lock = threading.Lock()
        self._path_dirty = False
        # rdmnet/keyframes as Pose messages, built once per keyframe (re-converting 10^4 poses per scan is not free).
        self._keyframe_msgs: Deque = collections.deque(maxlen=max(1, odom_cfg.keyframe_history))
        self._corrections_seen = 0
        self._engine_snapshot: Tuple[Dict[str, Any], Dict[str, str]] = ({}, {})
        self._seen_cloud = False
        self._skip_log: Dict[str, Tuple[float, int]] = {}  # reason -> (last logged, suppressed since)

        latched = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self.odom_pub = self.create_publisher(Odometry, TOPIC_ODOMETRY, 50)
        self.pose_pub = self.create_publisher(PoseStamped, TOPIC_POSE, 50)
        self.path_pub = self.create_publisher(Path, TOPIC_PATH, latched)
        self.keyframes_pub = self.create_publisher(PoseArray, TOPIC_KEYFRAMES, latched)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, 10)
        self.tf_broadcaster = self._make_tf_broadcaster() if cfg.publish_tf else None

        # Sensor-data QoS (best effort) matches both best-effort and reliable drivers; the standard ROS override
        # (-p qos_overrides./points.subscription.reliability:=reliable) can change it without code.
        self.cloud_sub = self.create_subscription(
            PointCloud2, cfg.input_topic, self._on_cloud, qos_profile_sensor_data,
            qos_overriding_options=QoSOverridingOptions.with_default_policies(),
        )
        self.reset_srv = self.create_service(
            Trigger, SERVICE_RESET, self._on_reset, callback_group=MutuallyExclusiveCallbackGroup()
        )
        # Steady clock: diagnostics keep coming when sim time stands still (paused bag, no /clock yet). Own
        # callback group: a long path message never delays the cloud callback.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        timers = MutuallyExclusiveCallbackGroup()
        self.diag_timer = self.create_timer(cfg.diagnostics_period, self._publish_diagnostics, timers, clock=steady)
        self.path_timer = self.create_timer(cfg.path_period, self._publish_path, timers, clock=steady)
        self._reset_pending = threading.Event()
        self._jump_handle = None
        if cfg.reset_on_time_jump:
            self._jump_handle = self.get_clock().create_jump_callback(
                JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1_000_000), on_clock_change=False),
                post_callback=self._on_time_jump,
            )
        self._worker = threading.Thread(target=self._work, name="rdmnet_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"listening on {self.cloud_sub.topic_name} (queue depth {cfg.queue_depth}); publishing "
            f"{cfg.odom_frame} -> {cfg.base_frame} on rdmnet/odometry"
        )

    # -- setup ----------------------------------------------------------------------------------------------
    def _declare_parameters(self):
        defaults = default_parameters()
        for name, default in defaults.items():
            descriptor = ParameterDescriptor(name=name, dynamic_typing=_is_float_param(default))
            self.declare_parameter(name, default, descriptor)
        self._reject_unknown_overrides(set(defaults))
        values = {name: self.get_parameter(name).value for name in defaults}
        values = {k: _coerce(k, v, defaults[k]) for k, v in values.items()}
        node_fields = {f.name for f in dataclasses.fields(NodeConfig)}
        node_cfg = from_dict(NodeConfig, {k: v for k, v in values.items() if k in node_fields},
                             where="node parameters")
        odom_values = {k[len("odometry."):]: v for k, v in values.items() if k.startswith("odometry.")}
        back = {v: k for k, v in _REGISTRAR_RENAMES.items()}
        reg_values = {back.get(k, k): v for k, v in values.items()
                      if k not in node_fields and not k.startswith("odometry.")}
        odom_cfg = self._build(OdometryConfig, odom_values, "odometry")
        reg_cfg = self._build(RegistrarConfig, reg_values, "registrar")
        return node_cfg, odom_cfg, reg_cfg

    def _reject_unknown_overrides(self, known) -> None:
        """A misspelt parameter in a params file or on the command line is an error, never silently ignored."""
        overrides = getattr(self, "_parameter_overrides", {}) or {}
        unknown = sorted(n for n in overrides if n not in known and n not in _ROS_PARAMETERS
                         and not n.startswith("qos_overrides."))
        if unknown:
            hints = []
            for name in unknown:
                close = [k for k in known if k.endswith("." + name) or k.split(".")[-1] == name.split(".")[-1]]
                if close:
                    hints.append(f"{name} -> {close[0]}?")
            raise ValueError(f"unknown parameter(s) {unknown}" + (f" (did you mean: {', '.join(hints)})"
                                                                  if hints else "")
                             + "; see config/rdmnet_ros.yaml for every parameter")

    @staticmethod
    def _build(cls, flat: Dict[str, Any], where: str):
        data = unflatten(flat)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):  # from_dict keeps lists; restore tuples where the dataclass has them
            if f.name in data and isinstance(data[f.name], list) and typing.get_origin(hints.get(f.name)) is tuple:
                data[f.name] = tuple(data[f.name])
        return from_dict(cls, data, where=where)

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

    # -- executor side: never blocks -------------------------------------------------------------------------
    def _on_cloud(self, msg: PointCloud2) -> None:
        now = time.monotonic()
        self.health.on_received(now)
        with self._queue_cv:
            if len(self._queue) >= self.config.queue_depth:
                self._queue.popleft()
                self.health.on_dropped()
            self._queue.append((msg, now))
            self._queue_cv.notify()

    def _on_reset(self, _request, response):
        with self._queue_cv:
            pending = len(self._queue)
            self._queue.clear()
        for _ in range(pending):
            self.health.on_skipped("reset")
        self._reset_engine()
        self.get_logger().info(f"odometry reset ({pending} queued scans discarded)")
        response.success = True
        response.message = f"odometry reset; {pending} queued scans discarded"
        return response

    def _on_time_jump(self, jump) -> None:
        # Runs inside the /clock callback and must not block: the worker performs the reset before its next scan.
        self.get_logger().info(f"time jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s: resetting odometry")
        self._reset_pending.set()

    def _reset_engine(self) -> None:
        with self._engine_lock:
            self.engine.reset()
            self._keyframe_msgs.clear()
            self._publish_keyframes(self.get_clock().now().to_msg())
        with self._path_lock:
            self._path.clear()
            self._path_dirty = True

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
        snap.extra.update(deskew)
        self.diag_pub.publish(
            diagnostic_array(snap, self.get_clock().now().to_msg(), f"{self.get_name()}: odometry",
                             self.config.input_topic)
        )

    # -- worker side ----------------------------------------------------------------------------------------
    def _work(self) -> None:
        while not self._stop.is_set():
            with self._queue_cv:
                while not self._queue and not self._stop.is_set():
                    self._queue_cv.wait(timeout=0.5)
                if self._stop.is_set():
                    return
                msg, received_at = self._queue.popleft()
            if self._reset_pending.is_set():
                self._reset_pending.clear()
                self._reset_engine()
            try:
                self._process(msg, received_at)
            except Exception as err:  # noqa: BLE001 - last line of defence: the worker thread must survive
                self.health.on_error(f"{type(err).__name__}: {err}")
                self._skip("error", f"{type(err).__name__}: {err}", error=True)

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
                before = self.engine.stats["degraded_reasons"]
                result = self.engine.process(scan)
                est = result.estimate
                if est is not None:
                    self._publish(est)
                engine_stats = self.engine.stats
                self._engine_snapshot = (engine_stats, self.engine.deskew_stats.diagnostic_values())
        except Exception as err:  # noqa: BLE001 - one bad scan must not take the node down
            self.health.on_error(f"{type(err).__name__}: {err}")
            self._skip("error", f"stamp {scan.stamp_ns} ns: {type(err).__name__}: {err}", error=True)
            return
        if est is None:
            self._skip(result.skipped_reason or "unknown", f"stamp {scan.stamp_ns} ns, {len(scan)} points")
            return
        after = engine_stats["degraded_reasons"]
        reason = next((r for r, n in after.items() if n > before.get(r, 0)), "")
        now_ns = self.get_clock().now().nanoseconds
        self.health.on_processed(time.monotonic() - received_at, est.status == EstimateStatus.DEGRADED,
                                 int(engine_stats["keyframes"]), degraded_reason=reason,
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

    def _publish(self, est: OdometryEstimate) -> None:
        cfg = self.config
        odom = conversions.odometry_to_msg(est, cfg.odom_frame, cfg.base_frame)
        pose = conversions.pose_stamped_msg(est.stamp_ns, est.pose, cfg.odom_frame)
        self.odom_pub.publish(odom)
        self.pose_pub.publish(pose)
        with self._path_lock:
            self._path.append(pose)
            self._path_dirty = True
        corrections = self.engine.stats["edges"].get("corrections_applied", 0)
        if corrections != self._corrections_seen:
            # A network edge that won arbitration after the fact moved its keyframe (and the ones after it): the
            # chain is rebuilt from the engine's (odom itself steps once by that correction). Rare: otherwise the
            # new keyframe's pose is appended, so a long drive costs nothing extra per keyframe.
            self._corrections_seen = corrections
            self._keyframe_msgs.clear()
            self._keyframe_msgs.extend(conversions.pose_stamped_msg(est.stamp_ns, p, cfg.odom_frame).pose
                                       for p in self.engine.keyframe_poses())
            self._publish_keyframes(pose.header.stamp)
        elif est.is_keyframe:  # this scan became a keyframe: its pose is the newest keyframe pose
            self._keyframe_msgs.append(pose.pose)
            self._publish_keyframes(pose.header.stamp)
        if self.tf_broadcaster is not None:
            self.tf_broadcaster.sendTransform(transform_msg(est, cfg.odom_frame, cfg.base_frame, cfg.invert_tf))

    def _publish_keyframes(self, stamp) -> None:
        arr = PoseArray()
        arr.header.stamp = stamp
        arr.header.frame_id = self.config.odom_frame
        arr.poses = list(self._keyframe_msgs)
        self.keyframes_pub.publish(arr)

    def destroy_node(self) -> None:
        self._stop.set()
        with self._queue_cv:
            self._queue_cv.notify_all()
        if self._worker.is_alive():
            self._worker.join(timeout=10.0)
        self.engine.close()
        super().destroy_node()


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


def _decode_reason(err: PointCloud2Error) -> str:
    """Short, stable reason key of a decode failure (diagnostics key ``skipped.<reason>``)."""
    from rdmnet_core import pointcloud2 as pc2

    for cls, key in ((pc2.MissingFieldError, "missing_field"), (pc2.LayoutError, "bad_layout"),
                     (pc2.UnsupportedDatatypeError, "unsupported_datatype")):
        if isinstance(err, cls):
            return key
    return "bad_cloud"


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``rdmnet_node`` / ``ros2 run rdmnet_ros rdmnet_node`` / ``python -m rdmnet_ros.node``."""
    rclpy.init(args=args)
    node = None
    try:
        node = RdmnetNode()
    except Exception as err:  # noqa: BLE001 - bad parameters or missing weights: one clear line, exit code 1
        rclpy.logging.get_logger(NODE_NAME).fatal(f"cannot start: {type(err).__name__}: {err}")
        rclpy.try_shutdown()
        return 1
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Health of the live node: counters every scan passes through, and their /diagnostics message.

``LiveHealth`` is plain Python (thread-safe, no ROS), so the accounting is testable without DDS: every received
scan ends in exactly one of processed / dropped (queue policy) / skipped (with a reason), and each counter is
reported. ``diagnostic_array`` turns a snapshot into a diagnostic_msgs/DiagnosticArray.
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Deque, Dict, List, Optional

OK, WARN, ERROR, STALE = 0, 1, 2, 3  # diagnostic_msgs/DiagnosticStatus levels (as bytes in the message)


@dataclass
class HealthSnapshot:
    received: int
    processed: int
    dropped: int
    skipped: Dict[str, int]
    degraded: int
    degraded_reasons: Dict[str, int]
    errors: int
    keyframes: int
    queue_size: int
    queue_depth: int
    input_rate_hz: float
    output_rate_hz: float
    latency_mean_ms: float
    latency_max_ms: float
    last_input_age_s: Optional[float]
    last_stamp_age_s: Optional[float]
    level: int
    message: str
    last_error: str = ""
    extra: Dict[str, str] = field(default_factory=dict)

    @property
    def skipped_total(self) -> int:
        return int(sum(self.skipped.values()))


class LiveHealth:
    """Counters and rolling rates of the live node (monotonic wall clock, so it works under sim time too)."""

    def __init__(self, queue_depth: int, window: int = 50, stale_after_s: float = 5.0) -> None:
        self.queue_depth = int(queue_depth)
        self.stale_after_s = float(stale_after_s)
        self._lock = threading.Lock()
        self.received = 0
        self.processed = 0
        self.dropped = 0
        self.skipped: Dict[str, int] = collections.Counter()
        self.degraded = 0
        self.errors = 0
        self.keyframes = 0
        self.degraded_reasons: Dict[str, int] = collections.Counter()
        self.last_error = ""
        self.last_stamp_age_s: Optional[float] = None
        self._arrivals: Deque[float] = collections.deque(maxlen=window)
        self._outputs: Deque[float] = collections.deque(maxlen=window)
        self._latencies: Deque[float] = collections.deque(maxlen=window)
        # Counters at the previous report: the level reflects what happened since then, not since start.
        self._reported = (0, 0, 0, 0)

    # -- events ---------------------------------------------------------------------------------------------
    def on_received(self, now: Optional[float] = None) -> None:
        with self._lock:
            self.received += 1
            self._arrivals.append(time.monotonic() if now is None else now)

    def on_dropped(self, count: int = 1) -> None:
        with self._lock:
            self.dropped += count

    def on_skipped(self, reason: str) -> None:
        with self._lock:
            self.skipped[reason] += 1

    def on_error(self, message: str) -> None:
        """An exception while processing a scan (the scan is also counted as skipped by the caller)."""
        with self._lock:
            self.errors += 1
            self.last_error = message

    def on_processed(self, latency_s: float, degraded: bool, keyframes: int, degraded_reason: str = "",
                     stamp_age_s: Optional[float] = None) -> None:
        """One estimate published; a degraded one (registration rejected) with the engine's reason.

        ``latency_s``: from the message's arrival to the publication of its estimate (queueing + inference).
        ``stamp_age_s``: node clock minus scan stamp at publication (adds driver and transport delay).
        """
        with self._lock:
            self.processed += 1
            self.last_stamp_age_s = stamp_age_s
            if degraded:
                self.degraded += 1
                self.degraded_reasons[degraded_reason or "unknown"] += 1
            self.keyframes = int(keyframes)
            self._latencies.append(float(latency_s))
            self._outputs.append(time.monotonic())

    # -- report ---------------------------------------------------------------------------------------------
    @staticmethod
    def _rate(stamps: Deque[float]) -> float:
        if len(stamps) < 2 or stamps[-1] <= stamps[0]:
            return 0.0
        return (len(stamps) - 1) / (stamps[-1] - stamps[0])

    def snapshot(self, queue_size: int = 0, mark_reported: bool = True) -> HealthSnapshot:
        with self._lock:
            now = time.monotonic()
            lat = list(self._latencies)
            skipped_total = int(sum(self.skipped.values()))
            current = (self.dropped, skipped_total, self.degraded, self.errors)
            new_drops, new_skips, new_degraded, new_errors = (c - r for c, r in zip(current, self._reported))
            if mark_reported:
                self._reported = current
            age = now - self._arrivals[-1] if self._arrivals else None
            problems: List[str] = []
            if new_errors:
                problems.append(f"{new_errors} processing errors")
            if new_drops:
                problems.append(f"{new_drops} scans dropped (queue full)")
            if new_skips:
                problems.append(f"{new_skips} scans skipped")
            if new_degraded:
                problems.append(f"{new_degraded} degraded estimates")
            if new_errors:
                level = ERROR
            elif problems:
                level = WARN
            elif age is None:
                level, problems = STALE, ["waiting for point clouds"]
            elif age > self.stale_after_s:
                level, problems = STALE, [f"no point cloud for {age:.1f} s"]
            else:
                level = OK
            return HealthSnapshot(
                received=self.received, processed=self.processed, dropped=self.dropped,
                skipped=dict(self.skipped), degraded=self.degraded, degraded_reasons=dict(self.degraded_reasons),
                errors=self.errors, keyframes=self.keyframes,
                queue_size=int(queue_size), queue_depth=self.queue_depth,
                input_rate_hz=self._rate(self._arrivals), output_rate_hz=self._rate(self._outputs),
                latency_mean_ms=1e3 * sum(lat) / len(lat) if lat else 0.0,
                latency_max_ms=1e3 * max(lat) if lat else 0.0,
                last_input_age_s=age, last_stamp_age_s=self.last_stamp_age_s,
                level=level, message="; ".join(problems) or "ok",
                last_error=self.last_error,
            )


def snapshot_values(snap: HealthSnapshot) -> Dict[str, str]:
    """Key/value pairs of the diagnostics status, in a stable order (keys are part of the interface)."""
    values = {
        "received": str(snap.received),
        "processed": str(snap.processed),
        "dropped": str(snap.dropped),
        "skipped": str(snap.skipped_total),
        "degraded": str(snap.degraded),
        "errors": str(snap.errors),
        "keyframes": str(snap.keyframes),
        "queue_size": str(snap.queue_size),
        "queue_depth": str(snap.queue_depth),
        "input_rate_hz": f"{snap.input_rate_hz:.3f}",
        "output_rate_hz": f"{snap.output_rate_hz:.3f}",
        "latency_mean_ms": f"{snap.latency_mean_ms:.2f}",
        "latency_max_ms": f"{snap.latency_max_ms:.2f}",
        "last_input_age_s": "" if snap.last_input_age_s is None else f"{snap.last_input_age_s:.3f}",
        "stamp_age_ms": "" if snap.last_stamp_age_s is None else f"{1e3 * snap.last_stamp_age_s:.2f}",
    }
    for reason, count in sorted(snap.skipped.items()):
        values[f"skipped.{reason}"] = str(count)
    for reason, count in sorted(snap.degraded_reasons.items()):
        values[f"degraded.{reason}"] = str(count)
    if snap.last_error:
        values["last_error"] = snap.last_error
    values.update(snap.extra)
    return values


def add_network_status(snap: HealthSnapshot, network: Dict[str, Any]) -> None:
    """The network worker's state (the engine's ``stats["network"]``) as ``network.*`` values. While its process
    is down, or still loading after a restart, keyframe edges and recoveries go without the network: the level is
    at least WARN then (an ERROR or STALE report stays one) and the message says so."""
    for key, value in sorted(network.items()):
        snap.extra[f"network.{key}"] = str(value)
    state, restarts = network.get("state"), int(network.get("restarts", 0))
    if state == "down":
        problem = f"network process down (restarts so far: {restarts}): edges and recoveries skipped"
    elif state == "starting" and restarts:
        problem = f"network process restarting (restart {restarts})"
    else:
        return
    if snap.level == OK:
        snap.level = WARN
    snap.message = problem if snap.message == "ok" else f"{snap.message}; {problem}"


def diagnostic_array(snap: HealthSnapshot, stamp, name: str, hardware_id: str):
    """diagnostic_msgs/DiagnosticArray holding one status for the node."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus()
    status.level = bytes([snap.level])
    status.name = name
    status.message = snap.message
    status.hardware_id = hardware_id
    status.values = [KeyValue(key=k, value=v) for k, v in snapshot_values(snap).items()]
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = [status]
    return msg

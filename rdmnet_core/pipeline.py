"""The one data path: source -> OdometryEngine -> sinks.

``run`` feeds every scan of a source to the engine, hands every estimate to every sink (``write(estimate)``), and
returns a :class:`RunSummary` with all counts and every skip with its reason (from the source's decoding and from
the engine's input checks). Offline policy: no scan is dropped; the live node uses the same engine with its own
queue policy. Sinks are closed when the run ends, also on error or Ctrl-C.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, Iterable, List, Optional

from .types import EstimateStatus

LOG = logging.getLogger(__name__)

# A source full of bad scans must not grow the summary without bound: the first N skips are itemised, all counted.
MAX_ITEMISED_SKIPS = 1000


@dataclass
class RunSummary:
    source: str = ""
    frame_id: str = ""  # of the first scan (the LiDAR frame the poses are computed in)
    scans_in: int = 0  # scans the source yielded
    registered: int = 0  # estimates written (initializing + ok + degraded)
    ok: int = 0
    degraded: int = 0
    keyframes: int = 0
    skipped_total: int = 0  # engine skips + source skips
    skipped_by_reason: Dict[str, int] = field(default_factory=dict)
    skipped: List[Dict[str, Any]] = field(default_factory=list)  # {index, stamp_ns, reason, stage}, capped
    degraded_by_reason: Dict[str, int] = field(default_factory=dict)
    # Which engine path produced each pose (tracking, network_edge, recovery, prior, reanchor, ...), the keyframe
    # edge arbitration (network_won / tracking_won / disagreements / ...), recoveries and stamp jumps.
    pose_sources: Dict[str, int] = field(default_factory=dict)
    edges: Dict[str, int] = field(default_factory=dict)
    recoveries: Dict[str, int] = field(default_factory=dict)
    stamp_jumps: Dict[str, int] = field(default_factory=dict)
    deskew: Dict[str, Any] = field(default_factory=dict)  # time source per scan (field / azimuth / off), reference
    source_errors: List[str] = field(default_factory=list)  # damage to the recording (truncated, corrupt)
    # the source's own notes: synthetic stamps, ground truth unavailable or partial, message counts off the index
    source_warnings: List[str] = field(default_factory=list)
    seconds: float = 0.0
    mean_ms_per_scan: float = 0.0
    interrupted: bool = False

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


def _add_skip(summary: RunSummary, index: int, stamp_ns: int, reason: str, stage: str) -> None:
    summary.skipped_total += 1
    summary.skipped_by_reason[reason] = summary.skipped_by_reason.get(reason, 0) + 1
    if len(summary.skipped) < MAX_ITEMISED_SKIPS:
        summary.skipped.append({"index": int(index), "stamp_ns": int(stamp_ns), "reason": reason, "stage": stage})


def run(source: Iterable, engine: Any, sinks: Iterable[Any] = (), progress: bool = True,
        max_scans: Optional[int] = None) -> RunSummary:
    """Process every scan of ``source`` (at most ``max_scans``) through ``engine`` into ``sinks``."""
    sinks = list(sinks)
    summary = RunSummary(source=str(getattr(source, "name", "")))
    total = getattr(source, "num_scans", None)
    if max_scans is not None and total is not None:
        total = min(total, max_scans)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="scan", desc="odometry", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        for scan in source:
            if max_scans is not None and summary.scans_in >= max_scans:
                break
            summary.scans_in += 1
            summary.frame_id = summary.frame_id or scan.frame_id
            result = engine.process(scan)
            est = result.estimate
            if est is None:
                _add_skip(summary, scan.index, scan.stamp_ns, result.skipped_reason or "unknown", "engine")
            else:
                summary.registered += 1
                if est.status == EstimateStatus.DEGRADED:
                    summary.degraded += 1
                else:
                    summary.ok += 1
                for sink in sinks:
                    sink.write(est)
            if bar is not None:
                bar.update(1)
                if summary.scans_in % 20 == 0:
                    bar.set_postfix(degraded=summary.degraded, skipped=summary.skipped_total, refresh=False)
    except KeyboardInterrupt:
        summary.interrupted = True
        LOG.warning("interrupted after %d scans; results so far are kept", summary.scans_in)
    finally:
        if bar is not None:
            bar.close()
        for sink in sinks:
            try:
                sink.close()
            except Exception:  # noqa: BLE001 - close every sink even if one fails
                LOG.exception("closing sink %r failed", sink)
    summary.seconds = time.perf_counter() - t0
    summary.mean_ms_per_scan = 1e3 * summary.seconds / max(1, summary.scans_in)
    for skip in getattr(source, "skipped", []) or []:
        _add_skip(summary, skip.index, skip.stamp_ns, skip.reason, "source")
    summary.source_errors = list(getattr(source, "errors", []) or [])
    summary.source_warnings = list(dict.fromkeys(getattr(source, "warnings", []) or []))
    stats = engine.stats
    summary.keyframes = int(stats.get("keyframes", 0))
    summary.degraded_by_reason = dict(stats.get("degraded_reasons", {}))
    for key in ("pose_sources", "edges", "recoveries", "stamp_jumps", "deskew"):
        setattr(summary, key, dict(stats.get(key, {})))
    return summary

"""The engine's counters, typed: one dataclass per group, each counted in one place.

:meth:`EngineStats.as_dict` is what ``OdometryEngine.stats`` returns and what summary.json (rdmnet_core.pipeline,
replay_run) and /diagnostics (rdmnet_ros.node, rdmnet_ros.diagnostics) are made from: its keys and their order are
those of the string-keyed dict the engine kept before (consumers and files index it by these names).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional


@dataclass
class EdgeStats:
    """Arbitration of keyframe edges between tracking and the network (``stats["edges"]``)."""

    network_won: int = 0
    tracking_won: int = 0
    disagreements: int = 0  # the network's own answer and the tracker's are further apart than disagreement_m/_deg
    network_failed: int = 0  # the network gave no candidate
    skipped_backlog: int = 0  # async / process: the job queue was full, the tracking edge was kept
    corrections_applied: int = 0  # a late (async / process) network win moved the chain
    max_backlog: int = 0
    full_resolution: int = 0  # coarse tracker: the full-resolution edge replaced the tracked one
    full_resolution_kept_tracked: int = 0
    skipped_network_down: int = 0  # edge_mode process: the network's process was down
    # Network edges whose older keyframe's prepared cloud (checks, voxels, pyramid) was reused from the last edge
    # (rdmnet_core.network_jobs.PreparedKeyframes) instead of being prepared again.
    prepared_reused: int = 0
    # Seconds from a keyframe's creation to its network edge being applied (arbitrated): sync, the network's time;
    # async / process, how late a winning edge moves the chain. Median of the last 256 edges, max of all.
    lag_median_s: float = 0.0
    lag_max_s: float = 0.0


@dataclass
class RecoveryStats:
    """Network re-localisations after lost tracking (``stats["recoveries"]``)."""

    attempted: int = 0
    succeeded: int = 0
    confirmed_tracking: int = 0  # of the succeeded: the answer confirmed the tracked one the prior had rejected
    failed: int = 0
    stale: int = 0  # async / process: tracking came back before the answer did
    skipped_network_down: int = 0


@dataclass
class GlobalRecoveryStats:
    """Global registration, the last resort of recovery over a gap (``stats["global_recovery"]``)."""

    attempted: int = 0
    succeeded: int = 0
    failed: int = 0
    won: Dict[str, int] = field(default_factory=dict)  # method (kiss_matcher | network) -> verified answers
    cpu_s: float = 0.0  # CPU seconds of every global registration of recovery


@dataclass
class HealStats:
    """Healing of a chain re-anchored on the prior (``stats["heals"]``): later keyframes registered globally
    against the references kept from before the gap."""

    pending: int = 0  # 1 while references are kept and tried
    attempted: int = 0  # keyframes tried
    succeeded: int = 0  # chains corrected
    abandoned: int = 0  # references given up after heal_max_attempts keyframes
    cpu_s: float = 0.0
    # The last episodes (at most 16): first lost scan, what verified a pose (recovery | global:<method> | heal),
    # stream seconds from the first lost scan to that pose, CPU seconds of recovery spent on the way.
    episodes: List[Dict[str, Any]] = field(default_factory=list)


@dataclass
class StampJumps:
    gap: int = 0  # a stamp step over gap_factor x the typical step (and min_gap_s), or over max_prior_dt
    back: int = 0  # a stamp over stamp_jump_back_s before the last: a restarted stream


@dataclass
class PointsDropped:
    non_finite: int = 0
    out_of_bounds: int = 0  # beyond max_abs_coordinate


@dataclass
class EngineStats:
    """Counters since the engine's last reset (see ``OdometryEngine.stats`` for each key's meaning)."""

    processed: int = 0  # scans past the input checks
    registered: int = 0  # accepted registrations, status OK
    degraded: int = 0
    keyframes: int = 0
    keyframe_resets: int = 0  # keyframes re-anchored on the prior while degraded
    skipped: Dict[str, int] = field(default_factory=dict)  # reason -> count, in order of first occurrence
    degraded_reasons: Dict[str, int] = field(default_factory=dict)
    pose_sources: Dict[str, int] = field(default_factory=dict)  # which path gave each pose (names.PoseSource)
    edges: EdgeStats = field(default_factory=EdgeStats)
    recoveries: RecoveryStats = field(default_factory=RecoveryStats)
    stamp_jumps: StampJumps = field(default_factory=StampJumps)
    # Scans tracked without the prior check once it had rejected every answer for degraded_reanchor_after scans
    # (OdometryEngine._without_prior).
    prior_dropped: int = 0
    # tracker local_map: scans the LocalMapTracker called still (standing: no keyframe promotion, no recovery)
    still_scans: int = 0
    # Created by the first scan that passes the empty / all-non-finite checks: before that the key is absent
    # from as_dict(), as it always was.
    points_dropped: Optional[PointsDropped] = None
    global_recovery: GlobalRecoveryStats = field(default_factory=GlobalRecoveryStats)
    heals: HealStats = field(default_factory=HealStats)

    def dropped(self) -> PointsDropped:
        if self.points_dropped is None:
            self.points_dropped = PointsDropped()
        return self.points_dropped

    @staticmethod
    def count(counts: Dict[str, int], key: str) -> None:
        """One more ``key`` (stored as its plain string: the dict goes to JSON, YAML and ROS messages)."""
        k = str(key)
        counts[k] = counts.get(k, 0) + 1

    def as_dict(self, pending_jobs: int = 0, network: Optional[Dict[str, Any]] = None,
                deskew: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        """The string-keyed form (fresh dicts: a copy), with ``skipped_total`` and what the engine's other parts
        report: ``pending_jobs`` (network jobs queued), ``network`` (where the network runs and, in edge_mode
        process, its process's state / restarts / deaths / lost jobs: rdmnet_core.network_jobs; None: no network)
        and ``deskew`` (rdmnet_core.deskew.DeskewStats)."""
        out = dataclasses.asdict(self)
        if out["points_dropped"] is None:
            del out["points_dropped"]
        out["skipped_total"] = sum(out["skipped"].values())
        out["pending_jobs"] = pending_jobs
        out["network"] = network if network is not None else {"mode": "none", "state": "none"}
        out["deskew"] = deskew if deskew is not None else {}
        return out

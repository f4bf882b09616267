"""A new keyframe's edge, and the work that lands after its scan: deferred edges (:mod:`.deferred`), network edges
and recoveries that finished on the worker (async / process, :mod:`.jobs`).

sync: the network's edge is arbitrated before the keyframe's pose is published. Live, a new keyframe's edge work
waits until its pose is out (:meth:`KeyframeEdges.run_deferred`) and then goes to the network's job, the
full-resolution edge included (not on the tracking thread), and the job's answer is applied when it finishes: a
winning edge, or the full-resolution one, moves the keyframe and everything after it (:func:`.arbitration.apply_edge`);
a recovery is applied only if tracking has not resumed by then (:func:`late_recovery`).
"""
from __future__ import annotations

import collections
import time
from typing import Any, Callable, Deque, Optional

import numpy as np

from ..network_jobs import Candidate
from . import arbitration, recovery
from .config import OdometryConfig
from .deferred import DeferredEdge
from .healing import Healing
from .jobs import JobRunner
from .keyframes import Keyframe, KeyframeChain
from .matching import Matcher
from .motion import Motion
from .names import PoseSource
from .stats import EngineStats


class KeyframeEdges:
    """The edge previous keyframe -> new keyframe, now (sync), deferred or late. ``runner``: the network's jobs,
    None without one; ``coarse``: the tracker's source is coarser than its references, so keyframe edges are
    registered again at full resolution. Works on the chain and stats given to :meth:`reset`."""

    def __init__(self, c: OdometryConfig, runner: Optional[JobRunner], matcher: Matcher, tracker: Any,
                 coarse: bool) -> None:
        self.config, self._runner, self._matcher, self._tracker, self.coarse = c, runner, matcher, tracker, coarse
        self.pending: Optional[DeferredEdge] = None

    def reset(self, chain: KeyframeChain, stats: EngineStats) -> None:
        self._chain, self._stats, self.pending = chain, stats, None
        self._lags: Deque[float] = collections.deque(maxlen=256)  # edges.lag_median_s: the recent edges only

    def defers(self, source: str) -> bool:
        """Live (async / process), a tracked keyframe's edge work waits until its pose is out (run_deferred)."""
        return (source == PoseSource.TRACKING and self.config.edge_mode != "sync"
                and (self.coarse or self._runner is not None))

    def before_push(self, points: np.ndarray, kf: Keyframe, cand: Candidate, source: str, defer: bool,
                    motion: Optional[Motion]) -> Candidate:
        """A scan is promoted: the pending deferred edge first (it moves ``kf``, to which the scan's pose is
        relative), then, coarse tracker and not deferred, its full-resolution edge (the candidate to use)."""
        if self.pending is not None:
            # (run_deferred kept yielding to arriving scans)
            self.run_deferred(motion)
        if source == PoseSource.TRACKING and self.coarse and not defer:
            cand = self._matcher.full_resolution_edge(points, kf, cand, self._stats.edges)
        return cand

    def after_push(self, kf: Keyframe, new_kf: Keyframe, cand: Candidate, points: np.ndarray, source: str,
                   defer: bool) -> Optional[arbitration.EdgeResult]:
        """The new keyframe is in the chain: defer its edge, or submit the network's (sync: its result, to be
        applied by the caller before the pose is published; else None)."""
        if defer:
            self.pending = DeferredEdge(kf, new_kf, cand, points)
        elif self._runner is not None and source == PoseSource.TRACKING:
            return self._runner.edge_job(kf, new_kf, cand)
        return None

    def run_deferred(self, motion: Optional[Motion], yield_to: Optional[Callable[[], bool]] = None) -> bool:
        """The pending deferred edge (OdometryEngine.run_deferred); returns whether the newest keyframe moved."""
        d = self.pending
        if d is None:
            return False
        offload = self.coarse and self._runner is not None and self._runner.full_resolution_edges
        # Step one, the keyframe at full resolution as the GICP's next reference: the keyframe tracker registers
        # the next scans onto it. The local map tracks against its map instead, and the edge job (or, not queued,
        # the full-resolution edge below) preprocesses the keyframe itself: ~19 ms a keyframe spared on this thread.
        if not (offload and self.config.tracker == "local_map"):
            d.prepare(self._tracker if self.coarse else None)
        if yield_to is not None and yield_to():
            return False
        self.pending = None
        cand, moved = d.tracking, False
        if offload:
            # The full-resolution edge goes with the network's job (its worker thread or process), not on this
            # thread: both answers come back together and are applied late (apply). Not queued (backlog full,
            # network down, counted there): registered here, as without a network.
            self._runner.edge_job(d.previous, d.keyframe, cand, full_resolution=True)
            if self._runner.queued:
                return False
        if self.coarse:
            cand, moved = d.full_resolution(self._matcher, self._chain, motion, self._stats.edges)
        if self._runner is not None and not offload:
            self._runner.edge_job(d.previous, d.keyframe, cand)  # queued: applied when it finishes
        return moved

    def apply(self, edge: arbitration.EdgeResult, late: bool, motion: Optional[Motion]) -> bool:
        """Count the arbitration (and the edge's lag since its keyframe was made); when the network won, move the
        keyframe (and, if late, everything after it)."""
        e = self._stats.edges
        lag = time.monotonic() - edge.keyframe.created_s
        self._lags.append(lag)
        e.lag_median_s = round(float(np.median(self._lags)), 4)
        e.lag_max_s = round(max(e.lag_max_s, lag), 4)
        return arbitration.apply_edge(edge, self._chain, e, late, motion)


def late_recovery(rec: recovery.RecoveryResult, healing: Healing, stats: EngineStats,
                  last_tracked_stamp: int) -> bool:
    """A recovery finished after its scan: counted; whether it is applied (recovery.applies_late), which ends the
    lost stretch."""
    healing.count_global(rec)
    if not recovery.applies_late(rec, stats.recoveries, last_tracked_stamp):
        return False
    healing.end_episode(rec.global_method and f"global:{rec.global_method}" or PoseSource.RECOVERY, rec.scan.stamp_ns)
    return True

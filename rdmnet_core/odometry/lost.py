"""The lost-tracking policy: what a scan whose tracking failed (rejected, poor fit, a gap, a stamp jump) gets.

In order: a discredited prior is dropped (GICP alone, :meth:`LostTracking.without_prior`); the network re-localises
the scan (sync: now; live: queued, GICP from a gap's seeds answering meanwhile); without a network, global
registration over a gap; else the scan is degraded onto the prior (the engine's ``_degrade``, which re-anchors the
keyframe as the last resort). The policy decides; the engine carries the decision out (:class:`Accept` or
:class:`Degrade`), so its bookkeeping (chain, motion state, edges) stays in one place.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from ..geometry import inverse, rigid, rotation_angle
from ..network_jobs import Candidate
from ..types import Scan
from . import recovery
from .config import OdometryConfig
from .healing import Healing
from .jobs import JobRunner
from .keyframes import Keyframe, KeyframeChain
from .matching import Matcher
from .motion import Motion
from .names import DegradedReason, PoseSource
from .stats import EngineStats


@dataclass(frozen=True)
class LostScan:
    """A scan whose tracking failed: against keyframe ``kf`` with the prior ``T_pred``, ``dt`` s after the last
    scan; ``gap``: over a stamp gap or jump (``typical``: the stream's usual step, s)."""

    scan: Scan
    points: np.ndarray
    m: Motion
    kf: Keyframe
    T_pred: np.ndarray
    dt: float
    reason: str
    gap: bool = False
    typical: float = 0.1
    rejected: Optional[Candidate] = None  # the tracked answer (scan -> kf) that only the prior's tolerance rejected


@dataclass(frozen=True)
class Accept:
    """The scan's pose is ``cand`` (scan -> ``keyframe``): the engine's ``_accept`` with these arguments
    (``motion``: the state to accept from, None: the scan's own)."""

    keyframe: Keyframe
    cand: Candidate
    source: str
    message: str = ""
    keep_velocity: bool = False
    force_keyframe: bool = False
    motion: Optional[Motion] = None


@dataclass(frozen=True)
class Degrade:
    """Still lost: the scan gets the prior's pose (the engine's ``_degrade``), ``note`` added to its message."""

    note: str = ""


Outcome = Union[Accept, Degrade]


class LostTracking:
    """The engine's lost-tracking policy (module docstring). ``runner``: the network's jobs, None without one."""

    def __init__(self, c: OdometryConfig, matcher: Matcher, runner: Optional[JobRunner], healing: Healing) -> None:
        self.config, self._matcher, self._runner, self._healing = c, matcher, runner, healing

    def resolve(self, s: LostScan, chain: KeyframeChain, stats: EngineStats, consecutive_degraded: int) -> Outcome:
        """Recover with the network, else degrade (unless the prior itself is discredited: :meth:`without_prior`)."""
        sync = self.config.edge_mode == "sync"
        runner, heal = self._runner, self._healing
        if runner is None or not sync:
            # No network, or one whose recovery arrives later: a discredited prior is dropped now.
            out = self.without_prior(s, stats, consecutive_degraded)
            if out is not None:
                return out
        if s.reason != DegradedReason.NO_PRIOR:  # the second scan of a stream is not lost
            heal.begin_episode(s.scan)
        use_global = self.config.recovery_global and s.gap  # over a gap only: seconds of CPU per try
        if runner is None:
            out = self.global_without_network(s, chain) if use_global else None
            return out or Degrade()
        if not sync:
            if not runner.recovery_pending:
                stats.recoveries.attempted += 1
                runner.recovery_job(s.scan, s.points, chain.recovery_references(), s.reason, s.T_pred,
                                    use_global=use_global)
            if recovery.seeds_left(s.reason, s.gap):
                # Live, this scan cannot wait for the network: GICP from the seeds a gap allows answers it;
                # the network's re-localisation is applied only if tracking has not resumed by then.
                cand = self._matcher.over_gap(s.points, s.m, s.kf, s.dt, s.typical)
                if cand is not None:
                    return Accept(s.kf, cand, PoseSource.TRACKING, keep_velocity=s.gap,
                                  message=f"{s.reason}: GICP while the network recovery runs")
            return Degrade("network recovery queued")
        stats.recoveries.attempted += 1
        t0 = time.process_time()
        rec = runner.recovery_job(s.scan, s.points, chain.recovery_references(), s.reason, s.T_pred,
                                  use_global=use_global)
        heal.episode_cpu(time.process_time() - t0)
        heal.count_global(rec)
        if rec.best is not None:
            stats.recoveries.succeeded += 1
            heal.end_episode(rec.global_method and f"global:{rec.global_method}" or PoseSource.RECOVERY,
                             s.scan.stamp_ns)
            confirmed = self.confirmed(s, rec)
            if confirmed is not None:
                stats.recoveries.confirmed_tracking += 1
                return confirmed
            return Accept(rec.keyframe, rec.best, PoseSource.RECOVERY, message=f"{s.reason}: {rec.note}",
                          keep_velocity=s.gap, force_keyframe=recovery.anchors(s.reason, rec.keyframe, chain.newest))
        stats.recoveries.failed += 1
        if recovery.seeds_left(s.reason, s.gap):  # the network found nothing: GICP from the seeds left, then give up
            cand = self._matcher.over_gap(s.points, s.m, s.kf, s.dt, s.typical)
            if cand is not None:
                return Accept(s.kf, cand, PoseSource.TRACKING, keep_velocity=True,
                              message=f"{s.reason}: {rec.note}; GICP over the gap")
        out = self.without_prior(s, stats, consecutive_degraded)
        return out if out is not None else Degrade(rec.note)

    def confirmed(self, s: LostScan, rec: recovery.RecoveryResult) -> Optional[Accept]:
        """The tracked answer the prior rejected (``s.rejected``), when the recovery ``rec`` places the scan within
        ``confirm_translation`` / ``confirm_rotation_deg`` of it: the network, without the prior, says the sensor
        really turned (or sped up) that much, so the map's registration stands, as tracked. None: not confirmed."""
        c = self.config
        if s.rejected is None or not (c.confirm_translation > 0 and c.confirm_rotation_deg > 0):
            return None
        tracked = s.kf.pose @ s.rejected.transform
        dev = inverse(tracked) @ (rec.keyframe.pose @ rec.best.transform)
        dist, angle = float(np.linalg.norm(dev[:3, 3])), float(np.degrees(rotation_angle(dev)))
        if dist > c.confirm_translation or angle > c.confirm_rotation_deg:
            return None
        return Accept(s.kf, s.rejected, PoseSource.TRACKING,
                      message=f"{s.reason}: the network's recovery ({rec.note}) confirms the tracked answer "
                              f"({100 * dist:.1f} cm, {angle:.2f} deg apart)")

    def without_prior(self, s: LostScan, stats: EngineStats, consecutive_degraded: int) -> Optional[Accept]:
        """The prior is discredited (recovery.prior_discredited): it stays frozen while degraded, and a wrong
        velocity is rejected by its own check forever (measured on a 25 m/s drive whose first steps turned at
        70 deg/s). GICP against the keyframe, which already sits on the prior one scan back, without the prior
        check; the best fit is accepted and re-measures the velocity. None: still lost."""
        if not recovery.prior_discredited(self.config, s.reason, s.gap, consecutive_degraded):
            return None
        best = self._matcher.without_prior(s.points, s.m, s.kf, s.dt)
        if best is None:
            return None
        stats.prior_dropped += 1
        # velocity_known False: the frozen velocity is not averaged into the new one, the step alone sets it
        return Accept(s.kf, best, PoseSource.TRACKING, motion=dataclasses.replace(s.m, velocity_known=False),
                      message=f"{s.reason} for {consecutive_degraded} scans: prior dropped, GICP alone")

    def global_without_network(self, s: LostScan, chain: KeyframeChain) -> Optional[Accept]:
        """No network: global registration (KISS-Matcher) over a gap, against the last accepted scan and the
        newest keyframe; a verified answer is the scan's pose (a keyframe: it anchors what follows)."""
        heal = self._healing
        refs = chain.recovery_references()
        idx = recovery.global_references(refs)
        k, res, cost = heal.global_recovery.register(s.points, [refs[i].points for i in idx])
        rec = recovery.RecoveryResult(s.scan, s.points, s.reason, global_tried=True, global_cpu_s=cost,
                                      global_method=res.method if k >= 0 else "")
        heal.episode_cpu(cost)
        heal.count_global(rec)
        if k < 0:
            return None
        ref = refs[idx[k]]
        cand = Candidate(f"global:{res.method}", rigid(res.T), float(res.fit))
        heal.end_episode(f"global:{res.method}", s.scan.stamp_ns)
        return Accept(ref, cand, PoseSource.RECOVERY, keep_velocity=True, force_keyframe=True,
                      message=f"{s.reason}: recovered globally ({res.method}) against scan {ref.scan_index} "
                              f"(fit {res.fit:.3f}; {cost:.2f} s CPU)")

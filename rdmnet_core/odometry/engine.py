"""OdometryEngine: the algorithm, each step a call into the package's modules (see the package docstring)."""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

from ..deskew import DeskewStats, sweep_timing
from ..fit import FitConfig
from ..geometry import adjoint, inverse, rigid, rotation_angle
from ..network_jobs import Candidate
from ..types import EstimateStatus, OdometryEstimate, Registration, Scan
from . import arbitration, recovery
from .config import OdometryConfig, parse_extrinsic
from .deferred import DeferredEdge
from .estimates import ProcessResult, first_estimate, make_estimate
from .jobs import EDGE, JobRunner, network_and_tracker
from .keyframes import Keyframe, KeyframeChain, propagate_covariance, should_promote
from .local_tracking import LocalMapTracking
from .matching import Matcher
from .motion import (GapDetector, Motion, deskew_twist, prior, prior_tolerance, smoothed_velocity, stamp_order,
                     step_twist)
from .names import DegradedReason, PoseSource, SkipReason
from .preprocess import preprocess
from .stats import EngineStats
from .sweep import SweepDeskew

LOG = logging.getLogger(__package__)  # the engine's one logger, named as before the split


class OdometryEngine:
    """Turns a stream of :class:`Scan` into :class:`OdometryEstimate` (see the package docstring).

    ``registrar``: anything with ``register(src (N,3), ref (M,3)[, initial_guess]) -> Registration``. A classical
    registrar (no ``is_learned`` attribute, e.g. :class:`~rdmnet_core.registration.GicpRegistrar`) is itself the
    tracker and there is no network; a learned one (``is_learned = True``: the RDMNet ``Registrar``, or a
    :class:`~rdmnet_core.registration.RefinedRegistrar` around it, which brings its refiner's GICP) is the network.
    ``tracker``: the GICP that tracks every scan (default: ``make_tracker()``, the default ``registrar.icp``).
    ``extrinsic_base_lidar``: 4x4 T_base_lidar; None takes ``config.extrinsic_base_lidar``.
    Not thread-safe: one engine per stream; in async mode it owns one worker thread (``close()`` stops it).
    """

    def __init__(self, config: Optional[OdometryConfig] = None, registrar: Any = None,
                 extrinsic_base_lidar: Optional[np.ndarray] = None, tracker: Any = None) -> None:
        if registrar is None:
            raise ValueError("OdometryEngine needs a registrar (see rdmnet_core.registration.make_registrar)")
        self.config = c = config or OdometryConfig()
        self.registrar = registrar
        self._fit_config = FitConfig(radius=c.fit_radius)
        self._network, self._tracker, gicp = network_and_tracker(registrar, tracker)
        self._runner = None if self._network is None else JobRunner(c, self._network, gicp, self._fit_config)
        self._jobs = self._runner.local if self._runner is not None else None  # the jobs run in this process
        # Healing (and global recovery without a network) runs on the engine's thread; live, the network is the
        # worker's, so KISS-Matcher alone heals there.
        heal_methods = c.recovery_global_methods if c.edge_mode == "sync" else \
            tuple(x for x in c.recovery_global_methods if x != "network") or ("kiss_matcher",)
        self._heal_global = recovery.GlobalRecovery(heal_methods, self._network if c.edge_mode == "sync" else None)
        # The tracker's source is coarser than its references: keyframe edges are registered again at full resolution.
        # (not with tracker local_map: its own edge, from the two tracked poses, is the one arbitrated)
        self._coarse_tracker = bool(getattr(self._tracker, "coarse_source", False)) and c.tracker == "keyframe"
        # tracker local_map: the scan-to-local-map step replaces the keyframe GICP of _track (local_tracking)
        self._local_map = LocalMapTracking(c) if c.tracker == "local_map" else None
        T_bl = parse_extrinsic(c.extrinsic_base_lidar) if extrinsic_base_lidar is None \
            else np.asarray(extrinsic_base_lidar, dtype=np.float64)
        self.extrinsic_base_lidar = parse_extrinsic(T_bl.ravel())  # validates rigidity
        self._Ad_bl = adjoint(self.extrinsic_base_lidar)
        self._every_scan = c.network_every_scan and self._network is not None
        self._use_prior = c.prior_mode != "none"
        # (the prior as initial_guess is the tracker's, or the registrar's in network_every_scan mode)
        self._matcher = Matcher(c, self._tracker, use_initial_guess=c.prior_mode == "auto")
        var_t, var_r = c.sigma_translation**2, np.radians(c.sigma_rotation_deg) ** 2
        self._nominal_cov = np.diag([var_t] * 3 + [var_r] * 3)
        self.reset()

    @property
    def deskew_stats(self) -> DeskewStats:
        """Scans by deskewing time source since the last reset (summary.json, /diagnostics)."""
        return self._sweeps.stats

    # ------------------------------------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Forget everything: the next scan starts a new trajectory at the origin (pending network jobs are
        abandoned: their results are dropped)."""
        c = self.config
        self._stats = EngineStats()
        if self._runner is not None:
            self._runner.reset(self._stats)
        self._chain = KeyframeChain(c, self.extrinsic_base_lidar, self._fit_config)
        self._motion: Optional[Motion] = None
        self._consecutive_degraded = 0
        self._deferred_edge: Optional[DeferredEdge] = None
        self._last_tracked_stamp = -1
        self._gaps = GapDetector(c)
        self._sweeps = SweepDeskew(c.deskew)
        self._heal: Optional[recovery.HealState] = None
        self._episode: Optional[Dict[str, Any]] = None  # the lost stretch under way (stats heals.episodes)
        if self._local_map is not None:
            self._local_map.reset()

    def close(self) -> None:
        """Stop the async worker (pending jobs finish, their results are dropped)."""
        if self._runner is not None:
            self._runner.close()

    @property
    def stats(self) -> Dict[str, Any]:
        """Counters since the last reset (a copy; every key is documented in :class:`.stats.EngineStats`), with
        ``skipped_total``, ``pending_jobs``, ``network`` (where the network runs; edge_mode process: its process's
        state, which survives reset(): jobs.JobRunner.network_stats) and ``deskew``."""
        runner = self._runner
        return self._stats.as_dict(pending_jobs=runner.pending if runner is not None else 0,
                                   network=runner.network_stats() if runner is not None else None,
                                   deskew=self._sweeps.stats.as_dict())

    def keyframe_poses(self) -> np.ndarray:
        """(K, 4, 4) base-frame poses of the keyframes (the last ``keyframe_history``), corrected by late edges."""
        return self._chain.keyframe_pose_stack()

    def newest_keyframe_pose(self) -> Optional[np.ndarray]:
        """Base-frame pose of the newest keyframe (without stacking the whole history as keyframe_poses does)."""
        return self._chain.newest_keyframe_pose()

    def trajectory(self) -> Tuple[np.ndarray, np.ndarray]:
        """(stamps_ns, (N,4,4) base poses) of the last ``pose_history`` estimates; empty when history is off."""
        return self._chain.trajectory(self.config.pose_history)

    @property
    def keyframe_buffer(self) -> Tuple[Keyframe, ...]:
        return tuple(self._chain.keyframes)

    def process(self, scan: Scan) -> ProcessResult:
        """Register one scan; returns its estimate, or the reason it was skipped (counted in ``stats``)."""
        self._apply_finished_jobs()
        c, m, raw, timing = self.config, self._motion, scan, None
        if c.deskew.enabled:
            # The pose belongs to the sweep's reference instant: every stamp below (order checks, dt, the output)
            # is that instant's. With ``reference: stamp`` (default) the offset is 0: the input stamp, exactly.
            timing = sweep_timing(scan, c.deskew)
            if timing.reference_offset_ns:
                scan = dataclasses.replace(scan, stamp_ns=scan.stamp_ns + timing.reference_offset_ns)
        jump = stamp_order(m, scan.stamp_ns, c)
        if jump == SkipReason.STAMP:
            return self._skip(scan, jump, f"stamp {scan.stamp_ns} <= last {m.stamp_ns}")
        self._sweeps.begin()
        if timing is not None:
            scan, timing = self._sweeps.deskew(raw, m, scan.stamp_ns, timing)
        points, reason = self._preprocess(scan)
        if reason:
            return self._skip(scan, reason, f"{len(scan)} raw points")
        self._stats.processed += 1
        if m is None:
            return ProcessResult(self._initialize(scan, points))
        if self._every_scan:
            return ProcessResult(self._track_every_scan(scan, points, m))
        if self._local_map is not None:
            self._raw_points = scan.points  # deskewed, before the voxel filter: the local map's scale
        return ProcessResult(self._track(scan, points, m, jump))

    # ------------------------------------------------------------------------------------------------ input
    # (_deskew_twist and _prior_tolerance: the engine's own settings applied, as tests call them)
    def _deskew_twist(self, m: Motion, dt: float) -> np.ndarray:
        return deskew_twist(self.config.deskew, m, dt)

    def _prior_tolerance(self, m: Motion, dt: float) -> Tuple[float, float]:
        return prior_tolerance(self.config, m, dt)

    def _prior(self, m: Motion, dt: float) -> np.ndarray:
        return prior(m, dt, self.config.max_prior_dt)

    def _skip(self, scan: Scan, reason: str, detail: str) -> ProcessResult:
        EngineStats.count(self._stats.skipped, reason)
        LOG.warning("skipped scan %d (stamp %d): %s (%s)", scan.index, scan.stamp_ns, reason, detail)
        return ProcessResult(skipped_reason=reason)

    def _preprocess(self, scan: Scan) -> Tuple[Optional[np.ndarray], str]:
        return preprocess(scan.points, self.config, self._stats)

    def _initialize(self, scan: Scan, points: np.ndarray) -> OdometryEstimate:
        cov = np.eye(6) * 1e-9  # the origin by definition; kept positive definite for consumers that invert
        self._motion = Motion.start(scan.stamp_ns, cov)
        self._push_keyframe(scan, np.eye(4), cov, points)
        return self._publish(first_estimate(scan, cov))

    # ------------------------------------------------------------------------------------------------ tracking
    def _track(self, scan: Scan, points: np.ndarray, m: Motion, jump: str) -> OdometryEstimate:
        c = self.config
        kf = self._chain.newest
        dt = (scan.stamp_ns - m.stamp_ns) * 1e-9
        T_pred = self._prior(m, dt)
        gap, typical = self._gaps.step(dt, jump)
        if gap:  # the prior is no guide over a gap: the network recovers without it (below), else GICP seeds
            if jump:
                self._stats.stamp_jumps.back += 1
            else:
                self._stats.stamp_jumps.gap += 1
            reason, reg, cand = gap, None, None
            if self._network is None:
                cand = self._matcher.over_gap(points, m, kf, dt, typical)
                reason = "" if cand is not None else gap
                reg = cand.registration if cand is not None else None
        elif not m.velocity_known and self._network is not None:
            # No velocity yet: GICP from the identity converges to a wrong minimum once scans are metres apart
            # (a 9 m step scores 0.33, as a right answer may), so the network registers this one prior-free.
            reason, reg, cand = DegradedReason.NO_PRIOR, None, None
        elif self._local_map is not None:
            # (the deskew refinement is the keyframe GICP's: not here, the map's registration is the answer)
            lm = self._local_map
            cand, reg, reason = lm.track(self._raw_points, points, scan.stamp_ns, kf, T_pred, m, dt)
            if cand is not None and cand.fit < c.min_fit:
                reason = DegradedReason.FIT
            if lm.still_at(scan.stamp_ns):
                self._stats.still_scans += 1
                if reason:  # standing still, the prior (no motion) is the pose: no recovery, no re-anchor
                    return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg, note="still: no recovery")
            if not reason:
                est = self._accept(scan, points, m, kf, cand, dt, PoseSource.TRACKING)
                lm.accepted(points, self._chain.newest)
                return est
        else:
            guess = rigid(inverse(kf.pose) @ T_pred) if self._use_prior else np.eye(4)
            cand, reg, reason = self._matcher.seeded(self._tracker, "tracking", points, kf, guess, T_pred, m, dt)
            if cand is not None and c.deskew.refine and self._sweeps.sweep is not None and m.velocity_known:
                cand, points = self._sweeps.refine(self._matcher, self._preprocess, cand, points, kf, T_pred, m, dt)
            if cand is not None and cand.fit < c.min_fit:
                reason = DegradedReason.FIT
        if gap and reason:  # degraded over a gap: one typical step of the prior, never a long extrapolation
            T_pred = self._prior(m, typical)
        if reason:
            return self._lost(scan, points, m, kf, T_pred, dt, reason, reg, gap=bool(gap), typical=typical)
        return self._accept(scan, points, m, kf, cand, dt, PoseSource.TRACKING, keep_velocity=bool(gap))

    def _track_every_scan(self, scan: Scan, points: np.ndarray, m: Motion) -> OdometryEstimate:
        """network_every_scan: the registrar (network, refined) registers every scan against the keyframe."""
        kf = self._chain.newest
        dt = (scan.stamp_ns - m.stamp_ns) * 1e-9
        T_pred = self._prior(m, dt)
        guess = rigid(inverse(kf.pose) @ T_pred) if self._use_prior else np.eye(4)
        cand, reg, reason = self._matcher.seeded(self.registrar, "network", points, kf, guess, T_pred, m, dt)
        if reason:
            return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg)
        return self._accept(scan, points, m, kf, cand, dt, PoseSource.NETWORK)  # no edge: the network made this one

    def _accept(self, scan: Scan, points: np.ndarray, m: Motion, kf: Keyframe, cand: Candidate, dt: float,
                source: str, message: str = "", keep_velocity: bool = False,
                force_keyframe: bool = False) -> OdometryEstimate:
        """A pose from ``cand`` (scan -> ``kf``) is accepted: update the chain, promote, arbitrate the edge."""
        c = self.config
        dt_ok = 0.0 < dt <= c.max_prior_dt
        measured = dt_ok and not keep_velocity  # a gap or a stamp jump measures no velocity
        velocity = smoothed_velocity(m, step_twist(m, rigid(kf.pose @ cand.transform), dt, measured),
                                     c.velocity_smoothing)
        # Standing still (tracker local_map) promotes nothing: a keyframe would only chain the still noise.
        still = self._local_map is not None and self._local_map.still_at(scan.stamp_ns) and not force_keyframe
        is_kf = force_keyframe or (not still and should_promote(c, cand.transform, velocity, dt if dt_ok else 0.1))
        coarse = self._coarse_tracker
        # Live (async / process), a new keyframe's edge work waits until its pose is out (run_deferred).
        defer = (is_kf and source == PoseSource.TRACKING and c.edge_mode != "sync"
                 and (coarse or self._network is not None))
        if is_kf and self._deferred_edge is not None:
            # The last keyframe's edge is still pending (run_deferred kept yielding to arriving scans): it comes
            # first, and it moves ``kf``, to which this scan's pose is relative.
            self.run_deferred()
        if is_kf and source == PoseSource.TRACKING and coarse and not defer:
            cand = self._matcher.full_resolution_edge(points, kf, cand, self._stats.edges)
        pose = rigid(kf.pose @ cand.transform)  # kf or cand may have changed above
        step = step_twist(m, pose, dt, measured)
        velocity = smoothed_velocity(m, step, c.velocity_smoothing)
        reg = cand.registration
        confidence = reg.confidence if reg is not None else cand.fit
        rel_cov = self._nominal_cov / float(np.clip(confidence, c.min_quality, 1.0))
        cov = propagate_covariance(kf.covariance, kf.pose, rel_cov)
        self._stats.registered += 1
        self._consecutive_degraded = 0
        self._last_tracked_stamp = scan.stamp_ns
        edge_note = ""
        if is_kf:
            new_kf = self._push_keyframe(scan, pose, cov, points)
            if defer:
                self._deferred_edge = DeferredEdge(kf, new_kf, cand, points)
            elif self._network is not None and source == PoseSource.TRACKING:
                edge = self._runner.edge_job(kf, new_kf, cand)
                if edge is not None:  # sync: arbitrated now, before the pose is published
                    if self._apply_edge(edge, late=False):
                        source, pose = PoseSource.EDGE, new_kf.pose.copy()
                        reg, cand = edge.best.registration or reg, edge.best
                    edge_note = edge.note
        message = "; ".join(x for x in (message, reg.message if reg is not None else "", edge_note) if x)
        est = self._estimate(scan, pose, cov, rel_cov, m, dt, EstimateStatus.OK, is_kf, reg, message,
                             source=source, keyframe=kf, fit=cand.fit)
        self._motion = m.moved(scan.stamp_ns, pose, cov, est.pose, good=True, velocity=velocity,
                               velocity_known=m.velocity_known or measured,
                               step_rate=None if step is None else step[3:])
        self._chain.last_accepted = None if is_kf else (scan, pose, cov, points)
        if self._motion.velocity_known:
            self._sweeps.redeskew_keyframes(self._chain.keyframes, velocity, self._preprocess, self._fit_config)
        return est

    # ------------------------------------------------------------------------------------------------ network edges
    def run_deferred(self, yield_to: Optional[Callable[[], bool]] = None) -> bool:
        """Live modes (async / process): the work a new keyframe left for after its pose was published (see
        :mod:`.deferred`). Before its second step it stops whenever ``yield_to()`` says a scan is waiting, and goes
        on at the next call: the scans tracked in between are relative to the keyframe and move with it. The node
        calls it after each publish; the next keyframe and ``drain`` finish it otherwise. Returns whether the
        newest keyframe moved."""
        d = self._deferred_edge
        if d is None:
            return False
        d.prepare(self._tracker if self._coarse_tracker else None)
        if yield_to is not None and yield_to():
            return False
        self._deferred_edge = None
        cand, moved = d.tracking, False
        if self._coarse_tracker:
            cand, moved = d.full_resolution(self._matcher, self._chain, self._motion, self._stats.edges)
        if self._network is not None:
            self._runner.edge_job(d.previous, d.keyframe, cand)  # queued: applied when it finishes
        return moved

    def _apply_edge(self, edge: arbitration.EdgeResult, late: bool) -> bool:
        """Count the arbitration; when the network won, move the keyframe (and, if late, everything after it)."""
        return arbitration.apply_edge(edge, self._chain, self._stats.edges, late, self._motion)

    def start_workers(self) -> None:
        """Start the network's child process now (edge_mode process), not at the first keyframe: loading it
        takes seconds. A no-op in the other modes."""
        if self._runner is not None:
            self._runner.start()

    def drain(self, timeout: Optional[float] = None) -> None:
        """async / process: wait for every queued network job and apply it (end of a stream, tests)."""
        self.run_deferred()
        if self._runner is not None:
            self._runner.wait(timeout)
        self._apply_finished_jobs()

    def _apply_finished_jobs(self) -> None:
        """async / process: fold in the edges and recoveries that finished since the last scan, in order; then
        (every mode) a healing attempt when one is due."""
        self._heal_step()
        if self._runner is None:
            return
        for kind, result in self._runner.finished():
            if kind == EDGE:
                self._apply_edge(result, late=True)
            else:
                self._apply_recovery_late(result)

    def _apply_recovery_late(self, rec: recovery.RecoveryResult) -> None:
        self._count_global(rec)
        if not recovery.applies_late(rec, self._stats.recoveries, self._last_tracked_stamp):
            return
        self._end_episode(rec.global_method and f"global:{rec.global_method}" or PoseSource.RECOVERY,
                          rec.scan.stamp_ns)
        pose = rigid(rec.keyframe.pose @ rec.best.transform)
        cov = propagate_covariance(rec.keyframe.covariance, rec.keyframe.pose, self._nominal_cov)
        self._push_keyframe(rec.scan, pose, cov, rec.points)
        self._motion = self._motion.moved(rec.scan.stamp_ns, pose, cov, self._chain.to_base(pose), good=True)
        self._consecutive_degraded = 0
        LOG.info("late %s", rec.note)

    # ------------------------------------------------------------------------------------------------ lost tracking
    def _lost(self, scan: Scan, points: np.ndarray, m: Motion, kf: Keyframe, T_pred: np.ndarray, dt: float,
              reason: str, reg: Optional[Registration], gap: bool = False,
              typical: float = 0.1) -> OdometryEstimate:
        """Tracking failed (rejected, poor fit, a gap, a stamp jump): recover with the network, else degrade (unless
        the prior itself is discredited: :meth:`_without_prior`)."""
        sync = self.config.edge_mode == "sync"
        if self._network is None or not sync:
            # No network, or one whose recovery arrives later: a discredited prior is dropped now.
            est = self._without_prior(scan, points, m, kf, dt, reason, gap)
            if est is not None:
                return est
        if reason != DegradedReason.NO_PRIOR:  # the second scan of a stream is not lost
            self._begin_episode(scan)
        use_global = self.config.recovery_global and gap  # over a gap only: seconds of CPU per try
        if self._network is None:
            est = self._global_without_network(scan, points, m, dt, reason) if use_global else None
            return est or self._degrade(scan, points, m, kf, T_pred, dt, reason, reg)
        if not sync:
            if not self._runner.recovery_pending:
                self._stats.recoveries.attempted += 1
                self._runner.recovery_job(scan, points, self._chain.recovery_references(), reason, T_pred,
                                          use_global=use_global)
            if recovery.seeds_left(reason, gap):
                # Live, this scan cannot wait for the network: GICP from the seeds a gap allows answers it;
                # the network's re-localisation is applied only if tracking has not resumed by then.
                cand = self._matcher.over_gap(points, m, kf, dt, typical)
                if cand is not None:
                    return self._accept(scan, points, m, kf, cand, dt, PoseSource.TRACKING, keep_velocity=gap,
                                        message=f"{reason}: GICP while the network recovery runs")
            return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg, note="network recovery queued")
        self._stats.recoveries.attempted += 1
        t0 = time.process_time()
        rec = self._runner.recovery_job(scan, points, self._chain.recovery_references(), reason, T_pred,
                                        use_global=use_global)
        self._episode_cpu(time.process_time() - t0)
        self._count_global(rec)
        if rec.best is not None:
            self._stats.recoveries.succeeded += 1
            self._end_episode(rec.global_method and f"global:{rec.global_method}" or PoseSource.RECOVERY,
                              scan.stamp_ns)
            return self._accept(scan, points, m, rec.keyframe, rec.best, dt, PoseSource.RECOVERY,
                                message=f"{reason}: {rec.note}", keep_velocity=gap,
                                force_keyframe=recovery.anchors(reason, rec.keyframe, self._chain.newest))
        self._stats.recoveries.failed += 1
        if recovery.seeds_left(reason, gap):  # the network found nothing: GICP from the seeds left, then give up
            cand = self._matcher.over_gap(points, m, kf, dt, typical)
            if cand is not None:
                return self._accept(scan, points, m, kf, cand, dt, PoseSource.TRACKING, keep_velocity=True,
                                    message=f"{reason}: {rec.note}; GICP over the gap")
        est = self._without_prior(scan, points, m, kf, dt, reason, gap)
        if est is not None:
            return est
        return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg, note=rec.note)

    def _without_prior(self, scan: Scan, points: np.ndarray, m: Motion, kf: Keyframe, dt: float, reason: str,
                       gap: bool) -> Optional[OdometryEstimate]:
        """The prior is discredited (recovery.prior_discredited): it stays frozen while degraded, and a wrong
        velocity is rejected by its own check forever (measured on a 25 m/s drive whose first steps turned at
        70 deg/s). GICP against the keyframe, which already sits on the prior one scan back, without the prior
        check; the best fit is accepted and re-measures the velocity. None: still lost."""
        if not recovery.prior_discredited(self.config, reason, gap, self._consecutive_degraded):
            return None
        best = self._matcher.without_prior(points, m, kf, dt)
        if best is None:
            return None
        self._stats.prior_dropped += 1
        # velocity_known False: the frozen velocity is not averaged into the new one, the step alone sets it
        return self._accept(scan, points, dataclasses.replace(m, velocity_known=False), kf, best, dt,
                            PoseSource.TRACKING,
                            message=f"{reason} for {self._consecutive_degraded} scans: prior dropped, GICP alone")

    def _degrade(self, scan: Scan, points: np.ndarray, m: Motion, kf: Keyframe, T_pred: np.ndarray, dt: float,
                 reason: str, reg: Optional[Registration], note: str = "") -> OdometryEstimate:
        """The scan gets the prior's pose, DEGRADED, with inflated covariance; the keyframe is re-anchored on the
        prior when recovery.reanchors says so (the last resort)."""
        self._stats.degraded += 1
        EngineStats.count(self._stats.degraded_reasons, reason)
        self._consecutive_degraded += 1
        rel_cov = self._nominal_cov * self.config.degraded_inflation
        cov = propagate_covariance(m.covariance, m.pose, rel_cov)
        message = f"{reason}: kept the motion prior ({self._consecutive_degraded} consecutive)"
        if note:
            message += f"; {note}"
        if reg is not None and reg.message:
            message += f"; registrar: {reg.message}"
        LOG.warning("scan %d degraded: %s", scan.index, message)
        is_kf = recovery.reanchors(self.config, inverse(kf.pose) @ T_pred, self._consecutive_degraded)
        source = PoseSource.PRIOR
        if is_kf:
            self._stats.keyframe_resets += 1
            refs = self._chain.recovery_references()  # before the push: the chain's last good poses
            anchored = self._push_keyframe(scan, T_pred, cov, points)
            self._keep_for_healing(refs, anchored)
            message += "; keyframe re-anchored on the prior (last resort)"
            source = PoseSource.REANCHOR
        est = self._estimate(scan, T_pred, cov, rel_cov, m, dt, EstimateStatus.DEGRADED, is_kf, reg, message,
                             source=source, keyframe=kf, degraded_reason=reason)
        self._motion = m.moved(scan.stamp_ns, T_pred, cov, est.pose, good=False)
        return est

    # ------------------------------------------------------------------------------------------------ healing
    def _global_without_network(self, scan: Scan, points: np.ndarray, m: Motion, dt: float,
                                reason: str) -> Optional[OdometryEstimate]:
        """No network: global registration (KISS-Matcher) over a gap, against the last accepted scan and the
        newest keyframe; a verified answer is the scan's pose (a keyframe: it anchors what follows)."""
        refs = self._chain.recovery_references()
        idx = recovery.global_references(refs)
        k, res, cost = self._heal_global.register(points, [refs[i].points for i in idx])
        rec = recovery.RecoveryResult(scan, points, reason, global_tried=True, global_cpu_s=cost,
                                      global_method=res.method if k >= 0 else "")
        self._episode_cpu(cost)
        self._count_global(rec)
        if k < 0:
            return None
        ref = refs[idx[k]]
        cand = Candidate(f"global:{res.method}", rigid(res.T), float(res.fit))
        self._end_episode(f"global:{res.method}", scan.stamp_ns)
        return self._accept(scan, points, m, ref, cand, dt, PoseSource.RECOVERY, keep_velocity=True,
                            force_keyframe=True,
                            message=f"{reason}: recovered globally ({res.method}) against scan {ref.scan_index} "
                                    f"(fit {res.fit:.3f}; {cost:.2f} s CPU)")

    def _count_global(self, rec: recovery.RecoveryResult) -> None:
        g = self._stats.global_recovery
        if not rec.global_tried:
            return
        g.attempted += 1
        g.cpu_s += rec.global_cpu_s
        if rec.global_method:
            g.succeeded += 1
            EngineStats.count(g.won, rec.global_method)
        else:
            g.failed += 1

    def _keep_for_healing(self, refs: Tuple[Keyframe, ...], anchored: Keyframe) -> None:
        """The keyframe was re-anchored on the prior: keep the references from before (first re-anchoring of the
        stretch only: later ones already sit on the prior) and heal from ``anchored`` on."""
        n = self.config.heal_references
        if n <= 0:
            self._end_episode("reanchored", anchored.stamp_ns)  # no verified pose will come: the prior's error stays
            return
        if self._heal is None:
            self._heal = recovery.HealState(recovery.healing_references(refs, n), anchored.kf_id)
            self._stats.heals.pending = 1
        else:
            self._heal.after_kf_id = anchored.kf_id

    def _heal_step(self) -> None:
        """One bounded healing attempt when due (recovery.heal_due): the newest keyframe registered globally
        against the kept references, newest first; a verified answer moves the chain from the re-anchored keyframe
        on (and the motion state) in one step, as a late network edge does."""
        h, c, st = self._heal, self.config, self._stats.heals
        if h is None:
            if self._episode is not None and self._consecutive_degraded == 0 and self._motion is not None:
                self._end_episode(PoseSource.TRACKING, self._last_tracked_stamp)  # tracking came back alone
            return
        kf = self._chain.newest
        if not recovery.heal_due(c, h, kf):
            return
        h.tried_kf_id, h.attempts = kf.kf_id, h.attempts + 1
        h.next_stamp_ns = kf.stamp_ns + int(c.heal_min_interval_s * 1e9)
        st.attempted += 1
        k, res, cost = self._heal_global.register(kf.points, [r.points for r in h.references])
        st.cpu_s += cost
        self._episode_cpu(cost)
        if k >= 0:
            ref = h.references[k]
            delta = rigid(ref.pose @ res.T) @ inverse(kf.pose)
            self._chain.correct_after(h.after_kf_id, delta, self._motion)
            st.succeeded += 1
            LOG.info("healed: keyframe %d (scan %d) registered globally (%s, fit %.3f) against scan %d from before "
                     "the gap; chain moved %.2f m / %.2f deg", kf.kf_id, kf.scan_index, res.method, res.fit,
                     ref.scan_index, float(np.linalg.norm(delta[:3, 3])), float(np.degrees(rotation_angle(delta))))
            self._end_episode("heal", kf.stamp_ns)
        elif h.attempts >= c.heal_max_attempts:
            st.abandoned += 1
            LOG.warning("healing given up after %d keyframes: the chain keeps the prior's error", h.attempts)
            self._end_episode("abandoned", kf.stamp_ns)
        else:
            return
        self._heal, st.pending = None, 0

    def _begin_episode(self, scan: Scan) -> None:
        if self._episode is None:
            self._episode = {"scan": scan.index, "stamp_ns": scan.stamp_ns, "cpu_s": 0.0}

    def _episode_cpu(self, seconds: float) -> None:
        if self._episode is not None:
            self._episode["cpu_s"] += seconds

    def _end_episode(self, verified_by: str, stamp_ns: int) -> None:
        """The lost stretch is over (a verified pose, or healing given up): reported in stats heals.episodes."""
        ep, self._episode = self._episode, None
        if ep is None or (self._heal is not None and verified_by in (PoseSource.RECOVERY, PoseSource.TRACKING)):
            self._episode = ep if self._heal is not None else None  # healing still decides this stretch
            return
        eps = self._stats.heals.episodes
        eps.append({"scan": ep["scan"], "verified_by": str(verified_by),
                    "after_s": round(max(0.0, (stamp_ns - ep["stamp_ns"]) * 1e-9), 3),
                    "cpu_s": round(ep["cpu_s"], 3)})
        del eps[:-16]

    # ------------------------------------------------------------------------------------------------ bookkeeping
    def _push_keyframe(self, scan: Scan, pose: np.ndarray, cov: np.ndarray, points: np.ndarray) -> Keyframe:
        blind = self._sweeps.blind_raw
        kf = self._chain.push(scan, pose, cov, points, kf_id=self._stats.keyframes,
                              raw=blind if blind is not None and blind.index == scan.index else None)
        self._stats.keyframes += 1
        return kf

    def _estimate(self, scan: Scan, pose: np.ndarray, cov: np.ndarray, rel_cov: np.ndarray, m: Motion, dt: float,
                  status: EstimateStatus, is_kf: bool, reg: Optional[Registration], message: str, source: str,
                  keyframe: Optional[Keyframe] = None, fit: float = float("nan"),
                  degraded_reason: str = "") -> OdometryEstimate:
        est = make_estimate(scan, self._chain.to_base(pose), cov, rel_cov, m, dt, self.config.max_prior_dt,
                            self._Ad_bl, status, is_kf, reg, message, source, keyframe, fit, degraded_reason)
        return self._publish(est)

    def _publish(self, est: OdometryEstimate) -> OdometryEstimate:
        """Count the estimate's pose source and keep its pose for trajectory()."""
        EngineStats.count(self._stats.pose_sources, est.pose_source)
        if self.config.pose_history > 0:
            self._chain.poses.append((est.stamp_ns, est.pose.copy()))
        return est

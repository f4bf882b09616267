"""OdometryEngine: the algorithm, each step a call into the package's modules (see the package docstring)."""
from __future__ import annotations

import dataclasses
import logging
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

from ..deskew import DeskewStats, sweep_timing
from ..fit import FitConfig
from ..geometry import adjoint, inverse, rigid
from ..network_jobs import Candidate
from ..tracking.scale import median_range, scaled_gicp_config, tracker_scale
from ..types import EstimateStatus, OdometryEstimate, Registration, Scan
from . import recovery
from .config import OdometryConfig, parse_extrinsic
from .estimates import ProcessResult, first_estimate, make_estimate
from .healing import Healing
from .jobs import EDGE, JobRunner, network_and_tracker
from .keyframes import Keyframe, KeyframeChain, propagate_covariance, should_promote
from .late import KeyframeEdges, late_recovery
from .local_tracking import LocalMapTracking
from .lost import Degrade, LostScan, LostTracking
from .matching import Matcher
from .motion import (GapDetector, Motion, deskew_twist, prior, prior_tolerance, smoothed_velocity, stamp_order,
                     step_twist)
from .names import DegradedReason, PoseSource, SkipReason
from .preprocess import preprocess
from .standstill import KeyframeTracking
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
    ``prepared_keyframes``: prepared keyframe clouds the network's edge jobs keep (0: off; the same poses either
    way, rdmnet_core.network_jobs.PreparedKeyframes).
    Not thread-safe: one engine per stream; in async mode it owns one worker thread (``close()`` stops it).
    """

    def __init__(self, config: Optional[OdometryConfig] = None, registrar: Any = None,
                 extrinsic_base_lidar: Optional[np.ndarray] = None, tracker: Any = None,
                 prepared_keyframes: int = 2) -> None:
        if registrar is None:
            raise ValueError("OdometryEngine needs a registrar (see rdmnet_core.registration.make_registrar)")
        self.config = c = config or OdometryConfig()
        self.registrar = registrar
        self._fit_config = FitConfig(radius=c.fit_radius)
        self._network, self._tracker, gicp = network_and_tracker(registrar, tracker)
        # The tracker's source is coarser than its references (keyframe), or its edge is the chain of scan-to-map poses
        # (local_map): keyframe edges are registered again pairwise at full resolution (full_resolution_edges); live,
        # by the network's edge jobs (with the tracker's GICP config), not on the tracking thread.
        coarse = bool(getattr(self._tracker, "coarse_source", False)) and c.full_resolution_edges
        self._runner = None if self._network is None else JobRunner(
            c, self._network, gicp, self._fit_config, prepared_keyframes,
            edge_gicp_config=getattr(self._tracker, "config", None) if coarse else None)
        self._jobs = self._runner.local if self._runner is not None else None  # the jobs run in this process
        self._healing = Healing(c, self._network)  # the healing store and the lost stretches (healing)
        # tracker local_map: the scan-to-local-map step replaces the keyframe GICP of _track (local_tracking)
        self._local_map = LocalMapTracking(c) if c.tracker == "local_map" else None
        self._edge_icp_base = getattr(self._tracker, "config", None)  # the keyframe GICP before any scaling
        # tracker keyframe: its sizes from the scene's range, and its still state (standstill)
        self._keyframe = KeyframeTracking(c, self._tracker) if c.tracker == "keyframe" else None
        T_bl = parse_extrinsic(c.extrinsic_base_lidar) if extrinsic_base_lidar is None \
            else np.asarray(extrinsic_base_lidar, dtype=np.float64)
        self.extrinsic_base_lidar = parse_extrinsic(T_bl.ravel())  # validates rigidity
        self._Ad_bl = adjoint(self.extrinsic_base_lidar)
        self._every_scan = c.network_every_scan and self._network is not None
        self._use_prior = c.prior_mode != "none"
        # (the prior as initial_guess is the tracker's, or the registrar's in network_every_scan mode)
        self._matcher = Matcher(c, self._tracker, use_initial_guess=c.prior_mode == "auto")
        self._lost_policy = LostTracking(c, self._matcher, self._runner, self._healing)
        self._edges = KeyframeEdges(c, self._runner, self._matcher, self._tracker, coarse)
        self._full_resolution = coarse  # local_map: per stream, by its scale (_scale_edge_gicp)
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
        self._edges.reset(self._chain, self._stats)  # (the deferred edge pending is dropped)
        self._last_tracked_stamp = -1
        self._gaps = GapDetector(c)
        self._sweeps = SweepDeskew(c.deskew)
        self._healing.reset(self._stats)
        if self._local_map is not None:
            self._local_map.reset()
        if self._keyframe is not None:
            self._keyframe.reset()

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

    def keyframe_poses(self, last: Optional[int] = None) -> np.ndarray:
        """(K, 4, 4) base-frame poses of the keyframes (the last ``keyframe_history``; ``last``: only the newest
        that many), corrected by late edges."""
        return self._chain.keyframe_pose_stack(last)

    def take_moved_keyframes(self) -> int:
        """How many of the newest keyframe poses late corrections (edges, healing) moved since the last call: a
        sink that mirrors keyframe_poses() rewrites that tail only (the node's ``rdmnet/keyframes``)."""
        return self._chain.take_moved_tail()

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
        if m is None and self._keyframe is not None:
            self._keyframe.derive(scan.points)  # the first scan sets the scale of the stream
        if m is None and self._local_map is not None:
            self._scale_edge_gicp(scan.points)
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
        c = self._keyframe.preprocess_config if self._keyframe is not None else self.config
        return preprocess(scan.points, c, self._stats)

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
        elif not m.velocity_known and self._network is not None and not self._still_start(points, m, kf, T_pred, dt):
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
            kt = self._keyframe
            if kt is not None and not reason:
                cand = kt.track(scan.stamp_ns, kf, cand, points)
                self._stats.still_scans += int(kt.still_at(scan.stamp_ns))
            elif kt is not None and kt.still and (not c.degraded_reanchor_after
                                                  or self._consecutive_degraded + 1 < c.degraded_reanchor_after):
                # standing still, the pose where it stands is the prior: no recovery, no re-anchor (yet)
                self._stats.still_scans += 1
                return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg, note="still: no recovery")
        if gap and reason:  # degraded over a gap: one typical step of the prior, never a long extrapolation
            T_pred = self._prior(m, typical)
        if reason:
            rejected = self._local_map.rejected if self._local_map is not None and not gap else None
            return self._lost(scan, points, m, kf, T_pred, dt, reason, reg, gap=bool(gap), typical=typical,
                              rejected=rejected)
        return self._accept(scan, points, m, kf, cand, dt, PoseSource.TRACKING, keep_velocity=bool(gap))

    def _scale_edge_gicp(self, raw: np.ndarray) -> None:
        """tracker local_map: the keyframe GICP (full-resolution edges; GICP over gaps) sized to this stream's scene
        from its first scan, by the keyframe tracker's rule (``scale_reference_range``, ``scale_exponent``,
        ``min_scale``); the tracker's own settings are the base."""
        c, base = self.config, self._edge_icp_base
        if base is None or not hasattr(self._tracker, "reconfigure"):
            return
        lm = c.local_map
        median = median_range(raw, lm.min_range, lm.max_range, lm.min_points)
        if median is None:
            return  # too few points to say (the scan is skipped): the next first scan decides
        s = tracker_scale(median, c.scale_reference_range, c.min_scale, c.scale_exponent)
        cfg = scaled_gicp_config(base, s)
        full = self._full_resolution and s >= c.full_resolution_min_scale
        if cfg != self._tracker.config or full != self._edges.coarse:
            LOG.info("keyframe GICP scale %.3f: downsampling %.3f m, correspondence %.3f m; full-resolution "
                     "edges %s", s, cfg.downsampling_resolution, cfg.max_correspondence_distance,
                     "on" if full else f"off (scale below {c.full_resolution_min_scale:g})")
        self._tracker.reconfigure(cfg)
        self._edges.coarse = full  # the one switch: the runner registers full-resolution edges only when asked
        if self._runner is not None:
            self._runner.set_edge_gicp_config(cfg)

    def _still_start(self, points: np.ndarray, m: Motion, kf: Keyframe, T_pred: np.ndarray, dt: float) -> bool:
        """The second scan (no velocity yet): the tracker from no motion says the sensor stands still
        (standstill.KeyframeTracking.still_start, local_tracking.LocalMapTracking.still_start), so it is tracked as
        any other scan; the network's prior-free registration is for a sensor that moved."""
        if self._local_map is not None:
            return self._local_map.still_start(self._raw_points, points, kf, T_pred)
        kt = self._keyframe
        if kt is None or kt.state is None:
            return False
        guess = rigid(inverse(kf.pose) @ T_pred)
        cand, _, reason = self._matcher.seeded(self._tracker, "tracking", points, kf, guess, T_pred, m, dt)
        return not reason and kt.still_start(cand)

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
        # Standing still (either tracker) promotes nothing: a keyframe would only chain the still noise.
        still = not force_keyframe and any(t is not None and t.still_at(scan.stamp_ns)
                                           for t in (self._local_map, self._keyframe))
        is_kf = force_keyframe or (not still and should_promote(c, cand.transform, velocity, dt if dt_ok else 0.1))
        defer = is_kf and self._edges.defers(source)
        if is_kf:
            cand = self._edges.before_push(points, kf, cand, source, defer, self._motion)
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
            edge = self._edges.after_push(kf, new_kf, cand, points, source, defer)
            if edge is not None:  # sync: arbitrated now, before the pose is published
                if self._edges.apply(edge, late=False, motion=self._motion):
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
        return self._edges.run_deferred(self._motion, yield_to)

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
        self._healing.step(self._chain, self._motion, self._consecutive_degraded, self._last_tracked_stamp)
        for kind, result in self._runner.finished() if self._runner is not None else ():
            if kind == EDGE:
                self._edges.apply(result, late=True, motion=self._motion)
            elif late_recovery(result, self._healing, self._stats, self._last_tracked_stamp):
                self._apply_recovery_late(result)

    def _apply_recovery_late(self, rec: recovery.RecoveryResult) -> None:
        """A recovery that finished after its scan re-anchors the chain on its answer (late_recovery said so)."""
        pose = rigid(rec.keyframe.pose @ rec.best.transform)
        cov = propagate_covariance(rec.keyframe.covariance, rec.keyframe.pose, self._nominal_cov)
        self._push_keyframe(rec.scan, pose, cov, rec.points)
        self._motion = self._motion.moved(rec.scan.stamp_ns, pose, cov, self._chain.to_base(pose), good=True)
        self._consecutive_degraded = 0
        LOG.info("late %s", rec.note)

    # ------------------------------------------------------------------------------------------------ lost tracking
    def _lost(self, scan: Scan, points: np.ndarray, m: Motion, kf: Keyframe, T_pred: np.ndarray, dt: float,
              reason: str, reg: Optional[Registration], gap: bool = False, typical: float = 0.1,
              rejected: Optional[Candidate] = None) -> OdometryEstimate:
        """Tracking failed: the lost-tracking policy (:mod:`.lost`) decides, accepted or degraded here.
        ``rejected``: the local map's answer that only the prior's tolerance rejected (a recovery may confirm it)."""
        out = self._lost_policy.resolve(LostScan(scan, points, m, kf, T_pred, dt, reason, gap, typical, rejected),
                                        self._chain, self._stats, self._consecutive_degraded)
        if isinstance(out, Degrade):
            return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg, note=out.note)
        est = self._accept(scan, points, out.motion or m, out.keyframe, out.cand, dt, out.source,
                           message=out.message, keep_velocity=out.keep_velocity, force_keyframe=out.force_keyframe)
        if rejected is not None and out.cand is rejected:  # confirmed: into the map, as a tracked scan
            self._local_map.confirm()
            self._local_map.accepted(points, self._chain.newest)
        return est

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
            self._healing.keep(refs, anchored)
            message += "; keyframe re-anchored on the prior (last resort)"
            source = PoseSource.REANCHOR
        est = self._estimate(scan, T_pred, cov, rel_cov, m, dt, EstimateStatus.DEGRADED, is_kf, reg, message,
                             source=source, keyframe=kf, degraded_reason=reason)
        self._motion = m.moved(scan.stamp_ns, T_pred, cov, est.pose, good=False)
        return est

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

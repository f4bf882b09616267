"""``tracker: local_map`` (issue #31): every scan registered against a :class:`~rdmnet_core.tracking.LocalMapTracker`
map of the recent tracked scans instead of against the newest keyframe's cloud alone.

The engine stays keyframe-based: keyframes (~10 m apart) are what the network registers and what poses are relative
to. The tracked scan's pose becomes a :class:`~rdmnet_core.network_jobs.Candidate` relative to the newest keyframe,
judged by the same checks as the keyframe tracker's (``motion.reject_reason``: inliers, speed, the prior's
tolerance; the engine's ``min_fit``) and scored by the same measure of fit against the keyframe, so a new
keyframe's edge (the two tracked poses) is arbitrated against the network's exactly as the keyframe tracker's is.

Frames: the map lives in its own frame, the chain's at the moment the map was seeded. A network edge that wins
(now or late) moves keyframes in the chain but not the map; the offset between the two is read off the newest
keyframe each scan (``chain <- map = kf.pose * inv(kf_map_pose)``), so corrections need no bookkeeping here.

The map belongs to the keyframes it produced: when the newest keyframe is one it did not (the first after a reset, a
re-anchor on the prior, a recovery, a promotion over a gap by the keyframe GICP) the map is reset and seeded with
that keyframe's cloud at its pose; its errors are not carried into the new stretch.
"""
from __future__ import annotations

import logging
from typing import Optional, Tuple

import numpy as np

from ..geometry import inverse, rigid
from ..network_jobs import Candidate
from ..tracking import LocalMapTracker, LocalMapTrackerConfig
from ..types import FailureReason, Registration
from .config import OdometryConfig
from .keyframes import Keyframe
from .motion import Motion, reject_reason
from .names import DegradedReason
from .standstill import is_still_start

LOG = logging.getLogger(__package__)  # the engine's one logger


class LocalMapTracking:
    """The engine's tracking step with ``tracker: local_map`` (module docstring)."""

    def __init__(self, c: OdometryConfig, config: Optional[LocalMapTrackerConfig] = None) -> None:
        self.config = c
        self.tracker = LocalMapTracker(config or c.local_map)
        self.reset()

    def reset(self) -> None:
        """Forget the map (engine reset)."""
        self.tracker.reset()
        self._kf_id: Optional[int] = None  # the newest keyframe the map knows
        self._kf_map_pose = np.eye(4)  # that keyframe's pose in the map frame
        self._map_pose: Optional[np.ndarray] = None  # the last registered scan's map pose (inserted if accepted)
        # The last scan's answer when the prior's tolerance alone rejected it (and its map pose): a recovery may
        # confirm it (lost.LostTracking.confirmed), then it is accepted as tracked.
        self.rejected: Optional[Candidate] = None
        self._rejected_map_pose: Optional[np.ndarray] = None
        self._still_stamp: Optional[int] = None  # the stamp of the last scan the tracker called still
        self.map_resets = 0  # seeds after the first: re-anchors, recoveries (logged)

    def still_at(self, stamp_ns: int) -> bool:
        """The tracker said still after registering the scan of this stamp."""
        return self._still_stamp is not None and self._still_stamp == stamp_ns

    def _seed(self, kf: Keyframe, raw: np.ndarray) -> None:
        """Start the map from ``kf``'s cloud at its chain pose (map frame = chain frame now). The sizes come from the
        raw scan being tracked (``raw``): the keyframe's cloud is voxel-filtered (tracker.derive_scale)."""
        if self._kf_id is not None:
            self.map_resets += 1
            LOG.info("local map reset: keyframe %d is not one the map produced", kf.kf_id)
        self.tracker.reset()
        self.tracker.derive_scale(raw)
        res = self.tracker.register(kf.points, initial_guess=kf.pose)  # empty map: accepted at the guess
        if res.source_points:
            self.tracker.update(kf.points, kf.pose)
        self._kf_id, self._kf_map_pose = kf.kf_id, kf.pose.copy()

    def still_start(self, raw: np.ndarray, points: np.ndarray, kf: Keyframe, T_pred: np.ndarray) -> bool:
        """The second scan (no velocity yet), aligned to the map from no motion (``T_pred``), is that of a sensor
        standing still: within the tracker's still bounds of ``kf`` with a still scene's fit (standstill.is_still_start,
        the keyframe tracker's rule too). Then it is tracked as any other scan; the network's prior-free
        registration is for a sensor that moved. Changes nothing but the seed of the map."""
        pose = self.tracker.probe(points, self._map_guess(kf, raw, T_pred))
        if pose is None or not np.isfinite(pose).all():
            return False
        T = rigid(inverse(self._kf_map_pose) @ pose)
        return is_still_start(self.tracker.still_detector, T, kf.fit.score(points, T))

    def _map_guess(self, kf: Keyframe, raw: np.ndarray, T_pred: np.ndarray) -> np.ndarray:
        """The prior ``T_pred`` (chain frame) in the map's frame, the map seeded from ``kf`` first if it is not one
        the map produced (module docstring)."""
        if kf.kf_id != self._kf_id:
            self._seed(kf, raw)
        T_chain_map = rigid(kf.pose @ inverse(self._kf_map_pose))
        return rigid(inverse(T_chain_map) @ T_pred)

    def track(self, raw: np.ndarray, points: np.ndarray, stamp_ns: int, kf: Keyframe, T_pred: np.ndarray,
              m: Motion, dt: float) -> Tuple[Optional[Candidate], Registration, str]:
        """Register ``points`` (the preprocessed scan; ``raw``: the deskewed scan before the voxel filter, for the
        scale) against the map from the prior ``T_pred`` (chain frame): (the candidate relative to ``kf``, or None;
        the registration; the rejection reason, "" when accepted), as ``Matcher.seeded``."""
        res = self.tracker.register(points, initial_guess=self._map_guess(kf, raw, T_pred))
        self._still_stamp = stamp_ns if res.still else None
        self._map_pose = None
        self.rejected = self._rejected_map_pose = None
        if res.source_points == 0 or not np.isfinite(res.pose).all():  # skipped by the tracker (counted there)
            reg = Registration(transform=rigid(inverse(kf.pose) @ T_pred), success=False,
                               failure=FailureReason.TOO_FEW_POINTS, message=f"local map: {res.reason}")
        else:
            # Relative to the keyframe through the map alone: a correction of the chain moves both alike.
            T_rel = rigid(inverse(self._kf_map_pose) @ res.pose)
            # converged False: small_gicp's best estimate after max_iterations (kept, as the tracker does); the
            # checks below judge it like any other answer.
            reg = Registration(transform=T_rel, success=True, num_inliers=res.inliers,
                               confidence=res.inlier_ratio, message=res.reason)
        reason = reject_reason(self.config, reg, kf.pose, T_pred, m, dt)
        if reason == DegradedReason.PRIOR:  # the last of reject_reason's checks: every other one passed
            self.rejected = Candidate("tracking", reg.transform, kf.fit.score(points, reg.transform), reg)
            self._rejected_map_pose = res.pose
        if reason:
            return None, reg, reason
        self._map_pose = res.pose
        return Candidate("tracking", reg.transform, kf.fit.score(points, reg.transform), reg), reg, ""

    def confirm(self) -> None:
        """The rejected answer (``rejected``) was confirmed by a recovery and accepted: ``accepted`` inserts it."""
        self._map_pose, self.rejected, self._rejected_map_pose = self._rejected_map_pose, None, None

    def accepted(self, points: np.ndarray, newest: Keyframe) -> None:
        """The scan just tracked was accepted: insert it into the map (the tracker skips still scans), and if it
        became the newest keyframe, remember its map pose."""
        if self._map_pose is None:
            return
        self.tracker.update(points, self._map_pose)
        if newest.kf_id != self._kf_id:
            self._kf_id, self._kf_map_pose = newest.kf_id, self._map_pose.copy()
        self._map_pose = None

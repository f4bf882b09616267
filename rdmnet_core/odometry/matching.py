"""Registration of a scan against a keyframe, judged against the motion prior: one seeded try, the best of several
seeds (a gap, a discredited prior), and the full-resolution registration of a new keyframe's edge.

Every answer is a :class:`~rdmnet_core.network_jobs.Candidate` scored by the shared measure of fit
(:mod:`rdmnet_core.fit`); a registrar that raises degrades one estimate, never the stream.
"""
from __future__ import annotations

import logging
from typing import Any, Optional, Sequence, Tuple

import numpy as np

from ..geometry import inverse, rigid
from ..network_jobs import Candidate, full_resolution_candidate
from ..registration.base import register_pretransformed
from ..types import FailureReason, Registration
from .arbitration import judge_full_resolution
from .config import OdometryConfig
from .keyframes import Keyframe
from .motion import Motion, prior, reject_reason
from .names import DegradedReason
from .stats import EdgeStats

LOG = logging.getLogger(__package__)  # the engine's one logger, named as before the split


class Matcher:
    """The registrations of the engine. ``tracker``: the GICP that tracks every scan; ``use_initial_guess``:
    registrars get the prior as ``initial_guess`` (``prior_mode: auto``), else the scan is moved by it."""

    def __init__(self, c: OdometryConfig, tracker: Any, use_initial_guess: bool) -> None:
        self.config, self.tracker, self.use_initial_guess = c, tracker, use_initial_guess

    def register(self, registrar: Any, points: np.ndarray, ref: np.ndarray,
                 guess: np.ndarray) -> Tuple[Registration, str]:
        """Registration of the scan in the keyframe frame (already composed with the guess)."""
        try:
            if self.use_initial_guess:
                return registrar.register(points, ref, initial_guess=guess), ""
            return register_pretransformed(registrar.register, points, ref, guess), ""
        except Exception as exc:  # noqa: BLE001 - a registrar fault degrades one estimate, never the stream
            LOG.exception("registrar raised on scan registration")
            return Registration(transform=guess.copy(), success=False, failure=FailureReason.REGISTRAR_ERROR,
                                message=repr(exc)), DegradedReason.ERROR

    def seeded(self, registrar: Any, name: str, points: np.ndarray, kf: Keyframe, guess: np.ndarray,
               T_pred: np.ndarray, m: Motion, dt: float,
               check_prior: bool = True) -> Tuple[Optional[Candidate], Registration, str]:
        """``registrar`` from ``guess`` (scan -> ``kf``), judged against the prior ``T_pred``: (the candidate with its
        fit, or None; the registration; the rejection reason, "" when accepted)."""
        reg, error = self.register(registrar, points, kf.points, guess)
        reason = error or reject_reason(self.config, reg, kf.pose, T_pred, m, dt, check_prior)
        if reason:
            return None, reg, reason
        T_rel = rigid(np.asarray(reg.transform, dtype=np.float64))
        return Candidate(name, T_rel, kf.fit.score(points, T_rel), reg), reg, ""

    def best_seeded(self, points: np.ndarray, m: Motion, kf: Keyframe, seeds: Sequence[Tuple[float, float]],
                    check_prior: bool = True) -> Optional[Candidate]:
        """GICP from the prior extrapolated over each ``(step, judged_dt)`` of ``seeds`` (judged against that seed
        over ``judged_dt``): the best fit of the accepted answers with at least ``min_fit``, or None."""
        best = None
        for step, judged_dt in seeds:
            T_seed = prior(m, step, self.config.max_prior_dt)
            cand, _, _ = self.seeded(self.tracker, "tracking", points, kf, rigid(inverse(kf.pose) @ T_seed),
                                     T_seed, m, judged_dt, check_prior=check_prior)
            if cand is not None and cand.fit >= self.config.min_fit and (best is None or cand.fit > best.fit):
                best = cand
        return best

    def over_gap(self, points: np.ndarray, m: Motion, kf: Keyframe, dt: float,
                 typical: float) -> Optional[Candidate]:
        """GICP over a gap or stamp jump, where the stamp step says little about the motion: seeded by the prior
        over the gap (capped at max_prior_dt), over one typical step of the stream, and by no motion; the best
        fit wins if it is an alignment at all and stays within the bounded tolerance of its own seed."""
        steps = sorted({float(np.clip(dt, 0.0, self.config.max_prior_dt)), float(typical), 0.0})
        return self.best_seeded(points, m, kf, [(step, max(step, typical)) for step in steps])

    def without_prior(self, points: np.ndarray, m: Motion, kf: Keyframe, dt: float) -> Optional[Candidate]:
        """GICP from the prior's step and from no motion, without the prior check (the physical limits and
        ``min_fit`` still apply): for when the prior itself is discredited."""
        steps = sorted({float(np.clip(dt, 0.0, self.config.max_prior_dt)), 0.0})
        return self.best_seeded(points, m, kf, [(step, dt) for step in steps], check_prior=False)

    def full_resolution_edge(self, points: np.ndarray, kf: Keyframe, cand: Candidate, e: EdgeStats) -> Candidate:
        """The edge of a scan that becomes a keyframe, registered again with the source at full resolution from the
        tracked answer. Tracking downsamples the source coarser to keep the sensor rate, but only keyframe edges
        chain (every other scan is registered to its keyframe and forgotten), so the drift is theirs alone. The
        full-resolution answer replaces the tracked one unless it fits worse (by more than the score's noise between
        two answers in one basin, ~0.005): on the real seq 00 scans it moved one coarse edge 1.3 m off by 0.8 m
        towards the truth, so its correction is not bounded by a distance (counted either way)."""
        full = full_resolution_candidate(self.tracker, points, kf.points, kf.fit, cand.transform)
        return judge_full_resolution(cand, full, e)

"""Deskew orchestration (motion compensation: :mod:`rdmnet_core.deskew`): every sweep moved to its reference instant
by the prior's velocity before it is tracked, deskewed again with its own tracked motion (``deskew.refine``), and
the keyframes deskewed while no velocity was known deskewed again once one is."""
from __future__ import annotations

import time
from typing import Any, Callable, Iterable, Optional, Tuple

import numpy as np

from ..deskew import DeskewConfig, DeskewStats, deskew_scan
from ..fit import FitConfig, ReferenceFit
from ..geometry import rigid
from ..network_jobs import Candidate
from ..types import Scan
from .keyframes import Keyframe
from .matching import Matcher
from .motion import Motion, deskew_twist, step_twist

Preprocess = Callable[[Scan], Tuple[Optional[np.ndarray], str]]


class SweepDeskew:
    """The deskewing of one stream (a new one after every engine reset): ``stats`` counts it (summary.json,
    /diagnostics); ``blind_raw`` / ``sweep`` are the current scan's raw form (kept while no velocity was known /
    whenever it has per-point times)."""

    def __init__(self, d: DeskewConfig) -> None:
        self.config = d
        self.stats = DeskewStats(d)
        self.blind_raw: Optional[Scan] = None  # this scan, raw, when it was deskewed with no velocity known
        self.sweep: Optional[Tuple[Scan, Any]] = None  # (raw scan, sweep timing) when it has per-point times

    def begin(self) -> None:
        """A new scan: forget the last one's raw forms."""
        self.blind_raw = self.sweep = None

    def deskew(self, raw: Scan, m: Optional[Motion], stamp_ns: int, timing: Any) -> Tuple[Scan, Any]:
        """The sweep moved to its reference instant (``stamp_ns``) by the prior's velocity (none known: by no
        motion, and the raw scan is kept to deskew the keyframe it may become again, :meth:`redeskew_keyframes`)."""
        t0 = time.perf_counter()
        known = m is not None and m.velocity_known
        twist = deskew_twist(self.config, m, (stamp_ns - m.stamp_ns) * 1e-9) if known else np.zeros(6)
        if not known and timing.times is not None:
            self.blind_raw = raw
        scan, timing = deskew_scan(raw, twist, self.config, timing)
        self.stats.update(timing, time.perf_counter() - t0)
        if timing.times is not None:
            self.sweep = (raw, timing)
        return scan, timing

    def refine(self, matcher: Matcher, preprocess: Preprocess, cand: Candidate, points: np.ndarray, kf: Keyframe,
               T_pred: np.ndarray, m: Motion, dt: float) -> Tuple[Candidate, np.ndarray]:
        """Deskew the sweep again with its own motion (the tracked pose against the previous one) and track it again
        from the first answer. Returns the first answer when the second is rejected. (Keeping whichever of the two
        fits the keyframe better was measured worse: the fit does not see a few centimetres of deskewing.)"""
        raw, timing = self.sweep
        t0 = time.perf_counter()
        twist = step_twist(m, rigid(kf.pose @ cand.transform), dt, measured=True)
        scan, _ = deskew_scan(raw, twist, self.config, timing)
        self.stats.total_ms += (time.perf_counter() - t0) * 1e3
        pts, reason = preprocess(scan)
        if reason:
            return cand, points
        again, _, reason = matcher.seeded(matcher.tracker, "tracking", pts, kf, cand.transform, T_pred, m, dt)
        if again is None:
            return cand, points
        self.stats.refined += 1
        return again, pts

    def redeskew_keyframes(self, keyframes: Iterable[Keyframe], velocity: np.ndarray, preprocess: Preprocess,
                           fit_config: FitConfig) -> None:
        """Keyframes deskewed while no velocity was known (the first scan, a scan re-localised before the first
        velocity) are deskewed again once one is: a distorted keyframe biases every scan tracked against it
        (measured: half the residual drift of deskewed drives, tools/bench_deskew_drift.py)."""
        for kf in keyframes:
            if kf.raw is None:
                continue
            scan, _ = deskew_scan(kf.raw, velocity, self.config)
            kf.raw = None
            points, reason = preprocess(scan)
            if not reason:
                kf.points = points
                kf.fit = ReferenceFit(points, fit_config)

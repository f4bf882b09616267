"""Arbitration of a keyframe edge between the tracker's answer and the network's, by the shared measure of fit
(:mod:`rdmnet_core.fit`): plain decisions over the candidates, the counting of their outcome."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ..geometry import inverse, rigid, rotation_angle
from ..network_jobs import Candidate
from .config import OdometryConfig
from .keyframes import Keyframe, KeyframeChain
from .motion import Motion
from .stats import EdgeStats

LOG = logging.getLogger(__package__)  # the engine's one logger, named as before the split

# Noise of the fit score between two answers in the same basin (rdmnet_core.fit; see edge_fit_margin).
SAME_BASIN_FIT_NOISE = 0.005


@dataclass
class EdgeResult:
    previous: Keyframe
    keyframe: Keyframe
    tracking: Candidate
    best: Candidate
    candidates: Tuple[Candidate, ...]
    disagreement: bool
    note: str = ""
    full_resolution: bool = False  # ``tracking`` is the full-resolution answer of the job: it moves the keyframe


def agrees(c: OdometryConfig, A: np.ndarray, B: np.ndarray) -> bool:
    """Two answers for one pair within the disagreement tolerance (``disagreement_m`` / ``_deg``)."""
    d = inverse(B) @ A
    return bool(np.linalg.norm(d[:3, 3]) <= c.disagreement_m
                and np.degrees(rotation_angle(d)) <= c.disagreement_deg)


def arbitrate(c: OdometryConfig, previous: Keyframe, keyframe: Keyframe, tracking: Candidate,
              cands: Tuple[Candidate, ...]) -> EdgeResult:
    """Arbitration of the edge previous -> keyframe between the tracker's and the network's answers."""
    best = tracking
    for cand in cands:
        # An answer within the disagreement tolerance of the tracker's is the same solution up to registration
        # noise: swapping it in would only trade one centimetre-level noise for another. The network changes
        # the chain only when it found another basin that fits better.
        if agrees(c, cand.transform, tracking.transform):
            continue
        if cand.fit > best.fit + (c.edge_fit_margin if best is tracking else 0.0):
            best = cand
    disagreement = False
    note = ""
    if cands:
        net = cands[0]  # the network's own answer (GICP from it may well fall back into the tracker's basin)
        d = inverse(tracking.transform) @ net.transform
        dt_m, dr = float(np.linalg.norm(d[:3, 3])), float(np.degrees(rotation_angle(d)))
        disagreement = not agrees(c, net.transform, tracking.transform)
        note = (f"edge {previous.scan_index}->{keyframe.scan_index}: {best.name} won (fit tracking "
                f"{tracking.fit:.3f}, " + ", ".join(f"{x.name} {x.fit:.3f}" for x in cands) +
                (f"; disagreement {dt_m:.2f} m / {dr:.2f} deg" if disagreement else "") + ")")
    else:
        note = f"edge {previous.scan_index}->{keyframe.scan_index}: network failed, tracking kept"
    return EdgeResult(previous, keyframe, tracking, best, cands, disagreement, note)


def count_edge(e: EdgeStats, edge: EdgeResult) -> bool:
    """Count the arbitration's outcome; True when the network won (the chain is to move)."""
    if not edge.candidates:
        e.network_failed += 1
    if edge.disagreement:
        e.disagreements += 1
        LOG.info("%s", edge.note)
    if edge.best is edge.tracking:
        e.tracking_won += 1
        return False
    e.network_won += 1
    return True


def apply_edge(edge: EdgeResult, chain: KeyframeChain, e: EdgeStats, late: bool, motion: Optional[Motion]) -> bool:
    """Count the arbitration; when the network won, or the edge's full-resolution answer came with the job
    (``edge.full_resolution``), move the keyframe and every later one onto the winner; a ``late`` edge (async /
    process: scans were tracked since) also moves the motion state ``motion``. True: the keyframe moved."""
    if not count_edge(e, edge) and not edge.full_resolution:
        return False
    delta = rigid(edge.previous.pose @ edge.best.transform) @ inverse(edge.keyframe.pose)
    chain.correct_after(edge.keyframe.kf_id, delta, motion if late else None)
    if late:
        e.corrections_applied += 1
    return True


def judge_full_resolution(tracked: Candidate, full: Optional[Candidate], e: EdgeStats) -> Candidate:
    """The keyframe edge to arbitrate against the network's: the full-resolution one (``full``, None: it failed)
    unless it fits worse than the tracked one (:func:`keeps_tracked`); counted either way."""
    if full is None or keeps_tracked(tracked.fit, full.fit):
        e.full_resolution_kept_tracked += 1
        return tracked
    e.full_resolution += 1
    return full


def keeps_tracked(tracked_fit: float, full_resolution_fit: float) -> bool:
    """The full-resolution answer of a keyframe edge replaces the tracked one unless it fits worse by more than the
    score's noise between two answers in one basin."""
    return full_resolution_fit < tracked_fit - SAME_BASIN_FIT_NOISE

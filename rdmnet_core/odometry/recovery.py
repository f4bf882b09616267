"""Recovery and the lost-tracking policy: which pairs the network re-localises a scan against, what its answer
means, and the decisions of a scan whose tracking failed (drop the prior, re-anchor, promote), as plain functions.

(The network's share of the work, the search itself, is :meth:`rdmnet_core.network_jobs.NetworkJobs.recover`.)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import inverse, make_transform, rotation_angle
from ..network_jobs import Candidate, Recovered
from ..types import Scan
from .config import OdometryConfig
from .keyframes import Keyframe
from .names import DegradedReason
from .stats import RecoveryStats

Hypothesis = Tuple[int, Optional[np.ndarray]]  # (index into the references, reference -> scan rotation or None)


@dataclass
class RecoveryResult:
    scan: Scan
    points: np.ndarray
    reason: str  # what lost the tracking
    keyframe: Optional[Keyframe] = None
    best: Optional[Candidate] = None
    tried: int = 0
    note: str = ""


def hypotheses(keyframes: Sequence[Keyframe], T_pred: Optional[np.ndarray],
               yaws_deg: Sequence[float]) -> List[Hypothesis]:
    """The pairs to try, newest reference first: each plain, then pre-rotated by the prior's rotation (when the
    prior turns over 5 deg); against the newest, also pre-rotated by each of ``yaws_deg``."""
    out: List[Hypothesis] = []
    for k in reversed(range(len(keyframes))):
        kf = keyframes[k]
        out.append((k, None))
        if T_pred is not None:
            R = inverse(inverse(kf.pose) @ T_pred)[:3, :3]  # reference -> scan, as the prior has it
            if np.degrees(rotation_angle(make_transform(R, np.zeros(3)))) > 5.0:
                out.append((k, R))
        if k == len(keyframes) - 1:  # a sharp turn the prior missed (50 deg within 9 m in KITTI 00)
            out += [(k, Rotation.from_euler("z", a, degrees=True).as_matrix()) for a in yaws_deg]
    return out


def outcome(found: Recovered, tried: Sequence[Hypothesis], keyframes: Sequence[Keyframe], scan: Scan,
            points: np.ndarray, reason: str) -> RecoveryResult:
    """The engine's result of the network's search ``found`` over the hypotheses ``tried``."""
    out = RecoveryResult(scan, points, reason, tried=found.tried)
    if found.best is None:
        out.note = f"recovery failed ({found.tried} pair(s) tried)"
        return out
    k, rotation = tried[found.hypothesis]
    out.keyframe, out.best = keyframes[k], found.best
    what = "keyframe" if keyframes[k].kf_id >= 0 else "last scan"
    out.note = (f"recovered against {what} {keyframes[k].scan_index} (fit {found.best.fit:.3f}, network "
                f"{found.network_fit:.3f}{', prior-rotated' if rotation is not None else ''}; "
                f"{found.tried} pair(s) tried)")
    return out


def applies_late(rec: RecoveryResult, r: RecoveryStats, last_tracked_stamp_ns: int) -> bool:
    """A recovery that finished after its scan (async / process) is applied only when it found an answer and
    tracking has not come back on its own meanwhile (counted: succeeded, failed or stale)."""
    if rec.best is None:
        r.failed += 1
        return False
    if last_tracked_stamp_ns > rec.scan.stamp_ns:
        r.stale += 1
        return False
    r.succeeded += 1
    return True


# ------------------------------------------------------------------------------------------------ lost tracking
def seeds_left(reason: str, gap: bool) -> bool:
    """Over a gap (or with no velocity yet) GICP from the gap's seeds may still answer the scan."""
    return gap or reason == DegradedReason.NO_PRIOR


def anchors(reason: str, recovered_against: Keyframe, newest: Keyframe) -> bool:
    """A re-localised scan anchors what follows, so it becomes a keyframe; the second scan of a stream (no
    velocity yet, registered against the first) only needs the usual promotion rule: forcing it would shift every
    later keyframe against the engine with GICP for no gain."""
    return reason != DegradedReason.NO_PRIOR or recovered_against is not newest


def prior_discredited(c: OdometryConfig, reason: str, gap: bool, consecutive_degraded: int) -> bool:
    """The prior has rejected every answer for ``degraded_reanchor_after`` scans in a row (so the keyframe already
    sits on the prior, one scan back): the prior's velocity, not the registrations, is what is wrong."""
    return not gap and reason == DegradedReason.PRIOR and 0 < c.degraded_reanchor_after <= consecutive_degraded


def reanchors(c: OdometryConfig, T_rel: np.ndarray, consecutive_degraded: int) -> bool:
    """While degraded, the keyframe is re-anchored on the prior once the prior is ``degraded_keyframe_stretch`` x
    ``keyframe_distance`` from it (``T_rel``), or after ``degraded_reanchor_after`` degraded scans in a row."""
    return bool(np.linalg.norm(T_rel[:3, 3]) > c.keyframe_distance * c.degraded_keyframe_stretch
                or 0 < c.degraded_reanchor_after <= consecutive_degraded)

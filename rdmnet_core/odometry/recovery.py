"""Recovery and the lost-tracking policy: which pairs the network re-localises a scan against, what its answer
means, and the decisions of a scan whose tracking failed (drop the prior, re-anchor, promote), as plain functions.

(The network's share of the work, the search itself, is :meth:`rdmnet_core.network_jobs.NetworkJobs.recover`.)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import inverse, make_transform, rigid, rotation_angle
from ..network_jobs.jobs import Candidate, Recovered  # the submodule: the package imports .process, which imports this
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
    global_tried: bool = False  # global registration ran (the network's hypotheses all failed)
    global_method: str = ""  # the method whose verified answer is ``best`` ("" when none)
    global_cpu_s: float = 0.0


# Network recovery pairs tried before KISS-Matcher (issue #30). The network's first pair (the newest reference,
# unrotated) answers 12 of the 21 hard-suite gaps that needed a recovery; when it fails, each further pair
# (prior-rotated, +-35 deg, older keyframes) costs a network pass and 2-7 of them ran before an answer, while
# KISS-Matcher (~0.5 s a pair, rotation-invariant, verified like any global answer) was right on 12 of 12 real
# seq 00 turn pairs (tools/bench_global_registration.py) and on 7 of those 9 gaps. So it goes second; the network's
# other pairs and its full circle of yaw hypotheses stay behind it, for the scans it refuses (docs/benchmarks.md,
# hard gap suite: the most recovery CPU of one real gap 2.5 -> 1.3 s, 37.8 -> 28.3 s over the suite).
GLOBAL_EARLY_AFTER_PAIRS = 1
CHEAP_GLOBAL_METHODS = ("kiss_matcher",)  # the global methods tried early (the network's circle is 6+ passes)


class GlobalRecovery:
    """Prior-free, heading-free registration of a scan against a few references (rdmnet_core.recovery): the
    engine's last resort before the prior, and what healing registers later keyframes with. Built once per engine
    (or per network process); KISS-Matcher and the network's hypotheses are loaded at the first call.
    ``network``: the engine's network (ordered), or None: KISS-Matcher alone. ``early_after``: network recovery
    pairs tried before the cheap global methods (recover_then_global; negative: those only after every pair)."""

    def __init__(self, methods: Sequence[str], network: Any = None,
                 early_after: int = GLOBAL_EARLY_AFTER_PAIRS) -> None:
        self.methods = tuple(m for m in methods if m != "network" or network is not None)
        self._network = network
        self._registration = None
        self.early_after = early_after

    def register(self, points: np.ndarray, refs: Sequence[np.ndarray],
                 methods: Optional[Sequence[str]] = None) -> Tuple[int, Any, float]:
        """(index of the first reference whose answer passed the verification or -1, its GlobalResult or the last
        one, CPU seconds of every try). ``methods``: only these of :attr:`methods` (None: all)."""
        if self._registration is None:
            from ..recovery import GlobalRegistration, GlobalRegistrationConfig

            self._registration = GlobalRegistration(GlobalRegistrationConfig(methods=self.methods), self._network)
        mine = None if methods is None else tuple(m for m in self.methods if m in methods)
        if mine is not None and not mine:
            return -1, None, 0.0
        cost, last = 0.0, None
        for k, ref in enumerate(refs):
            last = self._registration.register(points, ref, mine)
            cost += last.cost_s
            if last.valid:
                return k, last, cost
        return -1, last, cost


@dataclass
class HealState:
    """A chain re-anchored on the prior, waiting to be healed: the references from before the gap (newest first),
    the first keyframe of the chain to move (the newest re-anchored one: what follows it was tracked from it)."""

    references: Tuple[Keyframe, ...]
    after_kf_id: int
    attempts: int = 0
    tried_kf_id: int = -1  # newest keyframe tried (one attempt per keyframe)
    next_stamp_ns: int = 0  # no attempt before (heal_min_interval_s)


def healing_references(references: Sequence[Keyframe], n: int) -> Tuple[Keyframe, ...]:
    """The ``n`` newest of the recovery references (keyframes, last accepted scan), newest first: kept when the
    keyframe is first re-anchored on the prior, while they are still the chain's last good poses."""
    return tuple(reversed(tuple(references)[-n:])) if n > 0 else ()


def heal_due(c: OdometryConfig, h: Optional[HealState], newest: Keyframe) -> bool:
    """The re-anchored keyframe (the closest to the gap: recovery tried an earlier scan) or one tracked after it,
    not tried yet, ``heal_min_interval_s`` after the last try."""
    return (h is not None and newest.kf_id >= h.after_kf_id and newest.kf_id > h.tried_kf_id
            and newest.stamp_ns >= h.next_stamp_ns)


def global_references(keyframes: Sequence[Keyframe]) -> Tuple[int, ...]:
    """Indices (into the recovery references, oldest first) global registration tries, closest first: the last
    accepted scan when there is one, then the newest keyframe. Older keyframes are further from a scan after a gap
    and cost as much again each (~0.5-2 s of CPU)."""
    n = len(keyframes)
    if n == 0:
        return ()
    if keyframes[-1].kf_id < 0 and n >= 2:
        return (n - 1, n - 2)
    return (n - 1,)


def recover_then_global(jobs: Any, glob: Optional[GlobalRecovery], points: np.ndarray, refs: Sequence[np.ndarray],
                        tried: Sequence[Hypothesis], fits: Optional[Sequence[Any]],
                        global_refs: Sequence[int]) -> Recovered:
    """The recovery job: the network's hypotheses (NetworkJobs.recover); when none is accepted and ``glob`` is
    given, global registration against ``refs[i]`` for each of ``global_refs`` in order (the answer in
    ``found.global_*``). The cheap global methods go early, after ``glob.early_after`` network pairs
    (GLOBAL_EARLY_AFTER_PAIRS), the rest of the pairs and the other global methods only when they fail too."""
    if glob is None or not global_refs:
        return jobs.recover(points, refs, tried, fits)
    n = len(tried) if glob.early_after < 0 else min(glob.early_after, len(tried))
    cheap = tuple(m for m in glob.methods if m in CHEAP_GLOBAL_METHODS) if n < len(tried) else ()
    if not cheap:  # nothing cheap to try early: every pair first, then global registration as before
        n = len(tried)
    found = jobs.recover(points, refs, tried[:n], fits)
    if found.best is not None:
        return found
    stages: List[Optional[Tuple[str, ...]]] = [cheap, tuple(m for m in glob.methods if m not in cheap)] \
        if cheap else [None]
    for i, methods in enumerate(stages):
        if methods == ():
            continue
        k, res, cost = glob.register(points, [refs[j] for j in global_refs], methods)
        found.global_tried, found.global_cpu_s = True, found.global_cpu_s + cost
        if k >= 0:
            found.global_ref, found.global_result = global_refs[k], res
            return found
        if i == 0 and cheap:  # the cheap methods failed: the network's remaining pairs before its full circle
            rest = jobs.recover(points, refs, tried[n:], fits)
            found.tried += rest.tried
            found.structure_refused += rest.structure_refused
            if rest.best is not None:
                found.hypothesis, found.best, found.network_fit = n + rest.hypothesis, rest.best, rest.network_fit
                found.structure_fit = rest.structure_fit
                return found
    return found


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
    out = RecoveryResult(scan, points, reason, tried=found.tried, global_tried=found.global_tried,
                         global_cpu_s=found.global_cpu_s)
    res = found.global_result
    if found.best is None and res is not None:  # the network failed, global registration's verified answer
        k = found.global_ref
        out.keyframe, out.global_method = keyframes[k], res.method
        out.best = Candidate(f"global:{res.method}", rigid(res.T), float(res.fit))
        what = "keyframe" if keyframes[k].kf_id >= 0 else "last scan"
        out.note = (f"recovered globally ({res.method}) against {what} {keyframes[k].scan_index} (fit {res.fit:.3f}, "
                    f"above ground {res.structure_fit:.3f}; {found.tried} network pair(s) failed first; "
                    f"{found.global_cpu_s:.2f} s CPU)")
        return out
    # answers that fitted only through the ground planes (NetworkJobs.recover), said where they were refused
    refused = f", {found.structure_refused} refused above the ground" if found.structure_refused else ""
    if found.best is None:
        out.note = f"recovery failed ({found.tried} pair(s) tried{refused}"
        out.note += f", then global registration: {found.global_cpu_s:.2f} s CPU)" if found.global_tried else ")"
        return out
    k, rotation = tried[found.hypothesis]
    out.keyframe, out.best = keyframes[k], found.best
    what = "keyframe" if keyframes[k].kf_id >= 0 else "last scan"
    out.note = (f"recovered against {what} {keyframes[k].scan_index} (fit {found.best.fit:.3f}, network "
                f"{found.network_fit:.3f}"
                f"{'' if found.structure_fit is None else f', above ground {found.structure_fit:.3f}'}"
                f"{', prior-rotated' if rotation is not None else ''}; {found.tried} pair(s) tried{refused})")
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

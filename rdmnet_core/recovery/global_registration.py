"""Global, prior-free registration of a scan onto a reference whatever their relative heading.

What recovery needs after a gap inside a sharp turn (real KITTI seq 00: 86 deg of turn over 13.8 m): the network
alone, trained on pairs within +-45 deg of yaw, fails beyond, and the engine's +-35 deg hypotheses do not reach.
Two methods, tried in ``methods`` order until one answer passes the verification (:mod:`.verification`):

* ``kiss_matcher``: KISS-Matcher (Lim et al., ICRA 2025; the ``kiss-matcher`` wheel): FPFH-like features matched
  and pruned by a graph of pairwise-consistent correspondences, then a robust (GNC-TLS) pose. Its features are
  rotation-invariant, so the heading does not matter; about a second of CPU per HDL-64E pair at 0.5 m voxels.
* ``network``: the RDMNet registrar (prior-free, but rotation-sensitive) from yaw hypotheses covering the whole
  circle (every ``network_yaw_step_deg``; 60 deg leaves at most 30 deg to the network, well inside its +-45 deg),
  through :meth:`rdmnet_core.network_jobs.NetworkJobs.candidates`, the engine's own network job (pre-rotated
  reference, GICP refinement, fit). Every hypothesis is tried and the accepted answer with the best fit kept: on a
  self-similar street a turned hypothesis can pass too, and the better fit is the right one.

``global_register(src, ref, config, network=...) -> GlobalResult`` (src -> ref). The clouds are downsampled to
``voxel_size`` first (0.3 m: the engine's keyframes, and the resolution the fit thresholds were measured at).
"""
from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Dict, List, Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..config_io import Range, check_ranges
from ..geometry import rigid
from ..threads import on_one_cpu
from .verification import VerificationConfig, Verdict, VerifiedReference, Verifier, judge

LOG = logging.getLogger(__name__)

__all__ = ["GLOBAL_METHODS", "GlobalAttempt", "GlobalRegistration", "GlobalRegistrationConfig", "GlobalResult",
           "KissMatcherConfig", "global_register", "network_yaw_hypotheses"]

GLOBAL_METHODS = ("kiss_matcher", "network")
# Why an answer is missing (GlobalAttempt.reason, besides the verification's refusals).
NO_ANSWER = "no_answer"  # the method gave none (KISS-Matcher invalid, the network failed or below its confidence)
TOO_FEW_INLIERS = "too_few_inliers"
TOO_FEW_POINTS = "too_few_points"


@dataclass
class KissMatcherConfig:
    """KISS-Matcher settings (its ``KISSMatcherConfig``; the rest keep the library's defaults)."""

    # m; 0.5 m: on the real seq 00 turn pairs as accurate as 0.3 m (0.3-0.6 m / 0.3-2 deg) at half the CPU
    # (0.6-0.8 s against 1.3-1.8 s) and with more surviving correspondences
    voxel_size: float = 0.5
    # Its final (translation-consistent) inliers below which the answer is not even verified: right answers on
    # real seq 00 had 12-112, those of pairs without overlap 0-13 (the verification, not this, tells them apart).
    min_inliers: int = 5
    # One CPU (rdmnet_core.threads.on_one_cpu): the same answer on every run of a replay, whatever the load. Its
    # bundled TBB and OpenMP otherwise use every CPU and their answers vary with the scheduling (a replay of the
    # hard suite's VLP-16 drive with GICP: 0.22 % drift in one run, 77 % in another). Its pools are made at its first
    # use in a process, so the first registration's setting holds for the process.
    deterministic: bool = True

    RANGES: ClassVar[Dict[str, Range]] = {"voxel_size": Range(gt=0.05, le=5.0), "min_inliers": Range(ge=3)}

    def __post_init__(self) -> None:
        check_ranges(self, "kiss_matcher")


@dataclass
class GlobalRegistrationConfig:
    methods: Tuple[str, ...] = ("kiss_matcher", "network")  # tried in order until one is accepted
    voxel_size: float = 0.3  # m; 0: the clouds as given
    min_points: int = 100  # points per cloud (after downsampling) below which no method is tried
    network_yaw_step_deg: float = 60.0  # yaw hypotheses of the network: 0, step, 2 step, ... < 360
    kiss_matcher: KissMatcherConfig = field(default_factory=KissMatcherConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)

    RANGES: ClassVar[Dict[str, Range]] = {
        "voxel_size": Range(ge=0, le=5.0),
        "min_points": Range(ge=10),
        # the network registers within +-45 deg: a step beyond 90 deg leaves headings no hypothesis reaches
        "network_yaw_step_deg": Range(gt=0, le=90),
    }

    def __post_init__(self) -> None:
        check_ranges(self, "global_registration")
        self.methods = tuple(self.methods)
        bad = [m for m in self.methods if m not in GLOBAL_METHODS]
        if bad or not self.methods:
            raise ValueError(f"global_registration.methods must be a non-empty list of {GLOBAL_METHODS}, "
                             f"got {list(self.methods)}")


@dataclass
class GlobalAttempt:
    """One answer tried: the method, its yaw hypothesis (network), its verdict (None: no answer to verify)."""

    method: str
    yaw_deg: Optional[float] = None
    inliers: int = 0
    verdict: Optional[Verdict] = None
    reason: str = ""  # "" accepted; a verification refusal; NO_ANSWER / TOO_FEW_INLIERS


@dataclass
class GlobalResult:
    """``T`` src -> ref (4x4; identity when not valid), whether it passed the verification, the winning method's
    inliers (KISS-Matcher's final inliers; the network's correspondences), the CPU seconds of the whole call (every
    thread of the process: time.process_time), the method that produced ``T`` ("" when none did)."""

    T: np.ndarray
    valid: bool
    inliers: int
    cost_s: float
    method: str
    fit: float = 0.0
    structure_fit: float = 0.0
    reason: str = ""  # why not valid: TOO_FEW_POINTS, or the last attempt's reason
    attempts: List[GlobalAttempt] = field(default_factory=list)
    dropped_points: int = 0  # non-finite input rows left out
    method_cost_s: Dict[str, float] = field(default_factory=dict)  # CPU seconds per method tried


def network_yaw_hypotheses(step_deg: float) -> List[float]:
    """0, step, 2 step, ... below 360 deg."""
    return [float(a) for a in np.arange(0.0, 360.0 - 1e-9, step_deg)]


def _cloud(name: str, points: Any) -> Tuple[np.ndarray, int]:
    """(finite (N, 3) float64 points, rows dropped); a cloud that is no (N, >=3) array is an error."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3 or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"global_register: {name} must be an (N, 3+) numeric array, got shape {arr.shape} "
                         f"dtype {arr.dtype}")
    xyz = arr[:, :3].astype(np.float64)
    keep = np.isfinite(xyz).all(axis=1)
    return np.ascontiguousarray(xyz[keep]), int(len(xyz) - keep.sum())


class GlobalRegistration:
    """The methods with their state (the network, GICP and its reference cache), built once, used per pair.
    ``network``: an RDMNet ``Registrar`` or ``make_registrar``'s refined one (its network is used, ``ordered()``:
    one pass per hypothesis), needed only when ``methods`` names it."""

    def __init__(self, config: Optional[GlobalRegistrationConfig] = None, network: Any = None) -> None:
        self.config = config or GlobalRegistrationConfig()
        self.verifier = Verifier(self.config.verification)
        self._jobs = None
        if "network" in self.config.methods:
            if network is None:
                raise ValueError("global registration method 'network' needs a network registrar "
                                 "(rdmnet_core.registration.make_registrar)")
            from ..network_jobs.jobs import NetworkJobs, RecoverySettings

            from ..registration import RefinedRegistrar

            v = self.config.verification
            # The network itself, one pass per call (as the engine uses it): the verification refines its answers.
            net = network.base if isinstance(network, RefinedRegistrar) else network
            net = net.ordered() if hasattr(net, "ordered") else net
            # Only candidates() is used: its refinement is the verification's GICP, its fit the verification's.
            self._jobs = NetworkJobs(net, self.verifier.gicp, v.fit,
                                     RecoverySettings(v.max_correction_m, v.max_correction_deg, v.min_fit))
        if "kiss_matcher" in self.config.methods:
            try:
                with self._kiss_cpus():  # its OpenMP reads the affinity mask when it loads
                    import kiss_matcher  # noqa: F401
            except ImportError as exc:
                raise ImportError("global registration method 'kiss_matcher' needs the kiss-matcher package "
                                  "(pip install kiss-matcher)") from exc

    def _downsample(self, points: np.ndarray) -> np.ndarray:
        if self.config.voxel_size <= 0:
            return points
        import small_gicp

        return np.asarray(small_gicp.voxelgrid_sampling(points, self.config.voxel_size, num_threads=1).points()
                          )[:, :3].copy()

    def register(self, src: Any, ref: Any, methods: Optional[Tuple[str, ...]] = None) -> GlobalResult:
        """``src`` onto ``ref`` (each (N, 3+), their own sensor frames), no initial guess. ``methods``: a subset of
        the configured ones, tried in the configured order (None: all); recovery tries the cheap one early."""
        c = self.config
        if methods is None:
            methods = c.methods
        elif not methods or set(methods) - set(c.methods):
            raise ValueError(f"global registration methods {list(methods)} must be a non-empty subset of the "
                             f"configured {list(c.methods)}")
        t0 = time.process_time()
        (s, ds), (r, dr) = _cloud("src", src), _cloud("ref", ref)
        if ds or dr:
            LOG.warning("global registration: %d non-finite src and %d ref points left out", ds, dr)
        s, r = self._downsample(s), self._downsample(r)
        out = GlobalResult(np.eye(4), False, 0, 0.0, "", dropped_points=ds + dr)
        if min(len(s), len(r)) < c.min_points:
            out.reason = TOO_FEW_POINTS
            LOG.warning("global registration skipped: %d src / %d ref points after downsampling (< %d)",
                        len(s), len(r), c.min_points)
            out.cost_s = time.process_time() - t0
            return out
        vref = self.verifier.reference(r)
        for method in (m for m in c.methods if m in methods):
            tm = time.process_time()
            attempts = self._kiss(s, vref) if method == "kiss_matcher" else self._network(s, vref)
            out.method_cost_s[method] = time.process_time() - tm
            out.attempts += attempts
            accepted = [a for a in attempts if not a.reason]
            if accepted:
                best = max(accepted, key=lambda a: a.verdict.fit)
                v = best.verdict
                out.T, out.valid, out.inliers, out.method = v.transform, True, best.inliers, method
                out.fit, out.structure_fit, out.reason = v.fit, v.structure_fit, ""
                break
        else:
            out.reason = out.attempts[-1].reason if out.attempts else NO_ANSWER
        out.cost_s = time.process_time() - t0
        return out

    def _kiss_cpus(self):
        """The CPUs KISS-Matcher may use (KissMatcherConfig.deterministic)."""
        return on_one_cpu() if self.config.kiss_matcher.deterministic else contextlib.nullcontext()

    def _kiss(self, src: np.ndarray, ref: VerifiedReference) -> List[GlobalAttempt]:
        import kiss_matcher as km

        k = self.config.kiss_matcher
        with self._kiss_cpus():
            matcher = km.KISSMatcher(km.KISSMatcherConfig(voxel_size=k.voxel_size))
            sol = matcher.estimate(src.astype(np.float32), ref.points.astype(np.float32))
            inliers = int(matcher.get_num_final_inliers())
        T = np.eye(4)
        T[:3, :3] = np.asarray(sol.rotation, np.float64)
        T[:3, 3] = np.asarray(sol.translation, np.float64).reshape(3)
        att = GlobalAttempt("kiss_matcher", inliers=inliers)
        if not sol.valid or not np.isfinite(T).all():
            att.reason = NO_ANSWER
        elif inliers < k.min_inliers:
            att.reason = TOO_FEW_INLIERS
        else:
            att.verdict = self.verifier.verify(src, ref, rigid(T))
            att.reason = att.verdict.reason
        return [att]

    def _network(self, src: np.ndarray, ref: VerifiedReference) -> List[GlobalAttempt]:
        out = []
        for yaw in network_yaw_hypotheses(self.config.network_yaw_step_deg):
            # ``yaw``: the hypothesis' yaw of T (src -> ref); candidates' rotation maps the reference into the scan's
            # frame, the inverse turn
            R = None if yaw == 0.0 else Rotation.from_euler("z", -yaw, degrees=True).as_matrix()
            cands = self._jobs.candidates(src, ref.points, ref.fit, R)
            att = GlobalAttempt("network", yaw_deg=yaw)
            if len(cands) < 2:  # no answer, below its confidence, or GICP failed from it
                att.reason = NO_ANSWER
            else:
                net, refined = cands
                att.inliers = int(refined.registration.num_inliers) if refined.registration is not None else 0
                _, sfit = self.verifier.score(src, ref, refined.transform)
                att.verdict = judge(net.transform, refined.transform, refined.fit, sfit, self.config.verification)
                att.reason = att.verdict.reason
            out.append(att)
        return out


def global_register(src: Any, ref: Any, config: Optional[GlobalRegistrationConfig] = None,
                    network: Any = None) -> GlobalResult:
    """One pair; for many pairs build a :class:`GlobalRegistration` once (the network, GICP)."""
    return GlobalRegistration(config, network).register(src, ref)

"""The network's jobs, run in the calling process (:class:`NetworkJobs`), and what they give back.

Both jobs are pure functions of point arrays (so that they can run anywhere, :mod:`.process` included):

* ``candidates(points, ref_points, rotation)``: the network's prior-free answer for (scan, reference) and GICP
  refined from it, each scored by the shared measure of fit (:mod:`rdmnet_core.fit`); what arbitration of a keyframe
  edge and recovery both start from.
* ``edge(points, ref_points, keys)``: ``candidates`` of a keyframe edge (older keyframe ``ref_points`` -> newer
  ``points``), with the network's per-cloud work done once per keyframe (:class:`~.prepared.PreparedKeyframes`).
* ``recover(points, refs, hypotheses)``: recovery's search, hypothesis by hypothesis (a reference, optionally
  pre-rotated), until one is accepted: GICP from the network's answer moves it little, the fit is plausible and so
  is the fit above the ground (the global verification's check 3, :mod:`rdmnet_core.recovery.verification`).
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any, ClassVar, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..config_io import Range, check_ranges
from ..fit import FitConfig, ReferenceFit
from ..geometry import inverse, rigid, rotation_angle
from ..types import FailureReason, Registration
from .prepared import KeyframeKey, PreparedKeyframes

# The package's logger name, as when this was one module (log filters and the node's log lines name it).
LOG = logging.getLogger(__package__)


@dataclass
class Candidate:
    """One answer for a (scan, reference) pair, scored by the shared measure of fit."""

    name: str  # tracking | network | network+gicp
    transform: np.ndarray  # scan -> reference LiDAR frame
    fit: float
    registration: Optional[Registration] = None


@dataclass
class EdgeCandidates:
    """What :meth:`NetworkJobs.edge` gives back: the candidates, whether the older keyframe's prepared cloud came
    from the cache (counted by the engine as ``edges.prepared_reused``), and the full-resolution edge when one was
    asked for (None: not asked, or its GICP failed)."""

    candidates: Tuple[Candidate, ...]
    prepared_reused: bool = False
    full_resolution: Optional[Candidate] = None


@dataclass
class RecoverySettings:
    """When recovery accepts a network answer (OdometryConfig's recovery_max_correction_* and min_fit; the
    structure check's values are the global verification's, VerificationConfig)."""

    max_correction_m: float = 1.0
    max_correction_deg: float = 3.0
    min_fit: float = 0.2
    # Any two road scans fit through their ground planes, and the older references of the hypotheses may not
    # overlap the scan at all: the shipped network's answer for real KITTI 00 scan 93 against scan 55 (51 m back;
    # calibrated confidence 0.30 >= 0.26) was moved 0.42 m / 1.9 deg by GICP and fits 0.31, but 0.16 above the
    # ground; the right ones of the hard gap suite fit 0.52-0.88 there (docs/benchmarks.md). 0: no check.
    min_structure_fit: float = 0.2
    ground_clearance_m: float = 0.3

    RANGES: ClassVar[Dict[str, Range]] = {"min_structure_fit": Range(ge=0, le=1),  # a fraction of points
                                          "ground_clearance_m": Range(ge=0, le=5)}  # as VerificationConfig's

    def __post_init__(self) -> None:
        check_ranges(self, "recovery")


@dataclass
class Recovered:
    """Outcome of :meth:`NetworkJobs.recover`: the accepted hypothesis (-1: none) and its refined answer."""

    hypothesis: int = -1
    best: Optional[Candidate] = None
    network_fit: float = 0.0
    structure_fit: Optional[float] = None  # the accepted answer's fit above the ground (None: not checked)
    tried: int = 0
    structure_refused: int = 0  # answers that passed the correction and fit bounds but not the structure fit
    # Global registration after the hypotheses failed (rdmnet_core.odometry.recovery.recover_then_global): the
    # reference it matched (-1: none), its verified rdmnet_core.recovery.GlobalResult, its CPU seconds.
    global_tried: bool = False
    global_ref: int = -1
    global_result: Any = None
    global_cpu_s: float = 0.0


def full_resolution_candidate(gicp: Any, points: np.ndarray, ref_points: np.ndarray, fit: ReferenceFit,
                              guess: np.ndarray) -> Optional[Candidate]:
    """A keyframe edge registered again with the source at full resolution (``gicp.register(...,
    full_resolution=True)``) from ``guess`` (the tracked answer), scored by ``fit`` (the reference's); None when the
    GICP fails or raises (the tracked edge stands)."""
    try:
        reg = gicp.register(points, ref_points, initial_guess=guess, full_resolution=True)
    except Exception:  # noqa: BLE001 - the tracked edge stands
        LOG.exception("full-resolution keyframe edge raised")
        return None
    if reg is None or not reg.success:
        return None
    T = rigid(np.asarray(reg.transform, dtype=np.float64))
    return Candidate("tracking", T, fit.score(points, T), reg)


class NetworkJobs:
    """The jobs, run in the calling process. ``network``: the RDMNet ``Registrar`` (not refined: the refinement
    here is ``refine_gicp``, a :class:`~rdmnet_core.registration.GicpRegistrar` of its own). ``prepared_keyframes``:
    how many prepared keyframe clouds :meth:`edge` keeps (0: none, every edge prepares both clouds anew; the answers
    are the same either way); only a network with ``prepare`` (the RDMNet ``Registrar``) uses them."""

    def __init__(self, network: Any, refine_gicp: Any, fit_config: FitConfig, recovery: RecoverySettings,
                 prepared_keyframes: int = 2, edge_gicp: Any = None) -> None:
        self.network, self.refine_gicp = network, refine_gicp
        self.fit_config, self.recovery = fit_config, recovery
        self.prepared = PreparedKeyframes(prepared_keyframes)
        # The engine's keyframe GICP (its tracker's registrar config) for full-resolution edges (:meth:`edge`); it
        # registers the same pair as the refinement, so both build each cloud once where they preprocess alike
        self.edge_gicp = edge_gicp
        if edge_gicp is not None and hasattr(edge_gicp, "share_references"):
            edge_gicp.share_references(refine_gicp)

    def edge(self, points: np.ndarray, ref_points: np.ndarray, keys: Tuple[KeyframeKey, KeyframeKey],
             ref_fit: Optional[ReferenceFit] = None,
             full_resolution_guess: Optional[np.ndarray] = None, edge_gicp_config: Any = None) -> EdgeCandidates:
        """:meth:`candidates` of the keyframe edge ``ref_points`` (older, ``keys[1]``) -> ``points`` (newer,
        ``keys[0]``), unrotated: the network's src is the older cloud, prepared already when it was the newer one of
        the last edge; the newer cloud is prepared and kept for the next edge. A cloud ``prepare`` rejects goes to
        the network raw (its registration then fails with the same reason).

        ``full_resolution_guess`` (scan -> reference, the tracked edge): also the edge's full-resolution GICP from it
        (``edge_gicp``, the engine's keyframe GICP), which the live engine leaves to this job instead of running it
        on its tracking thread (odometry.late); returned scored, for the engine to arbitrate. ``edge_gicp_config``:
        that GICP's settings when the engine changed them (scaled to the stream's scene); None keeps them."""
        fit = ref_fit if ref_fit is not None else ReferenceFit(ref_points, self.fit_config)
        if edge_gicp_config is not None and self.edge_gicp is not None and edge_gicp_config != self.edge_gicp.config:
            self.edge_gicp.reconfigure(edge_gicp_config)
            self.edge_gicp.share_references(self.refine_gicp)  # again, where both now preprocess alike
        full = None
        if full_resolution_guess is not None and self.edge_gicp is not None:
            full = full_resolution_candidate(self.edge_gicp, points, ref_points, fit, full_resolution_guess)
        out = self._edge(points, ref_points, keys, fit)
        out.full_resolution = full
        return out

    def _edge(self, points: np.ndarray, ref_points: np.ndarray, keys: Tuple[KeyframeKey, KeyframeKey],
              ref_fit: ReferenceFit) -> EdgeCandidates:
        cache, prepare = self.prepared, getattr(self.network, "prepare", None)
        if prepare is None or cache.capacity == 0:
            return EdgeCandidates(self.candidates(points, ref_points, ref_fit))
        src = cache.get(keys[1], ref_points)
        reused = src is not None
        try:
            ref = prepare(points)
        except Exception:  # noqa: BLE001 - not a point cloud: register() says why (and candidates counts it)
            ref = None
        else:
            cache.put(keys[0], points, ref)
        return EdgeCandidates(self.candidates(points, ref_points, ref_fit,
                                              network_clouds=(src if reused else ref_points,
                                                              ref if ref is not None else points)), reused)

    def candidates(self, points: np.ndarray, ref_points: np.ndarray, ref_fit: Optional[ReferenceFit] = None,
                   rotation: Optional[np.ndarray] = None, network_clouds: Optional[Tuple[Any, Any]] = None
                   ) -> Tuple[Candidate, ...]:
        """The network registers the *reference onto the scan* (older onto newer: the direction of the KITTI
        training pairs) with no prior; its answer is inverted into scan -> reference. ``rotation`` (3x3, reference
        -> scan frame) pre-rotates the reference: a sharp turn then looks like the straight pairs the network was
        trained on, while the translation (what a prior knows least over a gap) is still the network's alone.
        ``network_clouds``: (src, ref) given to the network in place of (``ref_points``, ``points``), prepared clouds
        of them (:meth:`edge`; unrotated only)."""
        if network_clouds is not None and rotation is not None:
            raise ValueError("prepared clouds are unrotated: a rotated reference goes to the network raw")
        fit = ref_fit if ref_fit is not None else ReferenceFit(ref_points, self.fit_config)
        A = np.eye(4)
        if rotation is not None:
            A[:3, :3] = rotation
        src = ref_points if rotation is None else \
            (ref_points.astype(np.float64) @ A[:3, :3].T).astype(np.float32)
        try:
            reg = self.network.register(*(network_clouds or (src, points)))
        except Exception as exc:  # noqa: BLE001 - a network fault costs one edge, never the stream
            LOG.exception("network registration raised")
            reg = Registration(transform=np.eye(4), success=False, failure=FailureReason.REGISTRAR_ERROR,
                               message=repr(exc))
        T = np.asarray(reg.transform, dtype=np.float64)
        if not reg.success or not np.isfinite(T).all():
            return ()
        # A calibrated model says when its answer is likely wrong (rdmnet_core.calibration): such an answer is
        # never a candidate, however well GICP from it may then fit.
        threshold = getattr(self.network, "confidence_threshold", None)
        if threshold is not None and reg.confidence < threshold:
            return ()
        T_net = rigid(inverse(rigid(T) @ A))
        # Registrations are logged scan -> reference, like the tracker's (registrations.csv, pair metrics).
        reg = dataclasses.replace(reg, transform=T_net)
        out = [Candidate("network", T_net, fit.score(points, T_net), reg)]
        # full_resolution: the scan preprocessed at the reference resolution and kept, since an edge's newer keyframe
        # is the older one (the reference) of the next edge; the same cloud as a source (source_resolution 0)
        ref = self.refine_gicp.register(points, ref_points, initial_guess=T_net,
                                        full_resolution=not getattr(self.refine_gicp, "coarse_source", True))
        if ref.success:
            T_ref = rigid(np.asarray(ref.transform, dtype=np.float64))
            refined = dataclasses.replace(reg, transform=T_ref, seed_transform=T_net)
            out.append(Candidate("network+gicp", T_ref, fit.score(points, T_ref), refined))
        return tuple(out)

    def recover(self, points: np.ndarray, refs: Sequence[np.ndarray],
                hypotheses: Sequence[Tuple[int, Optional[np.ndarray]]],
                fits: Optional[Sequence[Optional[ReferenceFit]]] = None) -> Recovered:
        """Try ``hypotheses`` ((index into ``refs``, rotation or None), in order) until one is accepted."""
        from ..recovery.verification import structure_reference, structure_score  # its package imports this one

        s = self.recovery
        out = Recovered()
        built: List[Optional[ReferenceFit]] = list(fits) if fits is not None else [None] * len(refs)
        structures: dict = {}  # reference index -> its above-ground fit (None: nothing above the ground)
        for h, (k, rotation) in enumerate(hypotheses):
            out.tried += 1
            if built[k] is None:
                built[k] = ReferenceFit(refs[k], self.fit_config)
            cands = self.candidates(points, refs[k], built[k], rotation)
            if len(cands) < 2:
                continue
            net, refined = cands
            corr = inverse(net.transform) @ refined.transform
            agree = (np.linalg.norm(corr[:3, 3]) <= s.max_correction_m
                     and np.degrees(rotation_angle(corr)) <= s.max_correction_deg)
            if not (agree and refined.fit >= s.min_fit):
                continue
            sfit = None
            if s.min_structure_fit > 0:
                if k not in structures:
                    structures[k] = structure_reference(refs[k], self.fit_config, s.ground_clearance_m)
                sfit = structure_score(points, structures[k], refined.transform, s.ground_clearance_m)
                if sfit < s.min_structure_fit:
                    out.structure_refused += 1
                    LOG.info("recovery: hypothesis %d (reference %d) refused: fit %.3f but %.3f above the ground "
                             "(< %.2f): ground planes alone", h, k, refined.fit, sfit, s.min_structure_fit)
                    continue
            out.hypothesis, out.best, out.network_fit, out.structure_fit = h, refined, net.fit, sfit
            return out
        return out

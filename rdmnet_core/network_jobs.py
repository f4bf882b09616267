"""The network's share of the odometry engine's work, in the engine's process or in a process of its own.

Two jobs, both pure functions of point arrays (so that they can run anywhere):

* ``candidates(points, ref_points, rotation)``: the network's prior-free answer for (scan, reference) and GICP
  refined from it, each scored by the shared measure of fit (:mod:`rdmnet_core.fit`); what arbitration of a keyframe
  edge and recovery both start from.
* ``recover(points, refs, hypotheses)``: recovery's search, hypothesis by hypothesis (a reference, optionally
  pre-rotated), until one is accepted: GICP from the network's answer moves it little and the fit is plausible.

Why a process of its own (``OdometryConfig.edge_mode: process``): on a CPU the network takes
about a second per keyframe edge. On a thread of the engine's process it competes with tracking for the
interpreter lock (small_gicp's bindings and parts of numpy hold it), so tracking, which must keep the sensor rate,
waits for the network. In a child process the OS runs the two on different cores. The child receives the network
itself once (pickled model and calibration, with the GICP and fit settings), then only point arrays per job.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np

from .fit import FitConfig, ReferenceFit
from .geometry import inverse, rigid, rotation_angle
from .types import FailureReason, Registration

LOG = logging.getLogger(__name__)

__all__ = ["Candidate", "NetworkJobs", "ProcessNetworkJobs", "RecoverySettings", "Recovered"]


@dataclass
class Candidate:
    """One answer for a (scan, reference) pair, scored by the shared measure of fit."""

    name: str  # tracking | network | network+gicp
    transform: np.ndarray  # scan -> reference LiDAR frame
    fit: float
    registration: Optional[Registration] = None


@dataclass
class RecoverySettings:
    """When recovery accepts a network answer (OdometryConfig's recovery_max_correction_* and min_fit)."""

    max_correction_m: float = 1.0
    max_correction_deg: float = 3.0
    min_fit: float = 0.2


@dataclass
class Recovered:
    """Outcome of :meth:`NetworkJobs.recover`: the accepted hypothesis (-1: none) and its refined answer."""

    hypothesis: int = -1
    best: Optional[Candidate] = None
    network_fit: float = 0.0
    tried: int = 0


class NetworkJobs:
    """The jobs, run in the calling process. ``network``: the RDMNet ``Registrar`` (not refined: the refinement
    here is ``refine_gicp``, a :class:`~rdmnet_core.registration.GicpRegistrar` of its own)."""

    def __init__(self, network: Any, refine_gicp: Any, fit_config: FitConfig, recovery: RecoverySettings) -> None:
        self.network, self.refine_gicp = network, refine_gicp
        self.fit_config, self.recovery = fit_config, recovery

    def candidates(self, points: np.ndarray, ref_points: np.ndarray, ref_fit: Optional[ReferenceFit] = None,
                   rotation: Optional[np.ndarray] = None) -> Tuple[Candidate, ...]:
        """The network registers the *reference onto the scan* (older onto newer: the direction of the KITTI
        training pairs) with no prior; its answer is inverted into scan -> reference. ``rotation`` (3x3, reference
        -> scan frame) pre-rotates the reference: a sharp turn then looks like the straight pairs the network was
        trained on, while the translation (what a prior knows least over a gap) is still the network's alone."""
        fit = ref_fit if ref_fit is not None else ReferenceFit(ref_points, self.fit_config)
        A = np.eye(4)
        if rotation is not None:
            A[:3, :3] = rotation
        src = ref_points if rotation is None else \
            (ref_points.astype(np.float64) @ A[:3, :3].T).astype(np.float32)
        try:
            reg = self.network.register(src, points)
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
        ref = self.refine_gicp.register(points, ref_points, initial_guess=T_net)
        if ref.success:
            T_ref = rigid(np.asarray(ref.transform, dtype=np.float64))
            refined = dataclasses.replace(reg, transform=T_ref, seed_transform=T_net)
            out.append(Candidate("network+gicp", T_ref, fit.score(points, T_ref), refined))
        return tuple(out)

    def recover(self, points: np.ndarray, refs: Sequence[np.ndarray],
                hypotheses: Sequence[Tuple[int, Optional[np.ndarray]]],
                fits: Optional[Sequence[Optional[ReferenceFit]]] = None) -> Recovered:
        """Try ``hypotheses`` ((index into ``refs``, rotation or None), in order) until one is accepted."""
        s = self.recovery
        out = Recovered()
        built: List[Optional[ReferenceFit]] = list(fits) if fits is not None else [None] * len(refs)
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
            if agree and refined.fit >= s.min_fit:
                out.hypothesis, out.best, out.network_fit = h, refined, net.fit
                return out
        return out


# ------------------------------------------------------------------------------------------------ child process
# The child's jobs object. A module global only in the child: the executor's initializer sets it once, every job
# of that child uses it (the standard way to give pool workers expensive state: here, the loaded network).
_CHILD: Optional[NetworkJobs] = None


def lower_priority(niceness: int) -> None:
    """Raise the calling thread's niceness by ``niceness`` (Linux: per thread; elsewhere the process). Only ever
    lowers the priority, which needs no privilege; a platform without it keeps the priority (logged)."""
    if niceness <= 0:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                       min(19, os.getpriority(os.PRIO_PROCESS, 0) + niceness))
    except (AttributeError, OSError) as exc:
        LOG.info("network priority unchanged: %s", exc)


def _child_init(network: Any, gicp_config: Any, fit_config: FitConfig, recovery: RecoverySettings,
                niceness: int = 0) -> None:
    global _CHILD

    import torch

    lower_priority(niceness)

    from .registration import GicpRegistrar

    # One core stays with tracking: torch would otherwise spread the network over every core, and the tracker,
    # which must keep the sensor rate, would wait for it after all (the registrar's own inference.num_threads,
    # when set, still applies per call).
    torch.set_num_threads(max(1, (os.cpu_count() or 2) - 1))
    from .threads import limit_blas_threads

    limit_blas_threads(1)  # its numpy (GICP refinement, fits) is small too: no spinning OpenBLAS workers

    _CHILD = NetworkJobs(network, GicpRegistrar(gicp_config), fit_config, recovery)


def _child_candidates(points, ref_points, rotation=None):
    return _CHILD.candidates(points, ref_points, None, rotation)


def _child_recover(points, refs, hypotheses):
    return _CHILD.recover(points, list(refs), list(hypotheses))


_CHILD_JOBS = {"candidates": _child_candidates, "recover": _child_recover}


def _child_ready() -> bool:
    return _CHILD is not None


class ProcessNetworkJobs:
    """The same jobs in one child process (spawned: no fork of a process holding torch / DDS threads). The network
    is sent once; ``submit_*`` return futures. Jobs run one at a time, in submission order."""

    def __init__(self, network: Any, gicp_config: Any, fit_config: FitConfig, recovery: RecoverySettings,
                 niceness: int = 0) -> None:
        import multiprocessing

        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_child_init,
                                         initargs=(network, gicp_config, fit_config, recovery, niceness))
        # Start the child now (model transfer, imports: seconds), not at the first keyframe edge.
        self._ready: Future = self._pool.submit(_child_ready)

    def submit(self, job: str, *args) -> Future:
        """Queue job ``candidates`` (points, ref_points[, rotation]) or ``recover`` (points, refs, hypotheses):
        the :class:`NetworkJobs` method of that name, without the reference fits (the child builds them)."""
        return self._pool.submit(_CHILD_JOBS[job], *args)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

"""``Registrar``: numpy scans in, a ``Registration`` (src -> ref transform) out.

It owns the device, the input preparation (initial voxelization, neighbourhood pyramid), the RDMNet model and the
pose estimator (the network's LGR, or RANSAC over the same fine correspondences)::

    from rdmnet_core import Registrar
    reg = Registrar.from_checkpoint("rdmnet.pth.tar")          # architecture read from the checkpoint
    result = reg.register(src_scan_xyz, ref_scan_xyz)           # raw scans, (N, 3+) arrays
    result.transform                                            # 4x4 float64, p_ref = R p_src + t

Input checks, voxelization and :class:`PreparedCloud` live in :mod:`.prepared` (its docstring: which inputs raise
:class:`RegistrationInputError`, which give ``success=False``); the symmetric order, hypotheses and refinement passes
in :mod:`.passes`. An ``initial_guess`` is applied by moving ``src`` (the network is global: it needs none, but takes it
like every registrar, :mod:`rdmnet_core.registration.base`).

Confidence, in [0, 1]: with the final transform T, a fine correspondence (p_ref, p_src) is an inlier if
||T p_src - p_ref|| < ``inference.inlier_radius`` (0.6 m, the RDMNet acceptance radius). With n inliers out of C
correspondences, confidence = (n / C) * (1 - exp(-n / confidence_count_scale)): the inlier ratio, discounted when it
rests on few correspondences (n = 30 gives 63 % of the ratio, n = 100 gives 96 %). ``success`` additionally needs
``n >= inference.min_inliers`` and a finite transform. When the model file carries a confidence calibration
(``rdmnet calibrate``, :mod:`rdmnet_core.calibration`), ``confidence`` is instead the calibrated probability that
the answer is right, from the fit of the whole clouds and the inliers (``Registration.scores``), and
``confidence_threshold`` says below which value an answer counts as wrong.
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
import torch

from ..calibration import ConfidenceCalibration, calibration_from_meta
from ..fit import FitConfig, ReferenceFit
from ..model.config import RDMNetConfig, load_rdmnet_config
from ..types import FailureReason, Registration
from .base import register_pretransformed
from .passes import PassesMixin, _inverted, _joined  # noqa: F401 - re-exported (moved from here)
from .prepared import (MAX_COORDINATE, PreparationMixin, PreparedCloud, RegistrationInputError,  # noqa: F401
                       _as_cloud, _degeneracy, _range_problem, _torch_threads)

__all__ = ["Registrar", "RegistrationInputError", "PreparedCloud", "resolve_device", "compute_confidence"]

log = logging.getLogger(__name__)


def resolve_device(device: Union[str, torch.device, None] = "auto") -> torch.device:
    """``"auto"`` (or None) = the first CUDA device when one is usable, else the CPU."""
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but CUDA is not available (torch {torch.__version__})")
    return dev


def compute_confidence(ref_corr: np.ndarray, src_corr: np.ndarray, transform: np.ndarray, inlier_radius: float,
                       count_scale: float) -> Tuple[int, float]:
    """(number of inliers, confidence in [0, 1]); see the module docstring."""
    if len(ref_corr) == 0 or not np.all(np.isfinite(transform)):
        return 0, 0.0
    residual = np.linalg.norm(src_corr.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
                              - ref_corr.astype(np.float64), axis=1)
    n = int(np.count_nonzero(residual < inlier_radius))
    ratio = n / len(ref_corr)
    return n, float(np.clip(ratio * (1.0 - np.exp(-n / count_scale)), 0.0, 1.0))


class Registrar(PreparationMixin, PassesMixin):
    """RDMNet pair registration on one device. Thread-compatible, not thread-safe (one call at a time)."""

    # The odometry engine's role for it: the network (keyframe edges, recovery), not the per-scan tracker.
    is_learned = True

    def __init__(self, model, config: RDMNetConfig, device: Union[str, torch.device] = "auto") -> None:
        self.config = config.validate()
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.checkpoint: Optional[Path] = None
        # P(right) over the registration's quality features, when the model file carries one (rdmnet calibrate)
        self.calibration: Optional[ConfidenceCalibration] = None
        self._fit_config = FitConfig()

    @property
    def confidence_threshold(self) -> Optional[float]:
        """The calibrated confidence below which an answer counts as wrong (None: not calibrated, no gate)."""
        return None if self.calibration is None else float(self.calibration.threshold)

    # -- construction ------------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: Union[None, str, Path] = None, config: Union[None, str, Path, RDMNetConfig] = None,
                        device: Union[str, torch.device] = "auto") -> "Registrar":
        """Load weights (``path=None``: the shipped default model). Without ``config`` the architecture comes from
        the checkpoint itself (its stored config, a side-car file, or its tensor shapes); ``config`` is an
        ``RDMNetConfig`` or a YAML name/path. Raises ``CheckpointError`` with the reason and the fix."""
        from ..checkpoints import CheckpointError, default_checkpoint_path, load_model

        path = default_checkpoint_path() if path is None else Path(path)
        dev = resolve_device(device)
        model, cfg, meta = load_model(path, config=config, device=dev)
        reg = cls(model, cfg, dev)
        reg.checkpoint = Path(path)
        try:
            reg.calibration = calibration_from_meta(meta)
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: invalid confidence calibration: {exc}") from exc
        log.info("RDMNet loaded from %s (init_dim %d, %s, %s; confidence %s)", path, cfg.model.backbone.init_dim,
                 dev, ", ".join(f"{k} {meta[k]}" for k in ("epoch", "iteration") if k in meta) or "no epoch info",
                 "calibrated" if reg.calibration is not None else "not calibrated")
        return reg

    @classmethod
    def from_config(cls, config: Union[str, Path, RDMNetConfig] = "rdmnet_kitti.yaml",
                    device: Union[str, torch.device] = "auto", seed: int = 0) -> "Registrar":
        """Randomly initialised network of a given architecture (benchmarks, tests; NOT for real registration)."""
        from ..model.rdmnet import RDMNet

        cfg = config if isinstance(config, RDMNetConfig) else load_rdmnet_config(config)
        cfg.validate()
        # Local generators: the model's initial weights are reproducible without touching the global RNG state.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            state = np.random.get_state()
            np.random.seed(seed)  # KPConv kernel points are drawn with numpy, as in the reference
            try:
                model = RDMNet(cfg.model)
            finally:
                np.random.set_state(state)
        return cls(model, cfg, device)

    def with_inference(self, **changes: Any) -> "Registrar":
        """Same model, other ``inference`` settings (``estimator="ransac"``, ``symmetric=False``, ...)."""
        cfg = replace(self.config, inference=replace(self.config.inference, **changes)).validate()
        other = Registrar(self.model, cfg, self.device)
        other.checkpoint = self.checkpoint
        other.calibration = self.calibration
        return other

    def with_estimator(self, estimator: str) -> "Registrar":
        """Same model, another pose estimator ("lgr" or "ransac")."""
        return self.with_inference(estimator=estimator)

    def ordered(self) -> "Registrar":
        """This registrar for a caller that orders each pair itself and brings its own hypotheses (the odometry
        engine: older keyframe onto the newer scan, the training order, pre-rotated by its motion prior in
        recovery) and refines the answer itself (GICP): one network pass, neither the symmetric second one, the
        hypotheses nor the refinement passes."""
        inf = self.config.inference
        if not inf.symmetric and not inf.yaw_hypotheses_deg and not inf.shift_hypotheses_m and not inf.refine_passes:
            return self
        return self.with_inference(symmetric=False, yaw_hypotheses_deg=(), shift_hypotheses_m=(), refine_passes=0)

    # -- inference ---------------------------------------------------------------------------------------------
    def register(self, src, ref, initial_guess: Optional[np.ndarray] = None, voxelize: bool = True,
                 symmetric: Optional[bool] = None) -> Registration:
        """Register ``src`` onto ``ref`` (both (N, 3+) arrays in their own sensor frames; columns beyond xyz are
        ignored; or :class:`PreparedCloud` from :meth:`prepare`, the same answer), ``src`` moved by
        ``initial_guess`` first (a prepared ``src`` takes no guess: its voxelization was done unmoved). ``voxelize=True`` applies the initial voxelization
        (``config.input_voxel_size``, 0.3 m for KITTI) that the network was trained on; ``voxelize=False`` feeds the
        points to the first stage as given. ``symmetric`` (None: ``inference.symmetric``) also registers ``ref``
        onto ``src`` and keeps the answer more likely right (see :meth:`register_with_outputs`)."""
        if initial_guess is None:
            return self.register_with_outputs(src, ref, voxelize, symmetric=symmetric)[0]
        if isinstance(src, PreparedCloud) and not np.allclose(np.asarray(initial_guess, np.float64), np.eye(4)):
            raise ValueError("a prepared src cannot be moved by an initial_guess (it was voxelized unmoved): pass "
                             "the raw src array, or prepare the moved scan")
        return register_pretransformed(lambda s, r: self.register_with_outputs(s, r, voxelize,
                                                                               symmetric=symmetric)[0],
                                       src, ref, initial_guess)

    def register_with_outputs(self, src, ref, voxelize: bool = True, timer=None, symmetric: Optional[bool] = None
                              ) -> Tuple[Registration, Dict[str, torch.Tensor]]:
        """As :meth:`register`, also returning the network's named intermediate outputs (empty if it did not run).
        ``timer``: a ``StageTimer`` (or subclass, e.g. a memory sampler) that receives every stage.

        Symmetric registration: a network trained on pairs of one order (earlier scan as source, the KITTI
        protocol) learns the direction of travel, and registers the other order far worse (measured: 94 % against
        40 % of real seq 00 pairs). With ``symmetric`` the network also runs on (ref, src); the inverse of that
        answer competes with the direct one, and the answer with the higher confidence (the calibrated probability
        of being right when the file has a calibration) is returned, its correspondences in the (src, ref) order
        and the message saying which order won. It costs a second network pass; a caller that knows the
        chronological order (the odometry engine) orders the pair itself and passes ``symmetric=False``. An answer
        that is failed or below the calibrated threshold is tried again with the source turned by each of
        ``inference.yaw_hypotheses_deg`` and moved forward by each of ``inference.shift_hypotheses_m``
        (:meth:`_try_hypotheses`). Then ``inference.refine_passes`` more passes start from the answer
        (:meth:`_refine`). The outputs are always those of the given order's first pass."""
        symmetric = self.config.inference.symmetric if symmetric is None else bool(symmetric)
        with _torch_threads(self.config.inference.num_threads), torch.inference_mode():
            return self._register(src, ref, voxelize, timer, symmetric)

    def _failed(self, failure: FailureReason, message: str, timings: Dict[str, float]
                ) -> Tuple[Registration, Dict[str, torch.Tensor]]:
        log.warning("registration failed: %s", message)
        return Registration(transform=np.eye(4), timings=timings, success=False, failure=failure, message=message), {}

    def _register(self, src, ref, voxelize: bool, timer, symmetric: bool
                  ) -> Tuple[Registration, Dict[str, torch.Tensor]]:
        from ..model.rdmnet import StageTimer
        from ..ops import grid_subsample

        inf = self.config.inference
        t_start = time.perf_counter()
        timer = StageTimer(self.device) if timer is None else timer
        timer.times.clear()
        sides: Dict[str, Any] = {}
        for name, cloud in (("src", src), ("ref", ref)):
            if isinstance(cloud, PreparedCloud):
                if cloud.settings != self._prepared_settings(voxelize):
                    raise ValueError(f"{name}: prepared with settings {cloud.settings}, this call needs "
                                     f"{self._prepared_settings(voxelize)} (voxelize={voxelize}, this registrar)")
                sides[name] = cloud
            else:
                sides[name] = _as_cloud(name, cloud)
        dropped = {n: c.dropped if isinstance(c, PreparedCloud) else c[1] for n, c in sides.items()}
        raw = [n for n in ("ref", "src") if not isinstance(sides[n], PreparedCloud)]
        notes = []
        if dropped["src"] or dropped["ref"]:
            notes.append(f"dropped non-finite points: src {dropped['src']}, ref {dropped['ref']}")
        for name in ("ref", "src"):  # a prepared cloud's own problem first (it was checked when prepared)
            if name not in raw and sides[name].failure is not None:
                return self._failed(sides[name].failure, f"{name} {sides[name].reason}", dict(timer.times))

        for name in raw:
            why = _range_problem(sides[name][0])
            if why:
                return self._failed(FailureReason.OUT_OF_RANGE, f"{name} {why}", dict(timer.times))

        clouds: Dict[str, torch.Tensor] = {n: sides[n].points for n in ("ref", "src") if n not in raw}
        with timer("voxelize"):
            for name in raw:
                clouds[name] = torch.from_numpy(sides[name][0]).to(self.device)
            if voxelize and raw:
                for name in raw:
                    if clouds[name].shape[0] == 0:
                        return self._failed(FailureReason.NO_POINTS, f"{name} has no finite points",
                                            dict(timer.times))
                # cloud by cloud inside (the same points as one cloud at a time, which prepare does)
                lengths = torch.tensor([clouds[n].shape[0] for n in raw], dtype=torch.int64, device=self.device)
                pts, lens = grid_subsample(torch.cat([clouds[n] for n in raw], 0), lengths,
                                           self.config.input_voxel_size)
                start = 0
                for name, n in zip(raw, lens.tolist()):
                    clouds[name] = pts[start:start + n]
                    start += n
        for name in raw:
            problem = self._cloud_problem(clouds[name])
            if problem:
                return self._failed(problem[0], f"{name} {problem[1]}", dict(timer.times))
        ref_t, src_t = clouds["ref"], clouds["src"]
        pyramids = {n: sides[n].pyramid for n in ("ref", "src") if n not in raw}
        ref_pyr, src_pyr = pyramids.get("ref"), pyramids.get("src")
        encodings = {n: sides[n].encoding for n in ("ref", "src") if n not in raw}
        ref_enc, src_enc = encodings.get("ref"), encodings.get("src")

        result, outputs = self._orders(ref_t, src_t, timer, notes, symmetric, ref_pyr, src_pyr, ref_enc, src_enc)
        threshold = self.confidence_threshold
        if outputs and (inf.yaw_hypotheses_deg or inf.shift_hypotheses_m) and (not result.success or (
                threshold is not None and result.confidence < threshold)):
            result = self._try_hypotheses(ref_t, src_t, timer, notes, symmetric, result, ref_pyr, ref_enc)
        for _ in range(inf.refine_passes if outputs and result.success else 0):
            refined = self._refine(ref_t, src_t, timer, notes, symmetric, result, ref_pyr, ref_enc)
            if refined is result:  # not kept: a further pass would start from the same answer and repeat it
                break
            result = refined
        result.timings = dict(timer.times, total=time.perf_counter() - t_start)
        return result, outputs

    def _network_pass(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, pyramid, encodings=None
                      ) -> Tuple[Registration, Dict[str, torch.Tensor]]:
        """The network and the pose estimator on voxelized, checked clouds: ``src_t`` onto ``ref_t``, ``pyramid``
        their stacked pair pyramid, ``encodings`` their (ref, src) per-cloud encodings (a per-cloud encoder)."""
        inf = self.config.inference
        bb = self.config.model.backbone
        nodes = [int(x) for x in pyramid.lengths[-1].tolist()]
        if min(nodes) < inf.min_nodes:
            return self._failed(FailureReason.TOO_FEW_NODES,
                                f"too few coarse nodes (ref {nodes[0]}, src {nodes[1]}; need "
                                f"inference.min_nodes={inf.min_nodes}): the clouds are too small in extent",
                                dict(timer.times))

        feats = torch.ones((pyramid.points[0].shape[0], bb.input_dim), dtype=torch.float32, device=self.device)
        outputs = self.model(pyramid, feats, timer=timer, encodings=encodings)
        for i, lengths in enumerate(pyramid.lengths):
            outputs[f"lengths_s{i + 1}"] = lengths
        ref_corr = outputs["fine_ref_corr_points"].detach().cpu().numpy()
        src_corr = outputs["fine_src_corr_points"].detach().cpu().numpy()
        scores = outputs["fine_corr_scores"].detach().cpu().numpy()

        if inf.estimator == "ransac":
            from ..model.ransac import ransac_transform

            with timer("ransac"):
                if len(ref_corr) >= inf.ransac.num_points:
                    transform = np.asarray(ransac_transform(
                        ref_corr, src_corr, distance_threshold=inf.ransac.distance_threshold,
                        num_samples=inf.ransac.num_points, max_iterations=inf.ransac.num_iterations,
                        seed=inf.ransac.seed), dtype=np.float64)
                else:
                    transform = np.eye(4)
        else:
            transform = outputs["estimated_transform"].detach().cpu().numpy().astype(np.float64)
        num_inliers, confidence = compute_confidence(ref_corr, src_corr, transform, inf.inlier_radius,
                                                     inf.confidence_count_scale)
        quality: Dict[str, float] = {}
        if np.all(np.isfinite(transform)):
            with timer("confidence"):  # the features of rdmnet_core.calibration, on the network's own input clouds
                ref_np, src_np = ref_t.cpu().numpy(), src_t.cpu().numpy()
                quality = {"fit": ReferenceFit(ref_np, self._fit_config, one_shot=True).score(src_np, transform),
                           "inlier_ratio": num_inliers / max(1, len(ref_corr)),
                           "log_inliers": float(np.log1p(num_inliers))}
            if self.calibration is not None:
                confidence = self.calibration.probability(quality)
        failure = None
        if not np.all(np.isfinite(transform)):
            failure = FailureReason.NON_FINITE
            notes.append("the estimated transform is not finite")
            transform = np.eye(4)
        elif num_inliers < inf.min_inliers:
            failure = FailureReason.TOO_FEW_INLIERS
            notes.append(f"{num_inliers} inlier correspondences of {len(ref_corr)} (< inference.min_inliers="
                         f"{inf.min_inliers})")
        result = Registration(transform=transform, ref_corr_points=ref_corr, src_corr_points=src_corr,
                              corr_scores=scores, num_inliers=num_inliers, confidence=confidence,
                              timings=dict(timer.times), success=failure is None, failure=failure,
                              message="; ".join(notes), scores=quality)
        return result, outputs

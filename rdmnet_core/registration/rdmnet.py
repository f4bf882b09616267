"""``Registrar``: numpy scans in, a ``Registration`` (src -> ref transform) out.

It owns the device, the input preparation (initial voxelization, neighbourhood pyramid), the RDMNet model and the
pose estimator (the network's LGR, or RANSAC over the same fine correspondences)::

    from rdmnet_core import Registrar
    reg = Registrar.from_checkpoint("rdmnet.pth.tar")          # architecture read from the checkpoint
    result = reg.register(src_scan_xyz, ref_scan_xyz)           # raw scans, (N, 3+) arrays
    result.transform                                            # 4x4 float64, p_ref = R p_src + t

Input problems split in two kinds: arrays that are not point clouds at all (wrong rank, fewer than 3 columns, not
numeric) raise :class:`RegistrationInputError`; data that is valid but unusable (too few points after removing
non-finite rows and voxelization, collinear clouds, too few coarse nodes) return a result with ``success=False``, an
identity transform, a :class:`~rdmnet_core.types.FailureReason` and a message. Nothing reaches the network that it
cannot handle. An ``initial_guess`` is applied by moving ``src`` (the network is global: it needs none, but takes it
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

import contextlib
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple, Union

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..calibration import ConfidenceCalibration, calibration_from_meta
from ..fit import FitConfig, ReferenceFit
from ..geometry import inverse, make_transform
from ..model.config import RDMNetConfig, load_rdmnet_config
from ..types import FailureReason, Registration
from .base import moved, register_pretransformed

__all__ = ["Registrar", "RegistrationInputError", "PreparedCloud", "resolve_device", "compute_confidence"]

log = logging.getLogger(__name__)

# Beyond this the float32 voxel arithmetic loses the 0.3 m resolution (and integer cell indices overflow): no LiDAR
# scan in a sensor frame comes near it.
MAX_COORDINATE = 1.0e5  # m


class RegistrationInputError(ValueError):
    """An input array is not a point cloud (shape / dtype)."""


@dataclass(frozen=True, eq=False)
class PreparedCloud:
    """One cloud made ready for the network by :meth:`Registrar.prepare`: its checked (and voxelized) input points
    and its own neighbourhood pyramid, which depend on that cloud alone. Passed to :meth:`Registrar.register` in
    place of an array (either side, any number of pairs), it skips that work; the answers are identical.

    ``failure`` / ``reason``: why the cloud cannot be registered (the message of a registration with it is
    ``"<src|ref> <reason>"``, the same as for the raw array); ``pyramid`` is then None. ``settings``: the
    registrar settings it was made with (voxel sizes, radii, limits, device), checked on use."""

    points: torch.Tensor  # (N, 3) float32 on the registrar's device: the network's stage-1 input
    pyramid: Any  # rdmnet_core.ops.Pyramid of this cloud alone (lengths (1,) per stage), None on failure
    dropped: int  # non-finite rows removed
    voxelized: bool
    settings: Tuple
    failure: Optional[FailureReason] = None
    reason: str = ""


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


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """Set torch intra-op threads for one call and restore them (a global setting: never changed at import)."""
    if n <= 0:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _as_cloud(name: str, points) -> Tuple[np.ndarray, int]:
    """(N, 3) float32 finite xyz and the number of rows dropped as non-finite."""
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    try:
        arr = np.asarray(points)
    except Exception as exc:  # noqa: BLE001 - ragged lists etc.
        raise RegistrationInputError(f"{name}: cannot be read as an array: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise RegistrationInputError(f"{name}: expected an (N, 3+) array of points, got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise RegistrationInputError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    finite = np.isfinite(xyz).all(axis=1)
    dropped = int(xyz.shape[0] - np.count_nonzero(finite))
    if dropped:
        xyz = xyz[finite]
    return xyz, dropped


def _range_problem(xyz: np.ndarray) -> Optional[str]:
    """Why a cloud is not a LiDAR scan in metres (reason without the cloud's name), or None."""
    if xyz.size and float(np.abs(xyz).max()) > MAX_COORDINATE:
        return (f"has coordinates beyond {MAX_COORDINATE:g} m (max |x| {float(np.abs(xyz).max()):.3g}): not a "
                f"LiDAR scan in metres")
    return None


def _degeneracy(points: np.ndarray) -> Optional[str]:
    """Why a cloud cannot constrain a rigid transform, or None. Collinear (or single-point) clouds leave the rotation
    about their axis free; planar clouds are accepted (the network decides)."""
    if len(points) < 3:
        return f"only {len(points)} points"
    centred = points.astype(np.float64) - points.mean(axis=0)
    eig = np.linalg.eigvalsh(centred.T @ centred / len(points))  # ascending
    if eig[1] < 1e-4:  # second principal std < 1 cm
        return f"points are (nearly) collinear (principal std {np.sqrt(np.maximum(eig[::-1], 0)).round(4).tolist()} m)"
    return None


class Registrar:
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
    def _prepared_settings(self, voxelize: bool) -> Tuple:
        bb = self.config.model.backbone
        return (self.config.input_voxel_size if voxelize else None, bb.num_stages, bb.init_voxel_size,
                bb.init_radius, tuple(bb.neighbor_limits), str(self.device))

    def prepare(self, points, voxelize: bool = True) -> PreparedCloud:
        """The per-cloud part of a registration, done once: checks (non-finite rows, range, point count,
        degeneracy), the initial voxelization and the cloud's pyramid (grid subsampling, radius neighbours). Use
        it for a cloud registered more than once (an odometry keyframe against every new scan): ``register(src,
        prepared_ref)`` then only builds the other cloud's pyramid, with the same answer as ``register(src, ref)``
        (every pyramid op works cloud by cloud; the pair pyramid is the two stacked). Raises
        :class:`RegistrationInputError` for arrays that are not point clouds; unusable clouds come back with
        ``failure`` set (a registration with one fails with that reason)."""
        with _torch_threads(self.config.inference.num_threads), torch.inference_mode():
            return self._prepare(points, voxelize)

    def _prepare(self, points, voxelize: bool) -> PreparedCloud:
        from ..ops import grid_subsample

        xyz, dropped = _as_cloud("cloud", points)
        settings = self._prepared_settings(voxelize)

        def failed(failure: FailureReason, reason: str, pts: torch.Tensor) -> PreparedCloud:
            return PreparedCloud(pts, None, dropped, voxelize, settings, failure, reason)

        cloud = torch.from_numpy(xyz).to(self.device)
        why = _range_problem(xyz)
        if why:
            return failed(FailureReason.OUT_OF_RANGE, why, cloud)
        if voxelize:
            if cloud.shape[0] == 0:
                return failed(FailureReason.NO_POINTS, "has no finite points", cloud)
            cloud, _ = grid_subsample(cloud, torch.tensor([cloud.shape[0]], dtype=torch.int64, device=self.device),
                                      self.config.input_voxel_size)
        problem = self._cloud_problem(cloud)
        if problem:
            return failed(*problem, cloud)
        return PreparedCloud(cloud, self._cloud_pyramid(cloud), dropped, voxelize, settings)

    def _cloud_pyramid(self, cloud: torch.Tensor):
        """One cloud's pyramid, with the nearest-upsampling columns the decoder reads (stages 2..4) computed now so
        that a cached pyramid holds them too."""
        from ..ops import build_cloud_pyramid

        bb = self.config.model.backbone
        pyr = build_cloud_pyramid(cloud, bb.num_stages, bb.init_voxel_size, bb.init_radius, list(bb.neighbor_limits))
        for stage in range(1, bb.num_stages - 1):
            pyr.nearest_upsampling(stage)
        return pyr

    def _cloud_problem(self, cloud: torch.Tensor) -> Optional[Tuple[FailureReason, str]]:
        """Why a voxelized cloud cannot go to the network (reason without the cloud's name), or None."""
        inf = self.config.inference
        if cloud.shape[0] < inf.min_points:
            return (FailureReason.TOO_FEW_POINTS, f"has {cloud.shape[0]} points after voxelization, fewer than "
                    f"inference.min_points={inf.min_points}")
        why = _degeneracy(cloud.cpu().numpy())
        if why:
            return FailureReason.DEGENERATE, f"is degenerate: {why}"
        return None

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

        result, outputs = self._orders(ref_t, src_t, timer, notes, symmetric, ref_pyr, src_pyr)
        threshold = self.confidence_threshold
        if outputs and (inf.yaw_hypotheses_deg or inf.shift_hypotheses_m) and (not result.success or (
                threshold is not None and result.confidence < threshold)):
            result = self._try_hypotheses(ref_t, src_t, timer, notes, symmetric, result, ref_pyr)
        for _ in range(inf.refine_passes if outputs and result.success else 0):
            refined = self._refine(ref_t, src_t, timer, notes, symmetric, result, ref_pyr)
            if refined is result:  # not kept: a further pass would start from the same answer and repeat it
                break
            result = refined
        result.timings = dict(timer.times, total=time.perf_counter() - t_start)
        return result, outputs

    def _orders(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                ref_pyr=None, src_pyr=None) -> Tuple[Registration, Dict[str, torch.Tensor]]:
        """The given order, and with ``symmetric`` the swapped one too: the answer with the higher confidence.
        ``ref_pyr`` / ``src_pyr``: the clouds' own pyramids when already built (prepared clouds); each cloud's is
        built at most once, and both orders stack the same two."""
        from ..ops import stack_pyramids
        from ..ops.grid_subsample import map_clouds

        with timer("pyramid"):
            missing = [t for t, p in ((ref_t, ref_pyr), (src_t, src_pyr)) if p is None]
            # the two clouds side by side when torch may use 2 threads, as the stacked build does
            built = iter(map_clouds(self._cloud_pyramid, [(t,) for t in missing], sum(t.shape[0] for t in missing)))
            ref_pyr = next(built) if ref_pyr is None else ref_pyr
            src_pyr = next(built) if src_pyr is None else src_pyr
            pyramid = stack_pyramids(ref_pyr, src_pyr)
        direct, outputs = self._network_pass(ref_t, src_t, timer, list(notes), pyramid)
        if not (symmetric and outputs):  # no outputs: the network did not run (too few coarse nodes)
            return direct, outputs
        with timer("pyramid"):
            pyramid = stack_pyramids(src_pyr, ref_pyr)
        swapped, _ = self._network_pass(src_t, ref_t, timer, list(notes), pyramid)
        keep_swapped = swapped.success and (not direct.success or swapped.confidence > direct.confidence)
        result = _inverted(swapped) if keep_swapped else direct
        result.message = _joined(result.message, f"symmetric: {'swapped' if keep_swapped else 'given'} order kept "
                                 f"(confidence given {direct.confidence:.3f}, swapped {swapped.confidence:.3f})")
        return result, outputs

    def _hypotheses(self) -> List[Tuple[str, np.ndarray]]:
        """(label, A) of every hypothesis: the source is registered as A p (yaw turns, then forward shifts)."""
        inf = self.config.inference
        out = [(f"{yaw:+g} deg", make_transform(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), np.zeros(3)))
               for yaw in inf.yaw_hypotheses_deg]
        out += [(f"{dx:+g} m", make_transform(np.eye(3), np.array([dx, 0.0, 0.0]))) for dx in inf.shift_hypotheses_m]
        return out

    def _try_hypotheses(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                        best: Registration, ref_pyr=None) -> Registration:
        """The pair again from each of :meth:`_hypotheses`, run when the answer is failed or below the calibrated
        threshold. Yaw: the network was trained on pairs within +-45 deg of yaw (augmentation) and fails beyond (real
        seq 00 scans 72 -> 77, 57 deg: 37 deg off). Forward shift: on a self-similar road it can collapse to near-zero
        motion (simulated VLP-16 pair 110 -> 114: 8 m short; from a source 8 m ahead: 0.1 deg / 12 cm). The answer
        with the highest confidence wins, expressed in the untouched source frame."""
        tried = [f"given {best.confidence:.3f}"]
        for label, A in self._hypotheses():
            cand = self._orders_from(A, ref_t, src_t, timer, notes, symmetric, ref_pyr)
            tried.append(f"{label} {cand.confidence:.3f}")
            if cand.success and (not best.success or cand.confidence > best.confidence):
                best = replace(cand, message=_joined(cand.message, f"hypothesis {label} kept"))
        best.message = _joined(best.message, "hypotheses: " + ", ".join(tried))
        return best

    def _refine(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                first: Registration, ref_pyr=None) -> Registration:
        """One refinement pass: the source moved by the answer T and registered again (both orders with
        ``symmetric``); the new answer D composed as D T, its correspondences mapped back into the untouched source
        frame. Kept if it succeeds with at least the first answer's confidence. Why: the network registers a nearly
        aligned pair far more precisely than a 10 m one (its patches then hold the same surfaces); measured on the
        held-out real seq 00 9 m pairs (both directions): RRE 0.46 -> 0.28 deg, RTE 10.9 -> 8.4 cm; the pair
        76 -> 81 in the 57 deg turn from 2.4 to 0.38 deg."""
        cand = self._orders_from(np.asarray(first.transform, np.float64), ref_t, src_t, timer, notes, symmetric,
                                 ref_pyr)
        if not cand.success or cand.confidence < first.confidence:
            first.message = _joined(first.message, f"refinement pass not kept (confidence {cand.confidence:.3f})")
            return first
        return replace(cand, message=_joined(first.message, f"refined by a pass from the answer (confidence "
                                                            f"{first.confidence:.3f} -> {cand.confidence:.3f})"))

    def _orders_from(self, A: np.ndarray, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                     ref_pyr=None) -> Registration:
        """:meth:`_orders` with the source registered as A p (a hypothesis, or the answer of a refinement pass), the
        answer expressed in the untouched source frame: D A, the correspondences mapped back by A^-1."""
        R = torch.as_tensor(A[:3, :3], dtype=src_t.dtype, device=src_t.device)
        t = torch.as_tensor(A[:3, 3], dtype=src_t.dtype, device=src_t.device)
        cand, _ = self._orders(ref_t, src_t @ R.T + t, timer, notes, symmetric, ref_pyr)  # the moved src: new pyramid
        return replace(cand, transform=np.asarray(cand.transform, np.float64) @ A,
                       src_corr_points=moved(cand.src_corr_points, inverse(A)))

    def _network_pass(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, pyramid
                      ) -> Tuple[Registration, Dict[str, torch.Tensor]]:
        """The network and the pose estimator on voxelized, checked clouds: ``src_t`` onto ``ref_t``, ``pyramid``
        their stacked pair pyramid."""
        inf = self.config.inference
        bb = self.config.model.backbone
        nodes = [int(x) for x in pyramid.lengths[-1].tolist()]
        if min(nodes) < inf.min_nodes:
            return self._failed(FailureReason.TOO_FEW_NODES,
                                f"too few coarse nodes (ref {nodes[0]}, src {nodes[1]}; need "
                                f"inference.min_nodes={inf.min_nodes}): the clouds are too small in extent",
                                dict(timer.times))

        feats = torch.ones((pyramid.points[0].shape[0], bb.input_dim), dtype=torch.float32, device=self.device)
        outputs = self.model(pyramid, feats, timer=timer)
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
                quality = {"fit": ReferenceFit(ref_np, self._fit_config).score(src_np, transform),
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


def _joined(*parts: str) -> str:
    return "; ".join(p for p in parts if p)


def _inverted(result: Registration) -> Registration:
    """A registration of (ref, src) read as one of (src, ref): the inverse transform, the correspondence pairs
    swapped; the quality features (fit, inliers) stay those the answer was judged by."""
    return replace(result, transform=inverse(np.asarray(result.transform, np.float64)),
                   ref_corr_points=result.src_corr_points, src_corr_points=result.ref_corr_points)

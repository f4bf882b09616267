"""Registrars the odometry engine can drive, built from one typed config.

A registrar is anything with ``register(src, ref[, initial_guess]) -> Registration`` (src -> ref, 4x4 float64).
Kinds:

- ``"rdmnet"`` (the product default): the learned RDMNet :class:`rdmnet_core.registration.Registrar`; imported lazily
  so that the ICP path never imports torch.
- ``"icp"``: a classical small_gicp GICP (or point-to-plane / point-to-point ICP) baseline. It is the reference the
  model is measured against and what tests use while no trained weights exist.

Refinement: :class:`Refiner` runs a short GICP seeded by the model's transform; :class:`RefinedRegistrar` wraps any
registrar with it and keeps the model's own answer in ``Registration.seed_transform`` so both can be reported.
"""
from __future__ import annotations

import dataclasses
import hashlib
import inspect
import time
from dataclasses import dataclass, field
from typing import Any, Optional, Tuple

import numpy as np

from .geometry import inverse, rotation_angle
from .types import Registration


REGISTRAR_KINDS = ("rdmnet", "icp")
GICP_TYPES = ("GICP", "PLANE_ICP", "ICP")


@dataclass
class GicpConfig:
    """small_gicp parameters (see small_gicp.align)."""

    registration_type: str = "GICP"  # GICP | PLANE_ICP | ICP
    downsampling_resolution: float = 0.3  # m; the 0.3 m voxels of the RDMNet KITTI setting
    max_correspondence_distance: float = 1.0  # m
    num_neighbors: int = 20  # for covariance / normal estimation
    max_iterations: int = 50
    # One thread keeps the optimisation's reductions in a fixed order: the engine is deterministic for a given input.
    num_threads: int = 1


@dataclass
class RefineConfig:
    """Refinement of each network registration by a local method (GICP) seeded with the network's transform.

    On by default: the shipped small model finds the right basin (prior-free, 10 m apart) but its own pose is good
    to ~0.1-0.3 m / 0.2-0.8 deg, which chained over keyframes drifts several per cent; GICP from that seed brings
    it to centimetres (README, "Shipped default model"). It applies to the network only: the icp registrar is
    itself a local method."""

    enabled: bool = True
    gicp: GicpConfig = field(
        default_factory=lambda: GicpConfig(max_correspondence_distance=0.5, max_iterations=30)
    )
    # A refinement that moves the seed further than this did not converge to the same basin: keep the seed.
    max_correction_m: float = 1.0
    max_correction_deg: float = 5.0


@dataclass
class RegistrarConfig:
    kind: str = "rdmnet"  # rdmnet | icp
    checkpoint: str = ""  # RDMNet weights; empty = the shipped default model
    model_config: str = ""  # RDMNet architecture YAML; empty = inferred from the checkpoint
    device: str = "auto"  # auto | cpu | cuda | cuda:N (RDMNet only)
    icp: GicpConfig = field(default_factory=GicpConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)

    @property
    def refines(self) -> bool:
        """Whether registrations get refined: ``refine.enabled`` and a network registrar."""
        return bool(self.refine.enabled) and self.kind == "rdmnet"

    def __post_init__(self) -> None:
        if self.kind not in REGISTRAR_KINDS:
            raise ValueError(f"registrar kind {self.kind!r} unknown; choose one of {REGISTRAR_KINDS}")


def accepts_initial_guess(registrar: Any) -> bool:
    """Whether ``registrar.register`` takes an ``initial_guess`` keyword (duck typing on its signature)."""
    try:
        params = inspect.signature(registrar.register).parameters
    except (TypeError, ValueError):
        return False
    return "initial_guess" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def _content_key(points: np.ndarray) -> Tuple[Tuple[int, ...], bytes]:
    """Key of a cloud by content (not by id, which Python reuses once an array is freed)."""
    arr = np.ascontiguousarray(points)
    return arr.shape, hashlib.blake2b(arr.view(np.uint8), digest_size=16).digest()


class GicpRegistrar:
    """small_gicp registration of ``src`` onto ``ref``; the reference preprocessing is cached across calls.

    Odometry registers many consecutive scans against the same keyframe, so the keyframe's downsampling,
    covariances and k-d tree are built once per keyframe (the cache holds one reference, bounded).
    ``confidence`` is the inlier ratio: source points with a correspondence within max_correspondence_distance.
    """

    def __init__(self, config: Optional[GicpConfig] = None) -> None:
        import small_gicp  # noqa: F401 - fail early with a clear ImportError

        self.config = config or GicpConfig()
        if self.config.registration_type not in GICP_TYPES:
            raise ValueError(f"registration_type {self.config.registration_type!r} not in {GICP_TYPES}")
        self._ref_key = None
        self._ref_cache = None

    def _preprocess(self, points: np.ndarray):
        import small_gicp

        c = self.config
        return small_gicp.preprocess_points(
            np.asarray(points[:, :3], dtype=np.float64),
            downsampling_resolution=c.downsampling_resolution,
            num_neighbors=c.num_neighbors,
            num_threads=c.num_threads,
        )

    def _reference(self, ref: np.ndarray):
        key = _content_key(ref)
        if key != self._ref_key:
            self._ref_cache = self._preprocess(ref)
            self._ref_key = key
        return self._ref_cache

    def register(self, src: np.ndarray, ref: np.ndarray, initial_guess: Optional[np.ndarray] = None) -> Registration:
        import small_gicp

        c = self.config
        t0 = time.perf_counter()
        ref_cloud, ref_tree = self._reference(ref)
        src_cloud, _ = self._preprocess(src)
        t1 = time.perf_counter()
        guess = np.eye(4) if initial_guess is None else np.asarray(initial_guess, dtype=np.float64)
        if src_cloud.size() < 3 or ref_cloud.size() < 3:
            return Registration(transform=guess.copy(), success=False, message="too few points after downsampling")
        result = small_gicp.align(
            ref_cloud,
            src_cloud,
            ref_tree,
            init_T_target_source=guess,
            registration_type=c.registration_type,
            max_correspondence_distance=c.max_correspondence_distance,
            num_threads=c.num_threads,
            max_iterations=c.max_iterations,
        )
        t2 = time.perf_counter()
        transform = np.array(result.T_target_source, dtype=np.float64)
        finite = bool(np.isfinite(transform).all())
        # Hitting max_iterations on sparse clouds usually still leaves a good estimate (the step size just stays
        # above the epsilon); the engine's inlier and motion checks judge it, so only a non-finite result fails.
        success = finite
        message = "non-finite transform" if not finite else \
            ("" if result.converged else f"not converged after {result.iterations} iterations")
        return Registration(
            transform=transform if finite else guess.copy(),
            num_inliers=int(result.num_inliers),
            confidence=float(result.num_inliers) / max(1, src_cloud.size()),
            timings={"preprocess": t1 - t0, "align": t2 - t1},
            success=success,
            message=message,
        )


class Refiner:
    """Local refinement of a seed transform (GICP by default); rejects corrections outside the seed's basin."""

    def __init__(self, config: Optional[RefineConfig] = None) -> None:
        self.config = config or RefineConfig(enabled=True)
        self._gicp = GicpRegistrar(self.config.gicp)

    def refine(self, src: np.ndarray, ref: np.ndarray, seed: np.ndarray) -> Tuple[np.ndarray, str]:
        """(transform, note): the refined transform, or the seed with a note saying why it was kept."""
        result = self._gicp.register(src, ref, initial_guess=seed)
        if not result.success:
            return seed, f"refinement kept seed: {result.message}"
        correction = inverse(seed) @ result.transform
        dt = float(np.linalg.norm(correction[:3, 3]))
        dr = float(np.degrees(rotation_angle(correction)))
        if dt > self.config.max_correction_m or dr > self.config.max_correction_deg:
            return seed, f"refinement kept seed: correction {dt:.2f} m / {dr:.1f} deg too large"
        return result.transform, ""


class RefinedRegistrar:
    """Any registrar followed by a :class:`Refiner`; ``seed_transform`` keeps the unrefined answer."""

    def __init__(self, base: Any, refiner: Refiner) -> None:
        self.base = base
        self.is_learned = bool(getattr(base, "is_learned", False))  # the engine's role of the wrapped registrar
        self.refiner = refiner
        self._base_takes_guess = accepts_initial_guess(base)

    def register(self, src: np.ndarray, ref: np.ndarray, initial_guess: Optional[np.ndarray] = None) -> Registration:
        if self._base_takes_guess:
            reg = self.base.register(src, ref, initial_guess=initial_guess)
        else:
            # The base cannot take a guess: give it the pre-transformed source and undo it afterwards.
            guess = np.eye(4) if initial_guess is None else np.asarray(initial_guess, dtype=np.float64)
            moved = np.asarray(src, dtype=np.float32).copy()
            moved[:, :3] = (src[:, :3].astype(np.float64) @ guess[:3, :3].T + guess[:3, 3]).astype(np.float32)
            reg = self.base.register(moved, ref)
            reg = dataclasses.replace(reg, transform=np.asarray(reg.transform, np.float64) @ guess)
        if not reg.success:
            return reg
        t0 = time.perf_counter()
        refined, note = self.refiner.refine(src, ref, np.asarray(reg.transform, dtype=np.float64))
        timings = dict(reg.timings)
        timings["refine"] = time.perf_counter() - t0
        message = "; ".join(m for m in (reg.message, note) if m)
        return dataclasses.replace(reg, transform=refined, seed_transform=np.asarray(reg.transform, np.float64),
                                   timings=timings, message=message)


def make_registrar(config: Optional[RegistrarConfig] = None) -> Any:
    """Registrar of ``config.kind``, wrapped with refinement when ``config.refines``."""
    config = config or RegistrarConfig()
    if config.kind == "icp":
        registrar: Any = GicpRegistrar(config.icp)
    else:
        from .registration import Registrar  # torch and the network load only on this path

        registrar = Registrar.from_checkpoint(
            config.checkpoint or None, config=config.model_config or None, device=config.device
        )
    if config.refines:
        registrar = RefinedRegistrar(registrar, Refiner(config.refine))
    return registrar

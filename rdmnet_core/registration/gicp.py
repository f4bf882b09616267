"""small_gicp registration: the classical baseline and the engine's per-scan tracker (``registrar.kind: icp``)."""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ..types import FailureReason, Registration
from .base import as_guess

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

    is_learned = False  # a local method: the engine's per-scan tracker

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
        guess = as_guess(initial_guess)
        if src_cloud.size() < 3 or ref_cloud.size() < 3:
            return Registration(transform=guess.copy(), success=False, failure=FailureReason.TOO_FEW_POINTS,
                                message="too few points after downsampling")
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
            failure=None if success else FailureReason.NON_FINITE,
            message=message,
        )



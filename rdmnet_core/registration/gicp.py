"""small_gicp registration: the classical baseline and the engine's per-scan tracker (``registrar.kind: icp``)."""
from __future__ import annotations

import hashlib
import os
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, ClassVar, Dict, Optional, Tuple

import numpy as np

from ..config_io import Range, check_ranges
from ..types import FailureReason, Registration
from .base import as_guess

GICP_TYPES = ("GICP", "PLANE_ICP", "ICP")


@dataclass
class GicpConfig:
    """small_gicp parameters (see small_gicp.align)."""

    registration_type: str = "GICP"  # GICP | PLANE_ICP | ICP
    downsampling_resolution: float = 0.3  # m; the 0.3 m voxels of the RDMNet KITTI setting
    source_resolution: float = 0.0  # m; a source coarser than the reference (0: the same; see registrar.icp)
    max_correspondence_distance: float = 1.0  # m
    num_neighbors: int = 20  # for covariance / normal estimation
    max_iterations: int = 50
    # One thread keeps the optimisation's reductions in a fixed order: the engine is deterministic for a given input.
    num_threads: int = 1
    # Threads of the k-d tree and the per-point covariances (0 = every core). Each point's covariance is computed on
    # its own, so the result is the same for any count (tested); the downsampling, whose point order would change,
    # always runs on one thread. One by default: on the 2-core CPU measured, with the player and the network busy,
    # two OpenMP threads made the live node's tracking slower (p50 73 -> 120 ms), not faster.
    preprocess_threads: int = 1

    # Allowed values (rdmnet_core.config_io; every one also finite).
    RANGES: ClassVar[Dict[str, Range]] = {
        "downsampling_resolution": Range(gt=0),  # a voxel grid needs a voxel size
        "source_resolution": Range(ge=0),  # 0: the reference's
        "max_correspondence_distance": Range(gt=0),  # 0: no correspondence, no registration
        "num_neighbors": Range(ge=3),  # a covariance (a plane) needs 3 points
        "max_iterations": Range(ge=1),
        "num_threads": Range(ge=1),
        "preprocess_threads": Range(ge=0),  # 0: every core
    }

    def __post_init__(self) -> None:
        check_ranges(self)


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
        src, ref = self.config.source_resolution, self.config.downsampling_resolution
        if src != 0.0 and not src > ref:  # a finer source would silently fall back to the reference's voxels
            raise ValueError(f"source_resolution {src} m must be 0 (the reference's {ref} m) or coarser than "
                             f"downsampling_resolution {ref} m")
        # Preprocessed clouds by content: the keyframe being tracked against, and the newest cloud preprocessed at
        # full resolution as a source (a keyframe edge), which is the next reference. Two entries, bounded.
        self._cache: "OrderedDict[Tuple[Tuple[int, ...], bytes], Any]" = OrderedDict()

    def reconfigure(self, config: GicpConfig) -> None:
        """New settings (validated as by the constructor; the engine scales them to a stream's scene). The cached
        clouds, made at the old ones, are dropped, and a cache shared with another registrar is no longer shared."""
        if config == self.config:
            return
        fresh = GicpRegistrar(config)
        self.config, self._cache = fresh.config, fresh._cache

    def share_references(self, other: "GicpRegistrar") -> bool:
        """Use ``other``'s cache of preprocessed clouds when both preprocess alike (the same reference voxels and
        covariance neighbours: the same clouds, bit for bit), so that two registrars of one thread that register
        the same pair (a keyframe edge's full-resolution GICP and the refinement of the network's answer) build
        each cloud once. Returns whether they now share it. Not for registrars used by different threads."""
        a, b = self.config, other.config
        if (a.downsampling_resolution, a.num_neighbors) != (b.downsampling_resolution, b.num_neighbors):
            return False
        self._cache = other._cache
        return True

    def _preprocess(self, points: np.ndarray, resolution: float):
        """(cloud with normals and covariances, k-d tree): small_gicp.preprocess_points, with the downsampling on
        one thread (a fixed point order) and the rest on ``preprocess_threads``."""
        import small_gicp

        c = self.config
        threads = c.preprocess_threads or os.cpu_count() or 1
        cloud = small_gicp.voxelgrid_sampling(np.asarray(points[:, :3], dtype=np.float64), resolution, num_threads=1)
        tree = small_gicp.KdTree(cloud, num_threads=threads)
        small_gicp.estimate_normals_covariances(cloud, tree, num_neighbors=c.num_neighbors, num_threads=threads)
        return cloud, tree

    @property
    def coarse_source(self) -> bool:
        """Whether sources are downsampled coarser than references (the engine then registers keyframe edges again
        at full resolution: ``register(..., full_resolution=True)``)."""
        c = self.config
        return c.source_resolution > c.downsampling_resolution

    def prepare_reference(self, points: np.ndarray) -> None:
        """Preprocess ``points`` as a reference now (cached), so that the next registration onto it, or of it at
        full resolution, does not."""
        self._full(points)

    def _full(self, points: np.ndarray):
        """``points`` at the reference resolution, cached: a reference (or an edge's source that becomes one)."""
        key = _content_key(points)
        if key in self._cache:
            self._cache.move_to_end(key)
        else:
            self._cache[key] = self._preprocess(points, self.config.downsampling_resolution)
            while len(self._cache) > 2:
                self._cache.popitem(last=False)
        return self._cache[key]

    def register(self, src: np.ndarray, ref: np.ndarray, initial_guess: Optional[np.ndarray] = None, *,
                 full_resolution: bool = False) -> Registration:
        """``src`` onto ``ref`` from ``initial_guess``; ``full_resolution``: the source at the reference resolution
        even when ``source_resolution`` is coarser (and kept in the cache: a keyframe edge's source is the next
        reference)."""
        import small_gicp

        c = self.config
        t0 = time.perf_counter()
        ref_cloud, ref_tree = self._full(ref)
        if full_resolution:
            src_cloud = self._full(src)[0]
        else:
            resolution = c.source_resolution if self.coarse_source else c.downsampling_resolution
            src_cloud = self._preprocess(src, resolution)[0]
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



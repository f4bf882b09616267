"""One measure of fit for every registration the engine considers (tracking, network edges, recovery).

fit(src, ref, T) = the fraction of (a fixed subsample of) the source points that lie within ``radius`` of the
reference cloud after ``T`` is applied. It is computed the same way, on the same preprocessed clouds, whichever
method produced ``T``, so answers of GICP and of the network can be compared directly.

Why this measure: it needs nothing from the method (no residual model, no correspondences), it is bounded in
[0, 1], and it separates right from wrong alignments of real scans: on the real KITTI seq 00 scans 9-11 m apart
(0.3 m voxels) the ground-truth transform scores 0.52-0.57 at radius 0.3 m (mean; worst 0.33), against 0.44 for the same pair 0.5 m
off, 0.32 for 2 m off and 0.21 for 9 m off (one keyframe spacing, the repeated-structure failure). An absolute
threshold is therefore only a coarse lost-tracking check; the arbitration compares candidates on the same pair.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["FitConfig", "ReferenceFit"]


@dataclass
class FitConfig:
    radius: float = 0.3  # m: one 0.3 m voxel, the most discriminative radius measured (module docstring)
    max_points: int = 4000  # source points scored (an even stride over the cloud): ~2 ms per query

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.max_points < 10:
            raise ValueError("fit.radius must be > 0 and fit.max_points >= 10")


class ReferenceFit:
    """A reference (keyframe) cloud with its k-d tree, built once; ``score`` is thread-safe (read-only queries)."""

    def __init__(self, ref_points: np.ndarray, config: FitConfig, one_shot: bool = False) -> None:
        """``one_shot``: the fit of a single score (the registrar's confidence). Its tree splits at the sliding
        midpoint instead of the median: the same answers (the queries are exact), built in 2/3 of the time and
        queried ~10 % slower (real KITTI 09 scan, 13900 points: build + spacing + one score 4.4 -> 3.9 ms)."""
        self.config = config
        ref = np.asarray(ref_points[:, :3], dtype=np.float64)
        self._tree = cKDTree(ref, balanced_tree=not one_shot)
        # Sparse clouds (a 16-beam sensor, a thinned scan) have no neighbour within one voxel even when perfectly
        # aligned: the radius is at least 1.5x the reference's median point spacing (0.22 m on 0.3 m voxels of
        # an HDL-64E scan, so 0.32 m there; 0.7 m on the 3000-point synthetic ring scans, so 1.07 m).
        spacing = 0.0
        if len(ref) >= 2:
            d, _ = self._tree.query(ref[:: max(1, len(ref) // 2000)], k=2)
            spacing = float(np.median(d[:, 1]))
        self.radius = max(config.radius, 1.5 * spacing)

    def score(self, src_points: np.ndarray, transform: np.ndarray) -> float:
        """Fraction of the source subsample within ``radius`` of the reference after ``transform`` (src -> ref)."""
        T = np.asarray(transform, dtype=np.float64)
        if len(src_points) == 0 or not np.isfinite(T).all():
            return 0.0
        stride = max(1, len(src_points) // self.config.max_points)
        p = np.asarray(src_points[::stride, :3], dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        d, _ = self._tree.query(p, k=1, distance_upper_bound=self.radius)
        return float(np.isfinite(d).mean())

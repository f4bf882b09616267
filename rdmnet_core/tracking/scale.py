"""Scan scale: the range statistics of a scan and the voxel sizes derived from them (issue #31).

A 5 m room and a 60 m street need voxels two orders of magnitude apart (measured: 0.3 m keyframe voxels tuned to
KITTI streets let a still HDL-32E indoors creep 10-35 cm; 5 cm fixed it). KISS-ICP derives its voxel from the
maximum range; the maximum is one stray return (the indoor pair reaches 77 m through a window while its median is
3.8 m), so the scale here is the median range of the points kept, which every scan of a scene shares.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class ScanScale:
    """Range statistics of one scan [m] (points within the tracker's min/max range only)."""

    points: int
    median_range: float
    p90_range: float
    max_range: float

    @classmethod
    def of(cls, ranges: np.ndarray) -> "ScanScale":
        if len(ranges) == 0:
            raise ValueError("ScanScale of an empty scan")
        p50, p90 = np.percentile(ranges, [50.0, 90.0])
        return cls(int(len(ranges)), float(p50), float(p90), float(np.max(ranges)))


@dataclass(frozen=True)
class DerivedSizes:
    """The sizes a tracker uses, each either derived from a :class:`ScanScale` or given explicitly."""

    voxel_size: float  # m, map voxels (small_gicp GaussianVoxelMap leaf size)
    source_resolution: float  # m, voxel-grid downsampling of each registered scan
    still_translation: float  # m, motion over the still window below which the sensor is still
    min_range: float = 0.0  # m, points nearer than this are dropped (a robot's own body, the sensor's housing)
    refine_voxel_size: float = 0.0  # m, voxels of the slow-motion fine map (0: no refinement)


def derive_sizes(scale: ScanScale, *, voxel_size, voxel_range_ratio: float, min_voxel_size: float,
                 max_voxel_size: float, source_resolution, source_voxel_ratio: float,
                 still_translation, still_range_ratio: float, min_range: float = 0.0,
                 min_range_ratio: float = 0.0, refine_voxel_ratio: float = 0.0) -> DerivedSizes:
    """Sizes from ``scale``; an explicit (not None) ``voxel_size`` / ``source_resolution`` / ``still_translation``
    wins over its derived value. The derived voxel is clamped to [min_voxel_size, max_voxel_size]. The min range is
    the larger of ``min_range`` and ``min_range_ratio`` x median range; the fine voxel ``refine_voxel_ratio`` x voxel."""
    voxel = float(voxel_size) if voxel_size is not None else float(
        np.clip(voxel_range_ratio * scale.median_range, min_voxel_size, max_voxel_size))
    source = float(source_resolution) if source_resolution is not None else voxel * source_voxel_ratio
    # Registration noise grows with range (a fixed angular error moves far points more), so does the still bound;
    # clamped to [1, 5] cm: below 1 cm is under the sensor's own noise, above 5 cm over the window is real motion.
    still = float(still_translation) if still_translation is not None else float(
        np.clip(still_range_ratio * scale.median_range, 0.01, 0.05))
    # A body or housing sits within a fixed distance of the sensor while the scene's median lies one to two orders
    # further out: 0.1 x median is 2.1 m on the norlab robot (its body reaches ~2 m), 1 m in a KITTI street (no
    # return nearer than ~2.5 m) and 0.4 m in a 4 m room, so only what no scene needs is dropped.
    near = max(float(min_range), float(min_range_ratio) * scale.median_range)
    return DerivedSizes(voxel, source, still, near, voxel * float(refine_voxel_ratio))


def tracker_scale(median_range: float, reference_range: float, min_scale: float, exponent: float = 1.0) -> float:
    """Factor on the keyframe tracker's metric sizes (voxels, source resolution, correspondence distance), all tuned
    on KITTI streets: 1 for a scene whose median range is at least ``reference_range``, else (median range /
    ``reference_range``) ** ``exponent``, never below ``min_scale``. Smaller in a smaller scene because every
    structure is closer and finer: a 0.3 m voxel of a 4 m room averages across walls, doors and furniture that a
    street's voxel never holds together. ``exponent`` > 1 shrinks the sizes faster than the range, for a reference
    that must stay at the nearest street's median (see OdometryConfig.scale_exponent). ``reference_range`` 0: off (1)."""
    if not reference_range > 0:
        return 1.0
    if not np.isfinite(median_range) or median_range <= 0:
        raise ValueError(f"tracker_scale: median range must be finite and > 0, got {median_range!r}")
    if not (np.isfinite(exponent) and exponent > 0):
        raise ValueError(f"tracker_scale: exponent must be finite and > 0, got {exponent!r}")
    return float(np.clip(min(median_range / reference_range, 1.0) ** exponent, min_scale, 1.0))


def median_range(points: np.ndarray, min_range: float, max_range: float, min_points: int) -> Optional[float]:
    """Median range [m] of the valid points of a raw scan (N, >=3): finite, not (0, 0, 0) (an invalid beam, not a
    range), at least ``min_range`` and, when ``max_range`` > 0, at most it. None when fewer than ``min_points``."""
    r = np.linalg.norm(np.asarray(points, dtype=np.float64)[:, :3], axis=1)
    keep = np.isfinite(r) & (r > 0) & (r >= min_range)
    if max_range > 0:
        keep &= r <= max_range
    if keep.sum() < min_points:
        return None
    return float(np.median(r[keep]))


def scaled_gicp_config(base, scale: float):
    """A GICP config (``registrar.icp``, sizes tuned on KITTI streets) with its metric sizes times ``scale``:
    downsampling and source resolution, correspondence distance. ``base`` itself at scale 1."""
    if scale >= 1.0:
        return base
    return replace(base, downsampling_resolution=base.downsampling_resolution * scale,
                   source_resolution=base.source_resolution * scale,
                   max_correspondence_distance=base.max_correspondence_distance * scale)


__all__ = ["ScanScale", "DerivedSizes", "derive_sizes", "median_range", "scaled_gicp_config", "tracker_scale"]

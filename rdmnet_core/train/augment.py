"""Training augmentation of a (ref, src, T src->ref) pair, as in the GeoTransformer / RDMNet KITTI datasets.

In order: uniform noise (U(0,1) - 0.5) * ``noise`` on every coordinate of each cloud; one random rotation applied
to ref (probability 0.5; T <- R T) or else to src (T <- T R^T); a common scale U(scale_min, scale_max) of both clouds
and of t; an independent shift U(-shift, shift)^3 of each cloud, with t updated. The official rotation draws Euler
zyx angles each U(0, 2 pi * rotation_factor) (``rotation_factor`` 1.0 = any 3D rotation); ``yaw_only`` keeps only the
angle about z (the vertical of a LiDAR), a cheaper task for short training budgets.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

__all__ = ["AugmentConfig", "random_rotation", "augment_pair"]


@dataclass
class AugmentConfig:
    enabled: bool = True
    noise: float = 0.01  # m, peak-to-peak of the uniform per-coordinate noise
    rotation_factor: float = 1.0  # angles U(0, 2 pi * factor); 0 = no rotation
    yaw_only: bool = False
    scale_min: float = 0.8
    scale_max: float = 1.2
    shift: float = 2.0  # m, half-width of the per-cloud uniform shift


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def random_rotation(rng: np.random.Generator, factor: float = 1.0, yaw_only: bool = False) -> np.ndarray:
    """3x3 rotation Rz(a) Ry(b) Rx(c), angles U(0, 2 pi factor) (b = c = 0 when ``yaw_only``)."""
    a, b, c = rng.uniform(0.0, 2.0 * np.pi * factor, size=3)
    if yaw_only:
        return _rot(2, a)
    return _rot(2, a) @ _rot(1, b) @ _rot(0, c)


def augment_pair(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, cfg: AugmentConfig,
                 rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Augmented (ref, src, transform) with ``transform`` still mapping src onto ref exactly (noise aside)."""
    if not cfg.enabled:
        return ref, src, transform
    ref = ref.astype(np.float64)
    src = src.astype(np.float64)
    T = np.asarray(transform, dtype=np.float64).copy()
    ref = ref + (rng.random(ref.shape) - 0.5) * cfg.noise
    src = src + (rng.random(src.shape) - 0.5) * cfg.noise
    if cfg.rotation_factor > 0:
        R = random_rotation(rng, cfg.rotation_factor, cfg.yaw_only)
        A = np.eye(4)
        A[:3, :3] = R
        if rng.random() > 0.5:
            ref = ref @ R.T
            T = A @ T
        else:
            src = src @ R.T
            T = T @ A.T  # A is a pure rotation: inv(A) = A^T
    scale = rng.uniform(cfg.scale_min, cfg.scale_max)
    ref, src = ref * scale, src * scale
    T[:3, 3] *= scale
    ref_shift = rng.uniform(-cfg.shift, cfg.shift, 3)
    src_shift = rng.uniform(-cfg.shift, cfg.shift, 3)
    ref, src = ref + ref_shift, src + src_shift
    # p_ref + ref_shift = R (p_src + src_shift - src_shift) + t + ref_shift
    T[:3, 3] = T[:3, 3] + ref_shift - T[:3, :3] @ src_shift
    return ref.astype(np.float32), src.astype(np.float32), T

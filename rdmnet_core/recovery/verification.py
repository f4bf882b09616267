"""Verification of a prior-free registration: GICP refinement from the answer, then the shared measure of fit.

A global method (KISS-Matcher, the network from a yaw hypothesis) answers every pair, including pairs that do not
overlap at all; nothing else (no motion prior) says whether the answer is right. An answer is accepted when

1. GICP from it (``gicp``; 1 m correspondences, the basin of a 0.3 m-voxel GICP) moves it by at most
   ``max_correction_m`` / ``max_correction_deg``: a right seed lies inside GICP's basin, so GICP only polishes it;
2. the refined answer's fit (:class:`rdmnet_core.fit.ReferenceFit`, the engine's measure) is at least ``min_fit``;
3. the same measure on the points above the ground (``structure fit``) is at least ``min_structure_fit``.

Why the third check: on a road every scan has a flat ground, and any alignment of two ground planes puts those
points within the fit radius. Measured on the real KITTI seq 00 / seq 09 scans (GICP-refined KISS-Matcher
answers, 10 right pairs 5-15 m apart, most around the two turns, and 10 pairs without overlap: seq 00 scans
40-130 m apart, seq 09 against seq 00): on the raw clouds the right answers fit 0.45-0.78 and the wrong ones as
much as 0.35, a thin margin; on the 0.3 m voxels that global registration works on (the engine's keyframes) right
0.38-0.66, wrong at most 0.24, and above the ground right 0.36-0.68, wrong at most 0.07. The GICP correction
alone separates little (a wrong answer stuck in a local minimum moved 0.25 m / 2.3 deg, a right seed off by
4.7 deg was moved 4.7 deg): its bound only catches GICP leaving the seed's basin.

The ground is found without knowing the sensor's mounting height: the most populated height bin of the lower half
of the cloud (a LiDAR above a road or a floor sees more of the ground than of any other horizontal surface);
points below that level plus ``ground_clearance_m`` are left out of the structure fit.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Dict, Optional

import numpy as np

from ..config_io import Range, check_ranges
from ..fit import FitConfig, ReferenceFit
from ..geometry import inverse, rigid, rotation_angle
from ..registration import GicpConfig, GicpRegistrar

__all__ = ["VerificationConfig", "Verdict", "Verifier", "above_ground", "judge", "structure_reference",
           "structure_score"]

# Refusal reasons (stable strings: benchmark tables, the engine's recovery notes).
REFUSED_GICP = "gicp_failed"
REFUSED_CORRECTION = "correction"
REFUSED_FIT = "fit"
REFUSED_STRUCTURE = "structure_fit"

_GROUND_BIN_M = 0.2  # height bins of the ground search: a road's ground within one sweep is this flat near the car


@dataclass
class VerificationConfig:
    """When a prior-free answer is accepted (module docstring)."""

    # GICP of the verification: 1 m correspondences reach a seed off by the 0.3-0.6 m / 1-4 deg of KISS-Matcher at
    # 0.5 m voxels (0.5 m ones, the engine's refinement of network edges, do not always).
    gicp: GicpConfig = field(default_factory=lambda: GicpConfig(max_correspondence_distance=1.0, max_iterations=50))
    fit: FitConfig = field(default_factory=FitConfig)
    max_correction_m: float = 1.5
    max_correction_deg: float = 8.0  # KISS-Matcher's heading is off by up to 4.7 deg on the real pairs
    # between the wrong answers' highest fits (0.24; above the ground 0.07) and the right ones' lowest (0.38; 0.36)
    min_fit: float = 0.3
    min_structure_fit: float = 0.2
    ground_clearance_m: float = 0.3

    RANGES: ClassVar[Dict[str, Range]] = {
        "max_correction_m": Range(gt=0),
        "max_correction_deg": Range(gt=0, le=180),
        "min_fit": Range(ge=0, le=1),  # a fraction of points
        "min_structure_fit": Range(ge=0, le=1),  # 0: no structure check
        "ground_clearance_m": Range(ge=0, le=5),  # beyond 5 m nothing of a street scene is left
    }

    def __post_init__(self) -> None:
        check_ranges(self, "verification")


@dataclass
class Verdict:
    """One answer judged: ``transform`` is the GICP-refined answer (src -> ref), ``seed`` the answer given."""

    transform: np.ndarray
    seed: np.ndarray
    accepted: bool
    fit: float = 0.0
    structure_fit: float = 0.0
    correction_m: float = float("inf")
    correction_deg: float = float("inf")
    reason: str = ""  # "" when accepted, else the first check that failed (REFUSED_*)


SNAP_TRANSLATION_M = 0.1
SNAP_ROTATION_RAD = np.radians(0.5)


def snap_to_grid(T: np.ndarray) -> np.ndarray:
    """``T`` with its translation rounded to 0.1 m and its rotation vector to 0.5 deg per axis: two answers a few
    micrometres apart map to the same transform (unless they straddle a cell boundary, a chance of ~1e-4)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    out[:3, :3] = Rotation.from_rotvec(np.round(rotvec / SNAP_ROTATION_RAD) * SNAP_ROTATION_RAD).as_matrix()
    out[:3, 3] = np.round(T[:3, 3] / SNAP_TRANSLATION_M) * SNAP_TRANSLATION_M
    return out


def above_ground(points: np.ndarray, clearance: float) -> np.ndarray:
    """The points of ``points`` (N, 3+) higher than the ground level plus ``clearance`` (module docstring)."""
    z = np.asarray(points[:, 2], dtype=np.float64)
    if len(z) < 10:
        return points
    low = z[z <= np.median(z)]
    edges = np.arange(low.min(), low.max() + 2 * _GROUND_BIN_M, _GROUND_BIN_M)
    counts, edges = np.histogram(low, bins=edges)
    ground_top = edges[int(np.argmax(counts)) + 1]
    return points[z > ground_top + clearance]


def judge(seed: np.ndarray, refined: np.ndarray, fit: float, structure_fit: float,
          config: VerificationConfig) -> Verdict:
    """The checks of the module docstring on an answer already refined and scored."""
    corr = inverse(rigid(seed)) @ rigid(refined)
    dt, dr = float(np.linalg.norm(corr[:3, 3])), float(np.degrees(rotation_angle(corr)))
    reason = ""
    if dt > config.max_correction_m or dr > config.max_correction_deg:
        reason = REFUSED_CORRECTION
    elif fit < config.min_fit:
        reason = REFUSED_FIT
    elif structure_fit < config.min_structure_fit:
        reason = REFUSED_STRUCTURE
    return Verdict(np.asarray(refined, np.float64), np.asarray(seed, np.float64), not reason, fit, structure_fit,
                   dt, dr, reason)


def structure_reference(ref: np.ndarray, fit: FitConfig, clearance: float) -> Optional[ReferenceFit]:
    """The measure of fit on the points of ``ref`` above the ground (check 3 of the module docstring), built once
    per reference; None when fewer than two points are left (nothing above the ground scores 0)."""
    structure = above_ground(ref, clearance)
    return ReferenceFit(structure, fit) if len(structure) >= 2 else None


def structure_score(src: np.ndarray, ref: Optional[ReferenceFit], transform: np.ndarray, clearance: float) -> float:
    """The structure fit of ``transform`` (src -> ref): ``ref`` from :func:`structure_reference`. Shared by this
    verification and the network recovery's acceptance (rdmnet_core.network_jobs.NetworkJobs.recover)."""
    return ref.score(above_ground(src, clearance), transform) if ref is not None else 0.0


class VerifiedReference:
    """A reference cloud with what every verification against it needs, built once: its two fits."""

    def __init__(self, ref: np.ndarray, config: VerificationConfig) -> None:
        self.points = ref
        self.fit = ReferenceFit(ref, config.fit)
        self.structure_fit = structure_reference(ref, config.fit, config.ground_clearance_m)


class Verifier:
    """GICP refinement and the checks, with a GICP instance of its own (it caches the reference's covariances)."""

    def __init__(self, config: Optional[VerificationConfig] = None) -> None:
        self.config = config or VerificationConfig()
        self.gicp = GicpRegistrar(self.config.gicp)

    def reference(self, ref: np.ndarray) -> VerifiedReference:
        return VerifiedReference(ref, self.config)

    def score(self, src: np.ndarray, ref: VerifiedReference, transform: np.ndarray) -> tuple:
        """(fit, structure fit) of ``transform`` (src -> ref)."""
        sfit = structure_score(src, ref.structure_fit, transform, self.config.ground_clearance_m)
        return ref.fit.score(src, transform), sfit

    def verify(self, src: np.ndarray, ref: VerifiedReference, seed: np.ndarray) -> Verdict:
        """Refine ``seed`` (src -> ref) by GICP and judge it."""
        seed = np.asarray(seed, np.float64)
        reg = self.gicp.register(src, ref.points, initial_guess=seed)
        if not reg.success:
            return Verdict(seed, seed, False, reason=REFUSED_GICP)
        refined = rigid(np.asarray(reg.transform, np.float64))
        # Determinism: KISS-Matcher's answer varies in its last digits between runs (threaded), and GICP carries a
        # few 1e-5 m of that into its optimum. GICP again from the answer snapped to a coarse grid (well inside its
        # basin) makes the result a function of the grid cell alone, so a replay gives the same poses.
        again = self.gicp.register(src, ref.points, initial_guess=snap_to_grid(refined))
        if again.success:
            refined = rigid(np.asarray(again.transform, np.float64))
        return judge(seed, refined, *self.score(src, ref, refined), self.config)

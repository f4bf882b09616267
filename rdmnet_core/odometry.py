"""The odometry engine: scan-to-keyframe registration with a motion prior, chained into REP-105 odometry.

Each accepted scan is registered against the current keyframe; the registrar's src -> ref transform is the scan's
pose in the keyframe's LiDAR frame, so ``pose = keyframe pose * registration``. The initial guess comes from a
constant-velocity motion prior, given to the registrar as ``initial_guess`` (every registrar takes one:
:mod:`rdmnet_core.registration.base`); ``prior_mode: pretransform`` moves the scan by it instead.

A scan becomes the next keyframe once it is ``keyframe_distance`` (10 m, the spacing of the pairs RDMNet is trained
on) or ``keyframe_rotation_deg`` away from the current keyframe. With ``keyframe_lookahead`` it is promoted one scan
earlier when the prior predicts the next scan would pass the threshold, mirroring the KITTI pair rule ("first frame
farther than 10 m, minus one") so that no registered pair is longer than the model's training pairs.

Failure handling: a registration that failed, has too few inliers, too low a confidence, or implies motion that is
implausible against the prior (or physically: ``max_speed``, ``max_angular_rate_deg``) is rejected. The scan then gets
the prior's pose with status DEGRADED and inflated covariance, is never promoted to keyframe and never moves the
trajectory by more than the prior does; the next good registration recovers. If the prior carries the vehicle too
far from the keyframe while degraded, the keyframe is re-anchored on the prior so that registration can resume.

Frames: poses are computed in the LiDAR frame and conjugated by the extrinsic ``T_base_lidar`` (base_link ->
LiDAR), ``T_odom_base = T_bl * T_lidar0_lidar * inv(T_bl)``, so odom is the base frame at the first scan.
Covariances are 6x6 over (x, y, z, rot_x, rot_y, rot_z) of a left perturbation in the odom frame, propagated along
the keyframe chain with the SE(3) adjoint. Twists are body-frame (base_link) velocities from the SE(3) logarithm of
the pose delta over the stamp delta.

Memory is bounded: the keyframe clouds live in a deque of ``keyframe_buffer_size``; the optional pose and keyframe
histories are capped deques; everything else is a fixed number of 4x4 matrices.
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Deque, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from scipy.spatial.transform import Rotation

from .arrays import column_max, column_min, rows_all
from .config_io import Range, check_ranges
from .deskew import DeskewConfig, DeskewStats, deskew_scan, sweep_timing
from .fit import FitConfig, ReferenceFit
from .geometry import from_quaternion_xyzw, inverse, make_transform, rigid, rotation_angle
from .network_jobs import Candidate as _Candidate
from .network_jobs import NetworkJobs, ProcessNetworkJobs, RecoverySettings, lower_priority
from .registration.base import register_pretransformed
from .types import EstimateStatus, FailureReason, OdometryEstimate, Registration, Scan

LOG = logging.getLogger(__name__)

# Skip reasons (stable strings: they appear in logs, summary.json and diagnostics).
SKIP_EMPTY = "empty_cloud"
SKIP_NON_FINITE = "all_points_non_finite"
SKIP_TOO_FEW = "too_few_points"
SKIP_STAMP = "stamp_not_increasing"
SKIP_OUT_OF_BOUNDS = "too_few_points_within_max_abs_coordinate"

# Degradation reasons.
DEG_FAILED = "registration_failed"
DEG_ERROR = "registrar_error"
DEG_INLIERS = "too_few_inliers"
DEG_CONFIDENCE = "low_confidence"
DEG_PRIOR = "implausible_motion_vs_prior"
DEG_SPEED = "implausible_speed"
DEG_FIT = "poor_fit"
DEG_GAP = "gap_in_data"
DEG_STAMP_JUMP = "stamp_jump_back"
DEG_NO_PRIOR = "no_motion_prior"  # no velocity yet (second scan, after a reset): the network registers prior-free

# Where a pose came from (OdometryEstimate.pose_source; counted in stats["pose_sources"]).
SRC_INIT = "init"
SRC_TRACKING = "tracking"  # GICP against the current keyframe, seeded by the motion prior
SRC_EDGE = "network_edge"  # a keyframe whose edge the network won in arbitration
SRC_RECOVERY = "recovery"  # re-localised against a buffered keyframe without the prior
SRC_PRIOR = "prior"  # degraded: the bounded motion prior
SRC_REANCHOR = "reanchor"  # degraded, and the keyframe re-anchored on the prior (the last resort)
SRC_NETWORK = "network"  # network_every_scan: the network registered the scan (the v1 engine)
POSE_SOURCES = (SRC_INIT, SRC_TRACKING, SRC_EDGE, SRC_RECOVERY, SRC_PRIOR, SRC_REANCHOR, SRC_NETWORK)
EDGE_MODES = ("sync", "async", "process")

PRIOR_MODES = ("auto", "pretransform", "none")


@dataclass
class OdometryConfig:
    # Keyframes
    keyframe_distance: float = 10.0  # m (the paper's pair spacing)
    keyframe_rotation_deg: float = 30.0
    keyframe_lookahead: bool = True  # promote one scan early when the next would exceed the distance
    keyframe_buffer_size: int = 3  # keyframe clouds kept (only the newest is registered against)
    keyframe_history: int = 100000  # keyframe poses kept for keyframe_poses() (4x4 each; capped)
    pose_history: int = 0  # scan poses kept for trajectory(); 0 = none (sinks stream them instead)
    # Preprocessing of every scan before registration (the keyframe cloud is kept in this form)
    voxel_size: float = 0.3  # m; 0 = no downsampling
    min_range: float = 0.0  # m; 0 = no near crop
    max_range: float = 0.0  # m; 0 = no far crop
    # m; points with any |coordinate| beyond it are dropped (counted in stats "points_dropped") before the voxel
    # filter: finite garbage (a corrupt driver packet, 3e38) must not reach the voxel keys or the registrar.
    # 1000 m is 4x the range of any automotive LiDAR; 0 = no bound (except 1e12 m, which the voxel keys need).
    max_abs_coordinate: float = 1000.0
    min_points: int = 100  # after preprocessing; fewer -> skip "too_few_points"
    # Motion prior
    prior_mode: str = "auto"  # auto: the prior as initial_guess | pretransform: the scan moved by it | none
    # Failure detection
    min_inliers: int = 10
    min_confidence: float = 0.0  # in [0, 1]
    # Deviation from the prior allowed: tolerance (registration noise + velocity noise) plus what the vehicle can
    # do on its own over the time t since the last good estimate, a t^2 / 2 (so recovery after a long degraded
    # stretch, when the prior has drifted, is not itself rejected).
    prior_translation_tolerance: float = 0.5  # m
    prior_rotation_tolerance_deg: float = 2.0
    max_acceleration: float = 10.0  # m/s^2 (~1 g)
    max_angular_acceleration_deg: float = 180.0  # deg/s^2
    velocity_smoothing: float = 0.5  # prior velocity = s * previous + (1 - s) * latest pose delta; 0 = latest only
    max_speed: float = 60.0  # m/s, physical plausibility check applied even before the prior is established
    max_angular_rate_deg: float = 180.0  # deg/s
    # While degraded, re-anchor the keyframe on the prior's pose after this many consecutive degraded scans, or
    # once the prior is this x keyframe_distance from the keyframe: registration then resumes against a recent
    # cloud, over a short step that also re-measures the velocity the prior runs on.
    degraded_reanchor_after: int = 3
    degraded_keyframe_stretch: float = 1.5
    # Motion compensation of every scan before tracking and the network (rdmnet_core.deskew): per-point time from
    # the message's time field, else from the beam azimuth; the pose is at the sweep's reference instant
    # (``deskew.reference``: the message stamp by default, so every output keeps the input stamp; start / middle /
    # end move it into the sweep). ``deskew: false`` in YAML switches it off.
    deskew: Union[DeskewConfig, bool] = field(default_factory=DeskewConfig)
    # Engine v2 (see the module docstring): GICP tracks every scan; the network registers keyframe pairs and recovers.
    # network_every_scan: the registrar registers every scan instead (the v1 engine; for GPUs that keep up).
    network_every_scan: bool = False
    # sync: keyframe edges and recoveries run inside process() (replay: deterministic, nothing dropped);
    # async: on a worker thread, applied when they finish; process: the same in a child process holding its own
    # copy of the network (the live node: tracking never waits for the network, nor for the interpreter lock).
    edge_mode: str = "sync"
    max_pending_jobs: int = 4  # async / process backlog bound; an edge beyond it keeps the tracking edge (counted)
    # async / process: niceness (0-19) of the network's thread or process. Tracking is the real-time path and gets
    # the CPU first; the network takes what is left (on a CPU that is short of cores, edges then lag or are skipped,
    # counted, instead of every scan waiting). 0 = the engine's own priority. Live node on the 2-core CPU measured:
    # 65 % of the scans answered at 0, 78 % at 10, 89 % at 19 (README, "Live node at sensor rate").
    network_niceness: int = 19
    fit_radius: float = 0.3  # m, rdmnet_core.fit: the one measure of fit every candidate is scored by
    min_fit: float = 0.2  # below it a registration is no alignment at all (lost tracking, failed recovery)
    # A network edge replaces the tracking edge only when it fits better by this much (noise of the score between
    # two answers in the same basin: ~0.005; on the real seq 00 scans a +0.013 win made the chain slightly worse).
    edge_fit_margin: float = 0.02
    # Tracking and network edges further apart than this are a disagreement (counted and reported).
    disagreement_m: float = 0.3
    disagreement_deg: float = 1.0
    # Recovery accepts a network answer only when GICP from it moves it less than this (two methods agree).
    recovery_max_correction_m: float = 1.0
    recovery_max_correction_deg: float = 3.0
    # Against the newest keyframe, recovery also tries the keyframe pre-rotated by these yaws (deg): turns beyond
    # the network's +-45 deg training range, one network call each.
    recovery_yaw_hypotheses_deg: Tuple[float, ...] = (35.0, -35.0)
    # A gap in the data: a stamp step over gap_factor x the typical step of the stream (the median of the last
    # steps; so a regular 1.25 Hz log is no gap) and over min_gap_s. Over a gap the network recovers without the
    # prior. The prior is never extrapolated over more than max_prior_dt.
    gap_factor: float = 3.0
    min_gap_s: float = 0.5
    max_prior_dt: float = 3.0  # s
    # A stamp this far before the last one is a restarted stream (recovery); a smaller step back is out of order
    # and skipped.
    stamp_jump_back_s: float = 1.0
    # The prior tolerance's growth with time (a t^2 / 2 term) is capped: a wrong answer of metres and tens of
    # degrees never passes, whatever dt.
    prior_tolerance_cap_m: float = 1.5
    prior_tolerance_cap_deg: float = 8.0
    # Covariance model (registration of a scan against its keyframe at confidence 1)
    sigma_translation: float = 0.05  # m
    sigma_rotation_deg: float = 0.2
    min_quality: float = 0.05  # floor of the quality factor (variance grows as 1 / quality)
    degraded_inflation: float = 100.0  # variance factor of a degraded step
    # T_base_lidar: [x, y, z, roll, pitch, yaw] (m, rad, fixed axes XYZ), [x, y, z, qx, qy, qz, qw] or 16 row-major
    # numbers ([] is the identity too, but cannot be a ROS parameter)
    extrinsic_base_lidar: Tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    # Allowed values (rdmnet_core.config_io; every one also finite). 0 only where a comment above gives it a meaning
    # ("0 = none / no crop / no bound / off"); elsewhere 0 would silently disable what the setting controls.
    RANGES: ClassVar[Dict[str, Range]] = {
        "keyframe_distance": Range(gt=0),
        "keyframe_rotation_deg": Range(gt=0, le=180),  # a rotation angle is at most 180 deg: above, never reached
        "keyframe_buffer_size": Range(ge=1),
        "keyframe_history": Range(ge=1),  # the deque keeps at least one anyway
        "pose_history": Range(ge=0),
        "voxel_size": Range(ge=0),
        "min_range": Range(ge=0),
        "max_range": Range(ge=0),
        "max_abs_coordinate": Range(ge=0, le=1e12),  # the voxel keys' own bound
        "min_points": Range(ge=1),  # an empty cloud is never registered
        "min_inliers": Range(ge=0),  # 0: no inlier check
        "min_confidence": Range(ge=0, le=1),
        "prior_translation_tolerance": Range(gt=0),
        "prior_rotation_tolerance_deg": Range(gt=0),
        "max_acceleration": Range(ge=0),  # 0: the tolerance does not grow with time
        "max_angular_acceleration_deg": Range(ge=0),
        "velocity_smoothing": Range(ge=0, lt=1),  # 1 would freeze the prior's velocity forever
        "max_speed": Range(gt=0),
        "max_angular_rate_deg": Range(gt=0),
        "degraded_reanchor_after": Range(ge=0),  # 0: re-anchor by distance only
        "degraded_keyframe_stretch": Range(gt=0),
        "max_pending_jobs": Range(ge=1),  # 0 would skip every network edge
        "network_niceness": Range(ge=0, le=19),  # nice(2)'s range
        "fit_radius": Range(gt=0),
        "min_fit": Range(ge=0, le=1),  # a fraction of points; 0: any fit
        "edge_fit_margin": Range(ge=0, le=1),  # 0: any better fit wins
        "disagreement_m": Range(gt=0),
        "disagreement_deg": Range(gt=0),
        "recovery_max_correction_m": Range(gt=0),
        "recovery_max_correction_deg": Range(gt=0),
        "recovery_yaw_hypotheses_deg": Range(ge=-180, le=180),  # each; () = none
        "gap_factor": Range(gt=1),  # <= 1 would make every step above the median a gap
        "min_gap_s": Range(ge=0),  # 0: gap_factor alone decides
        "max_prior_dt": Range(gt=0),
        "stamp_jump_back_s": Range(gt=0),
        "prior_tolerance_cap_m": Range(ge=0),  # 0: no growth, as max_acceleration 0
        "prior_tolerance_cap_deg": Range(ge=0),
        "sigma_translation": Range(gt=0),  # a covariance must stay positive definite
        "sigma_rotation_deg": Range(gt=0),
        "min_quality": Range(gt=0, le=1),  # variance / quality: 0 would be infinite
        "degraded_inflation": Range(ge=1),  # a degraded step is never more certain than a good one
        "extrinsic_base_lidar": Range(),  # each number; its shape is parse_extrinsic's
    }

    def __post_init__(self) -> None:
        check_ranges(self)  # first: the checks below assume finite numbers
        if self.prior_mode not in PRIOR_MODES:
            raise ValueError(f"prior_mode {self.prior_mode!r} not in {PRIOR_MODES}")
        parse_extrinsic(self.extrinsic_base_lidar)  # validate early
        if isinstance(self.deskew, bool):
            self.deskew = DeskewConfig(enabled=self.deskew)
        elif isinstance(self.deskew, dict):  # dataclasses.asdict() round trips
            self.deskew = DeskewConfig(**self.deskew)
        if self.edge_mode not in EDGE_MODES:
            raise ValueError(f"edge_mode {self.edge_mode!r} not in {EDGE_MODES}")


def parse_extrinsic(values: Optional[Sequence[float]]) -> np.ndarray:
    """4x4 ``T_base_lidar`` from 0, 6 (x y z roll pitch yaw, rad), 7 (x y z qx qy qz qw) or 16 (row-major) numbers."""
    if values is None or len(values) == 0:
        return np.eye(4)
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 6:
        return make_transform(Rotation.from_euler("xyz", v[3:]).as_matrix(), v[:3])
    if v.size == 7:
        if not np.isclose(np.linalg.norm(v[3:]), 1.0, atol=1e-3):
            raise ValueError(f"extrinsic quaternion {v[3:].tolist()} is not unit length")
        return from_quaternion_xyzw(v[3:] / np.linalg.norm(v[3:]), v[:3])
    if v.size == 16:
        T = v.reshape(4, 4)
        R = T[:3, :3]
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
                and np.allclose(T[3], [0, 0, 0, 1])):
            raise ValueError("extrinsic 4x4 is not a rigid transform")
        return T.copy()
    raise ValueError(f"extrinsic needs 0, 6, 7 or 16 numbers, got {v.size}")


# ---------------------------------------------------------------------------------------------------- SE(3) algebra
def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist (rho, phi) with ``T = exp([rho, phi]^)``: the constant body velocity x dt that produces ``T``."""
    phi = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(phi))
    K = _skew(phi)
    if theta < 1e-6:
        c = 1.0 / 12.0
    else:
        c = (1.0 - theta * np.sin(theta) / (2.0 * (1.0 - np.cos(theta)))) / theta**2
    V_inv = np.eye(3) - 0.5 * K + c * (K @ K)
    return np.concatenate([V_inv @ T[:3, 3], phi])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    rho, phi = np.asarray(xi[:3], float), np.asarray(xi[3:6], float)
    theta = float(np.linalg.norm(phi))
    K = _skew(phi)
    if theta < 1e-6:
        V = np.eye(3) + 0.5 * K + (K @ K) / 6.0
    else:
        V = np.eye(3) + (1 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * (K @ K)
    return make_transform(Rotation.from_rotvec(phi).as_matrix(), V @ rho)


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint for (translation, rotation) ordering: exp(Ad(T) xi) T = T exp(xi)."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = _skew(t) @ R
    Ad[3:, 3:] = R
    return Ad


# ---------------------------------------------------------------------------------------------------- preprocessing
# Largest |cell index| voxel_downsample accepts: cell indices and their per-axis ranges stay exact in int64
# (and in float64), whatever the point coordinates.
_MAX_CELL_INDEX = 2.0**52


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Barycentre of the points in each occupied ``voxel`` cell, cells in lexicographic (ix, iy, iz) order.

    Every point must be finite and within 2^52 cells of the origin, else ``ValueError`` (the engine drops such points
    first and counts them, see ``OdometryConfig.max_abs_coordinate``). Cells are never merged: when the occupied
    box is too large for one int64 key per cell, the cells are compared as (ix, iy, iz) rows instead."""
    if voxel <= 0 or len(points) == 0:
        return np.ascontiguousarray(points, dtype=np.float32)
    p = points[:, :3].astype(np.float64)
    scaled = p / voxel
    if not np.isfinite(scaled).all() or np.abs(scaled).max() > _MAX_CELL_INDEX:
        bad = int((~np.isfinite(scaled) | (np.abs(scaled) > _MAX_CELL_INDEX)).any(axis=1).sum())
        raise ValueError(f"voxel_downsample: {bad} of {len(p)} points are non-finite or beyond "
                         f"{_MAX_CELL_INDEX * voxel:.3g} m (voxel {voxel} m); drop them first")
    cells = np.floor(scaled).astype(np.int64)
    cells -= column_min(cells)
    dims = column_max(cells) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, inverse_idx, counts = np.unique(keys, return_inverse=True, return_counts=True)
    else:  # one int64 key per cell would overflow and merge distinct cells
        _, inverse_idx, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
        inverse_idx = inverse_idx.reshape(-1)
    # Per-cell sums by bincount: the same sequential float64 sums as np.add.at, about 10x faster.
    out = np.stack([np.bincount(inverse_idx, weights=p[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return (out / counts[:, None]).astype(np.float32)


# Noise of the fit score between two answers in the same basin (rdmnet_core.fit; see edge_fit_margin).
_SAME_BASIN_FIT_NOISE = 0.005


# ---------------------------------------------------------------------------------------------------- state
@dataclass
class Keyframe:
    scan_index: int
    stamp_ns: int
    pose: np.ndarray  # T_lidar0_lidar (LiDAR chain); corrected in place when a network edge wins late (async)
    covariance: np.ndarray  # 6x6, LiDAR chain, odom-frame perturbation
    points: np.ndarray  # preprocessed cloud (replaced, never modified in place: the worker may hold it)
    fit: Optional[ReferenceFit] = None  # k-d tree of ``points`` for the measure of fit
    kf_id: int = -1  # running keyframe number (scan indices may be unknown, -1)
    # The raw scan, kept while the cloud was deskewed with no velocity known: deskewed again once one is.
    raw: Optional[Scan] = None


@dataclass
class ProcessResult:
    estimate: Optional[OdometryEstimate] = None
    skipped_reason: Optional[str] = None

    @property
    def skipped(self) -> bool:
        return self.estimate is None


@dataclass
class _Motion:
    """Last accepted scan and the constant-velocity prior (LiDAR frame)."""

    stamp_ns: int
    pose: np.ndarray
    covariance: np.ndarray
    base_pose: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(6))  # body twist per second, LiDAR frame
    velocity_known: bool = False
    last_good_stamp_ns: int = 0
    # Angular velocity [rad/s] of the last tracked step alone (unsmoothed; None when unknown: first scans, after a
    # gap, a degraded scan): what the deskewing turns the sweep with (DeskewConfig.rotation_rate).
    step_rate: Optional[np.ndarray] = None


@dataclass
class _EdgeResult:
    previous: Keyframe
    keyframe: Keyframe
    tracking: _Candidate
    best: _Candidate
    candidates: Tuple[_Candidate, ...]
    disagreement: bool
    note: str = ""


@dataclass
class _DeferredEdge:
    """A new keyframe's edge work, left for after its pose is published (OdometryEngine.run_deferred)."""

    previous: "Keyframe"
    keyframe: "Keyframe"
    tracking: _Candidate
    points: np.ndarray
    prepared: bool = False  # the keyframe's full-resolution preprocessing is done


@dataclass
class _RecoveryResult:
    scan: Scan
    points: np.ndarray
    reason: str  # what lost the tracking
    keyframe: Optional[Keyframe] = None
    best: Optional[_Candidate] = None
    tried: int = 0
    note: str = ""


class OdometryEngine:
    """Turns a stream of :class:`Scan` into :class:`OdometryEstimate` (see module docstring).

    ``registrar``: anything with ``register(src (N,3), ref (M,3)[, initial_guess]) -> Registration``. A classical
    registrar (no ``is_learned`` attribute, e.g. :class:`~rdmnet_core.registration.GicpRegistrar`) is itself the
    tracker and there is no network; a learned one (``is_learned = True``: the RDMNet ``Registrar``, or a
    :class:`~rdmnet_core.registration.RefinedRegistrar` around it, which brings its refiner's GICP) is the network.
    ``tracker``: the GICP that tracks every scan (default: ``make_tracker()``, the default ``registrar.icp``).
    ``extrinsic_base_lidar``: 4x4 T_base_lidar; None takes ``config.extrinsic_base_lidar``.
    Not thread-safe: one engine per stream; in async mode it owns one worker thread (``close()`` stops it).
    """

    def __init__(self, config: Optional[OdometryConfig] = None, registrar: Any = None,
                 extrinsic_base_lidar: Optional[np.ndarray] = None, tracker: Any = None) -> None:
        from .registration import GicpRegistrar, RefineConfig, RefinedRegistrar, make_tracker

        if registrar is None:
            raise ValueError("OdometryEngine needs a registrar (see rdmnet_core.registration.make_registrar)")
        self.config = config or OdometryConfig()
        self.registrar = registrar
        c = self.config
        if not getattr(registrar, "is_learned", False):  # a classical registrar is itself the tracker
            self._network, self._tracker = None, registrar
            self._refine_gicp = None
        else:
            base = registrar.base if isinstance(registrar, RefinedRegistrar) else registrar
            # The engine orders every network pair itself (older keyframe onto the newer scan): one pass each.
            self._network = base.ordered() if hasattr(base, "ordered") else base
            self._tracker = tracker if tracker is not None else make_tracker()
            gicp = registrar.refiner.config.gicp if isinstance(registrar, RefinedRegistrar) else RefineConfig().gicp
            self._refine_gicp = GicpRegistrar(gicp)  # its own instance: it may run on the worker thread
            self._refine_gicp_config = gicp
        # The tracker's source is coarser than its references: keyframe edges are registered again at full resolution.
        self._coarse_tracker = bool(getattr(self._tracker, "coarse_source", False))
        self._fit_config = FitConfig(radius=c.fit_radius)
        self._recovery_settings = RecoverySettings(c.recovery_max_correction_m, c.recovery_max_correction_deg,
                                                   c.min_fit)
        self._jobs = None if self._network is None else \
            NetworkJobs(self._network, self._refine_gicp, self._fit_config, self._recovery_settings)
        self._remote: Optional[ProcessNetworkJobs] = None  # edge_mode process: started at the first job
        T_bl = parse_extrinsic(self.config.extrinsic_base_lidar) if extrinsic_base_lidar is None \
            else np.asarray(extrinsic_base_lidar, dtype=np.float64)
        self.extrinsic_base_lidar = parse_extrinsic(T_bl.ravel())  # validates rigidity
        self._T_bl_inv = inverse(self.extrinsic_base_lidar)
        self._Ad_bl = adjoint(self.extrinsic_base_lidar)
        mode = self.config.prior_mode
        every_scan = c.network_every_scan and self._network is not None
        self._every_scan = every_scan
        self._use_initial_guess = mode == "auto"  # every registrar takes a guess (registration.base)
        self._use_prior = mode != "none"
        var_t = c.sigma_translation**2
        var_r = np.radians(c.sigma_rotation_deg) ** 2
        self._nominal_cov = np.diag([var_t] * 3 + [var_r] * 3)
        self._executor = None
        self.reset()

    @property
    def deskew_stats(self) -> DeskewStats:
        """Scans by deskewing time source since the last reset (summary.json, /diagnostics)."""
        return self._deskew_stats

    # ------------------------------------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Forget everything: the next scan starts a new trajectory at the origin (pending network jobs are
        abandoned: their results are dropped)."""
        c = self.config
        self._generation = getattr(self, "_generation", 0) + 1
        self._keyframes: Deque[Keyframe] = collections.deque(maxlen=c.keyframe_buffer_size)
        self._keyframe_poses: Deque[Tuple[int, np.ndarray]] = collections.deque(maxlen=max(1, c.keyframe_history))
        self._poses: Deque[Tuple[int, np.ndarray]] = collections.deque(maxlen=max(1, c.pose_history))
        self._motion: Optional[_Motion] = None
        self._consecutive_degraded = 0
        self._pending: list = []  # (generation, kind, future, finish) of queued network jobs
        self._recovery_pending = False
        self._deferred_edge: Optional[_DeferredEdge] = None
        self._last_tracked_stamp = -1
        self._recent_dt: Deque[float] = collections.deque(maxlen=9)  # stamp steps of the stream, for gaps
        self._deskew_stats = DeskewStats(c.deskew)
        self._blind_raw: Optional[Scan] = None  # this scan, raw, when it was deskewed with no velocity known
        # The last accepted scan when it is newer than the newest keyframe: the closest reference to a scan after
        # a gap (a keyframe may be up to 10 m behind it), tried first by recovery. (scan, pose, cov, points)
        self._last_accepted: Optional[Tuple[Scan, np.ndarray, np.ndarray, np.ndarray]] = None
        self._stats: Dict[str, Any] = {
            "processed": 0, "registered": 0, "degraded": 0, "keyframes": 0, "keyframe_resets": 0,
            "skipped": {}, "degraded_reasons": {}, "pose_sources": {},
            "edges": {"network_won": 0, "tracking_won": 0, "disagreements": 0, "network_failed": 0,
                      "skipped_backlog": 0, "corrections_applied": 0, "max_backlog": 0,
                      "full_resolution": 0, "full_resolution_kept_tracked": 0},
            "recoveries": {"attempted": 0, "succeeded": 0, "failed": 0, "stale": 0},
            "stamp_jumps": {"gap": 0, "back": 0}, "prior_dropped": 0,
        }

    def close(self) -> None:
        """Stop the async worker (pending jobs finish, their results are dropped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        if self._remote is not None:
            self._remote.shutdown()
            self._remote = None

    @property
    def stats(self) -> Dict[str, Any]:
        """Counters since the last reset: ``processed`` (scans past the input checks), ``registered`` (accepted
        registrations, status OK), ``degraded``, ``keyframes``, ``keyframe_resets`` (re-anchored while degraded),
        ``skipped`` / ``degraded_reasons`` (reason -> count), ``skipped_total``, ``pose_sources`` (which path gave
        each pose), ``edges`` (arbitration of keyframe edges), ``recoveries``, ``stamp_jumps``, ``prior_dropped``
        (scans tracked without the prior check once it had rejected every answer for ``degraded_reanchor_after``
        scans, :meth:`_without_prior`), ``network`` (where the network runs and, in edge_mode process, its
        process's state / restarts / deaths / lost jobs; the edges and recoveries it could not do are counted as
        ``skipped_network_down`` in their groups). A copy."""
        s = {k: (dict(v) if isinstance(v, dict) else v) for k, v in self._stats.items()}
        s["skipped_total"] = sum(s["skipped"].values())
        s["pending_jobs"] = len(self._pending)
        for group in ("edges", "recoveries"):
            s[group].setdefault("skipped_network_down", 0)
        # The network's worker (survives reset()): edge_mode process supervises a child process
        # (rdmnet_core.network_jobs: state starting / up / down / stopped, restarts, deaths, jobs lost, pid); in
        # sync / async the network runs in this process and is up whenever there is one.
        if self._network is None:
            s["network"] = {"mode": "none", "state": "none"}
        elif self.config.edge_mode != "process":
            s["network"] = {"mode": self.config.edge_mode, "state": "up"}
        elif self._remote is None:
            s["network"] = {"mode": "process", "state": "stopped", "restarts": 0, "deaths": 0, "jobs_lost": 0}
        else:
            s["network"] = {"mode": "process", **self._remote.stats()}
        s["deskew"] = self._deskew_stats.as_dict()
        return s

    def keyframe_poses(self) -> np.ndarray:
        """(K, 4, 4) base-frame poses of the keyframes (the last ``keyframe_history``), corrected by late edges."""
        if not self._keyframe_poses:
            return np.zeros((0, 4, 4))
        return np.stack([p for _, p in self._keyframe_poses])

    def newest_keyframe_pose(self) -> Optional[np.ndarray]:
        """Base-frame pose of the newest keyframe (without stacking the whole history as keyframe_poses does)."""
        return self._keyframe_poses[-1][1].copy() if self._keyframe_poses else None

    def trajectory(self) -> Tuple[np.ndarray, np.ndarray]:
        """(stamps_ns, (N,4,4) base poses) of the last ``pose_history`` estimates; empty when history is off."""
        if self.config.pose_history <= 0 or not self._poses:
            return np.zeros(0, np.int64), np.zeros((0, 4, 4))
        return np.array([s for s, _ in self._poses], np.int64), np.stack([p for _, p in self._poses])

    @property
    def keyframe_buffer(self) -> Tuple[Keyframe, ...]:
        return tuple(self._keyframes)

    def process(self, scan: Scan) -> ProcessResult:
        """Register one scan; returns its estimate, or the reason it was skipped (counted in ``stats``)."""
        self._apply_finished_jobs()
        m = self._motion
        jump = ""
        raw = scan
        timing = None
        if self.config.deskew.enabled:
            # The pose belongs to the sweep's reference instant: every stamp below (order checks, dt, the output)
            # is that instant's. With ``reference: stamp`` (default) the offset is 0: the input stamp, exactly.
            timing = sweep_timing(scan, self.config.deskew)
            if timing.reference_offset_ns:
                scan = dataclasses.replace(scan, stamp_ns=scan.stamp_ns + timing.reference_offset_ns)
        if m is not None and scan.stamp_ns <= m.stamp_ns:
            back = (m.stamp_ns - scan.stamp_ns) * 1e-9
            if back <= self.config.stamp_jump_back_s:
                return self._skip(scan, SKIP_STAMP, f"stamp {scan.stamp_ns} <= last {m.stamp_ns}")
            jump = DEG_STAMP_JUMP  # a restarted stream (or a bogus earlier stamp): the time base starts again
        self._blind_raw = None
        self._sweep = None
        if timing is not None:
            t0 = time.perf_counter()
            known = m is not None and m.velocity_known
            twist = self._deskew_twist(m, (scan.stamp_ns - m.stamp_ns) * 1e-9) if known else np.zeros(6)
            if not known and timing.times is not None:
                self._blind_raw = raw
            scan, timing = deskew_scan(raw, twist, self.config.deskew, timing)
            self._deskew_stats.update(timing, time.perf_counter() - t0)
            if timing.times is not None:
                self._sweep = (raw, timing)
        points, reason = self._preprocess(scan)
        if reason:
            return self._skip(scan, reason, f"{len(scan)} raw points")
        self._stats["processed"] += 1
        if m is None:
            return ProcessResult(self._initialize(scan, points))
        if self._every_scan:
            return ProcessResult(self._track_every_scan(scan, points, m))
        return ProcessResult(self._track(scan, points, m, jump))

    def _deskew_twist(self, m: _Motion, dt: float) -> np.ndarray:
        """The sweep's constant body velocity for deskewing, before the sweep is tracked: the smoothed prior's, with
        the angular velocity of the last tracked step alone (``rotation_rate: last_step``, or ``auto`` when the
        scan comes ``dt`` <= ``last_step_max_interval`` after the last): the smoothed rotation lags a turn by about
        one step at 10 Hz (tools/bench_deskew_drift.py), while at 1 Hz one step spans a whole bend (hard suite;
        README "Motion compensation")."""
        d = self.config.deskew
        twist = np.array(m.velocity, dtype=np.float64)
        last_step = d.rotation_rate == "last_step" or (d.rotation_rate == "auto" and dt <= d.last_step_max_interval)
        if last_step and m.step_rate is not None:
            twist[3:] = m.step_rate
        return twist

    def _skip(self, scan: Scan, reason: str, detail: str) -> ProcessResult:
        self._stats["skipped"][reason] = self._stats["skipped"].get(reason, 0) + 1
        LOG.warning("skipped scan %d (stamp %d): %s (%s)", scan.index, scan.stamp_ns, reason, detail)
        return ProcessResult(skipped_reason=reason)

    def _preprocess(self, scan: Scan) -> Tuple[Optional[np.ndarray], str]:
        c = self.config
        pts = scan.points
        if len(pts) == 0:
            return None, SKIP_EMPTY
        finite = rows_all(np.isfinite(pts))
        if not finite.any():
            return None, SKIP_NON_FINITE
        dropped = self._stats.setdefault("points_dropped", {"non_finite": 0, "out_of_bounds": 0})
        if not finite.all():
            dropped["non_finite"] += int(len(pts) - finite.sum())
            pts = pts[finite]
        bound = c.max_abs_coordinate if c.max_abs_coordinate > 0 else 1e12  # 0: only what the voxel keys need
        inside = rows_all(np.abs(pts[:, :3]) <= bound)
        if not inside.all():
            dropped["out_of_bounds"] += int(len(pts) - inside.sum())
            pts = pts[inside]
            if len(pts) < c.min_points:  # the scan is lost because of the bound: say so
                return None, SKIP_OUT_OF_BOUNDS
        if c.min_range > 0 or c.max_range > 0:
            r2 = np.einsum("ij,ij->i", pts, pts)
            keep = np.ones(len(pts), bool)
            if c.min_range > 0:
                keep &= r2 >= c.min_range**2
            if c.max_range > 0:
                keep &= r2 <= c.max_range**2
            pts = pts[keep]
        pts = voxel_downsample(pts, c.voxel_size)
        if len(pts) < c.min_points:
            return None, SKIP_TOO_FEW
        return pts, ""

    def _initialize(self, scan: Scan, points: np.ndarray) -> OdometryEstimate:
        cov = np.eye(6) * 1e-9  # the origin by definition; kept positive definite for consumers that invert
        self._motion = _Motion(stamp_ns=scan.stamp_ns, pose=np.eye(4), covariance=cov, base_pose=np.eye(4),
                               last_good_stamp_ns=scan.stamp_ns)
        self._push_keyframe(scan, np.eye(4), cov, points)
        est = OdometryEstimate(
            stamp_ns=scan.stamp_ns, pose=np.eye(4), twist=np.zeros(6), pose_covariance=cov.copy(),
            twist_covariance=np.eye(6) * 1e6,  # no velocity information from a single scan
            status=EstimateStatus.INITIALIZING, is_keyframe=True, scan_index=scan.index,
            message="first scan: origin of the odom frame", pose_source=SRC_INIT,
        )
        self._count_source(SRC_INIT)
        self._record(est)
        return est

    # ------------------------------------------------------------------------------------------------ prior
    def _prior(self, m: _Motion, dt: float) -> np.ndarray:
        """Constant body velocity, extrapolated over at most ``max_prior_dt`` (never a runaway extrapolation)."""
        dt_eff = float(np.clip(dt, 0.0, self.config.max_prior_dt))
        return rigid(m.pose @ se3_exp(m.velocity * dt_eff))

    # ------------------------------------------------------------------------------------------------ tracking
    def _track(self, scan: Scan, points: np.ndarray, m: _Motion, jump: str) -> OdometryEstimate:
        c = self.config
        kf = self._keyframes[-1]
        dt = (scan.stamp_ns - m.stamp_ns) * 1e-9
        T_pred = self._prior(m, dt)
        typical = float(np.median(self._recent_dt)) if self._recent_dt else c.min_gap_s
        gap = jump or (DEG_GAP if dt > max(c.gap_factor * typical, c.min_gap_s) or dt > c.max_prior_dt else "")
        if not gap:
            self._recent_dt.append(dt)
        if gap:  # the prior is no guide over a gap: the network recovers without it (below), else GICP seeds
            self._stats["stamp_jumps"]["back" if jump else "gap"] += 1
            reason, reg, cand = gap, None, None
            if self._network is None:
                cand = self._track_over_gap(points, m, kf, dt, typical)
                reason = "" if cand is not None else gap
                reg = cand.registration if cand is not None else None
        elif not m.velocity_known and self._network is not None:
            # No velocity yet: GICP from the identity converges to a wrong minimum once scans are metres apart
            # (a 9 m step scores 0.33, as a right answer may), so the network registers this one prior-free.
            reason, reg, cand = DEG_NO_PRIOR, None, None
        else:
            guess = rigid(inverse(kf.pose) @ T_pred) if self._use_prior else np.eye(4)
            cand, reg, reason = self._seeded(self._tracker, "tracking", points, kf, guess, T_pred, m, dt)
            if cand is not None and c.deskew.refine and self._sweep is not None and m.velocity_known:
                cand, points = self._refine_deskew(cand, points, kf, T_pred, m, dt)
            if cand is not None and cand.fit < c.min_fit:
                reason = DEG_FIT
        if gap and reason:  # degraded over a gap: one typical step of the prior, never a long extrapolation
            T_pred = self._prior(m, typical)
        if reason:
            return self._lost(scan, points, m, kf, T_pred, dt, reason, reg, gap=bool(gap), typical=typical)
        return self._accept(scan, points, m, kf, cand, dt, SRC_TRACKING, keep_velocity=bool(gap))

    def _refine_deskew(self, cand: _Candidate, points: np.ndarray, kf: Keyframe, T_pred: np.ndarray, m: _Motion,
                       dt: float) -> Tuple[_Candidate, np.ndarray]:
        """Deskew the sweep again with its own motion (the tracked pose against the previous one) and track it again
        from the first answer. Returns the first answer when the second is rejected. (Keeping whichever of the two
        fits the keyframe better was measured worse: the fit does not see a few centimetres of deskewing.)"""
        raw, timing = self._sweep
        t0 = time.perf_counter()
        twist = se3_log(inverse(m.pose) @ rigid(kf.pose @ cand.transform)) / dt
        scan, _ = deskew_scan(raw, twist, self.config.deskew, timing)
        self._deskew_stats.total_ms += (time.perf_counter() - t0) * 1e3
        pts, reason = self._preprocess(scan)
        if reason:
            return cand, points
        again, _, reason = self._seeded(self._tracker, "tracking", pts, kf, cand.transform, T_pred, m, dt)
        if again is None:
            return cand, points
        self._deskew_stats.refined += 1
        return again, pts

    def _track_over_gap(self, points: np.ndarray, m: _Motion, kf: Keyframe, dt: float,
                        typical: float) -> Optional[_Candidate]:
        """GICP over a gap or stamp jump, where the stamp step says little about the motion: seeded by the prior
        over the gap (capped at max_prior_dt), over one typical step of the stream, and by no motion; the best
        fit wins if it is an alignment at all and stays within the bounded tolerance of its own seed."""
        steps = sorted({float(np.clip(dt, 0.0, self.config.max_prior_dt)), float(typical), 0.0})
        return self._best_seeded(points, m, kf, [(step, max(step, typical)) for step in steps])

    def _best_seeded(self, points: np.ndarray, m: _Motion, kf: Keyframe, seeds: Sequence[Tuple[float, float]],
                     check_prior: bool = True) -> Optional[_Candidate]:
        """GICP from the prior extrapolated over each ``(step, judged_dt)`` of ``seeds`` (judged against that seed
        over ``judged_dt``): the best fit of the accepted answers with at least ``min_fit``, or None."""
        best = None
        for step, judged_dt in seeds:
            T_seed = self._prior(m, step)
            cand, _, _ = self._seeded(self._tracker, "tracking", points, kf, rigid(inverse(kf.pose) @ T_seed),
                                      T_seed, m, judged_dt, check_prior=check_prior)
            if cand is not None and cand.fit >= self.config.min_fit and (best is None or cand.fit > best.fit):
                best = cand
        return best

    def _seeded(self, registrar: Any, name: str, points: np.ndarray, kf: Keyframe, guess: np.ndarray,
                T_pred: np.ndarray, m: _Motion, dt: float,
                check_prior: bool = True) -> Tuple[Optional[_Candidate], Registration, str]:
        """``registrar`` from ``guess`` (scan -> ``kf``), judged against the prior ``T_pred``: (the candidate with its
        fit, or None; the registration; the rejection reason, "" when accepted)."""
        # (_use_initial_guess is the tracker's, or the registrar's in network_every_scan mode: the one used here)
        reg, error = self._register(registrar, self._use_initial_guess, points, kf.points, guess)
        reason = error or self._reject_reason(reg, kf, T_pred, m, dt, check_prior)
        if reason:
            return None, reg, reason
        T_rel = rigid(np.asarray(reg.transform, dtype=np.float64))
        return _Candidate(name, T_rel, kf.fit.score(points, T_rel), reg), reg, ""

    def _accept(self, scan: Scan, points: np.ndarray, m: _Motion, kf: Keyframe, cand: _Candidate, dt: float,
                source: str, message: str = "", keep_velocity: bool = False,
                force_keyframe: bool = False) -> OdometryEstimate:
        """A pose from ``cand`` (scan -> ``kf``) is accepted: update the chain, promote, arbitrate the edge."""
        c = self.config
        dt_ok = 0.0 < dt <= c.max_prior_dt

        def step_at(pose: np.ndarray) -> Optional[np.ndarray]:
            """The twist of this step alone (per second); None after a gap or a stamp jump."""
            return se3_log(inverse(m.pose) @ pose) / dt if dt_ok and not keep_velocity else None

        def velocity_of(step: Optional[np.ndarray]) -> np.ndarray:
            if step is None:  # after a gap or a stamp jump the last known velocity is the best guess of the next step
                return m.velocity
            if m.velocity_known:  # average out registration noise; a lag of ~dt at the smoothing 0.5 default
                return c.velocity_smoothing * m.velocity + (1.0 - c.velocity_smoothing) * step
            return step

        velocity = velocity_of(step_at(rigid(kf.pose @ cand.transform)))
        is_kf = force_keyframe or self._should_promote(cand.transform, velocity, dt if dt_ok else 0.1)
        coarse = self._coarse_tracker
        # Live (async / process), a new keyframe's edge work waits until its pose is out (run_deferred).
        defer = is_kf and source == SRC_TRACKING and c.edge_mode != "sync" and (coarse or self._network is not None)
        if is_kf and self._deferred_edge is not None:
            # The last keyframe's edge is still pending (run_deferred kept yielding to arriving scans): it comes
            # first, and it moves ``kf``, to which this scan's pose is relative.
            self.run_deferred()
        if is_kf and source == SRC_TRACKING and coarse and not defer:
            cand = self._full_resolution_edge(points, kf, cand)
        pose = rigid(kf.pose @ cand.transform)  # kf or cand may have changed above
        step = step_at(pose)
        velocity = velocity_of(step)
        reg = cand.registration
        T_rel = cand.transform
        confidence = reg.confidence if reg is not None else cand.fit
        quality = float(np.clip(confidence, c.min_quality, 1.0))
        rel_cov = self._nominal_cov / quality
        cov = kf.covariance + adjoint(kf.pose) @ rel_cov @ adjoint(kf.pose).T
        self._stats["registered"] += 1
        self._consecutive_degraded = 0
        self._last_tracked_stamp = scan.stamp_ns
        edge_note = ""
        if is_kf:
            new_kf = self._push_keyframe(scan, pose, cov, points)
            if defer:
                self._deferred_edge = _DeferredEdge(kf, new_kf, cand, points)
            elif self._network is not None and source == SRC_TRACKING:
                edge = self._edge_job(kf, new_kf, cand)
                if edge is not None:  # sync: arbitrated now, before the pose is published
                    if self._apply_edge(edge, late=False):
                        source, pose, T_rel = SRC_EDGE, new_kf.pose.copy(), edge.best.transform
                        reg = edge.best.registration or reg
                        cand = edge.best
                    edge_note = edge.note
        self._count_source(source)
        message = "; ".join(x for x in (message, reg.message if reg is not None else "", edge_note) if x)
        est = self._estimate(scan, pose, cov, rel_cov, m, dt, EstimateStatus.OK, is_kf, reg, message,
                             source=source, keyframe=kf, fit=cand.fit)
        self._motion = _Motion(stamp_ns=scan.stamp_ns, pose=pose, covariance=cov, base_pose=est.pose,
                               velocity=velocity, velocity_known=m.velocity_known or (dt_ok and not keep_velocity),
                               last_good_stamp_ns=scan.stamp_ns,
                               step_rate=None if step is None else step[3:])
        self._last_accepted = None if is_kf else (scan, pose, cov, points)
        if self._motion.velocity_known:
            self._redeskew_blind_keyframes(velocity)
        return est

    def run_deferred(self, yield_to: Optional[Callable[[], bool]] = None) -> bool:
        """Live modes (async / process): the work a new keyframe left for after its pose was published, so that it
        never delays an odometry message: its full-resolution edge (which moves the keyframe, and the motion state,
        by the refinement: centimetres; odom steps once) and the submission of its network edge. Two steps (the
        keyframe's full-resolution preprocessing, then the edge); before the second it stops whenever ``yield_to()``
        says a scan is waiting, and goes on at the next call: the scans tracked in between are relative to the
        keyframe and move with it (the correction moves the keyframe, later ones and the motion state). The node
        calls it after each publish; the next keyframe and ``drain`` finish it otherwise. Returns whether the
        newest keyframe moved."""
        d = self._deferred_edge
        if d is None:
            return False
        if self._coarse_tracker and not d.prepared:
            self._tracker.prepare_reference(d.keyframe.points)  # the reference of the next scans, and the edge's source
            d.prepared = True
        if yield_to is not None and yield_to():
            return False
        self._deferred_edge = None
        moved = False
        cand = d.tracking
        if self._coarse_tracker:
            refined = self._full_resolution_edge(d.points, d.previous, cand)
            if refined is not cand:
                delta = rigid(d.previous.pose @ refined.transform) @ inverse(d.keyframe.pose)
                self._correct_after(d.keyframe.kf_id, delta, include_motion=True)
                cand, moved = refined, True
        if self._network is not None:
            self._edge_job(d.previous, d.keyframe, cand)  # queued: applied when it finishes
        return moved

    def _full_resolution_edge(self, points: np.ndarray, kf: Keyframe, cand: _Candidate) -> _Candidate:
        """The edge of a scan that becomes a keyframe, registered again with the source at full resolution from the
        tracked answer. Tracking downsamples the source coarser to keep the sensor rate, but only keyframe edges
        chain (every other scan is registered to its keyframe and forgotten), so the drift is theirs alone. The
        full-resolution answer replaces the tracked one unless it fits worse (by more than the score's noise between
        two answers in one basin, ~0.005): on the real seq 00 scans it moved one coarse edge 1.3 m off by 0.8 m
        towards the truth, so its correction is not bounded by a distance (counted either way)."""
        e = self._stats["edges"]
        try:
            reg = self._tracker.register(points, kf.points, initial_guess=cand.transform, full_resolution=True)
        except Exception:  # noqa: BLE001 - the tracked edge stands
            LOG.exception("full-resolution keyframe edge raised")
            reg = None
        T = None if reg is None or not reg.success else rigid(np.asarray(reg.transform, dtype=np.float64))
        fit = kf.fit.score(points, T) if T is not None else 0.0
        if T is None or fit < cand.fit - _SAME_BASIN_FIT_NOISE:
            e["full_resolution_kept_tracked"] += 1
            return cand
        e["full_resolution"] += 1
        return _Candidate(cand.name, T, fit, reg)

    def _redeskew_blind_keyframes(self, velocity: np.ndarray) -> None:
        """Keyframes deskewed while no velocity was known (the first scan, a scan re-localised before the first
        velocity) are deskewed again once one is: a distorted keyframe biases every scan tracked against it
        (measured: half the residual drift of deskewed drives, tools/bench_deskew_drift.py)."""
        for kf in self._keyframes:
            if kf.raw is None:
                continue
            scan, _ = deskew_scan(kf.raw, velocity, self.config.deskew)
            kf.raw = None
            points, reason = self._preprocess(scan)
            if not reason:
                kf.points = points
                kf.fit = ReferenceFit(points, self._fit_config)

    def _track_every_scan(self, scan: Scan, points: np.ndarray, m: _Motion) -> OdometryEstimate:
        """network_every_scan: the registrar (network, refined) registers every scan against the keyframe."""
        kf = self._keyframes[-1]
        dt = (scan.stamp_ns - m.stamp_ns) * 1e-9
        T_pred = self._prior(m, dt)
        guess = rigid(inverse(kf.pose) @ T_pred) if self._use_prior else np.eye(4)
        cand, reg, reason = self._seeded(self.registrar, "network", points, kf, guess, T_pred, m, dt)
        if reason:
            return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg)
        return self._accept(scan, points, m, kf, cand, dt, SRC_NETWORK)  # no edge: the network made this one

    def _register(self, registrar: Any, use_guess: bool, points: np.ndarray, ref: np.ndarray,
                  guess: np.ndarray) -> Tuple[Registration, str]:
        """Registration of the scan in the keyframe frame (already composed with the guess)."""
        try:
            if use_guess:
                return registrar.register(points, ref, initial_guess=guess), ""
            return register_pretransformed(registrar.register, points, ref, guess), ""
        except Exception as exc:  # noqa: BLE001 - a registrar fault degrades one estimate, never the stream
            LOG.exception("registrar raised on scan registration")
            return Registration(transform=guess.copy(), success=False, failure=FailureReason.REGISTRAR_ERROR,
                                message=repr(exc)), DEG_ERROR

    def _reject_reason(self, reg: Registration, kf: Keyframe, T_pred: np.ndarray, m: _Motion, dt: float,
                       check_prior: bool = True) -> str:
        c = self.config
        T = np.asarray(reg.transform, dtype=np.float64)
        if not reg.success or T.shape != (4, 4) or not np.isfinite(T).all():
            return DEG_FAILED
        if reg.num_inliers < c.min_inliers:
            return DEG_INLIERS
        if reg.confidence < c.min_confidence:
            return DEG_CONFIDENCE
        pose = kf.pose @ rigid(T)
        step = inverse(m.pose) @ pose
        if (np.linalg.norm(step[:3, 3]) > c.max_speed * dt
                or np.degrees(rotation_angle(step)) > c.max_angular_rate_deg * dt):
            return DEG_SPEED
        if m.velocity_known and check_prior:
            dev = inverse(T_pred) @ pose
            tol_t, tol_r = self._prior_tolerance(m, dt)
            if np.linalg.norm(dev[:3, 3]) > tol_t or np.degrees(rotation_angle(dev)) > tol_r:
                return DEG_PRIOR
        return ""

    def _prior_tolerance(self, m: _Motion, dt: float) -> Tuple[float, float]:
        """(m, deg) allowed between the prior and an answer: noise plus a bounded t^2 / 2 growth."""
        c = self.config
        since_good = min((m.stamp_ns - m.last_good_stamp_ns) * 1e-9 + dt, c.max_prior_dt)
        tol_t = c.prior_translation_tolerance + min(0.5 * c.max_acceleration * since_good**2, c.prior_tolerance_cap_m)
        tol_r = c.prior_rotation_tolerance_deg + min(0.5 * c.max_angular_acceleration_deg * since_good**2,
                                                     c.prior_tolerance_cap_deg)
        return tol_t, tol_r

    def _should_promote(self, T_rel: np.ndarray, velocity: np.ndarray, dt: float) -> bool:
        c = self.config
        dist = float(np.linalg.norm(T_rel[:3, 3]))
        angle = float(np.degrees(rotation_angle(T_rel)))
        if dist >= c.keyframe_distance or angle >= c.keyframe_rotation_deg:
            return True
        if c.keyframe_lookahead:
            nxt = T_rel @ se3_exp(velocity * dt)
            return bool(np.linalg.norm(nxt[:3, 3]) > c.keyframe_distance
                        or np.degrees(rotation_angle(nxt)) > c.keyframe_rotation_deg)
        return False

    # ------------------------------------------------------------------------------------------------ network jobs
    def _edge_job(self, previous: Keyframe, keyframe: Keyframe, tracking: _Candidate) -> Any:
        """The network's candidates for the edge previous -> keyframe: run now (sync) or queued (None)."""
        return self._run_or_submit(
            "edge", (self._jobs.candidates, keyframe.points, previous.points, previous.fit),
            ("candidates", keyframe.points, previous.points),
            lambda cands: self._arbitrate(previous, keyframe, tracking, cands))

    def _arbitrate(self, previous: Keyframe, keyframe: Keyframe, tracking: _Candidate,
                   cands: Tuple[_Candidate, ...]) -> _EdgeResult:
        """Arbitration of the edge previous -> keyframe between the tracker's and the network's answers."""
        c = self.config
        best = tracking
        for cand in cands:
            # An answer within the disagreement tolerance of the tracker's is the same solution up to registration
            # noise: swapping it in would only trade one centimetre-level noise for another. The network changes
            # the chain only when it found another basin that fits better.
            if self._agrees(cand.transform, tracking.transform):
                continue
            if cand.fit > best.fit + (c.edge_fit_margin if best is tracking else 0.0):
                best = cand
        disagreement = False
        note = ""
        if cands:
            net = cands[0]  # the network's own answer (GICP from it may well fall back into the tracker's basin)
            d = inverse(tracking.transform) @ net.transform
            dt_m, dr = float(np.linalg.norm(d[:3, 3])), float(np.degrees(rotation_angle(d)))
            disagreement = not self._agrees(net.transform, tracking.transform)
            note = (f"edge {previous.scan_index}->{keyframe.scan_index}: {best.name} won (fit tracking "
                    f"{tracking.fit:.3f}, " + ", ".join(f"{x.name} {x.fit:.3f}" for x in cands) +
                    (f"; disagreement {dt_m:.2f} m / {dr:.2f} deg" if disagreement else "") + ")")
        else:
            note = f"edge {previous.scan_index}->{keyframe.scan_index}: network failed, tracking kept"
        return _EdgeResult(previous, keyframe, tracking, best, cands, disagreement, note)

    def _agrees(self, A: np.ndarray, B: np.ndarray) -> bool:
        """Two answers for one pair within the disagreement tolerance (``disagreement_m`` / ``_deg``)."""
        d = inverse(B) @ A
        return bool(np.linalg.norm(d[:3, 3]) <= self.config.disagreement_m
                    and np.degrees(rotation_angle(d)) <= self.config.disagreement_deg)

    def _apply_edge(self, edge: _EdgeResult, late: bool) -> bool:
        """Count the arbitration; when the network won, move the keyframe (and, if late, everything after it)."""
        e = self._stats["edges"]
        if not edge.candidates:
            e["network_failed"] += 1
        if edge.disagreement:
            e["disagreements"] += 1
            LOG.info("%s", edge.note)
        if edge.best is edge.tracking:
            e["tracking_won"] += 1
            return False
        e["network_won"] += 1
        corrected = rigid(edge.previous.pose @ edge.best.transform)
        delta = corrected @ inverse(edge.keyframe.pose)
        self._correct_after(edge.keyframe.kf_id, delta, include_motion=late)
        if late:
            e["corrections_applied"] += 1
        return True

    def _correct_after(self, kf_id: int, delta: np.ndarray, include_motion: bool) -> None:
        """Left-multiply ``delta`` onto keyframe ``kf_id`` and every later keyframe (and the motion state)."""
        for kf in self._keyframes:
            if kf.kf_id >= kf_id:
                kf.pose = rigid(delta @ kf.pose)
        D = self._to_base(delta)
        self._keyframe_poses = collections.deque(
            ((i, D @ p if i >= kf_id else p) for i, p in self._keyframe_poses),
            maxlen=self._keyframe_poses.maxlen)
        m = self._motion
        if include_motion and m is not None:
            m.pose = rigid(delta @ m.pose)
            m.base_pose = self._to_base(m.pose)
            if self._last_accepted is not None:  # it is newer than every keyframe: it moves with them
                scan, pose, cov, points = self._last_accepted
                self._last_accepted = (scan, rigid(delta @ pose), cov, points)

    def _recovery_references(self) -> Tuple[Keyframe, ...]:
        """What recovery registers against, oldest first: the buffered keyframes, then the last accepted scan
        if it is newer (a reference that is not a keyframe: kf_id -1, not in the buffer)."""
        refs = tuple(self._keyframes)
        if self._last_accepted is not None:
            scan, pose, cov, points = self._last_accepted
            refs += (Keyframe(scan.index, scan.stamp_ns, pose.copy(), cov.copy(), points),)  # fit built if tried
        return refs

    def _recovery_job(self, scan: Scan, points: np.ndarray, keyframes: Tuple[Keyframe, ...],
                      reason: str, T_pred: Optional[np.ndarray] = None) -> Optional[_RecoveryResult]:
        """Re-localise the scan without the prior: the network against the newest reference, then the older ones;
        an answer counts when GICP from it agrees (small correction) and the fit is plausible. When the plain
        pair fails, the same pair again with the reference pre-rotated by the prior's rotation; against the
        newest, also the yaw hypotheses. Run now (sync: the result) or queued (None)."""
        c = self.config
        hypotheses: List[Tuple[int, Optional[np.ndarray]]] = []
        for k in reversed(range(len(keyframes))):
            kf = keyframes[k]
            hypotheses.append((k, None))
            if T_pred is not None:
                R = inverse(inverse(kf.pose) @ T_pred)[:3, :3]  # reference -> scan, as the prior has it
                if np.degrees(rotation_angle(make_transform(R, np.zeros(3)))) > 5.0:
                    hypotheses.append((k, R))
            if k == len(keyframes) - 1:  # a sharp turn the prior missed (50 deg within 9 m in KITTI 00)
                hypotheses += [(k, Rotation.from_euler("z", a, degrees=True).as_matrix())
                               for a in c.recovery_yaw_hypotheses_deg]
        refs = [kf.points for kf in keyframes]

        def finish(found) -> _RecoveryResult:
            out = _RecoveryResult(scan, points, reason, tried=found.tried)
            if found.best is None:
                out.note = f"recovery failed ({found.tried} pair(s) tried)"
                return out
            k, rotation = hypotheses[found.hypothesis]
            out.keyframe, out.best = keyframes[k], found.best
            what = "keyframe" if keyframes[k].kf_id >= 0 else "last scan"
            out.note = (f"recovered against {what} {keyframes[k].scan_index} (fit {found.best.fit:.3f}, network "
                        f"{found.network_fit:.3f}{', prior-rotated' if rotation is not None else ''}; "
                        f"{found.tried} pair(s) tried)")
            return out

        return self._run_or_submit(
            "recovery", (self._jobs.recover, points, refs, hypotheses, [kf.fit for kf in keyframes]),
            ("recover", points, refs, hypotheses), finish)

    def _run_or_submit(self, kind: str, local: tuple, remote: tuple, finish):
        """One network job: ``local`` = (callable, *args) in this process, ``remote`` = (job name, *args) for the
        child process; ``finish`` turns the job's output into the engine's result. sync: run now and return the
        result; async / process: queue it (None), applied by _apply_finished_jobs."""
        c = self.config
        mode = c.edge_mode
        if mode == "sync":
            return finish(local[0](*local[1:]))
        if len(self._pending) >= c.max_pending_jobs:
            if kind == "edge":
                self._stats["edges"]["skipped_backlog"] += 1
                LOG.warning("keyframe worker backlog full (%d jobs): edge kept from tracking", len(self._pending))
            return None
        if mode == "process":
            from .network_jobs import NetworkDown

            self.start_workers()
            try:
                fut = self._remote.submit(*remote)
            except NetworkDown as exc:  # tracking goes on without the network until its process is back
                self._network_skipped(kind, str(exc))
                return None
        else:
            if self._executor is None:
                from concurrent.futures import ThreadPoolExecutor

                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rdmnet-keyframes",
                                                    initializer=lower_priority, initargs=(c.network_niceness,))
            fut = self._executor.submit(*local)
        self._pending.append((self._generation, kind, fut, finish))
        self._stats["edges"]["max_backlog"] = max(self._stats["edges"]["max_backlog"], len(self._pending))
        if kind == "recovery":
            self._recovery_pending = True
        return None

    def _network_skipped(self, kind: str, why: str) -> None:
        """A keyframe edge (kept from tracking) or a recovery the network's process could not do: counted as
        ``edges`` / ``recoveries`` ``skipped_network_down``."""
        from .network_jobs import NETWORK_DOWN

        group = self._stats["edges" if kind == "edge" else "recoveries"]
        group[f"skipped_{NETWORK_DOWN}"] = group.get(f"skipped_{NETWORK_DOWN}", 0) + 1
        LOG.warning("%s skipped (%s): %s", "keyframe edge" if kind == "edge" else "network recovery",
                    NETWORK_DOWN, why)

    def start_workers(self) -> None:
        """Start the network's child process now (edge_mode process), not at the first keyframe: loading it
        takes seconds. A no-op in the other modes."""
        if self.config.edge_mode == "process" and self._network is not None and self._remote is None:
            self._remote = ProcessNetworkJobs(self._network, self._refine_gicp_config, self._fit_config,
                                              self._recovery_settings, niceness=self.config.network_niceness)

    def drain(self, timeout: Optional[float] = None) -> None:
        """async / process: wait for every queued network job and apply it (end of a stream, tests)."""
        from concurrent.futures import wait

        self.run_deferred()
        wait([p[2] for p in self._pending], timeout=timeout)
        self._apply_finished_jobs()

    def _apply_finished_jobs(self) -> None:
        """async / process: fold in the edges and recoveries that finished since the last scan, in order (and
        restart the network's process once its backoff is over, if it died)."""
        from concurrent.futures import BrokenExecutor

        if self._remote is not None:
            self._remote.poll()
        while self._pending and self._pending[0][2].done():
            generation, kind, fut, finish = self._pending.pop(0)
            if kind == "recovery":
                self._recovery_pending = False
            if generation != self._generation:
                continue  # from before a reset
            if fut.cancelled() or isinstance(fut.exception(), BrokenExecutor):
                # Its process died under it (or the engine is closing): dropped and counted, never raised here.
                self._network_skipped(kind, "the job was lost with the network's process")
                continue
            try:
                result = finish(fut.result())
            except Exception:  # noqa: BLE001
                LOG.exception("keyframe worker job failed")
                continue
            if kind == "edge":
                self._apply_edge(result, late=True)
            else:
                self._apply_recovery_late(result)

    def _apply_recovery_late(self, rec: _RecoveryResult) -> None:
        r = self._stats["recoveries"]
        if rec.best is None:
            r["failed"] += 1
            return
        if self._last_tracked_stamp > rec.scan.stamp_ns:  # tracking came back on its own meanwhile
            r["stale"] += 1
            return
        r["succeeded"] += 1
        pose = rigid(rec.keyframe.pose @ rec.best.transform)
        cov = rec.keyframe.covariance + adjoint(rec.keyframe.pose) @ self._nominal_cov @ adjoint(rec.keyframe.pose).T
        self._push_keyframe(rec.scan, pose, cov, rec.points)
        m = self._motion
        self._motion = _Motion(stamp_ns=rec.scan.stamp_ns, pose=pose, covariance=cov, base_pose=self._to_base(pose),
                               velocity=m.velocity, velocity_known=m.velocity_known,
                               last_good_stamp_ns=rec.scan.stamp_ns)
        self._consecutive_degraded = 0
        LOG.info("late %s", rec.note)

    # ------------------------------------------------------------------------------------------------ lost tracking
    def _lost(self, scan: Scan, points: np.ndarray, m: _Motion, kf: Keyframe, T_pred: np.ndarray, dt: float,
              reason: str, reg: Optional[Registration], gap: bool = False,
              typical: float = 0.1) -> OdometryEstimate:
        """Tracking failed (rejected, poor fit, a gap, a stamp jump): recover with the network, else degrade (unless
        the prior itself is discredited: :meth:`_without_prior`)."""
        if self._network is None or self.config.edge_mode != "sync":
            # No network, or one whose recovery arrives later: a discredited prior is dropped now.
            est = self._without_prior(scan, points, m, kf, dt, reason, gap)
            if est is not None:
                return est
        if self._network is not None:
            if self.config.edge_mode != "sync":
                if not self._recovery_pending:
                    self._stats["recoveries"]["attempted"] += 1
                    self._recovery_job(scan, points, self._recovery_references(), reason, T_pred)
                if gap or reason == DEG_NO_PRIOR:
                    # Live, this scan cannot wait for the network: GICP from the seeds a gap allows answers it;
                    # the network's re-localisation is applied only if tracking has not resumed by then.
                    cand = self._track_over_gap(points, m, kf, dt, typical)
                    if cand is not None:
                        return self._accept(scan, points, m, kf, cand, dt, SRC_TRACKING, keep_velocity=gap,
                                            message=f"{reason}: GICP while the network recovery runs")
                return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg, note="network recovery queued")
            self._stats["recoveries"]["attempted"] += 1
            rec = self._recovery_job(scan, points, self._recovery_references(), reason, T_pred)
            if rec.best is not None:
                self._stats["recoveries"]["succeeded"] += 1
                # A re-localised scan anchors what follows, so it becomes a keyframe; the second scan of a stream
                # (no velocity yet, registered against the first) only needs the usual promotion rule: forcing it
                # would shift every later keyframe against the engine with GICP for no gain.
                anchor = reason != DEG_NO_PRIOR or rec.keyframe is not self._keyframes[-1]
                return self._accept(scan, points, m, rec.keyframe, rec.best, dt, SRC_RECOVERY,
                                    message=f"{reason}: {rec.note}", keep_velocity=gap, force_keyframe=anchor)
            self._stats["recoveries"]["failed"] += 1
            if gap or reason == DEG_NO_PRIOR:  # the network found nothing: GICP from the seeds left, then give up
                cand = self._track_over_gap(points, m, kf, dt, typical)
                if cand is not None:
                    return self._accept(scan, points, m, kf, cand, dt, SRC_TRACKING, keep_velocity=True,
                                        message=f"{reason}: {rec.note}; GICP over the gap")
            est = self._without_prior(scan, points, m, kf, dt, reason, gap)
            if est is not None:
                return est
            return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg, note=rec.note)
        return self._degrade(scan, points, m, kf, T_pred, dt, reason, reg)

    def _without_prior(self, scan: Scan, points: np.ndarray, m: _Motion, kf: Keyframe, dt: float, reason: str,
                       gap: bool) -> Optional[OdometryEstimate]:
        """The prior has rejected every answer for ``degraded_reanchor_after`` scans in a row, so the keyframe already
        sits on the prior, one scan back: the prior's velocity, not the registrations, is what is wrong (it stays
        frozen while degraded, and a wrong velocity is rejected by its own check forever: measured on a 25 m/s
        drive whose first steps turned at 70 deg/s). GICP against that keyframe from the prior's step and from no
        motion, without the prior check (the physical limits and ``min_fit`` still apply); the best fit is
        accepted and re-measures the velocity. None: still lost."""
        c = self.config
        if gap or reason != DEG_PRIOR or not 0 < c.degraded_reanchor_after <= self._consecutive_degraded:
            return None
        steps = sorted({float(np.clip(dt, 0.0, c.max_prior_dt)), 0.0})
        best = self._best_seeded(points, m, kf, [(step, dt) for step in steps], check_prior=False)
        if best is None:
            return None
        self._stats["prior_dropped"] += 1
        # velocity_known False: the frozen velocity is not averaged into the new one, the step alone sets it
        return self._accept(scan, points, dataclasses.replace(m, velocity_known=False), kf, best, dt, SRC_TRACKING,
                            message=f"{reason} for {self._consecutive_degraded} scans: prior dropped, GICP alone")

    def _degrade(self, scan: Scan, points: np.ndarray, m: _Motion, kf: Keyframe, T_pred: np.ndarray, dt: float,
                 reason: str, reg: Optional[Registration], note: str = "") -> OdometryEstimate:
        c = self.config
        self._stats["degraded"] += 1
        self._stats["degraded_reasons"][reason] = self._stats["degraded_reasons"].get(reason, 0) + 1
        self._consecutive_degraded += 1
        rel_cov = self._nominal_cov * c.degraded_inflation
        cov = m.covariance + adjoint(m.pose) @ rel_cov @ adjoint(m.pose).T
        message = f"{reason}: kept the motion prior ({self._consecutive_degraded} consecutive)"
        if note:
            message += f"; {note}"
        if reg is not None and reg.message:
            message += f"; registrar: {reg.message}"
        LOG.warning("scan %d degraded: %s", scan.index, message)
        T_rel = inverse(kf.pose) @ T_pred
        is_kf = bool(np.linalg.norm(T_rel[:3, 3]) > c.keyframe_distance * c.degraded_keyframe_stretch
                     or 0 < c.degraded_reanchor_after <= self._consecutive_degraded)
        source = SRC_PRIOR
        if is_kf:
            self._stats["keyframe_resets"] += 1
            self._push_keyframe(scan, T_pred, cov, points)
            message += "; keyframe re-anchored on the prior (last resort)"
            source = SRC_REANCHOR
        self._count_source(source)
        est = self._estimate(scan, T_pred, cov, rel_cov, m, dt, EstimateStatus.DEGRADED, is_kf, reg, message,
                             source=source, keyframe=kf, degraded_reason=reason)
        self._motion = _Motion(stamp_ns=scan.stamp_ns, pose=T_pred, covariance=cov, base_pose=est.pose,
                               velocity=m.velocity, velocity_known=m.velocity_known,
                               last_good_stamp_ns=m.last_good_stamp_ns)
        return est

    # ------------------------------------------------------------------------------------------------ bookkeeping
    def _push_keyframe(self, scan: Scan, pose: np.ndarray, cov: np.ndarray, points: np.ndarray) -> Keyframe:
        kf = Keyframe(scan.index, scan.stamp_ns, pose.copy(), cov.copy(), points,
                      ReferenceFit(points, self._fit_config), kf_id=int(self._stats["keyframes"]),
                      raw=self._blind_raw if self._blind_raw is not None and self._blind_raw.index == scan.index
                      else None)
        self._keyframes.append(kf)
        self._keyframe_poses.append((kf.kf_id, self._to_base(pose)))
        self._stats["keyframes"] += 1
        return kf

    def _count_source(self, source: str) -> None:
        self._stats["pose_sources"][source] = self._stats["pose_sources"].get(source, 0) + 1

    def _to_base(self, T_lidar: np.ndarray) -> np.ndarray:
        return self.extrinsic_base_lidar @ T_lidar @ self._T_bl_inv

    def _estimate(self, scan: Scan, pose: np.ndarray, cov: np.ndarray, rel_cov: np.ndarray, m: _Motion, dt: float,
                  status: EstimateStatus, is_kf: bool, reg: Optional[Registration], message: str, source: str = "",
                  keyframe: Optional[Keyframe] = None, fit: float = float("nan"),
                  degraded_reason: str = "") -> OdometryEstimate:
        base_pose = self._to_base(pose)
        Ad = self._Ad_bl
        if 0.0 < dt <= self.config.max_prior_dt:
            twist = se3_log(inverse(m.base_pose) @ base_pose) / dt
            # Two scan-to-keyframe estimates with independent errors differ by ~2x the per-estimate variance.
            twist_cov = Ad @ (2.0 * rel_cov) @ Ad.T / dt**2
        else:  # a gap or a stamp jump: no velocity measurement over this step; report the prior's, uncertain
            twist = Ad @ m.velocity
            twist_cov = np.eye(6) * 1e6
        est = OdometryEstimate(
            stamp_ns=scan.stamp_ns, pose=base_pose, twist=twist, pose_covariance=Ad @ cov @ Ad.T,
            twist_covariance=twist_cov, status=status, is_keyframe=is_kf, scan_index=scan.index,
            registration=reg, message=message, pose_source=source, degraded_reason=degraded_reason,
            keyframe_scan_index=keyframe.scan_index if keyframe is not None else -1,
            keyframe_stamp_ns=keyframe.stamp_ns if keyframe is not None else -1, fit=fit,
        )
        self._record(est)
        return est

    def _record(self, est: OdometryEstimate) -> None:
        if self.config.pose_history > 0:
            self._poses.append((est.stamp_ns, est.pose.copy()))

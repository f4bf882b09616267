"""The odometry engine: scan-to-keyframe registration with a motion prior, chained into REP-105 odometry.

Each accepted scan is registered against the current keyframe; the registrar's src -> ref transform is the scan's
pose in the keyframe's LiDAR frame, so ``pose = keyframe pose * registration``. The initial guess comes from a
constant-velocity motion prior; registrars whose ``register`` takes ``initial_guess`` get it directly, the others
(RDMNet) get the scan pre-transformed by the guess and their answer is composed with it.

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
import logging
from dataclasses import dataclass, field
from typing import Any, Deque, Dict, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from .geometry import from_quaternion_xyzw, inverse, make_transform, rotation_angle
from .registrars import accepts_initial_guess
from .types import EstimateStatus, OdometryEstimate, Registration, Scan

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
    prior_mode: str = "auto"  # auto: initial_guess if the registrar takes it, else pretransform | pretransform | none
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
    # Covariance model (registration of a scan against its keyframe at confidence 1)
    sigma_translation: float = 0.05  # m
    sigma_rotation_deg: float = 0.2
    min_quality: float = 0.05  # floor of the quality factor (variance grows as 1 / quality)
    degraded_inflation: float = 100.0  # variance factor of a degraded step
    # base_link -> LiDAR extrinsic: [] identity, [x y z roll pitch yaw], [x y z qx qy qz qw] or 16 row-major values
    extrinsic_base_lidar: Tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.prior_mode not in PRIOR_MODES:
            raise ValueError(f"prior_mode {self.prior_mode!r} not in {PRIOR_MODES}")
        if self.keyframe_distance <= 0 or self.keyframe_rotation_deg <= 0:
            raise ValueError("keyframe_distance and keyframe_rotation_deg must be > 0")
        if not 0.0 <= self.velocity_smoothing < 1.0:
            raise ValueError("velocity_smoothing must be in [0, 1)")
        if self.keyframe_buffer_size < 1:
            raise ValueError("keyframe_buffer_size must be >= 1")
        parse_extrinsic(self.extrinsic_base_lidar)  # validate early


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


def rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation projected onto SO(3) (SVD).

    Registrars hand back rotations that are orthonormal only to ~1e-6 (small_gicp also keeps whatever error its
    initial guess had); chained through keyframes and exact-inverse formulas, such errors double at every keyframe.
    Every transform entering the chain is therefore re-projected.
    """
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return make_transform(R, T[:3, 3])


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
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, inverse_idx, counts = np.unique(keys, return_inverse=True, return_counts=True)
    else:  # one int64 key per cell would overflow and merge distinct cells
        _, inverse_idx, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
        inverse_idx = inverse_idx.reshape(-1)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inverse_idx, p)
    return (out / counts[:, None]).astype(np.float32)


# ---------------------------------------------------------------------------------------------------- state
@dataclass
class Keyframe:
    scan_index: int
    stamp_ns: int
    pose: np.ndarray  # T_lidar0_lidar (LiDAR chain)
    covariance: np.ndarray  # 6x6, LiDAR chain, odom-frame perturbation
    points: np.ndarray  # preprocessed cloud (never modified)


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


class OdometryEngine:
    """Turns a stream of :class:`Scan` into :class:`OdometryEstimate` (see module docstring).

    ``registrar``: anything with ``register(src (N,3), ref (M,3)[, initial_guess]) -> Registration``.
    ``extrinsic_base_lidar``: 4x4 T_base_lidar; None takes ``config.extrinsic_base_lidar``.
    Not thread-safe: one engine per stream.
    """

    def __init__(self, config: Optional[OdometryConfig] = None, registrar: Any = None,
                 extrinsic_base_lidar: Optional[np.ndarray] = None) -> None:
        if registrar is None:
            raise ValueError("OdometryEngine needs a registrar (see rdmnet_core.registrars.make_registrar)")
        self.config = config or OdometryConfig()
        self.registrar = registrar
        T_bl = parse_extrinsic(self.config.extrinsic_base_lidar) if extrinsic_base_lidar is None \
            else np.asarray(extrinsic_base_lidar, dtype=np.float64)
        self.extrinsic_base_lidar = parse_extrinsic(T_bl.ravel())  # validates rigidity
        self._T_bl_inv = inverse(self.extrinsic_base_lidar)
        self._Ad_bl = adjoint(self.extrinsic_base_lidar)
        mode = self.config.prior_mode
        self._use_initial_guess = mode == "auto" and accepts_initial_guess(registrar)
        self._use_prior = mode != "none"
        c = self.config
        var_t = c.sigma_translation**2
        var_r = np.radians(c.sigma_rotation_deg) ** 2
        self._nominal_cov = np.diag([var_t] * 3 + [var_r] * 3)
        self.reset()

    # ------------------------------------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Forget everything: the next scan starts a new trajectory at the origin."""
        c = self.config
        self._keyframes: Deque[Keyframe] = collections.deque(maxlen=c.keyframe_buffer_size)
        self._keyframe_poses: Deque[np.ndarray] = collections.deque(maxlen=max(1, c.keyframe_history))
        self._poses: Deque[Tuple[int, np.ndarray]] = collections.deque(maxlen=max(1, c.pose_history))
        self._motion: Optional[_Motion] = None
        self._consecutive_degraded = 0
        self._stats: Dict[str, Any] = {
            "processed": 0, "registered": 0, "degraded": 0, "keyframes": 0, "keyframe_resets": 0,
            "skipped": {}, "degraded_reasons": {},
        }

    @property
    def stats(self) -> Dict[str, Any]:
        """Counters since the last reset: ``processed`` (scans past the input checks), ``registered`` (accepted
        registrations, status OK), ``degraded``, ``keyframes``, ``keyframe_resets`` (re-anchored while degraded),
        ``skipped`` / ``degraded_reasons`` (reason -> count), ``skipped_total``. A copy: safe to keep."""
        s = dict(self._stats)
        s["skipped"] = dict(s["skipped"])
        s["degraded_reasons"] = dict(s["degraded_reasons"])
        s["skipped_total"] = sum(s["skipped"].values())
        return s

    def keyframe_poses(self) -> np.ndarray:
        """(K, 4, 4) base-frame poses of the keyframes (the last ``keyframe_history``)."""
        if not self._keyframe_poses:
            return np.zeros((0, 4, 4))
        return np.stack(list(self._keyframe_poses))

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
        m = self._motion
        if m is not None and scan.stamp_ns <= m.stamp_ns:
            return self._skip(scan, SKIP_STAMP, f"stamp {scan.stamp_ns} <= last {m.stamp_ns}")
        points, reason = self._preprocess(scan)
        if reason:
            return self._skip(scan, reason, f"{len(scan)} raw points")
        self._stats["processed"] += 1
        if m is None:
            return ProcessResult(self._initialize(scan, points))
        return ProcessResult(self._track(scan, points, m))

    # ------------------------------------------------------------------------------------------------ steps
    def _skip(self, scan: Scan, reason: str, detail: str) -> ProcessResult:
        self._stats["skipped"][reason] = self._stats["skipped"].get(reason, 0) + 1
        LOG.warning("skipped scan %d (stamp %d): %s (%s)", scan.index, scan.stamp_ns, reason, detail)
        return ProcessResult(skipped_reason=reason)

    def _preprocess(self, scan: Scan) -> Tuple[Optional[np.ndarray], str]:
        c = self.config
        pts = scan.points
        if len(pts) == 0:
            return None, SKIP_EMPTY
        finite = np.isfinite(pts).all(axis=1)
        if not finite.any():
            return None, SKIP_NON_FINITE
        dropped = self._stats.setdefault("points_dropped", {"non_finite": 0, "out_of_bounds": 0})
        if not finite.all():
            dropped["non_finite"] += int(len(pts) - finite.sum())
            pts = pts[finite]
        bound = c.max_abs_coordinate if c.max_abs_coordinate > 0 else 1e12  # 0: only what the voxel keys need
        inside = (np.abs(pts[:, :3]) <= bound).all(axis=1)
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
            message="first scan: origin of the odom frame",
        )
        self._record(est)
        return est

    def _track(self, scan: Scan, points: np.ndarray, m: _Motion) -> OdometryEstimate:
        c = self.config
        kf = self._keyframes[-1]
        dt = (scan.stamp_ns - m.stamp_ns) * 1e-9
        T_pred = rigid(m.pose @ se3_exp(m.velocity * dt))  # constant body velocity
        guess = rigid(inverse(kf.pose) @ T_pred) if self._use_prior else np.eye(4)
        reg, error = self._register(points, kf.points, guess)
        reason = error or self._reject_reason(reg, kf, T_pred, m, dt)

        if reason:
            return self._degraded(scan, points, m, kf, T_pred, dt, reason, reg)

        T_rel = rigid(np.asarray(reg.transform, dtype=np.float64))
        pose = rigid(kf.pose @ T_rel)
        # Variance grows as 1 / confidence (RDMNet: its score; ICP: the inlier ratio), floored at min_quality.
        quality = float(np.clip(reg.confidence, c.min_quality, 1.0))
        rel_cov = self._nominal_cov / quality
        cov = kf.covariance + adjoint(kf.pose) @ rel_cov @ adjoint(kf.pose).T
        self._stats["registered"] += 1
        self._consecutive_degraded = 0
        velocity = se3_log(inverse(m.pose) @ pose) / dt
        if m.velocity_known:  # average out registration noise; a lag of ~dt at the smoothing 0.5 default
            velocity = c.velocity_smoothing * m.velocity + (1.0 - c.velocity_smoothing) * velocity
        is_kf = self._should_promote(T_rel, velocity, dt)
        if is_kf:
            self._push_keyframe(scan, pose, cov, points)
        est = self._estimate(scan, pose, cov, rel_cov, m, dt, EstimateStatus.OK, is_kf, reg, reg.message)
        self._motion = _Motion(stamp_ns=scan.stamp_ns, pose=pose, covariance=cov, base_pose=est.pose,
                               velocity=velocity, velocity_known=True, last_good_stamp_ns=scan.stamp_ns)
        return est

    def _register(self, points: np.ndarray, ref: np.ndarray, guess: np.ndarray) -> Tuple[Registration, str]:
        """Registration of the scan in the keyframe frame (already composed with the guess)."""
        try:
            if self._use_initial_guess:
                reg = self.registrar.register(points, ref, initial_guess=guess)
                return reg, ""
            src = points if np.allclose(guess, np.eye(4)) else \
                (points.astype(np.float64) @ guess[:3, :3].T + guess[:3, 3]).astype(np.float32)
            reg = self.registrar.register(src, ref)
            T = np.asarray(reg.transform, dtype=np.float64) @ guess
            seed = None if reg.seed_transform is None else np.asarray(reg.seed_transform, np.float64) @ guess
            return Registration(transform=T, ref_corr_points=reg.ref_corr_points,
                                src_corr_points=reg.src_corr_points, corr_scores=reg.corr_scores,
                                num_inliers=reg.num_inliers, confidence=reg.confidence, timings=reg.timings,
                                success=reg.success, message=reg.message, seed_transform=seed), ""
        except Exception as exc:  # noqa: BLE001 - a registrar fault degrades one estimate, never the stream
            LOG.exception("registrar raised on scan registration")
            return Registration(transform=guess.copy(), success=False, message=repr(exc)), DEG_ERROR

    def _reject_reason(self, reg: Registration, kf: Keyframe, T_pred: np.ndarray, m: _Motion, dt: float) -> str:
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
        if m.velocity_known:
            since_good = (m.stamp_ns - m.last_good_stamp_ns) * 1e-9 + dt
            dev = inverse(T_pred) @ pose
            tol_t = c.prior_translation_tolerance + 0.5 * c.max_acceleration * since_good**2
            tol_r = c.prior_rotation_tolerance_deg + 0.5 * c.max_angular_acceleration_deg * since_good**2
            if np.linalg.norm(dev[:3, 3]) > tol_t or np.degrees(rotation_angle(dev)) > tol_r:
                return DEG_PRIOR
        return ""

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

    def _degraded(self, scan: Scan, points: np.ndarray, m: _Motion, kf: Keyframe, T_pred: np.ndarray, dt: float,
                  reason: str, reg: Registration) -> OdometryEstimate:
        c = self.config
        self._stats["degraded"] += 1
        self._stats["degraded_reasons"][reason] = self._stats["degraded_reasons"].get(reason, 0) + 1
        self._consecutive_degraded += 1
        rel_cov = self._nominal_cov * c.degraded_inflation
        cov = m.covariance + adjoint(m.pose) @ rel_cov @ adjoint(m.pose).T
        message = f"{reason}: kept the motion prior ({self._consecutive_degraded} consecutive)"
        if reg.message:
            message += f"; registrar: {reg.message}"
        LOG.warning("scan %d degraded: %s", scan.index, message)
        T_rel = inverse(kf.pose) @ T_pred
        is_kf = bool(np.linalg.norm(T_rel[:3, 3]) > c.keyframe_distance * c.degraded_keyframe_stretch
                     or 0 < c.degraded_reanchor_after <= self._consecutive_degraded)
        if is_kf:
            self._stats["keyframe_resets"] += 1
            self._push_keyframe(scan, T_pred, cov, points)
            message += "; keyframe re-anchored on the prior"
        est = self._estimate(scan, T_pred, cov, rel_cov, m, dt, EstimateStatus.DEGRADED, is_kf, reg, message)
        self._motion = _Motion(stamp_ns=scan.stamp_ns, pose=T_pred, covariance=cov, base_pose=est.pose,
                               velocity=m.velocity, velocity_known=m.velocity_known,
                               last_good_stamp_ns=m.last_good_stamp_ns)
        return est

    def _push_keyframe(self, scan: Scan, pose: np.ndarray, cov: np.ndarray, points: np.ndarray) -> None:
        self._keyframes.append(Keyframe(scan.index, scan.stamp_ns, pose.copy(), cov.copy(), points))
        self._keyframe_poses.append(self._to_base(pose))
        self._stats["keyframes"] += 1

    def _to_base(self, T_lidar: np.ndarray) -> np.ndarray:
        return self.extrinsic_base_lidar @ T_lidar @ self._T_bl_inv

    def _estimate(self, scan: Scan, pose: np.ndarray, cov: np.ndarray, rel_cov: np.ndarray, m: _Motion, dt: float,
                  status: EstimateStatus, is_kf: bool, reg: Optional[Registration], message: str) -> OdometryEstimate:
        base_pose = self._to_base(pose)
        twist = se3_log(inverse(m.base_pose) @ base_pose) / dt
        # Two scan-to-keyframe estimates with independent errors differ by ~2x the per-estimate variance.
        Ad = self._Ad_bl
        twist_cov = Ad @ (2.0 * rel_cov) @ Ad.T / dt**2
        est = OdometryEstimate(
            stamp_ns=scan.stamp_ns, pose=base_pose, twist=twist, pose_covariance=Ad @ cov @ Ad.T,
            twist_covariance=twist_cov, status=status, is_keyframe=is_kf, scan_index=scan.index,
            registration=reg, message=message,
        )
        self._record(est)
        return est

    def _record(self, est: OdometryEstimate) -> None:
        if self.config.pose_history > 0:
            self._poses.append((est.stamp_ns, est.pose.copy()))


def load_engine_config(path: Optional[str] = None) -> Tuple[OdometryConfig, Any]:
    """(OdometryConfig, RegistrarConfig) from the ``odometry:`` and ``registrar:`` sections of a YAML file
    (default: the package's ``config/odometry.yaml``); missing keys keep their defaults."""
    from .config_io import from_dict, load_yaml
    from .registrars import RegistrarConfig
    from .resources import config_path

    p = config_path(path or "odometry.yaml")
    data = load_yaml(p)
    unknown = sorted(set(data) - {"odometry", "registrar"})
    if unknown:
        raise ValueError(f"{p}: unknown section(s) {unknown}; expected 'odometry' and 'registrar'")
    return (from_dict(OdometryConfig, data.get("odometry") or {}, where=f"{p}:odometry"),
            from_dict(RegistrarConfig, data.get("registrar") or {}, where=f"{p}:registrar"))

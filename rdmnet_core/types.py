"""The few data types every part of the pipeline speaks.

Units follow REP-103 (metres, radians, seconds); stamps are integer nanoseconds so that no precision is lost
between ROS time, bag time and pose files.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np


@dataclass
class Scan:
    """One LiDAR sweep, as every source yields it.

    points:    (N, 3) float32, in the sensor frame ``frame_id``; finite values only.
    intensity: optional (N,) float32.
    time:      optional (N,) float64 per-point time offset in seconds relative to ``stamp_ns``.
    ring:      optional (N,) int beam index when the driver provides one.
    index:     position of the scan in its source (message index), -1 if unknown.
    """

    stamp_ns: int
    points: np.ndarray
    intensity: Optional[np.ndarray] = None
    time: Optional[np.ndarray] = None
    ring: Optional[np.ndarray] = None
    frame_id: str = ""
    index: int = -1
    # The source says the sweep is already motion-compensated (the KITTI odometry scans): no azimuth-derived
    # deskewing (rdmnet_core.deskew); a per-point time field, when present, still wins.
    motion_compensated: bool = False

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"Scan.points must be (N, 3), got shape {pts.shape}")
        self.points = np.ascontiguousarray(pts, dtype=np.float32)
        n = self.points.shape[0]
        for name in ("intensity", "time", "ring"):
            value = getattr(self, name)
            if value is not None and np.asarray(value).shape != (n,):
                raise ValueError(f"Scan.{name} must have shape ({n},), got {np.asarray(value).shape}")
        self.stamp_ns = int(self.stamp_ns)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


class FailureReason(str, enum.Enum):
    """Why a registration failed (``Registration.failure``); ``message`` adds the details."""

    NO_POINTS = "no_points"  # a cloud has no finite point
    TOO_FEW_POINTS = "too_few_points"  # after voxelization / downsampling
    DEGENERATE = "degenerate"  # (nearly) collinear: the rotation about the line is free
    OUT_OF_RANGE = "out_of_range"  # coordinates no LiDAR scan in metres has
    TOO_FEW_NODES = "too_few_nodes"  # the clouds are too small in extent for the network's coarse stage
    NON_FINITE = "non_finite"  # the estimated transform is not finite
    TOO_FEW_INLIERS = "too_few_inliers"
    REGISTRAR_ERROR = "registrar_error"  # the registrar raised


@dataclass
class Registration:
    """Result of registering a source cloud onto a reference cloud.

    transform maps source to reference: p_ref = R p_src + t (4x4 float64). ``success`` has no default: every
    registrar says whether it succeeded, and a failure says why (``failure``).
    """

    transform: np.ndarray
    success: bool
    ref_corr_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    src_corr_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    corr_scores: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    num_inliers: int = 0
    confidence: float = 0.0
    timings: Dict[str, float] = field(default_factory=dict)
    failure: Optional[FailureReason] = None  # set exactly when success is False
    message: str = ""
    # Set by refinement (rdmnet_core.registration.refine.RefinedRegistrar): the registrar's own transform before
    # refinement, kept so that refined and unrefined accuracy can both be reported. None when no refinement ran.
    seed_transform: Optional[np.ndarray] = None
    # The quality features the network's confidence is computed from (rdmnet_core.calibration: fit, inlier_ratio,
    # log_inliers); empty for registrars that have none.
    scores: Dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.success and self.failure is not None:
            raise ValueError(f"a successful registration has no failure reason (got {self.failure})")
        if not self.success and not isinstance(self.failure, FailureReason):
            raise ValueError("a failed registration needs its FailureReason (Registration.failure)")

    @property
    def num_correspondences(self) -> int:
        return int(self.corr_scores.shape[0])


class EstimateStatus(str, enum.Enum):
    """Quality of one odometry estimate (published in diagnostics and summaries)."""

    INITIALIZING = "initializing"  # first scan: pose is the origin by definition
    OK = "ok"
    DEGRADED = "degraded"  # registration rejected: the motion prior was kept, covariance inflated


@dataclass
class OdometryEstimate:
    """Pose of the base frame in the odom frame at the scan stamp (REP-105).

    pose: 4x4 float64 T_odom_base. twist: (6,) [vx, vy, vz, wx, wy, wz] in the base frame (nav_msgs/Odometry
    convention). covariances: 6x6, order (x, y, z, rot_x, rot_y, rot_z) as in ROS messages.
    """

    stamp_ns: int
    pose: np.ndarray
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    pose_covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e-3)
    twist_covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e-3)
    status: EstimateStatus = EstimateStatus.OK
    is_keyframe: bool = False
    scan_index: int = -1
    registration: Optional[Registration] = None
    message: str = ""
    # Which path of the engine produced the pose (rdmnet_core.odometry.POSE_SOURCES): "init", "tracking",
    # "network_edge", "recovery", "prior", "reanchor", "network" (network_every_scan).
    pose_source: str = ""
    degraded_reason: str = ""  # why the estimate is DEGRADED ("" otherwise)
    keyframe_scan_index: int = -1  # the keyframe the scan was registered against (its scan index)
    keyframe_stamp_ns: int = -1  # and its stamp
    fit: float = float("nan")  # rdmnet_core.fit score of the accepted registration

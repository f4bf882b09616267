"""The engine's output: an :class:`~rdmnet_core.types.OdometryEstimate` in the base frame, with its twist and
covariances, and ``ProcessResult``."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..geometry import inverse, twist_log
from ..types import EstimateStatus, OdometryEstimate, Registration, Scan
from .keyframes import Keyframe
from .motion import Motion
from .names import PoseSource


@dataclass
class ProcessResult:
    estimate: Optional[OdometryEstimate] = None
    skipped_reason: Optional[str] = None

    @property
    def skipped(self) -> bool:
        return self.estimate is None


def first_estimate(scan: Scan, cov: np.ndarray) -> OdometryEstimate:
    """The first scan's: the origin of the odom frame."""
    return OdometryEstimate(
        stamp_ns=scan.stamp_ns, pose=np.eye(4), twist=np.zeros(6), pose_covariance=cov.copy(),
        twist_covariance=np.eye(6) * 1e6,  # no velocity information from a single scan
        status=EstimateStatus.INITIALIZING, is_keyframe=True, scan_index=scan.index,
        message="first scan: origin of the odom frame", pose_source=PoseSource.INIT,
    )


def make_estimate(scan: Scan, base_pose: np.ndarray, cov: np.ndarray, rel_cov: np.ndarray, m: Motion, dt: float,
                  max_prior_dt: float, Ad_bl: np.ndarray, status: EstimateStatus, is_kf: bool,
                  reg: Optional[Registration], message: str, source: str, keyframe: Optional[Keyframe],
                  fit: float = float("nan"), degraded_reason: str = "") -> OdometryEstimate:
    """The estimate of ``scan`` at ``base_pose`` (LiDAR-chain covariance ``cov``; ``rel_cov`` that of its step):
    covariances moved into base_link by the extrinsic's adjoint ``Ad_bl``; the twist is the body velocity of the
    step from the last scan ``m`` over ``dt``."""
    Ad = Ad_bl
    if 0.0 < dt <= max_prior_dt:
        twist = twist_log(inverse(m.base_pose) @ base_pose) / dt
        # Two scan-to-keyframe estimates with independent errors differ by ~2x the per-estimate variance.
        twist_cov = Ad @ (2.0 * rel_cov) @ Ad.T / dt**2
    else:  # a gap or a stamp jump: no velocity measurement over this step; report the prior's, uncertain
        twist = Ad @ m.velocity
        twist_cov = np.eye(6) * 1e6
    return OdometryEstimate(
        stamp_ns=scan.stamp_ns, pose=base_pose, twist=twist, pose_covariance=Ad @ cov @ Ad.T,
        twist_covariance=twist_cov, status=status, is_keyframe=is_kf, scan_index=scan.index,
        registration=reg, message=message, pose_source=source, degraded_reason=degraded_reason,
        keyframe_scan_index=keyframe.scan_index if keyframe is not None else -1,
        keyframe_stamp_ns=keyframe.stamp_ns if keyframe is not None else -1, fit=fit,
    )

"""The constant-velocity motion prior and what it gates: the stamp order, gaps in the data, and the plausibility of
a registration against the prior and against physics.

Everything is in the LiDAR frame; velocities are body twists per second (:func:`~rdmnet_core.geometry.twist_log` of
the pose delta over the stamp delta).
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Deque, Optional, Tuple

import numpy as np

from ..deskew import DeskewConfig
from ..geometry import inverse, rigid, rotation_angle, twist_exp, twist_log
from ..types import Registration
from .config import OdometryConfig
from .names import DegradedReason, SkipReason


@dataclass
class Motion:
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

    @classmethod
    def start(cls, stamp_ns: int, covariance: np.ndarray) -> "Motion":
        """The first scan: the origin, no velocity yet."""
        return cls(stamp_ns=stamp_ns, pose=np.eye(4), covariance=covariance, base_pose=np.eye(4),
                   last_good_stamp_ns=stamp_ns)

    def moved(self, stamp_ns: int, pose: np.ndarray, covariance: np.ndarray, base_pose: np.ndarray, good: bool,
              velocity: Optional[np.ndarray] = None, velocity_known: Optional[bool] = None,
              step_rate: Optional[np.ndarray] = None) -> "Motion":
        """The state after a scan at ``pose``: ``good`` (registered, recovered) restarts the prior tolerance's
        clock; the velocity is kept unless a new one is given (a degraded scan measures none)."""
        return Motion(stamp_ns=stamp_ns, pose=pose, covariance=covariance, base_pose=base_pose,
                      velocity=self.velocity if velocity is None else velocity,
                      velocity_known=self.velocity_known if velocity_known is None else velocity_known,
                      last_good_stamp_ns=stamp_ns if good else self.last_good_stamp_ns, step_rate=step_rate)


def prior(m: Motion, dt: float, max_prior_dt: float) -> np.ndarray:
    """Constant body velocity, extrapolated over at most ``max_prior_dt`` (never a runaway extrapolation)."""
    dt_eff = float(np.clip(dt, 0.0, max_prior_dt))
    return rigid(m.pose @ twist_exp(m.velocity * dt_eff))


def step_twist(m: Motion, pose: np.ndarray, dt: float, measured: bool) -> Optional[np.ndarray]:
    """The twist (per second) of the step from ``m`` to ``pose`` alone; None when the step measures no velocity
    (``measured`` False: after a gap or a stamp jump)."""
    return twist_log(inverse(m.pose) @ pose) / dt if measured else None


def smoothed_velocity(m: Motion, step: Optional[np.ndarray], smoothing: float) -> np.ndarray:
    """The prior's next velocity from this step's twist."""
    if step is None:  # after a gap or a stamp jump the last known velocity is the best guess of the next step
        return m.velocity
    if m.velocity_known:  # average out registration noise; a lag of ~dt at the smoothing 0.5 default
        return smoothing * m.velocity + (1.0 - smoothing) * step
    return step


def deskew_twist(d: DeskewConfig, m: Motion, dt: float) -> np.ndarray:
    """The sweep's constant body velocity for deskewing, before the sweep is tracked: the smoothed prior's, with
    the angular velocity of the last tracked step alone (``rotation_rate: last_step``, or ``auto`` when the
    scan comes ``dt`` <= ``last_step_max_interval`` after the last): the smoothed rotation lags a turn by about
    one step at 10 Hz (tools/bench_deskew_drift.py), while at 1 Hz one step spans a whole bend (hard suite;
    README "Motion compensation")."""
    twist = np.array(m.velocity, dtype=np.float64)
    last_step = d.rotation_rate == "last_step" or (d.rotation_rate == "auto" and dt <= d.last_step_max_interval)
    if last_step and m.step_rate is not None:
        twist[3:] = m.step_rate
    return twist


# ------------------------------------------------------------------------------------------------ stamps and gaps
def stamp_order(m: Optional[Motion], stamp_ns: int, c: OdometryConfig) -> str:
    """"" (in order), ``stamp_not_increasing`` (a small step back: out of order, the scan is skipped) or
    ``stamp_jump_back`` (over ``stamp_jump_back_s`` back: a restarted stream, the time base starts again)."""
    if m is None or stamp_ns > m.stamp_ns:
        return ""
    if (m.stamp_ns - stamp_ns) * 1e-9 <= c.stamp_jump_back_s:
        return SkipReason.STAMP
    return DegradedReason.STAMP_JUMP


class GapDetector:
    """A gap in the data: a stamp step over ``gap_factor`` x the typical step of the stream (the median of the last
    steps, so a regular 1.25 Hz log is no gap) and over ``min_gap_s``, or over ``max_prior_dt``."""

    def __init__(self, c: OdometryConfig) -> None:
        self.config = c
        self.recent_dt: Deque[float] = collections.deque(maxlen=9)

    def step(self, dt: float, jump: str) -> Tuple[str, float]:
        """(the gap's reason, "" when none; the typical step before this one). ``jump``: the stamp order's."""
        c = self.config
        typical = float(np.median(self.recent_dt)) if self.recent_dt else c.min_gap_s
        gap = jump or (DegradedReason.GAP if dt > max(c.gap_factor * typical, c.min_gap_s) or dt > c.max_prior_dt
                       else "")
        if not gap:
            self.recent_dt.append(dt)
        return gap, typical


# ------------------------------------------------------------------------------------------------ gating
def prior_tolerance(c: OdometryConfig, m: Motion, dt: float) -> Tuple[float, float]:
    """(m, deg) allowed between the prior and an answer: noise plus a bounded t^2 / 2 growth."""
    since_good = min((m.stamp_ns - m.last_good_stamp_ns) * 1e-9 + dt, c.max_prior_dt)
    tol_t = c.prior_translation_tolerance + min(0.5 * c.max_acceleration * since_good**2, c.prior_tolerance_cap_m)
    tol_r = c.prior_rotation_tolerance_deg + min(0.5 * c.max_angular_acceleration_deg * since_good**2,
                                                 c.prior_tolerance_cap_deg)
    return tol_t, tol_r


def reject_reason(c: OdometryConfig, reg: Registration, kf_pose: np.ndarray, T_pred: np.ndarray, m: Motion,
                  dt: float, check_prior: bool = True) -> str:
    """Why the registration ``reg`` (scan -> the keyframe at ``kf_pose``) is rejected; "" when it is accepted."""
    T = np.asarray(reg.transform, dtype=np.float64)
    if not reg.success or T.shape != (4, 4) or not np.isfinite(T).all():
        return DegradedReason.FAILED
    if reg.num_inliers < c.min_inliers:
        return DegradedReason.INLIERS
    if reg.confidence < c.min_confidence:
        return DegradedReason.CONFIDENCE
    pose = kf_pose @ rigid(T)
    step = inverse(m.pose) @ pose
    if (np.linalg.norm(step[:3, 3]) > c.max_speed * dt
            or np.degrees(rotation_angle(step)) > c.max_angular_rate_deg * dt):
        return DegradedReason.SPEED
    if m.velocity_known and check_prior:
        dev = inverse(T_pred) @ pose
        tol_t, tol_r = prior_tolerance(c, m, dt)
        if np.linalg.norm(dev[:3, 3]) > tol_t or np.degrees(rotation_angle(dev)) > tol_r:
            return DegradedReason.PRIOR
    return ""

"""The keyframe chain: the buffered keyframe clouds, the pose history, the promotion rule, late corrections of the
chain, and covariance propagation along it.

Poses are T_lidar0_lidar (the LiDAR chain); the base-frame poses that are published are the chain conjugated by the
extrinsic, ``T_odom_base = T_bl * T_lidar0_lidar * inv(T_bl)``. Memory is bounded: the clouds live in a deque of
``keyframe_buffer_size``, the pose histories are capped deques of 4x4 matrices.
"""
from __future__ import annotations

import collections
import itertools
import time
from dataclasses import dataclass, field
from typing import Deque, Optional, Tuple

import numpy as np

from ..fit import FitConfig, ReferenceFit
from ..geometry import adjoint, inverse, rigid, rotation_angle, twist_exp
from ..types import Scan
from .config import OdometryConfig
from .motion import Motion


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
    # time.monotonic() at creation: the lag of its network edge (stats edges.lag_*_s) is counted from it.
    created_s: float = field(default_factory=time.monotonic)


def propagate_covariance(covariance: np.ndarray, pose: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """Covariance of ``pose * step`` (6x6, odom-frame left perturbation): ``covariance`` of ``pose`` plus the step's
    ``relative`` covariance moved into the odom frame by the SE(3) adjoint of ``pose``."""
    Ad = adjoint(pose)
    return covariance + Ad @ relative @ Ad.T


def should_promote(c: OdometryConfig, T_rel: np.ndarray, velocity: np.ndarray, dt: float) -> bool:
    """The scan at ``T_rel`` from the keyframe becomes the next keyframe: ``keyframe_distance`` or
    ``keyframe_rotation_deg`` away, or (``keyframe_lookahead``) the prior says the next scan would be."""
    dist = float(np.linalg.norm(T_rel[:3, 3]))
    angle = float(np.degrees(rotation_angle(T_rel)))
    if dist >= c.keyframe_distance or angle >= c.keyframe_rotation_deg:
        return True
    if c.keyframe_lookahead:
        nxt = T_rel @ twist_exp(velocity * dt)
        return bool(np.linalg.norm(nxt[:3, 3]) > c.keyframe_distance
                    or np.degrees(rotation_angle(nxt)) > c.keyframe_rotation_deg)
    return False


class KeyframeChain:
    """The keyframes (newest last), their base-frame pose history and the scan poses kept for ``trajectory()``."""

    def __init__(self, c: OdometryConfig, extrinsic_base_lidar: np.ndarray, fit_config: FitConfig) -> None:
        self.extrinsic_base_lidar = extrinsic_base_lidar
        self._T_bl_inv = inverse(extrinsic_base_lidar)
        self.fit_config = fit_config
        self.keyframes: Deque[Keyframe] = collections.deque(maxlen=c.keyframe_buffer_size)
        self.keyframe_poses: Deque[Tuple[int, np.ndarray]] = collections.deque(maxlen=max(1, c.keyframe_history))
        self.poses: Deque[Tuple[int, np.ndarray]] = collections.deque(maxlen=max(1, c.pose_history))
        # The last accepted scan when it is newer than the newest keyframe: the closest reference to a scan after
        # a gap (a keyframe may be up to 10 m behind it), tried first by recovery. (scan, pose, cov, points)
        self.last_accepted: Optional[Tuple[Scan, np.ndarray, np.ndarray, np.ndarray]] = None
        # The oldest keyframe id correct_after moved since take_moved_tail (None: none), for a sink's update
        self._moved_from: Optional[int] = None

    @property
    def newest(self) -> Keyframe:
        return self.keyframes[-1]

    def keyframe_pose_stack(self, last: Optional[int] = None) -> np.ndarray:
        """(K, 4, 4) base-frame poses of the keyframes in the history (``last``: the newest that many)."""
        n = len(self.keyframe_poses) if last is None else min(max(int(last), 0), len(self.keyframe_poses))
        if n == 0:
            return np.zeros((0, 4, 4))
        return np.stack([p for _, p in itertools.islice(reversed(self.keyframe_poses), n)][::-1])

    def newest_keyframe_pose(self) -> Optional[np.ndarray]:
        return self.keyframe_poses[-1][1].copy() if self.keyframe_poses else None

    def take_moved_tail(self) -> int:
        """How many of the newest keyframe_poses entries late corrections moved since the last call (0: none; the
        keyframes pushed since then count too: they are newer than the moved one)."""
        if self._moved_from is None:
            return 0
        n, first = 0, self._moved_from
        self._moved_from = None
        for i, _ in reversed(self.keyframe_poses):
            if i < first:
                break
            n += 1
        return n

    def trajectory(self, pose_history: int) -> Tuple[np.ndarray, np.ndarray]:
        """(stamps_ns, (N,4,4) base poses) kept; empty when the history is off (``pose_history`` 0)."""
        if pose_history <= 0 or not self.poses:
            return np.zeros(0, np.int64), np.zeros((0, 4, 4))
        return np.array([s for s, _ in self.poses], np.int64), np.stack([p for _, p in self.poses])

    def to_base(self, T_lidar: np.ndarray) -> np.ndarray:
        return self.extrinsic_base_lidar @ T_lidar @ self._T_bl_inv

    def push(self, scan: Scan, pose: np.ndarray, cov: np.ndarray, points: np.ndarray, kf_id: int,
             raw: Optional[Scan] = None) -> Keyframe:
        kf = Keyframe(scan.index, scan.stamp_ns, pose.copy(), cov.copy(), points,
                      ReferenceFit(points, self.fit_config), kf_id=kf_id, raw=raw)
        self.keyframes.append(kf)
        self.keyframe_poses.append((kf.kf_id, self.to_base(pose)))
        return kf

    def correct_after(self, kf_id: int, delta: np.ndarray, motion: Optional[Motion] = None) -> None:
        """Left-multiply ``delta`` onto keyframe ``kf_id`` and every later keyframe (and, given, the motion state
        and the last accepted scan: both are newer than every keyframe)."""
        for kf in self.keyframes:
            if kf.kf_id >= kf_id:
                kf.pose = rigid(delta @ kf.pose)
        D = self.to_base(delta)
        # From the newest back: a late edge moves the last few entries of a history of up to keyframe_history
        # (live, one per keyframe: rebuilding the whole deque would cost O(history) each time)
        history = self.keyframe_poses
        j = len(history) - 1
        while j >= 0 and history[j][0] >= kf_id:
            history[j] = (history[j][0], D @ history[j][1])
            j -= 1
        if j < len(history) - 1:
            self._moved_from = kf_id if self._moved_from is None else min(self._moved_from, kf_id)
        if motion is not None:
            motion.pose = rigid(delta @ motion.pose)
            motion.base_pose = self.to_base(motion.pose)
            if self.last_accepted is not None:  # it is newer than every keyframe: it moves with them
                scan, pose, cov, points = self.last_accepted
                self.last_accepted = (scan, rigid(delta @ pose), cov, points)

    def recovery_references(self) -> Tuple[Keyframe, ...]:
        """What recovery registers against, oldest first: the buffered keyframes, then the last accepted scan
        if it is newer (a reference that is not a keyframe: kf_id -1, not in the buffer)."""
        refs = tuple(self.keyframes)
        if self.last_accepted is not None:
            scan, pose, cov, points = self.last_accepted
            refs += (Keyframe(scan.index, scan.stamp_ns, pose.copy(), cov.copy(), points),)  # fit built if tried
        return refs

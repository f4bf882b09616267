"""Standing still as a state: the motion over the last k tracked scans below the registration noise.

A sensor standing still must not promote keyframes, start recoveries or grow its map with copies of the same view:
registration noise chained over a still minute is what made the old single-keyframe tracker creep. Telling still
from slow needs a window, not one step: k steps of 1 cm each in one direction is motion, k steps of +-1 cm is not.
"""
from __future__ import annotations

from collections import deque
from typing import Deque, List

import numpy as np


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


class StillDetector:
    """Still when every pose of the last ``window`` scans lies within ``translation`` m and ``rotation_deg`` of the
    oldest of them (so both a drift and a jitter beyond the bounds end it); needs a full window."""

    def __init__(self, window: int, translation: float, rotation_deg: float) -> None:
        if window < 2:
            raise ValueError(f"StillDetector: window must be >= 2 scans, got {window}")
        self.translation, self.rotation_deg = float(translation), float(rotation_deg)
        self._poses: Deque[np.ndarray] = deque(maxlen=int(window))

    def update(self, pose: np.ndarray) -> bool:
        """Add the newest tracked pose; returns :attr:`still`."""
        self._poses.append(np.array(pose, dtype=np.float64))
        return self.still

    def within(self, reference: np.ndarray, pose: np.ndarray) -> bool:
        """``pose`` lies within ``translation`` m and ``rotation_deg`` of ``reference`` (4x4 each)."""
        rel = np.linalg.inv(reference) @ np.asarray(pose, dtype=np.float64)
        return not (np.linalg.norm(rel[:3, 3]) > self.translation or _angle_deg(rel[:3, :3]) > self.rotation_deg)

    @property
    def poses(self) -> List[np.ndarray]:
        """The window's poses, oldest first."""
        return list(self._poses)

    @property
    def still(self) -> bool:
        if len(self._poses) < self._poses.maxlen:
            return False
        first = self._poses[0]
        return all(self.within(first, pose) for pose in self.poses[1:])

    def reset(self) -> None:
        self._poses.clear()


def mean_pose(poses) -> np.ndarray:
    """The mean of nearby 4x4 poses: translations averaged, rotations by the chordal L2 mean (scipy)."""
    from scipy.spatial.transform import Rotation

    stack = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(stack[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = stack[:, :3, 3].mean(axis=0)
    return out


class StillState:
    """Standing still as a state with an anchor (the engine's keyframe tracker, issue #31).

    Entered when a full window of registered poses is still (:class:`StillDetector`); the anchor is the window's
    mean. It lasts while each new pose stays within the bounds of that anchor, so a slow creep leaves it once it
    has moved ``translation`` from where it stopped (the window alone would call a robot at 1 cm per scan still
    for ever). While still, :attr:`pose` is the mean of the last ``window`` registrations: each is an independent
    registration against the same keyframe, so the mean has the noise of one over sqrt(window) and lags a true
    motion by at most half a window before the state ends. Poses are relative to one reference (a keyframe):
    :meth:`reset` when it changes."""

    def __init__(self, window: int, translation: float, rotation_deg: float) -> None:
        self.detector = StillDetector(window, translation, rotation_deg)
        self.anchor = None  # np.ndarray while still

    @property
    def still(self) -> bool:
        return self.anchor is not None

    def update(self, pose: np.ndarray) -> bool:
        """Add the newest registered pose; returns :attr:`still`."""
        d = self.detector
        if self.anchor is not None and not d.within(self.anchor, pose):
            self.reset()  # moved away from where it stopped: a new window starts from this pose
        if d.update(pose) and self.anchor is None:
            self.anchor = mean_pose(d.poses)
        return self.still

    @property
    def pose(self) -> np.ndarray:
        """The pose to use while still: the mean of the window's registrations."""
        return mean_pose(self.detector.poses)

    def reset(self) -> None:
        self.detector.reset()
        self.anchor = None


__all__ = ["StillDetector", "StillState", "mean_pose"]

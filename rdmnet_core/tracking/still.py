"""Standing still as a state: the motion over the last k tracked scans below the registration noise.

A sensor standing still must not promote keyframes, start recoveries or grow its map with copies of the same view:
registration noise chained over a still minute is what made the old single-keyframe tracker creep. Telling still
from slow needs a window, not one step: k steps of 1 cm each in one direction is motion, k steps of +-1 cm is not.
"""
from __future__ import annotations

from collections import deque
from typing import Deque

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

    @property
    def still(self) -> bool:
        if len(self._poses) < self._poses.maxlen:
            return False
        first = self._poses[0]
        inv_first = np.linalg.inv(first)
        for pose in list(self._poses)[1:]:
            rel = inv_first @ pose
            if np.linalg.norm(rel[:3, 3]) > self.translation or _angle_deg(rel[:3, :3]) > self.rotation_deg:
                return False
        return True

    def reset(self) -> None:
        self._poses.clear()


__all__ = ["StillDetector"]

"""Adaptive correspondence threshold from recent model deviations (the idea of KISS-ICP, Vizzo et al., RA-L 2023,
Sec. III-C; own code).

The motion model (the caller's initial guess) is wrong by some amount each scan; the registration corrects it. The
typical size of that correction says how far apart true correspondences can be at the guess, so the registration's
maximum correspondence distance follows it: wide after a turn's onset, tight on a straight road.
"""
from __future__ import annotations

from collections import deque
from typing import Deque, Optional

import numpy as np


def model_deviation(correction: np.ndarray, scene_range: float) -> float:
    """Size [m] of a 4x4 correction (guess -> registered pose): its translation plus the displacement its rotation
    causes at ``scene_range`` (the chord 2 r sin(theta / 2) of a point at that range)."""
    R, t = correction[:3, :3], correction[:3, 3]
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    return float(np.linalg.norm(t) + 2.0 * scene_range * np.sin(theta / 2.0))


class AdaptiveThreshold:
    """RMS of the last ``window`` model deviations (sigma), and the correspondence distance derived from it:
    ``clamp(multiplier * sigma, floor, ceiling)``; ``floor`` until a deviation was recorded."""

    def __init__(self, window: int, multiplier: float, floor: float, ceiling: float) -> None:
        if not 0 < floor <= ceiling:
            raise ValueError(f"AdaptiveThreshold: need 0 < floor ({floor}) <= ceiling ({ceiling})")
        self.multiplier, self.floor, self.ceiling = float(multiplier), float(floor), float(ceiling)
        self._deviations: Deque[float] = deque(maxlen=int(window))

    def record(self, deviation: float) -> None:
        if not np.isfinite(deviation) or deviation < 0:
            raise ValueError(f"AdaptiveThreshold.record: deviation must be finite and >= 0, got {deviation!r}")
        self._deviations.append(float(deviation))

    @property
    def sigma(self) -> Optional[float]:
        """RMS deviation [m]; None before the first one."""
        if not self._deviations:
            return None
        return float(np.sqrt(np.mean(np.square(self._deviations))))

    @property
    def max_correspondence_distance(self) -> float:
        sigma = self.sigma
        if sigma is None:
            return self.floor
        return float(np.clip(self.multiplier * sigma, self.floor, self.ceiling))

    def reset(self) -> None:
        self._deviations.clear()


__all__ = ["AdaptiveThreshold", "model_deviation"]

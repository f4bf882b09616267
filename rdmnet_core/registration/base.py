"""What every registrar is: ``register(src, ref, initial_guess=None) -> Registration`` (src -> ref, 4x4 float64).

:class:`PairRegistrar` is the protocol the odometry engine drives. ``is_learned`` tells it the registrar's role:
the learned network (True) registers keyframe pairs and recovers, while a classical one (False) is itself the
per-scan tracker. Every registrar takes an ``initial_guess``: local methods (GICP) start from it; global ones
(the network) answer for the source moved by it, through :func:`register_pretransformed`, the one place that
applies a guess by moving the points.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np

from ..types import Registration

try:  # Python >= 3.8
    from typing import Protocol, runtime_checkable
except ImportError:  # pragma: no cover
    from typing_extensions import Protocol, runtime_checkable  # type: ignore


@runtime_checkable
class PairRegistrar(Protocol):
    """A registration method the engine can drive (GICP, RDMNet, either refined)."""

    is_learned: bool

    def register(self, src: np.ndarray, ref: np.ndarray,
                 initial_guess: Optional[np.ndarray] = None) -> Registration:
        """Transform taking ``src`` onto ``ref`` (both (N, 3+) in their own frames), from ``initial_guess``."""


def as_guess(initial_guess: Optional[np.ndarray]) -> np.ndarray:
    """The guess as a 4x4 float64 (None: identity)."""
    return np.eye(4) if initial_guess is None else np.asarray(initial_guess, dtype=np.float64)


def moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``points`` (N, 3+) with xyz moved by ``T`` (float64 arithmetic, float32 out; other columns kept)."""
    xyz = (np.asarray(points)[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    if points.shape[1] == 3:
        return xyz
    out = np.asarray(points, dtype=np.float32).copy()
    out[:, :3] = xyz
    return out


def register_pretransformed(register: Callable[[np.ndarray, np.ndarray], Registration], src: np.ndarray,
                            ref: np.ndarray, initial_guess: Optional[np.ndarray]) -> Registration:
    """``register`` (a guess-free method) applied to ``src`` moved by the guess, its answer composed with it: the
    result is src -> ref like any other registrar's. An identity guess moves nothing (bit-identical points)."""
    guess = as_guess(initial_guess)
    if np.allclose(guess, np.eye(4)):
        return register(src, ref)
    reg = register(moved(src, guess), ref)
    seed = None if reg.seed_transform is None else np.asarray(reg.seed_transform, np.float64) @ guess
    return dataclasses.replace(reg, transform=np.asarray(reg.transform, dtype=np.float64) @ guess,
                               seed_transform=seed)

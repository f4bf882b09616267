"""Refinement: a short GICP seeded by another registrar's answer (the network's), kept only inside the seed's basin."""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import ClassVar, Dict, Optional, Tuple

import numpy as np

from ..config_io import Range, check_ranges
from ..geometry import inverse, rotation_angle
from ..types import Registration
from .base import PairRegistrar
from .gicp import GicpConfig, GicpRegistrar


@dataclass
class RefineConfig:
    """Refinement of each network registration by a local method (GICP) seeded with the network's transform.

    On by default: the shipped small model finds the right basin (prior-free, 10 m apart) but its own pose is good
    to ~0.1-0.3 m / 0.2-0.8 deg, which chained over keyframes drifts several per cent; GICP from that seed brings
    it to centimetres (README, "Shipped default model"). It applies to the network only: the icp registrar is
    itself a local method."""

    enabled: bool = True
    gicp: GicpConfig = field(
        default_factory=lambda: GicpConfig(max_correspondence_distance=0.5, max_iterations=30)
    )
    # A refinement that moves the seed further than this did not converge to the same basin: keep the seed.
    max_correction_m: float = 1.0
    max_correction_deg: float = 5.0

    # Allowed values (rdmnet_core.config_io; every one also finite). 0 would keep every seed: refinement off, which
    # is ``enabled: false``.
    RANGES: ClassVar[Dict[str, Range]] = {"max_correction_m": Range(gt=0), "max_correction_deg": Range(gt=0, le=180)}

    def __post_init__(self) -> None:
        check_ranges(self)


class Refiner:
    """Local refinement of a seed transform (GICP by default); rejects corrections outside the seed's basin."""

    def __init__(self, config: Optional[RefineConfig] = None) -> None:
        self.config = config or RefineConfig(enabled=True)
        self._gicp = GicpRegistrar(self.config.gicp)

    def refine(self, src: np.ndarray, ref: np.ndarray, seed: np.ndarray) -> Tuple[np.ndarray, str]:
        """(transform, note): the refined transform, or the seed with a note saying why it was kept."""
        result = self._gicp.register(src, ref, initial_guess=seed)
        if not result.success:
            return seed, f"refinement kept seed: {result.message}"
        correction = inverse(seed) @ result.transform
        dt = float(np.linalg.norm(correction[:3, 3]))
        dr = float(np.degrees(rotation_angle(correction)))
        if dt > self.config.max_correction_m or dr > self.config.max_correction_deg:
            return seed, f"refinement kept seed: correction {dt:.2f} m / {dr:.1f} deg too large"
        return result.transform, ""


class RefinedRegistrar:
    """Any registrar followed by a :class:`Refiner`; ``seed_transform`` keeps the unrefined answer."""

    def __init__(self, base: PairRegistrar, refiner: Refiner) -> None:
        self.base = base
        self.is_learned = base.is_learned  # the engine's role is the wrapped registrar's
        self.refiner = refiner

    def register(self, src: np.ndarray, ref: np.ndarray, initial_guess: Optional[np.ndarray] = None) -> Registration:
        reg = self.base.register(src, ref, initial_guess=initial_guess)
        if not reg.success:
            return reg
        t0 = time.perf_counter()
        refined, note = self.refiner.refine(src, ref, np.asarray(reg.transform, dtype=np.float64))
        timings = dict(reg.timings)
        timings["refine"] = time.perf_counter() - t0
        message = "; ".join(m for m in (reg.message, note) if m)
        return dataclasses.replace(reg, transform=refined, seed_transform=np.asarray(reg.transform, np.float64),
                                   timings=timings, message=message)



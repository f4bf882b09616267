"""The one place a registrar is built from its config (``registrar:`` of the configuration tree)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from .base import PairRegistrar
from .gicp import GicpConfig, GicpRegistrar
from .refine import RefineConfig, RefinedRegistrar, Refiner

REGISTRAR_KINDS = ("rdmnet", "icp")


@dataclass
class RegistrarConfig:
    kind: str = "rdmnet"  # rdmnet | icp
    checkpoint: str = ""  # RDMNet weights; empty = the shipped default model
    model_config: str = ""  # RDMNet architecture YAML; empty = inferred from the checkpoint
    device: str = "auto"  # auto | cpu | cuda | cuda:N (RDMNet only)
    # The GICP that tracks every scan (make_tracker), and the registrar itself when kind: icp. Its source is
    # downsampled to 1 m (26k points at 0.3 m, 5.8k at 1 m: ~110 -> ~35 ms per HDL-64E scan on the 2-core CPU
    # measured); the engine registers each new keyframe's edge again at full resolution, and only those edges
    # chain, so the drift stays that of full-resolution tracking (README, "Tracking at sensor rate").
    icp: GicpConfig = field(default_factory=lambda: GicpConfig(source_resolution=1.0))
    refine: RefineConfig = field(default_factory=RefineConfig)

    @property
    def refines(self) -> bool:
        """Whether registrations get refined: ``refine.enabled`` and a network registrar."""
        return bool(self.refine.enabled) and self.kind == "rdmnet"

    def limit_threads(self, threads: int) -> None:
        """Every GICP (tracking, refinement) on at most ``threads`` threads (benchmarks pin one per method)."""
        for gicp in (self.icp, self.refine.gicp):
            gicp.num_threads = min(gicp.num_threads, threads)
            gicp.preprocess_threads = threads

    def __post_init__(self) -> None:
        if self.kind not in REGISTRAR_KINDS:
            raise ValueError(f"registrar kind {self.kind!r} unknown; choose one of {REGISTRAR_KINDS}")


def make_registrar(config: Optional[RegistrarConfig] = None) -> PairRegistrar:
    """Registrar of ``config.kind``, wrapped with refinement when ``config.refines``."""
    config = config or RegistrarConfig()
    if config.kind == "icp":
        registrar: PairRegistrar = GicpRegistrar(config.icp)
    else:
        from .rdmnet import Registrar  # torch and the network load only on this path

        registrar = Registrar.from_checkpoint(
            config.checkpoint or None, config=config.model_config or None, device=config.device
        )
    if config.refines:
        registrar = RefinedRegistrar(registrar, Refiner(config.refine))
    return registrar


def make_tracker(config: Optional[RegistrarConfig] = None) -> GicpRegistrar:
    """The engine's per-scan tracker: GICP with ``config.icp`` (for kind icp, the registrar is the tracker)."""
    return GicpRegistrar((config or RegistrarConfig()).icp)

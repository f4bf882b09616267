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
    icp: GicpConfig = field(default_factory=GicpConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)

    @property
    def refines(self) -> bool:
        """Whether registrations get refined: ``refine.enabled`` and a network registrar."""
        return bool(self.refine.enabled) and self.kind == "rdmnet"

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

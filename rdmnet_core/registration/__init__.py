"""Registration: one protocol, one module per method, one factory.

- :mod:`.base`: :class:`PairRegistrar` (``register(src, ref, initial_guess=None) -> Registration``, ``is_learned``)
  and :func:`register_pretransformed`, the one place a guess is applied by moving the source.
- :mod:`.gicp`: small_gicp GICP / point-to-plane / point-to-point ICP (the baseline and the engine's tracker).
- :mod:`.rdmnet`: the learned RDMNet :class:`Registrar` (torch; imported on first use only, so that the ICP path
  never imports torch).
- :mod:`.refine`: GICP refinement of another registrar's answer.
- :mod:`.factory`: :class:`RegistrarConfig` and :func:`make_registrar`.

Results are :class:`rdmnet_core.types.Registration`; a failure carries a :class:`~rdmnet_core.types.FailureReason`.
"""
from ..types import FailureReason, Registration
from .base import PairRegistrar, register_pretransformed
from .factory import REGISTRAR_KINDS, RegistrarConfig, make_registrar, make_tracker
from .gicp import GICP_TYPES, GicpConfig, GicpRegistrar
from .refine import RefineConfig, RefinedRegistrar, Refiner

_RDMNET_NAMES = ("Registrar", "RegistrationInputError", "resolve_device", "compute_confidence", "MAX_COORDINATE")

__all__ = ["PairRegistrar", "register_pretransformed", "RegistrarConfig", "make_registrar", "make_tracker", "REGISTRAR_KINDS",
           "GicpConfig", "GicpRegistrar", "GICP_TYPES", "RefineConfig", "Refiner", "RefinedRegistrar",
           "Registration", "FailureReason", *_RDMNET_NAMES]


def __getattr__(name):
    if name in _RDMNET_NAMES:  # torch loads here, not when the package is imported
        from . import rdmnet

        return getattr(rdmnet, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

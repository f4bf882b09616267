"""Deprecated module name: the registrars live in :mod:`rdmnet_core.registration` (base, gicp, rdmnet, refine,
factory). Kept so that old imports keep working; new code imports from the package."""
from .registration.factory import REGISTRAR_KINDS, RegistrarConfig, make_registrar  # noqa: F401
from .registration.gicp import GICP_TYPES, GicpConfig, GicpRegistrar  # noqa: F401
from .registration.refine import RefineConfig, RefinedRegistrar, Refiner  # noqa: F401

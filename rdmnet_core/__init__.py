"""rdmnet_core: everything of rdmnet_ros that needs no ROS (network, odometry engine, data sources, sinks).

``from rdmnet_core import Registrar`` is resolved lazily so that importing the package does not import torch.
"""
from .types import EstimateStatus, OdometryEstimate, Registration, Scan

__all__ = ["Scan", "Registration", "OdometryEstimate", "EstimateStatus", "Registrar"]
__version__ = "0.1.0"


def __getattr__(name):
    if name == "Registrar":
        from .registration import Registrar

        return Registrar
    raise AttributeError(f"module 'rdmnet_core' has no attribute {name!r}")

"""Peer odometry packages run on the same scans as this product, for the benchmark (``rdmnet compare``).

KISS-ICP (Vizzo et al., RA-L 2023; ``pip install kiss-icp``, the reference ROS 2 LiDAR odometry) is driven through
its Python API (``kiss_icp.kiss_icp.KissICP``), scan by scan, exactly as its own pipeline does: the pose it returns
after ``register_frame`` is the LiDAR pose in the frame of the first scan, which is what our ground truth describes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .types import Scan


class PeerUnavailableError(ImportError):
    """The peer package is not installed (the message says how to install it)."""


@dataclass
class KissIcpConfig:
    """The KISS-ICP settings that matter for a benchmark; everything else keeps KISS-ICP's defaults."""

    max_range: float = 100.0  # m (KISS-ICP default)
    min_range: float = 0.0  # m
    # KITTI scans are already motion-compensated and the simulator's default scans are instantaneous: deskewing
    # them again would add error. Turn it on for scans with per-point time.
    deskew: bool = False
    voxel_size: Optional[float] = None  # m; None = max_range / 100, as KISS-ICP's config loader does
    max_points_per_voxel: int = 20
    max_num_threads: int = 0  # 0 = KISS-ICP's automatic choice (all cores)


def kiss_icp_version() -> Optional[str]:
    try:
        from importlib.metadata import version

        return version("kiss-icp")
    except Exception:  # noqa: BLE001 - not installed
        return None


class KissIcpOdometry:
    """KISS-ICP over a stream of :class:`Scan`: ``process(scan) -> 4x4`` LiDAR pose relative to the first scan."""

    def __init__(self, config: Optional[KissIcpConfig] = None) -> None:
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError as exc:
            raise PeerUnavailableError("KISS-ICP is not installed: pip install kiss-icp (or the [bench] extra)") \
                from exc
        self.config = config or KissIcpConfig()
        c = self.config
        kc = KISSConfig()
        kc.data.max_range, kc.data.min_range, kc.data.deskew = c.max_range, c.min_range, c.deskew
        kc.mapping.voxel_size = float(c.voxel_size if c.voxel_size else c.max_range / 100.0)
        kc.mapping.max_points_per_voxel = c.max_points_per_voxel
        kc.registration.max_num_threads = c.max_num_threads
        self._kiss = KissICP(kc)
        self.processed = 0

    def process(self, scan: Scan) -> np.ndarray:
        points = np.asarray(scan.points, np.float64)
        if self.config.deskew and scan.time is not None and len(scan):
            # KISS-ICP expects per-point stamps normalised to [0, 1] over the sweep.
            t = np.asarray(scan.time, np.float64)
            span = float(t.max() - t.min())
            stamps = (t - t.min()) / span if span > 0 else np.zeros(len(t))
        else:
            stamps = np.zeros(len(points))
        self._kiss.register_frame(points, stamps)
        self.processed += 1
        return np.array(self._kiss.last_pose, dtype=np.float64)


__all__ = ["KissIcpConfig", "KissIcpOdometry", "PeerUnavailableError", "kiss_icp_version"]

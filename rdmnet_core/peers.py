"""Peer odometry packages run on the same scans as this product, for the benchmark (``rdmnet compare``).

KISS-ICP (Vizzo et al., RA-L 2023; ``pip install kiss-icp``, the reference ROS 2 LiDAR odometry) is driven through
its Python API (``kiss_icp.kiss_icp.KissICP``), scan by scan, exactly as its own pipeline does: the pose it returns
after ``register_frame`` is the LiDAR pose in the frame of the first scan, which is what our ground truth describes.

GenZ-ICP (Lee et al., RA-L 2025; ``pip install genz-icp``, point-to-plane / point-to-point ICP weighted by
planarity, built on KISS-ICP) is driven the same way (``genz_icp.genz_icp.GenZICP``), with the settings of its
documented KITTI preset (``genz_icp/config/pretuned/kitti.yaml``) unless another preset or YAML file is named.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .provenance import distribution_version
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
    return distribution_version("kiss-icp")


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
        self.last_stamp_ns: Optional[int] = None  # the instant the last pose belongs to

    def process(self, scan: Scan) -> np.ndarray:
        points = np.asarray(scan.points, np.float64)
        self._kiss.register_frame(points, _sweep_stamps(scan, self.config.deskew))
        self.processed += 1
        # KISS-ICP 1.x deskews every sweep to the instant of its last point (checked against the simulator's exact
        # per-column poses), so with deskewing its pose belongs to that instant, not to the header stamp.
        self.last_stamp_ns = scan.stamp_ns + _sweep_offset_ns(scan, self.config.deskew, 1.0)
        return np.array(self._kiss.last_pose, dtype=np.float64)


def _sweep_stamps(scan: Scan, deskew: bool) -> np.ndarray:
    """Per-point stamps normalised to [0, 1] over the sweep (what KISS-ICP and GenZ-ICP expect); zeros without
    deskewing or without a time field."""
    if deskew and scan.time is not None and len(scan):
        t = np.asarray(scan.time, np.float64)
        span = float(t.max() - t.min())
        return (t - t.min()) / span if span > 0 else np.zeros(len(t))
    return np.zeros(len(scan.points))


def _sweep_offset_ns(scan: Scan, deskew: bool, fraction: float) -> int:
    """Where a peer's deskewed pose lies relative to the header stamp [ns]: ``fraction`` of the way through the
    sweep's time field (0 = first point, 1 = last); 0 when the peer does not deskew this scan."""
    if deskew and scan.time is not None and len(scan):
        t = np.asarray(scan.time, np.float64)
        lo, hi = float(t.min()), float(t.max())
        if hi > lo:
            return int(round((lo + fraction * (hi - lo)) * 1e9))
    return 0


def genz_icp_version() -> Optional[str]:
    return distribution_version("genz-icp")


@dataclass
class GenZIcpConfig:
    """GenZ-ICP settings: a preset of the package (``kitti``, ``outdoor``, ...) or a YAML path; deskew and thread
    count as for KISS-ICP (the scans given here are motion-compensated unless they carry per-point time)."""

    preset: str = "kitti"
    deskew: bool = False


class GenZIcpOdometry:
    """GenZ-ICP over a stream of :class:`Scan`: ``process(scan) -> 4x4`` LiDAR pose relative to the first scan."""

    def __init__(self, config: Optional[GenZIcpConfig] = None) -> None:
        try:
            from genz_icp.config import load_config
            from genz_icp.genz_icp import GenZICP
        except ImportError as exc:
            raise PeerUnavailableError("GenZ-ICP is not installed: pip install genz-icp (or the [bench] extra)") \
                from exc
        from pathlib import Path

        self.config = config or GenZIcpConfig()
        gc = load_config(Path(self.config.preset))  # a package preset name resolves to its pretuned YAML
        gc.data.deskew = self.config.deskew
        self.settings = gc.model_dump()
        self._genz = GenZICP(gc)
        self.processed = 0
        self.last_stamp_ns: Optional[int] = None  # the instant the last pose belongs to

    def process(self, scan: Scan) -> np.ndarray:
        points = np.asarray(scan.points, np.float64)
        stamps = _sweep_stamps(scan, self.config.deskew) if self.config.deskew else None
        self._genz.register_frame(points, stamps)
        self.processed += 1
        # GenZ-ICP keeps the pre-1.0 KISS-ICP convention: its preprocessor deskews to mid-sweep (checked as for
        # KISS-ICP above).
        self.last_stamp_ns = scan.stamp_ns + _sweep_offset_ns(scan, self.config.deskew, 0.5)
        return np.array(self._genz.last_pose, dtype=np.float64)


__all__ = ["GenZIcpConfig", "GenZIcpOdometry", "KissIcpConfig", "KissIcpOdometry", "PeerUnavailableError",
           "genz_icp_version", "kiss_icp_version"]

"""Peer odometry packages run on the same scans as this product, for the benchmark (``rdmnet compare``).

KISS-ICP (Vizzo et al., RA-L 2023; ``pip install kiss-icp``, the reference ROS 2 LiDAR odometry) is driven through
its Python API (``kiss_icp.kiss_icp.KissICP``), scan by scan, exactly as its own pipeline does: the pose it returns
after ``register_frame`` is the LiDAR pose in the frame of the first scan, which is what our ground truth describes.

GenZ-ICP (Lee et al., RA-L 2025; ``pip install genz-icp``, point-to-plane / point-to-point ICP weighted by
planarity, built on KISS-ICP) is driven the same way (``genz_icp.genz_icp.GenZICP``), with the settings of its
documented KITTI preset (``genz_icp/config/pretuned/kitti.yaml``) unless another preset or YAML file is named.

MAD-ICP (Ferrari et al., RA-L 2024; ``mad-icp`` 0.0.10, built from source: docs/benchmarks.md) is driven through
its pybind pipeline with its ``kitti`` dataset configuration and ``default`` parameters unless others are named.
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


def mad_icp_version() -> Optional[str]:
    return distribution_version("mad-icp")


MAD_ICP_INSTALL = ("MAD-ICP is not installed: it builds from source (C++, Eigen 3, OpenMP) and pins dependencies "
                   "that conflict with this package (rosbags==0.9.23); tools/install_mad_icp.sh builds it from PyPI "
                   "(docs/benchmarks.md, 'Installing MAD-ICP')")


@dataclass
class MadIcpConfig:
    """MAD-ICP settings, as its own runner (``mad_icp.apps.mad_icp``) reads them: a dataset configuration (one of
    its presets, ``kitti`` = HDL-64E: range 0.7..120 m, 10 Hz, no deskewing, the KITTI vertical-angle correction;
    or a YAML file of the same keys) and a parameter set (``default``: b_max 0.2 m, b_min 0.1 m, b_ratio 0.02,
    p_th 0.8, rho_ker 0.1; or a YAML file). ``None`` keeps the preset's value."""

    dataset: str = "kitti"
    params: str = "default"
    deskew: Optional[bool] = None
    apply_correction: Optional[bool] = None
    num_threads: int = 0  # 0 = its runner's default (num_cores 4)
    num_keyframes: int = 4  # its runner's default (local map of 4 keyframes)
    realtime: bool = False  # its runner's default: every ICP iteration runs, whatever the time


_MAD_DATASET_KEYS = ("min_range", "max_range", "sensor_hz", "deskew")
_MAD_PARAM_KEYS = ("b_max", "b_min", "b_ratio", "p_th", "rho_ker")
_MAD_VERTICAL_OFFSET_RAD = np.radians(0.205)  # its KITTI reader's correction of the HDL-64E's beam angles


def _mad_settings(name: str, presets: dict, keys: tuple, what: str) -> dict:
    """A MAD-ICP preset by name, or a YAML file with the same keys (as its runner resolves ``--dataset-config`` /
    ``--mad-icp-params``); a clear error naming what is missing."""
    from pathlib import Path

    import yaml

    path = Path(name)
    if path.is_file():
        settings = yaml.safe_load(path.read_text()) or {}
    elif name in presets:
        settings = dict(presets[name])
    else:
        raise ValueError(f"MAD-ICP {what} {name!r}: neither a file nor one of its presets {sorted(map(str, presets))}")
    missing = [k for k in keys if k not in settings]
    if missing:
        raise ValueError(f"MAD-ICP {what} {name!r} lacks {missing}")
    return settings


def _kitti_vertical_correction(points: np.ndarray) -> np.ndarray:
    """MAD-ICP's (and KISS-ICP's) KITTI correction: every point rotated by 0.205 deg about the horizontal axis
    perpendicular to it (``p x z``), i.e. its elevation raised by 0.205 deg. Points on the z axis have no such
    axis and stay as they are (MAD-ICP's own reader would turn them into NaN)."""
    axis = np.stack([points[:, 1], -points[:, 0], np.zeros(len(points))], axis=1)  # p x (0, 0, 1)
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = np.divide(axis, norm, out=np.zeros_like(axis), where=norm > 0)
    # Rodrigues with the axis perpendicular to p (k . p = 0): p cos(a) + (k x p) sin(a)
    a = _MAD_VERTICAL_OFFSET_RAD
    return np.where(norm > 0, points * np.cos(a) + np.cross(axis, points) * np.sin(a), points)


ELEVATION_CORRECTION_MARKER = "elevation_correction.txt"  # written by tools/kitti_elevation_correction.py


def kitti_beam_error_expected(source) -> bool:
    """Whether a recording carries the KITTI HDL-64E beam-angle error that MAD-ICP's ``kitti`` preset corrects: a
    KITTI-layout folder (``velodyne/``) of real scans. A simulated drive (``simulation.yaml``: exact beam angles)
    or a copy already corrected by ``tools/kitti_elevation_correction.py`` (its marker file) has no such error,
    and a bag is not KITTI's; correcting those would tilt every scan by 0.205 deg."""
    from pathlib import Path

    folder = Path(source)
    return ((folder / "velodyne").is_dir() and not (folder / "simulation.yaml").is_file()
            and not (folder / ELEVATION_CORRECTION_MARKER).is_file())


class MadIcpOdometry:
    """MAD-ICP (Ferrari et al., RA-L 2024, "MAD-ICP: It Is All About Matching Data") over a stream of :class:`Scan`:
    ``process(scan) -> 4x4`` LiDAR pose relative to the first scan.

    Driven through its pybind pipeline (``mad_icp.src.pybind.pypeline.Pipeline``) exactly as its runner does:
    the reader's range filter (and, with ``apply_correction``, the KITTI beam-angle correction), then
    ``Pipeline.compute``; ``currentPose()`` is the LiDAR pose in the frame of the first scan (the runner only
    conjugates it into the KITTI camera frame when it writes files; our ground truth is the LiDAR's)."""

    def __init__(self, config: Optional[MadIcpConfig] = None) -> None:
        try:
            from mad_icp.configurations.datasets.dataset_configurations import DatasetConfiguration_lut
            from mad_icp.configurations.mad_params import MADConfiguration_lut
            from mad_icp.src.pybind.pypeline import Pipeline, VectorEigen3d
        except ImportError as exc:
            raise PeerUnavailableError(MAD_ICP_INSTALL) from exc
        self.config = c = config or MadIcpConfig()
        data = _mad_settings(c.dataset, DatasetConfiguration_lut, _MAD_DATASET_KEYS, "dataset configuration")
        params = _mad_settings(c.params, MADConfiguration_lut, _MAD_PARAM_KEYS, "parameter set")
        self.min_range, self.max_range = float(data["min_range"]), float(data["max_range"])
        self.deskew = bool(data["deskew"] if c.deskew is None else c.deskew)
        # Its runner: data_cf.get("apply_correction", False)
        self.apply_correction = bool(data.get("apply_correction", False) if c.apply_correction is None
                                     else c.apply_correction)
        threads = c.num_threads or 4
        self.settings = {"min_range": self.min_range, "max_range": self.max_range,
                         "sensor_hz": float(data["sensor_hz"]), "deskew": self.deskew,
                         "apply_correction": self.apply_correction, "num_threads": threads,
                         "num_keyframes": c.num_keyframes, "realtime": c.realtime,
                         **{k: float(params[k]) for k in _MAD_PARAM_KEYS}}
        s = self.settings
        self._vector = VectorEigen3d
        self._mad = Pipeline(s["sensor_hz"], s["deskew"], s["b_max"], s["rho_ker"], s["p_th"], s["b_min"],
                             s["b_ratio"], int(c.num_keyframes), int(threads), bool(c.realtime))
        self.processed = 0
        self.empty_skipped = 0  # scans with no point inside the range window (not given to MAD-ICP)
        self.last_stamp_ns: Optional[int] = None  # the instant the last pose belongs to

    def process(self, scan: Scan) -> Optional[np.ndarray]:
        """The LiDAR pose after ``scan``; None for a scan with no point in the range window (counted in
        ``empty_skipped``, logged, not given to MAD-ICP)."""
        points = np.asarray(scan.points, np.float64)
        r = np.linalg.norm(points, axis=1)
        keep = (r >= self.min_range) & (r <= self.max_range)
        points = points[keep]
        if len(points) == 0:
            # MAD-ICP would build a tree of nothing and divide by zero leaves: a counted, logged skip instead.
            self.empty_skipped += 1
            import logging

            logging.getLogger("rdmnet.peers").warning("MAD-ICP: scan %d has no point within %.1f..%.1f m; skipped",
                                                      scan.index, self.min_range, self.max_range)
            return None
        if self.apply_correction:
            points = _kitti_vertical_correction(points)
        # Its stamp is only stored (the motion model runs on sensor_hz); give it the header time in seconds.
        self._mad.compute(scan.stamp_ns * 1e-9, self._vector(np.ascontiguousarray(points)))
        # It deskews from its third scan on (it needs two poses for the velocity): the first two are as given.
        deskewed = self.processed >= 2
        self.processed += 1
        self.last_stamp_ns = scan.stamp_ns + (self._deskew_offset_ns(scan, keep) if deskewed else 0)
        return np.array(self._mad.currentPose(), dtype=np.float64)

    def _deskew_offset_ns(self, scan: Scan, keep: np.ndarray) -> int:
        """MAD-ICP deskews by azimuth, not by a time field (``Pipeline::deskew``): it assumes a clockwise sweep
        from azimuth +pi to -pi and leaves the points at -pi where they are, so its pose belongs to the instant
        the sweep passes azimuth -pi. With a time field that instant is the time of the points in its last
        azimuth chunk (1024 chunks); 0 (the header stamp) when it does not deskew or there is no time field."""
        if not self.deskew or scan.time is None:
            return 0
        pts = np.asarray(scan.points, np.float64)[keep]
        t = np.asarray(scan.time, np.float64)[keep]
        az = np.arctan2(pts[:, 1], pts[:, 0])
        last_chunk = az < -np.pi + 2 * np.pi / 1024
        if not last_chunk.any():
            return 0
        return int(round(float(np.median(t[last_chunk])) * 1e9))


__all__ = ["ELEVATION_CORRECTION_MARKER", "GenZIcpConfig", "GenZIcpOdometry", "KissIcpConfig", "KissIcpOdometry",
           "MadIcpConfig", "MadIcpOdometry", "PeerUnavailableError", "genz_icp_version", "kiss_icp_version",
           "kitti_beam_error_expected", "mad_icp_version"]

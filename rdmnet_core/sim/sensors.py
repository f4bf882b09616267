"""Spinning LiDAR models: beam table, azimuth sampling, timing and return model (noise, dropout, intensity).

Conventions: sensor frame x forward, y left, z up (REP-103). Ring 0 is the TOP beam (the order of KITTI's
``.bin`` files and of Ouster drivers). The head spins clockwise seen from above (Velodyne / Ouster), so azimuth
(counter-clockwise from x) decreases with time. The sweep starts and ends behind the vehicle and the scan stamp
is the instant the head faces forward (KITTI triggers its cameras then), so per-point times are in [-T/2, T/2).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from typing import Dict

import numpy as np


@dataclass(frozen=True)
class SensorModel:
    name: str
    elevations_deg: tuple  # one per ring, ring 0 first (top beam), strictly decreasing
    num_columns: int  # azimuth samples per revolution
    max_range: float = 120.0
    min_range: float = 0.9
    rate_hz: float = 10.0
    range_noise_std: float = 0.02  # 1-sigma along the ray [m]
    dropout: float = 0.01  # random loss of a return, independent of the target
    # Return-strength model: a return is detected with probability min(1, s / detect_threshold) where
    # s = reflectivity * |cos(incidence)| * (reference_range / r)^2; weak, grazing, far returns get lost.
    reference_range: float = 70.0
    detect_threshold: float = 0.03
    intensity_noise_std: float = 0.03
    # Beam origins above the sensor origin, per block (HDL-64E lasers sit ~0.15-0.2 m above/below the optical
    # centre; that is why real KITTI elevations smear between rings): (first ring of block, z offset [m]) pairs.
    beam_z_offsets: tuple = ()
    range_bias_std: float = 0.0  # per-beam residual range calibration error [m], fixed per sensor
    # Per-beam elevation calibration error [deg]: the beam really fires this much off its nominal angle, while
    # points are computed with the nominal one (as a driver with an imperfect calibration file does).
    elevation_bias_std_deg: float = 0.0

    def __post_init__(self) -> None:
        el = np.asarray(self.elevations_deg, dtype=np.float64)
        if el.ndim != 1 or len(el) < 1 or np.any(np.diff(el) >= 0):
            raise ValueError(f"{self.name}: elevations_deg must be a non-empty, strictly decreasing sequence")
        if self.num_columns < 8 or self.max_range <= self.min_range or self.rate_hz <= 0:
            raise ValueError(f"{self.name}: invalid num_columns / range limits / rate")

    @property
    def num_beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def num_rays(self) -> int:
        return self.num_beams * self.num_columns

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def azimuth_step(self) -> float:
        return 2.0 * np.pi / self.num_columns

    def elevations(self) -> np.ndarray:
        """(B,) beam elevations in radians, ring order."""
        return np.radians(np.asarray(self.elevations_deg, dtype=np.float64))

    def azimuths(self) -> np.ndarray:
        """(C,) column azimuths in radians in (-pi, pi], in firing order (decreasing, starting behind)."""
        return np.pi - (np.arange(self.num_columns) + 0.5) * self.azimuth_step

    def column_times(self) -> np.ndarray:
        """(C,) firing time of each column relative to the scan stamp (head facing forward) [s]."""
        return (np.arange(self.num_columns) + 0.5) / self.num_columns * self.period - 0.5 * self.period

    def directions(self, actual: bool = False) -> np.ndarray:
        """(B, C, 3) unit ray directions in the sensor frame: nominal, or as really fired (``actual``)."""
        el = (self.elevations() + (self.elevation_biases() if actual else 0.0))[:, None]
        az = self.azimuths()[None, :]
        ce = np.cos(el)
        return np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), np.sin(el)), axis=-1)

    def z_offsets(self) -> np.ndarray:
        """(B,) height of each beam's origin above the sensor origin, along the sensor z axis [m]."""
        z = np.zeros(self.num_beams)
        for first, value in self.beam_z_offsets:
            z[int(first):] = value
        return z

    def range_biases(self) -> np.ndarray:
        """(B,) per-beam range bias, deterministic for the sensor name (a fixed calibration residual)."""
        if self.range_bias_std <= 0:
            return np.zeros(self.num_beams)
        return np.random.default_rng(zlib.crc32(self.name.encode())).normal(0.0, self.range_bias_std, self.num_beams)

    def elevation_biases(self) -> np.ndarray:
        """(B,) per-beam elevation error [rad], deterministic for the sensor name."""
        if self.elevation_bias_std_deg <= 0:
            return np.zeros(self.num_beams)
        rng = np.random.default_rng(zlib.crc32(self.name.encode()) + 1)
        return np.radians(rng.normal(0.0, self.elevation_bias_std_deg, self.num_beams))

    def reduced(self, beam_step: int = 1, column_step: int = 1) -> "SensorModel":
        """Same sensor with every ``beam_step``-th ring and every ``column_step``-th column (fast tests)."""
        el = tuple(self.elevations_deg[::beam_step])
        z = self.z_offsets()[::beam_step]
        blocks = tuple((i, float(v)) for i, v in enumerate(z) if i == 0 or v != z[i - 1])
        return replace(self, name=f"{self.name}/{beam_step}x{column_step}", elevations_deg=el,
                       num_columns=self.num_columns // column_step, beam_z_offsets=blocks, range_bias_std=0.0,
                       elevation_bias_std_deg=0.0)


def _hdl64_elevations() -> tuple:
    # Two laser blocks: the upper one (+2.0 .. -8.33 deg) about 1/3 deg apart, the lower one (-8.83 .. -24.8 deg)
    # about 1/2 deg apart (Velodyne HDL-64E S2 datasheet: 26.9 deg vertical field of view).
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.8, 32)
    return tuple(float(v) for v in np.concatenate([upper, lower]))


SENSORS: Dict[str, SensorModel] = {
    # ~0.17 deg azimuth at 10 Hz -> 2083 columns, ~130k rays per sweep; KITTI scans hold ~120-130k points.
    # Noise: datasheet < 2 cm; 2.5 cm, 1.5 cm per-beam range bias and 0.04 deg
    # per-beam elevation error reproduce the GT point-to-plane residuals of KITTI 09.
    "hdl64": SensorModel("hdl64", _hdl64_elevations(), num_columns=2083, max_range=120.0, min_range=0.9,
                         range_noise_std=0.025, beam_z_offsets=((0, 0.20), (32, 0.15)), range_bias_std=0.015,
                         elevation_bias_std_deg=0.04),
    # Velodyne VLP-16: +-15 deg in 2 deg steps, 0.2 deg at 10 Hz, 100 m, +-3 cm.
    "vlp16": SensorModel("vlp16", tuple(float(v) for v in np.linspace(15.0, -15.0, 16)), num_columns=1800,
                         max_range=100.0, min_range=0.5, range_noise_std=0.03, reference_range=55.0),
    # Ouster OS1-64-like: 64 beams uniformly over 33.2 deg (+-16.6), 1024 columns at 10 Hz, 120 m.
    "os1-64": SensorModel("os1-64", tuple(float(v) for v in np.linspace(16.6, -16.6, 64)), num_columns=1024,
                          max_range=120.0, min_range=0.5, range_noise_std=0.015),
}


def get_sensor(name: str) -> SensorModel:
    try:
        return SENSORS[name]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; known: {sorted(SENSORS)}") from None

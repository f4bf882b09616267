"""Sweeps of a sensor model along a trajectory through a procedural scene, with exact ground truth.

Return model per ray: detected with probability min(1, s / threshold) * (1 - dropout), with return strength
s = reflectivity * |cos(incidence)| * (reference_range / r)^2, so dark, grazing and far surfaces thin out the
way they do on a real sensor; range noise is Gaussian along the ray; intensity follows reflectivity and
incidence. With motion distortion each column fires from the pose at its own time (interpolated along the
trajectory) and points are expressed in the sensor frame of that instant, as a driver publishes them; the
per-point ``time`` is relative to the scan stamp (head facing forward).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from ..types import Scan
from .raycast import Hits, RayCaster
from .scene import Scene, SceneConfig, generate_scene
from .sensors import SensorModel
from .trajectory import Trajectory


@dataclass
class SimScan:
    scan: Scan
    pose: np.ndarray  # (4, 4) T_world_lidar at the scan stamp (the ground truth)
    label: np.ndarray  # (N,) int16 object class per point (primitives.CLASS_NAMES)
    num_rays: int = 0
    num_pairs: int = 0


class Simulator:
    def __init__(self, trajectory: Trajectory, sensor: SensorModel, seed: int = 0,
                 scene: Optional[Scene] = None, scene_config: SceneConfig = SceneConfig(),
                 motion_distortion: bool = False, frame_id: str = "lidar", stamp0_ns: int = 1_600_000_000 * 10**9,
                 scene_span: Optional[tuple] = None) -> None:
        """``scene_span`` = (first, last) trajectory samples the scene must cover (default: all)."""
        self.trajectory, self.sensor, self.seed = trajectory, sensor, int(seed)
        self.motion_distortion, self.frame_id, self.stamp0_ns = motion_distortion, frame_id, int(stamp0_ns)
        if scene is None:
            a, b = scene_span if scene_span is not None else (0, len(trajectory) - 1)
            scene = generate_scene(trajectory.poses[a:b + 1, :3, 3], self.seed, scene_config,
                                   s_offset=float(trajectory.arc_length()[a]))
        self.scene = scene
        self.caster = RayCaster(scene, sensor)

    def sweep_poses(self, time_s: float) -> np.ndarray:
        """(C, 4, 4) pose of the head when each column fires."""
        if self.motion_distortion:
            return self.trajectory.interpolate(time_s + self.sensor.column_times())
        return np.repeat(self.trajectory.interpolate([time_s]), self.sensor.num_columns, axis=0)

    def scan_at(self, time_s: float, index: int = -1, brute_force: bool = False) -> SimScan:
        sensor = self.sensor
        # Noise keyed by the seed and the scan time: a scan is the same whichever run or order produces it.
        rng = np.random.default_rng([self.seed & 0xFFFFFFFF, int(round(time_s * 1e6)) % 2**63, 7])
        poses = self.sweep_poses(time_s)
        caster = self.caster
        if self.scene.movers is not None and len(self.scene.movers.s0):
            caster = RayCaster(self.scene.at_time(time_s), sensor)  # traffic moves between sweeps
        hits = caster.cast(poses[:, :3, 3], poses[:, :3, :3], rng, brute_force=brute_force)
        return self._returns(hits, poses, time_s, index, rng)

    def _returns(self, hits: Hits, poses: np.ndarray, time_s: float, index: int, rng) -> SimScan:
        sensor = self.sensor
        B, C = sensor.num_beams, sensor.num_columns
        local = sensor.directions().reshape(-1, 3)
        world_dirs = hits.dirs
        t = hits.t
        valid = np.isfinite(t) & (t >= sensor.min_range) & (t <= sensor.max_range)
        cos_inc = np.abs((hits.normal * world_dirs).sum(1))
        with np.errstate(divide="ignore", invalid="ignore"):
            strength = hits.reflectivity * np.maximum(cos_inc, 0.02) * (sensor.reference_range / t) ** 2
        p_detect = np.clip(strength / sensor.detect_threshold, 0.0, 1.0) * (1.0 - sensor.dropout)
        valid &= rng.random(B * C) < np.nan_to_num(p_detect)
        ray = np.flatnonzero(valid)  # ring-major, firing order within a ring (like KITTI .bin files)
        ring = ray // C
        # Noise drawn for every ray (not only returns), so one more or one less return elsewhere in the sweep
        # leaves the other points untouched.
        noise = rng.normal(0.0, 1.0, (2, B * C))
        r = t[ray] + sensor.range_biases()[ring] + sensor.range_noise_std * noise[0, ray]
        points = r[:, None] * local[ray]
        points[:, 2] += sensor.z_offsets()[ring]
        points = points.astype(np.float32)
        # Scaled so that asphalt, facades and vegetation land where KITTI HDL-64E reflectances do (median ~0.3).
        inten = 1.35 * hits.reflectivity[ray] * (0.7 + 0.3 * cos_inc[ray]) + sensor.intensity_noise_std * noise[1, ray]
        ring = ring.astype(np.uint16)
        col = ray % C
        times = sensor.column_times()[col] if self.motion_distortion else None
        scan = Scan(stamp_ns=self.stamp0_ns + int(round(time_s * 1e9)), points=points,
                    intensity=np.clip(inten, 0.0, 1.0).astype(np.float32), time=times, ring=ring,
                    frame_id=self.frame_id, index=index,
                    # instantaneous sweeps must not be deskewed again from the azimuth
                    motion_compensated=not self.motion_distortion)
        pose = self.trajectory.interpolate([time_s])[0]
        return SimScan(scan, pose, hits.label[ray], num_rays=B * C, num_pairs=hits.num_pairs)

    def run(self, indices: np.ndarray) -> Iterator[SimScan]:
        """Scans at trajectory samples ``indices``, numbered (``Scan.index``) 0, 1, ... in output order."""
        for k, i in enumerate(indices):
            yield self.scan_at(float(self.trajectory.times[i]), index=k)

"""Soak benchmark: hours-long odometry in bounded memory (a benchmark, not a test).

``python -m rdmnet_core.soak --scans 5000`` drives the real data path (pipeline -> engine -> sinks) with the cheap
small_gicp registrar over small synthetic scans of a static scene and samples the process RSS every ``--every``
scans. The figure of merit is the RSS growth after warm-up (MiB per 1000 scans); a leak of one cloud per scan would
show as megabytes per 1000 scans.

The synthetic drive: a vehicle circling a ring road (radius ``--radius``) lined with random box-shaped buildings
and poles over a ground plane; each scan is a random subset of the scene points within sensor range, expressed in
the sensor frame, with centimetre noise. Exact ground truth is known (``ring_pose``).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator, List, Optional

import numpy as np

from .geometry import inverse, make_transform
from .resources import rss_mib
from .types import Scan


class RingScene:
    """Static scene around a circular road; sensor height 1.7 m (KITTI's HDL-64E mount)."""

    def __init__(self, radius: float = 80.0, seed: int = 0, num_boxes: int = 120, density: float = 4.0) -> None:
        rng = np.random.default_rng(seed)
        self.radius = radius
        parts = []
        # Ground: an annulus around the road.
        n_ground = int(2 * np.pi * radius * 60 * density)
        ang = rng.uniform(0, 2 * np.pi, n_ground)
        rad = radius + rng.uniform(-30, 30, n_ground)
        parts.append(np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(n_ground, -1.7)], 1))
        # Boxes (buildings) beside the road, random size and yaw; points on their vertical faces.
        for _ in range(num_boxes):
            a = rng.uniform(0, 2 * np.pi)
            r = radius + rng.choice([-1, 1]) * rng.uniform(8, 25)
            c = np.array([r * np.cos(a), r * np.sin(a)])
            w, d, h = rng.uniform(3, 12), rng.uniform(3, 12), rng.uniform(3, 10)
            yaw = rng.uniform(0, np.pi)
            n = int(2 * (w + d) * h * density)
            s = rng.uniform(0, 2 * (w + d), n)
            local = np.where(s[:, None] < w, np.stack([s - w / 2, np.full(n, -d / 2)], 1),
                             np.where(s[:, None] < w + d, np.stack([np.full(n, w / 2), s - w - d / 2], 1),
                                      np.where(s[:, None] < 2 * w + d,
                                               np.stack([s - w - d - w / 2, np.full(n, d / 2)], 1),
                                               np.stack([np.full(n, -w / 2), s - 2 * w - d - d / 2], 1))))
            R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            xy = local @ R.T + c
            parts.append(np.column_stack([xy, rng.uniform(-1.7, -1.7 + h, n)]))
        self.points = np.concatenate(parts).astype(np.float64)
        from scipy.spatial import cKDTree

        self._tree = cKDTree(self.points[:, :2])

    def pose(self, s: float) -> np.ndarray:
        """T_world_sensor after driving arc length ``s`` (counter-clockwise, x forward, z up)."""
        a = s / self.radius
        yaw = a + np.pi / 2
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        return make_transform(R, [self.radius * np.cos(a), self.radius * np.sin(a), 0.0])

    def scan(self, pose: np.ndarray, rng: np.random.Generator, num_points: int, max_range: float,
             noise: float = 0.02) -> np.ndarray:
        idx = np.asarray(self._tree.query_ball_point(pose[:2, 3], max_range), dtype=np.int64)
        if len(idx) > num_points:
            idx = rng.choice(idx, num_points, replace=False)
        local = (self.points[idx] - pose[:3, 3]) @ pose[:3, :3]
        return (local + rng.normal(0, noise, local.shape)).astype(np.float32)


def synthetic_scans(num_scans: int, *, speed: float = 10.0, rate_hz: float = 10.0, points_per_scan: int = 3000,
                    max_range: float = 40.0, seed: int = 0, scene: Optional[RingScene] = None) -> Iterator[Scan]:
    """Scans of a drive around :class:`RingScene` at constant ``speed``; stamps from t = 1 s."""
    scene = scene or RingScene(seed=seed)
    for i in range(num_scans):
        rng = np.random.default_rng([seed, i])
        pts = scene.scan(scene.pose(speed * i / rate_hz), rng, points_per_scan, max_range)
        # Each scan is sampled at one pose (an instantaneous sweep): nothing to deskew.
        yield Scan(stamp_ns=int(1e9 + i * 1e9 / rate_hz), points=pts, frame_id="lidar", index=i,
                   motion_compensated=True)


def ring_ground_truth(num_scans: int, *, speed: float = 10.0, rate_hz: float = 10.0,
                      scene: Optional[RingScene] = None) -> np.ndarray:
    """(N, 4, 4) true poses relative to the first scan."""
    scene = scene or RingScene()
    poses = np.stack([scene.pose(speed * i / rate_hz) for i in range(num_scans)])
    return inverse(poses[0])[None] @ poses


class _ListSource:
    """Minimal ScanSource over a generator (the pipeline needs only iteration and bookkeeping attributes)."""

    def __init__(self, scans, num_scans: int) -> None:
        self._scans = scans
        self.num_scans = num_scans
        self.skipped: List = []
        self.errors: List[str] = []
        self.name = "synthetic ring drive"
        self.ground_truth = None

    def __iter__(self):
        return iter(self._scans)


class _RssProbe:
    """Sink that samples RSS every ``every`` estimates (keeps one float per sample: negligible)."""

    def __init__(self, every: int) -> None:
        self.every = every
        self.count = 0
        self.samples: List[List[float]] = []
        self.t0 = time.perf_counter()
        self.last = None

    def write(self, estimate) -> None:
        self.count += 1
        self.last = estimate
        if self.count % self.every == 0:
            self.samples.append([self.count, round(rss_mib(), 2), round(time.perf_counter() - self.t0, 2)])

    def close(self) -> None:
        pass


def soak(num_scans: int = 5000, every: int = 250, output: Optional[Path] = None, with_files: bool = True,
         progress: bool = True) -> dict:
    from .odometry import OdometryConfig, OdometryEngine
    from .pipeline import run
    from .registration import GicpConfig, GicpRegistrar

    scene = RingScene()
    engine = OdometryEngine(OdometryConfig(voxel_size=0.3, min_points=50),
                            GicpRegistrar(GicpConfig(downsampling_resolution=0.5)))
    probe = _RssProbe(every)
    sinks = [probe]
    tmp = None
    if with_files:  # the replay's file sinks too, so their buffers are part of the measurement
        from .sinks.pose_files import KittiPoseSink, TumPoseSink

        tmp = tempfile.TemporaryDirectory()
        from .sinks.registration_log import RegistrationLogSink
        from .sinks.bag_writer import BagOdometrySink

        d = Path(tmp.name)
        sinks += [KittiPoseSink(d / "poses_kitti.txt"), TumPoseSink(d / "poses_tum.txt"),
                  BagOdometrySink(d / "odometry"), RegistrationLogSink(d / "registrations.csv")]
    speed, rate_hz = 10.0, 10.0  # 36 km/h, a 10 Hz LiDAR: 1 m per scan, a keyframe every ~10 scans
    source = _ListSource(synthetic_scans(num_scans, speed=speed, rate_hz=rate_hz, scene=scene), num_scans)
    summary = run(source, engine, sinks, progress=progress)
    samples = np.array(probe.samples)
    warm = samples[samples[:, 0] >= min(1000, samples[-1, 0] / 2)]
    slope = float(np.polyfit(warm[:, 0], warm[:, 1], 1)[0] * 1000) if len(warm) >= 2 else float("nan")
    from .evaluation import pose_error

    distance = speed * (num_scans - 1) / rate_hz
    true_end = inverse(scene.pose(0.0)) @ scene.pose(distance)
    end_rre, end_rte = pose_error(probe.last.pose, true_end)
    result = {
        "scans": num_scans,
        "distance_m": distance,
        "end_pose_error_m": round(end_rte, 3),
        "end_pose_error_deg": round(end_rre, 3),
        "registered": summary.registered,
        "degraded": summary.degraded,
        "keyframes": engine.stats["keyframes"],
        "rss_mib_first": float(samples[0, 1]),
        "rss_mib_last": float(samples[-1, 1]),
        "rss_mib_max_after_warmup": float(warm[:, 1].max()),
        "rss_mib_min_after_warmup": float(warm[:, 1].min()),
        "rss_growth_mib_per_1000_scans_after_warmup": round(slope, 4),
        "seconds": float(samples[-1, 2]),
        "samples": probe.samples,
    }
    if tmp is not None:
        tmp.cleanup()
    if output:
        Path(output).write_text(json.dumps(result, indent=1))
    return result


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rdmnet_core.soak", description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=5000, help="number of synthetic scans (default 5000)")
    p.add_argument("--every", type=int, default=250, help="sample RSS every N scans")
    p.add_argument("--output", type=Path, help="write the samples and summary as JSON")
    p.add_argument("--no-files", action="store_true", help="leave the pose-file sink out")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    res = soak(args.scans, args.every, args.output, not args.no_files, not args.no_progress)
    short = {k: v for k, v in res.items() if k != "samples"}
    print(json.dumps(short, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

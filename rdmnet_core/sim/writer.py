"""Outputs of a simulated sequence: a KITTI odometry folder and a rosbag2 (mcap) of PointCloud2 + ground truth.

KITTI layout (what every KITTI reader expects):
- ``velodyne/%06d.bin``: float32 x, y, z, intensity in the LiDAR frame;
- ``poses.txt``: cam0 poses P_i = Tr * T_lidar_i * inv(Tr), 3x4 row-major, relative to the first scan, so that
  the standard conversion inv(Tr) * P_i * Tr gives back the exact LiDAR poses;
- ``calib.txt``: ``Tr:`` (velodyne -> cam0, KITTI sequences 04-21); ``times.txt``: seconds from the first scan.
Also ``poses_lidar.txt`` (the LiDAR poses directly, same layout) and ``simulation.yaml`` (how it was made).
Bag topics: ``/points`` (sensor_msgs/PointCloud2 with intensity, ring and, with motion distortion, per-point time)
and ``/ground_truth`` (nav_msgs/Odometry, T_world_lidar with world = first scan frame).
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import yaml

from ..geometry import inverse
from .simulator import SimScan
from .trajectory import KITTI_TR, lidar_to_cam


def _rows(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.12e}" for v in P[:3, :4].reshape(-1)) + "\n" for P in poses)


class SequenceWriter:
    """Streams scans to ``out_dir`` (KITTI layout) and optionally to ``out_dir/bag`` (rosbag2 mcap)."""

    def __init__(self, out_dir, *, bag: bool = True, storage: str = "mcap", points_topic: str = "/points",
                 gt_topic: str = "/ground_truth", world_frame: str = "world", overwrite: bool = False,
                 metadata: Optional[Dict] = None) -> None:
        self.root = Path(out_dir)
        velodyne = self.root / "velodyne"
        if velodyne.exists() and any(velodyne.iterdir()) and not overwrite:
            raise FileExistsError(f"{velodyne} is not empty; choose a new --output or pass --overwrite")
        velodyne.mkdir(parents=True, exist_ok=True)
        for old in velodyne.glob("*.bin") if overwrite else ():
            old.unlink()
        self.velodyne = velodyne
        self.points_topic, self.gt_topic, self.world_frame = points_topic, gt_topic, world_frame
        self.metadata = dict(metadata or {})
        self._poses: List[np.ndarray] = []
        self._stamps: List[int] = []
        self._bag = None
        self.bag_path: Optional[Path] = None
        if bag:
            from ..sinks.bag_writer import OdometryBagWriter

            bag_dir = self.root / "bag"
            if bag_dir.exists():
                if not overwrite:
                    raise FileExistsError(f"{bag_dir} exists; choose a new --output or pass --overwrite")
                import shutil

                shutil.rmtree(bag_dir)
            self._bag = OdometryBagWriter(bag_dir, storage=storage).open()
            self.bag_path = bag_dir

    def write(self, sim: SimScan) -> None:
        scan = sim.scan
        k = len(self._poses)
        data = np.column_stack([scan.points, scan.intensity if scan.intensity is not None
                                else np.zeros(len(scan), np.float32)]).astype("<f4")
        data.tofile(self.velodyne / f"{k:06d}.bin")
        self._poses.append(np.asarray(sim.pose, dtype=np.float64))
        self._stamps.append(int(scan.stamp_ns))
        if self._bag is not None:
            self._bag.write_pointcloud(self.points_topic, scan)
            self._bag.write_ground_truth(self.gt_topic, scan.stamp_ns, self._relative()[-1], self.world_frame,
                                         scan.frame_id)

    def _relative(self) -> np.ndarray:
        P = np.asarray(self._poses)
        return inverse(P[0])[None] @ P

    def close(self) -> None:
        if self._bag is not None:
            self._bag.close()
            self._bag = None
        if not self._poses:
            return
        lidar = self._relative()
        (self.root / "poses.txt").write_text(_rows(lidar_to_cam(lidar, KITTI_TR)))
        (self.root / "poses_lidar.txt").write_text(_rows(lidar))
        (self.root / "calib.txt").write_text("Tr: " + " ".join(f"{v:.12e}" for v in KITTI_TR[:3, :4].reshape(-1))
                                             + "\n")
        t = (np.asarray(self._stamps, dtype=np.int64) - self._stamps[0]) * 1e-9
        (self.root / "times.txt").write_text("".join(f"{v:.6e}\n" for v in t))
        meta = dict(self.metadata, num_scans=len(self._poses), first_stamp_ns=int(self._stamps[0]))
        with open(self.root / "simulation.yaml", "w", encoding="utf-8") as fh:
            yaml.safe_dump(meta, fh, sort_keys=False)

    def __enter__(self) -> "SequenceWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""KITTI odometry folders: ``velodyne/*.bin`` (float32 x, y, z, reflectance) plus optional calibration and poses.

Ground truth in KITTI is the pose of the left camera (cam0) in the cam0 frame of frame 0. The LiDAR pose follows
by conjugation with ``Tr`` (velodyne -> cam0, from ``calib.txt``): T_lidar_i = inv(Tr) P_i Tr, so the relative
pose i -> j (mapping points of scan j into scan i) is inv(Tr) inv(P_i) P_j Tr.

Rows of ``poses.txt`` / ``times.txt`` are matched to scans by frame number when the file names are numbers and the
files cover the whole sequence (e.g. the official ``09.txt`` next to a few extracted frames), otherwise by order.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Dict, Iterator, List, Optional

import numpy as np

from ..geometry import inverse
from ..sinks.pose_files import parse_kitti_pose_table
from ..types import Scan
from .base import GroundTruth, ScanSource, SkippedScan, SourceError

LOG = logging.getLogger(__name__)

KITTI_PERIOD_NS = 100_000_000  # 10 Hz HDL-64E, used when no times.txt exists


def read_kitti_calib(path) -> Dict[str, np.ndarray]:
    """``key: v1 v2 ...`` lines of a KITTI calib file; 12-value entries become 4x4 transforms."""
    out: Dict[str, np.ndarray] = {}
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise ValueError(f"{path}:{lineno}: expected 'key: values', got {line[:60]!r}")
        key, values = line.split(":", 1)
        vals = np.array(values.split(), dtype=np.float64)
        if vals.size == 12:
            T = np.eye(4)
            T[:3, :4] = vals.reshape(3, 4)
            out[key.strip()] = T
        else:
            out[key.strip()] = vals
    return out


def read_velodyne_bin(path) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance; ValueError when the size is not a whole number of points."""
    size = Path(path).stat().st_size
    if size % 16:
        raise ValueError(f"{path}: {size} bytes is not a whole number of 16-byte points")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


class KittiSource(ScanSource):
    """Scans of a KITTI odometry folder, with LiDAR-frame ground truth when poses and calibration exist.

    ``poses_path`` / ``calib_path`` / ``times_path`` override the files in the folder (defaults ``poses.txt``,
    ``calib.txt``, ``times.txt``). Stamps come from times.txt (or a 13-column poses file's time column), else
    frame number x 100 ms.
    """

    def __init__(self, path, *, poses_path=None, calib_path=None, times_path=None) -> None:
        self.root = Path(path)
        super().__init__(self.root.name)
        velodyne = self.root / "velodyne"
        if not velodyne.is_dir():
            raise SourceError(f"{self.root}: not a KITTI odometry folder (no velodyne/ directory)")
        self.files: List[Path] = sorted(velodyne.glob("*.bin"))
        if not self.files:
            raise SourceError(f"{velodyne}: no .bin scans")
        self.num_scans = len(self.files)
        stems = [f.stem for f in self.files]
        self.frame_ids: Optional[List[int]] = [int(s) for s in stems] if all(s.isdigit() for s in stems) else None

        poses_path = Path(poses_path) if poses_path else self.root / "poses.txt"
        calib_path = Path(calib_path) if calib_path else self.root / "calib.txt"
        times_path = Path(times_path) if times_path else self.root / "times.txt"

        pose_times, cam_poses = (None, None)
        if poses_path.exists():
            pose_times, cam_poses = parse_kitti_pose_table(poses_path)
            cam_poses = self._rows_for_frames(cam_poses, poses_path)
            pose_times = self._rows_for_frames(pose_times, poses_path) if pose_times is not None else None

        if times_path.exists():
            seconds = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
            self.stamps_ns = self._seconds_to_ns(self._rows_for_frames(seconds, times_path))
        elif pose_times is not None:
            self.stamps_ns = self._seconds_to_ns(pose_times)
        else:
            frames = np.asarray(self.frame_ids if self.frame_ids is not None else range(len(self.files)), np.int64)
            self.stamps_ns = frames * KITTI_PERIOD_NS
            self.warnings.append(f"{self.root}: no times.txt; synthetic 10 Hz stamps")

        # KITTI odometry scans are distributed motion-compensated (measured here on the real seq 00 scans:
        # deskewing them again from the azimuth makes drift slightly worse). A folder written by `rdmnet simulate`
        # says in simulation.yaml whether its scans carry motion distortion.
        self.motion_compensated = True
        sim_yaml = self.root / "simulation.yaml"
        if sim_yaml.is_file():
            import yaml

            try:
                self.motion_compensated = not bool((yaml.safe_load(sim_yaml.read_text()) or {}).get(
                    "motion_distortion", False))
            except (OSError, yaml.YAMLError) as exc:
                self.warnings.append(f"{sim_yaml}: unreadable ({exc}); scans taken as motion-compensated")
        self.Tr = None
        if calib_path.exists():
            calib = read_kitti_calib(calib_path)
            if "Tr" not in calib or np.shape(calib["Tr"]) != (4, 4):
                raise SourceError(f"{calib_path}: no 12-value 'Tr:' entry (velodyne -> cam0)")
            self.Tr = calib["Tr"]
        if cam_poses is not None:
            if self.Tr is None:
                # Without Tr the poses stay in the camera frame: wrong for every LiDAR metric, so none is given.
                self.warnings.append(f"{poses_path} present but no calib.txt: ground truth unavailable "
                                     "(KITTI poses are in the cam0 frame; pass calib_path)")
                LOG.warning(self.warnings[-1])
            else:
                lidar = inverse(self.Tr)[None] @ cam_poses @ self.Tr[None]
                self.ground_truth = GroundTruth.from_absolute(self.stamps_ns, lidar, "lidar")

    def _rows_for_frames(self, rows: np.ndarray, path: Path) -> np.ndarray:
        n = len(self.files)
        if len(rows) == n:
            return rows
        if self.frame_ids is not None and len(rows) > max(self.frame_ids):
            return rows[np.asarray(self.frame_ids)]
        raise SourceError(f"{path}: {len(rows)} rows cannot be matched to {n} scans "
                          f"(frames {self.files[0].stem}..{self.files[-1].stem})")

    @staticmethod
    def _seconds_to_ns(seconds: np.ndarray) -> np.ndarray:
        return np.round(np.asarray(seconds, dtype=np.float64) * 1e9).astype(np.int64)

    def _iter_scans(self) -> Iterator[Scan]:
        for index, path in enumerate(self.files):
            stamp = int(self.stamps_ns[index])
            try:
                data = read_velodyne_bin(path)
            except (OSError, ValueError) as exc:
                self.skipped.append(SkippedScan(index, stamp, f"unreadable scan file: {exc}"))
                LOG.warning("%s: skipping %s: %s", self.name, path.name, exc)
                continue
            finite = np.isfinite(data).all(axis=1)
            data = data[finite]
            yield Scan(stamp_ns=stamp, points=data[:, :3], intensity=np.ascontiguousarray(data[:, 3]),
                       frame_id="velodyne", index=index, motion_compensated=self.motion_compensated)


def is_kitti_folder(path) -> bool:
    return (Path(path) / "velodyne").is_dir()


__all__ = ["KittiSource", "read_kitti_calib", "read_velodyne_bin", "is_kitti_folder", "KITTI_PERIOD_NS"]

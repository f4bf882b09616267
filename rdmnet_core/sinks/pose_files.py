"""Trajectory files in the two formats trajectory tools (evo, the KITTI devkit) read.

KITTI: one pose per line, the top 3x4 of T_world_i row-major, 12 space-separated floats, no stamps.
TUM:   ``t x y z qx qy qz qw`` per line, t in seconds; ``#`` lines are comments. Stamps are written from integer
       nanoseconds as ``<sec>.<9 digits>`` so no precision is lost on absolute ROS times (a float64 second count
       only keeps ~0.2 us at 2024 epoch values).
The streaming sinks flush every line, so an interrupted run keeps every pose written so far.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..geometry import from_quaternion_xyzw, quaternion_xyzw
from ..types import OdometryEstimate


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("poses contain non-finite values")
    return poses


def format_kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(T, dtype=np.float64)[:3, :4].reshape(12))


def format_stamp(stamp_ns: int) -> str:
    """Integer nanoseconds as exact decimal seconds, e.g. 1673400471837873222 -> '1673400471.837873222'."""
    stamp_ns = int(stamp_ns)
    sign = "-" if stamp_ns < 0 else ""
    sec, nsec = divmod(abs(stamp_ns), 1_000_000_000)
    return f"{sign}{sec}.{nsec:09d}"


def parse_stamp(text: str) -> int:
    """Decimal seconds (any number of digits, optional exponent) to integer nanoseconds, exact for plain decimals."""
    text = text.strip()
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    sign = -1 if text.startswith("-") else 1
    text = text.lstrip("+-")
    whole, _, frac = text.partition(".")
    frac = (frac + "000000000")[:9] if len(frac) <= 9 else frac
    ns = int(whole or "0") * 1_000_000_000 + int(frac[:9])
    if len(frac) > 9 and int(frac[9]) >= 5:  # round beyond-ns digits half up
        ns += 1
    return sign * ns


def format_tum_line(stamp_ns: int, T: np.ndarray) -> str:
    t = np.asarray(T, dtype=np.float64)[:3, 3]
    q = quaternion_xyzw(np.asarray(T, dtype=np.float64)[:3, :3])
    return f"{format_stamp(stamp_ns)} " + " ".join(f"{v:.9f}" for v in t) + " " + " ".join(f"{v:.9f}" for v in q)


def write_kitti_poses(path, poses: np.ndarray) -> Path:
    """KITTI pose file of (N, 4, 4) or (N, 3, 4) poses."""
    poses = _check_poses(poses)
    path = Path(path)
    path.write_text("".join(format_kitti_line(T) + "\n" for T in poses))
    return path


def write_tum_poses(path, stamps_ns: np.ndarray, poses: np.ndarray) -> Path:
    """TUM pose file; stamps are integer nanoseconds."""
    poses = _check_poses(poses)
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if len(stamps_ns) != len(poses):
        raise ValueError(f"{len(stamps_ns)} stamps for {len(poses)} poses")
    path = Path(path)
    path.write_text("".join(format_tum_line(int(s), T) + "\n" for s, T in zip(stamps_ns, poses)))
    return path


def parse_kitti_pose_table(path) -> Tuple[Optional[np.ndarray], np.ndarray]:
    """(times in seconds or None, (N, 4, 4) poses) of a KITTI pose file with 12 columns, or 13 with a leading
    time column (the layout of some published ground-truth files)."""
    path = Path(path)
    rows = [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    if not rows:
        return None, np.zeros((0, 4, 4))
    widths = {len(r) for r in rows}
    if len(widths) != 1 or widths.pop() not in (12, 13):
        bad = next(i for i, r in enumerate(rows) if len(r) not in (12, 13) or len(r) != len(rows[0]))
        raise ValueError(f"{path}: line {bad + 1} has {len(rows[bad])} values; expected 12 (3x4 row-major) or "
                         "13 (time + 3x4) on every line")
    table = np.array(rows, dtype=np.float64)
    times = table[:, 0].copy() if table.shape[1] == 13 else None
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :4] = table[:, -12:].reshape(-1, 3, 4)
    return times, poses


def read_kitti_poses(path) -> np.ndarray:
    """(N, 4, 4) poses of a KITTI pose file (12 columns, or 13 with a leading time column)."""
    return parse_kitti_pose_table(path)[1]


def read_tum_poses(path) -> Tuple[np.ndarray, np.ndarray]:
    """(stamps_ns int64 (N,), poses (N, 4, 4)) of a TUM file; quaternions are normalised."""
    path = Path(path)
    stamps = []
    values = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values 't x y z qx qy qz qw', got {len(parts)}")
        stamps.append(parse_stamp(parts[0]))
        values.append([float(v) for v in parts[1:]])
    if not values:
        return np.zeros(0, np.int64), np.zeros((0, 4, 4))
    arr = np.array(values)
    q = arr[:, 3:7]
    norms = np.linalg.norm(q, axis=1)
    if (norms < 1e-9).any():
        raise ValueError(f"{path}: zero quaternion on data line {int(np.argmax(norms < 1e-9)) + 1}")
    poses = np.stack([from_quaternion_xyzw(qi / n, ti) for qi, n, ti in zip(q, norms, arr[:, :3])])
    return np.asarray(stamps, dtype=np.int64), poses


class _LineSink:
    def __init__(self, path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", encoding="utf-8")
        self.count = 0

    def _line(self, text: str) -> None:
        self._fh.write(text + "\n")
        self._fh.flush()
        self.count += 1

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class KittiPoseSink(_LineSink):
    """Pipeline sink: one KITTI line per odometry estimate (pose T_odom_base)."""

    def write(self, estimate: OdometryEstimate) -> None:
        self._line(format_kitti_line(_check_poses(estimate.pose[None])[0]))


class TumPoseSink(_LineSink):
    """Pipeline sink: one TUM line per odometry estimate, stamped with the scan stamp."""

    def write(self, estimate: OdometryEstimate) -> None:
        self._line(format_tum_line(estimate.stamp_ns, _check_poses(estimate.pose[None])[0]))

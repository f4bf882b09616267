"""Sensor trajectories for the simulator: real KITTI ground-truth paths or generated ones.

A :class:`Trajectory` holds LiDAR poses T_world_lidar at sample times and interpolates between them (linear
translation, geodesic rotation), which motion distortion needs. The world frame is the LiDAR frame of the first
sample, z up; the road surface lies ``sensor_height`` below the LiDAR along the path.

KITTI ground truth is given in the cam0 frame: T_lidar = inv(Tr) * P_cam * Tr, with Tr = T_cam0_velodyne.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import inverse

# Velodyne -> cam0 extrinsic of KITTI odometry sequences 04-21 (calib.txt "Tr", identical to the one shipped with
# ../shared/data/kitti_09_frames_0010-0014). Used both to read the GT paths and to write poses.txt / calib.txt.
_KITTI_TR_RAW = np.array([
    [-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03],
    [-6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02],
    [9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01],
    [0.0, 0.0, 0.0, 1.0],
])


def _orthonormalised(T: np.ndarray) -> np.ndarray:
    # The published rotation is orthonormal only to ~1e-6; snapping it to SO(3) (a 1e-6 change) makes
    # inv(Tr) * (Tr * T * inv(Tr)) * Tr exact whichever inverse a KITTI reader uses (transpose or general).
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ Vt
    return out


KITTI_TR = _orthonormalised(_KITTI_TR_RAW)

KITTI_SEQUENCES = tuple(f"kitti-{i:02d}" for i in range(11))

# Bounds of a drivable height profile (Trajectory.drivable): steeper than any KITTI road, far below the
# ground-truth artefacts it removes.
MAX_GRADE = 0.15
HEIGHT_NOISE_BAND = 0.10  # m
GENERATED = ("straight", "loop")


class TrajectoryError(ValueError):
    pass


@dataclass
class Trajectory:
    times: np.ndarray  # (N,) seconds, strictly increasing
    poses: np.ndarray  # (N, 4, 4) T_world_lidar
    name: str = ""

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        self.poses = np.asarray(self.poses, dtype=np.float64)
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4) or len(self.poses) != len(self.times):
            raise TrajectoryError("Trajectory needs (N,) times and (N,4,4) poses")
        if len(self.times) < 2 or np.any(np.diff(self.times) <= 0):
            raise TrajectoryError(f"{self.name}: need >= 2 samples with strictly increasing times")

    def __len__(self) -> int:
        return len(self.times)

    def interpolate(self, t: np.ndarray) -> np.ndarray:
        """(M, 4, 4) poses at times ``t``; outside the samples the end segments are extrapolated."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        u = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
        P0, P1 = self.poses[i], self.poses[i + 1]
        R0 = Rotation.from_matrix(P0[:, :3, :3])
        dR = R0.inv() * Rotation.from_matrix(P1[:, :3, :3])
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, :3, :3] = (R0 * Rotation.from_rotvec(dR.as_rotvec() * u[:, None])).as_matrix()
        out[:, :3, 3] = P0[:, :3, 3] + u[:, None] * (P1[:, :3, 3] - P0[:, :3, 3])
        return out

    def arc_length(self) -> np.ndarray:
        """(N,) distance travelled in the ground plane up to each sample [m]."""
        seg = np.linalg.norm(np.diff(self.poses[:, :2, 3], axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    def subset(self, start: int, count: int, stride: int = 1) -> np.ndarray:
        """Sample indices start, start+stride, ... (count of them); raises when the path is too short."""
        if start < 0 or stride < 1 or count < 1:
            raise TrajectoryError("start must be >= 0, stride >= 1, count >= 1")
        last = start + (count - 1) * stride
        if last >= len(self):
            raise TrajectoryError(f"trajectory {self.name!r} has {len(self)} samples; start {start} + "
                                  f"{count} scans x stride {stride} needs {last + 1}")
        return np.arange(start, last + 1, stride)

    def smoothed(self, sigma_m: float, spacing_m: float = 0.25) -> "Trajectory":
        """The path with a Gaussian of ``sigma_m`` (over arc length) taken over its poses, resampled every
        ``spacing_m``; times follow the original ones.

        Linear interpolation between GNSS/INS ground-truth samples (KITTI: 10 Hz, 2.6 m apart on the highway)
        gives a motion whose rotation rate jumps at every sample: the pitch rate of KITTI 01 steps by 0.5 deg/s
        (median) from one 0.1 s interval to the next, which no vehicle does and which no deskewing with one
        velocity per sweep can follow. Smoothing over a few metres removes those steps and keeps the road's
        curves; dense resampling keeps the piecewise-linear interpolation close to the smooth curve."""
        if sigma_m <= 0:
            raise TrajectoryError("sigma_m must be > 0")
        s = self.arc_length()
        keep = np.concatenate([[True], np.diff(s) > 1e-6])  # standing still: one sample
        s, times, poses = s[keep], self.times[keep], self.poses[keep]
        grid = np.arange(0.0, s[-1] + 1e-9, spacing_m)
        rot = Rotation.from_matrix(poses[:, :3, :3])
        out = np.tile(np.eye(4), (len(grid), 1, 1))
        half = 3.0 * sigma_m
        for k, sk in enumerate(grid):
            a, b = np.searchsorted(s, [sk - half, sk + half])
            w = np.exp(-0.5 * ((s[a:b] - sk) / sigma_m) ** 2)
            out[k, :3, 3] = (w[:, None] * poses[a:b, :3, 3]).sum(0) / w.sum()
            out[k, :3, :3] = rot[a:b].mean(weights=w).as_matrix()
        return Trajectory(np.interp(grid, s, times), out, f"{self.name} smoothed {sigma_m:g} m")

    def drivable(self, max_grade: float = MAX_GRADE, noise_band: float = HEIGHT_NOISE_BAND) -> "Trajectory":
        """The path with the height steps removed that no vehicle can drive: between any two samples the height
        changes by at most ``max_grade`` times the distance travelled in the plane, plus ``noise_band`` [m] for the
        ground truth's own vertical noise. A step beyond that bound is removed from every later height too (the
        path keeps its shape after the artefact, one offset lower).

        The simulator builds the road along the path's own height, so a height the vehicle cannot have driven
        becomes a road no vehicle drives: KITTI 08's ground truth rises 8.1 m over 5.6 m of travel (frames 16-60,
        the attitude level throughout: the GNSS/INS settling), which made a 55 deg ramp street, and KITTI 07 sinks
        0.2 m while standing at a light (frames 690-726). KITTI's real grades stay below 13 %; with the defaults
        no height of KITTI 00-06, 09 or 10 changes, nor of 07 before frame 691."""
        if max_grade <= 0 or noise_band < 0:
            raise TrajectoryError("max_grade must be > 0 and noise_band >= 0")
        z, s = self.poses[:, 2, 3], self.arc_length()
        out = z.copy()
        removed = 0.0
        # Running bounds over all earlier samples i: out_j <= out_i + g (s_j - s_i) + band and >= out_i - g (...) - band.
        low_line, high_line = out[0] - max_grade * s[0], out[0] + max_grade * s[0]
        for j in range(1, len(z)):
            upper = max_grade * s[j] + noise_band + low_line
            lower = -max_grade * s[j] - noise_band + high_line
            out[j] = min(max(z[j] - removed, lower), upper)
            removed = z[j] - out[j]
            low_line = min(low_line, out[j] - max_grade * s[j])
            high_line = max(high_line, out[j] + max_grade * s[j])
        poses = self.poses.copy()
        poses[:, 2, 3] = out
        return Trajectory(self.times, poses, self.name)

    def rebased(self, index: int) -> "Trajectory":
        """Same path expressed in the LiDAR frame of sample ``index`` (so that sample is the identity)."""
        T0inv = inverse(self.poses[index])
        return Trajectory(self.times - self.times[index], np.einsum("ij,njk->nik", T0inv, self.poses), self.name)


def cam_to_lidar(poses_cam: np.ndarray, Tr: np.ndarray = KITTI_TR) -> np.ndarray:
    return np.einsum("ij,njk,kl->nil", inverse(Tr), poses_cam, Tr)


def lidar_to_cam(poses_lidar: np.ndarray, Tr: np.ndarray = KITTI_TR) -> np.ndarray:
    return np.einsum("ij,njk,kl->nil", Tr, poses_lidar, inverse(Tr))


def load_kitti_gt(path: Union[str, Path], Tr: np.ndarray = KITTI_TR, dt: float = 0.1) -> Trajectory:
    """KITTI GT file with 13 columns (time + 3x4 row-major) or 12 (poses.txt; times assumed ``dt`` apart)."""
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise TrajectoryError(f"cannot read trajectory {path}: {exc}") from exc
    if data.shape[1] == 13:
        times, flat = data[:, 0], data[:, 1:]
    elif data.shape[1] == 12:
        times, flat = np.arange(len(data)) * dt, data
    else:
        raise TrajectoryError(f"{path}: expected 12 or 13 columns, got {data.shape[1]}")
    P = np.tile(np.eye(4), (len(flat), 1, 1))
    P[:, :3, :4] = flat.reshape(-1, 3, 4)
    return Trajectory(times, cam_to_lidar(P, Tr), name=Path(path).stem)


def default_gt_dir(shared: Optional[Union[str, Path]] = None) -> Path:
    """Folder of the KITTI GT paths in the shared data folder (``shared``, else $RDMNET_SHARED; never guessed)."""
    from ..resources import SharedDataError, shared_data

    try:
        return shared_data("kitti_odometry_gt_poses", shared)
    except SharedDataError as exc:
        raise TrajectoryError(f"KITTI GT poses: {exc} (or pass --trajectory-dir)") from exc


def _slope_profile(s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Road elevation along arc length: two gentle sinusoids, grade below ~3 %."""
    z = np.zeros_like(s)
    for _ in range(2):
        wavelength = rng.uniform(150.0, 400.0)
        amp = rng.uniform(0.2, 0.45) * 0.03 * wavelength / (2 * np.pi)
        z += amp * np.sin(2 * np.pi * s / wavelength + rng.uniform(0, 2 * np.pi))
    return z - z[0]


def _poses_from_planar_path(xy: np.ndarray, heading: np.ndarray, z: np.ndarray, s: np.ndarray) -> np.ndarray:
    pitch = -np.arctan(np.gradient(z, s, edge_order=1)) if len(s) > 1 else np.zeros_like(s)
    poses = np.tile(np.eye(4), (len(s), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("ZY", np.stack([heading, pitch], 1)).as_matrix()
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = z
    return poses


def straight_trajectory(num: int, dt: float = 0.1, speed: float = 10.0, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng([seed, 11])
    s = np.arange(num) * speed * dt
    xy = np.stack([s, np.zeros_like(s)], 1)
    poses = _poses_from_planar_path(xy, np.zeros_like(s), _slope_profile(s, rng), s)
    return Trajectory(np.arange(num) * dt, poses, "straight").rebased(0)


def loop_trajectory(num: int, dt: float = 0.1, speed: float = 8.0, seed: int = 0) -> Trajectory:
    """Laps of a rounded rectangle (city block) so that the path revisits places (loop closures)."""
    rng = np.random.default_rng([seed, 12])
    a, b, rc = rng.uniform(60, 120), rng.uniform(40, 90), rng.uniform(10, 18)  # half sides, corner radius
    lx, ly = a - rc, b - rc
    # Perimeter pieces: straight along +x at y=-b, corner, +y at x=a, corner, ... (counter-clockwise).
    pieces = [2 * lx, 0.5 * np.pi * rc, 2 * ly, 0.5 * np.pi * rc, 2 * lx, 0.5 * np.pi * rc, 2 * ly,
              0.5 * np.pi * rc]
    bounds = np.concatenate([[0.0], np.cumsum(pieces)])
    perimeter = bounds[-1]
    s = np.arange(num) * speed * dt
    q = np.mod(s, perimeter)
    k = np.clip(np.searchsorted(bounds, q, side="right") - 1, 0, 7)
    u = q - bounds[k]
    starts = [(-lx, -b), (lx, -ly), (a, -ly), (lx, ly), (lx, b), (-lx, ly), (-a, ly), (-lx, -ly)]
    xy = np.zeros((num, 2))
    heading = np.zeros(num)
    for piece in range(8):  # 8 fixed pieces of the path, each vectorised over its samples
        m = k == piece
        h0 = (piece // 2) * 0.5 * np.pi
        if piece % 2 == 0:
            d = np.array([np.cos(h0), np.sin(h0)])
            xy[m] = np.asarray(starts[piece]) + u[m, None] * d
            heading[m] = h0
        else:
            c = np.asarray(starts[piece])  # corner centre
            ang = h0 - 0.5 * np.pi + u[m] / rc
            xy[m] = c + rc * np.stack([np.cos(ang), np.sin(ang)], 1)
            heading[m] = h0 + u[m] / rc
    # One elevation period per lap, so the road closes on itself; grade <= 3 %.
    phase = rng.uniform(0, 2 * np.pi)
    amp = min(2.0, rng.uniform(0.3, 1.0) * 0.03 * perimeter / (2 * np.pi))
    z = amp * (np.sin(2 * np.pi * q / perimeter + phase) - np.sin(phase))
    poses = _poses_from_planar_path(xy, heading, z, s)
    return Trajectory(np.arange(num) * dt, poses, "loop").rebased(0)


def make_trajectory(name: str, num_frames: int, seed: int = 0, gt_dir: Optional[Union[str, Path]] = None,
                    speed: Optional[float] = None, shared: Optional[Union[str, Path]] = None,
                    max_grade: Optional[float] = MAX_GRADE) -> Trajectory:
    """``kitti-00`` .. ``kitti-10`` (from ``gt_dir``, else the shared data folder), ``straight``, ``loop`` or a path
    to a KITTI pose file. Ground-truth paths are made :meth:`Trajectory.drivable` with ``max_grade`` (None: their
    heights as recorded); the generated ones are drivable by construction (grade <= 3 %)."""
    if name in KITTI_SEQUENCES:
        d = Path(gt_dir) if gt_dir is not None else default_gt_dir(shared)
        path = d / f"{name[-2:]}.txt"
        if not path.is_file():
            raise TrajectoryError(f"KITTI GT poses not found: {path} (set --trajectory-dir, --shared or RDMNET_SHARED)")
        return _recorded(load_kitti_gt(path), max_grade)
    if name == "straight":
        return straight_trajectory(max(num_frames, 2), speed=speed or 10.0, seed=seed)
    if name == "loop":
        return loop_trajectory(max(num_frames, 2), speed=speed or 8.0, seed=seed)
    if os.path.isfile(name):
        return _recorded(load_kitti_gt(name), max_grade)
    raise TrajectoryError(f"unknown trajectory {name!r}; use {', '.join(KITTI_SEQUENCES + GENERATED)} or a file")


def _recorded(traj: Trajectory, max_grade: Optional[float]) -> Trajectory:
    return traj if max_grade is None else traj.drivable(max_grade)

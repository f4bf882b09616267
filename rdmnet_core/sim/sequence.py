"""A simulated sequence from its description: the library side of ``rdmnet simulate`` (and of ``rdmnet compare``'s
simulated sequences)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple, Union

import numpy as np

from .trajectory import MAX_GRADE


@dataclass
class SimulationRequest:
    """What to simulate (the options of ``rdmnet simulate``)."""

    sensor: str = "hdl64"
    trajectory: str = "kitti-00"
    scans: int = 100
    seed: int = 0
    start_index: int = 0
    stride: int = 1
    speed: Optional[float] = None
    motion_distortion: bool = False
    moving_cars_per_km: float = 0.0
    frame_id: str = "lidar"
    max_grade: Optional[float] = MAX_GRADE  # recorded paths made drivable (Trajectory.drivable); None: as recorded
    trajectory_dir: Optional[Union[str, Path]] = None  # KITTI GT pose files; default: the shared data folder's
    shared: Optional[Union[str, Path]] = None  # the shared data folder (default $RDMNET_SHARED)
    scene: str = "street"  # or an indoor scene (rdmnet_core.sim.indoor.INDOOR_SCENES) with its "patrol" path


def scene_span(traj, indices, reach: float, margin: float = 30.0):
    """(first, last) trajectory samples the scene must cover: every sample within ``reach`` (in the plane) of a
    scan position, since a curving path comes back into view, plus ``margin`` of arc length either side.

    Samples more than 1.5 m above or below the scan do not count: that is another level (a bridge) or, at the
    loop closures of KITTI 09 and 00, ground-truth height drift; pulling them in would put a step into the road.
    """
    from scipy.spatial import cKDTree

    xy, z = traj.poses[:, :2, 3], traj.poses[:, 2, 3]
    idx = np.asarray(indices)
    near = cKDTree(xy).query_ball_point(xy[idx], r=reach)
    parts = [idx] + [np.asarray(n, dtype=np.int64)[np.abs(z[np.asarray(n, dtype=np.int64)] - z[i]) < 1.5]
                     for i, n in zip(idx, near)]
    hit = np.unique(np.concatenate(parts))
    s = traj.arc_length()
    a = int(np.searchsorted(s, s[hit[0]] - margin, side="left"))
    b = int(np.searchsorted(s, s[hit[-1]] + margin, side="right")) - 1
    return max(0, a), min(len(s) - 1, max(b, int(hit[-1])))


def build_simulator(req: SimulationRequest):
    """(simulator, scan indices into its trajectory) of ``req``."""
    from .scene import SceneConfig
    from .sensors import get_sensor
    from .simulator import Simulator
    from .trajectory import make_trajectory

    if req.scans < 1 or req.stride < 1 or req.start_index < 0:
        raise ValueError("--scans and --stride must be >= 1, --start-index >= 0")
    sensor = get_sensor(req.sensor)
    need = req.start_index + (req.scans - 1) * req.stride + 1
    if req.scene != "street":
        return _build_indoor(req, sensor, need)
    traj = make_trajectory(req.trajectory, need, seed=req.seed, gt_dir=req.trajectory_dir, speed=req.speed,
                           shared=req.shared, max_grade=req.max_grade)
    indices = traj.subset(req.start_index, req.scans, req.stride)
    # The world stays the trajectory's frame (the same seed gives the same streets for any start or length);
    # the writers express all poses relative to the first scan.
    span = scene_span(traj, indices, sensor.max_range + 60.0)
    config = SceneConfig(moving_cars_per_km=float(req.moving_cars_per_km))
    sim = Simulator(traj, sensor, seed=req.seed, scene_config=config, motion_distortion=req.motion_distortion,
                    frame_id=req.frame_id, scene_span=span)
    return sim, indices


def _build_indoor(req: SimulationRequest, sensor, need: int):
    """An indoor scene with its own patrol path: a street trajectory or traffic does not fit in a room."""
    from .indoor import PATROL, SCENES, build_indoor
    from .simulator import Simulator

    if req.scene not in SCENES:
        raise ValueError(f"unknown scene {req.scene!r}; use one of {', '.join(SCENES)}")
    if req.trajectory != PATROL:
        raise ValueError(f"scene {req.scene!r} has its own trajectory {PATROL!r}, not {req.trajectory!r}")
    if req.moving_cars_per_km > 0:
        raise ValueError("--moving-cars drive on streets; the indoor scenes are static")
    scene, traj, _ = build_indoor(req.scene, need, req.seed, speed=req.speed)
    sim = Simulator(traj, sensor, seed=req.seed, scene=scene, motion_distortion=req.motion_distortion,
                    frame_id=req.frame_id)
    return sim, traj.subset(req.start_index, req.scans, req.stride)


def write_sequence(req: SimulationRequest, output: Union[str, Path], bag: bool = True, overwrite: bool = False,
                   progress: bool = False, prebuilt=None) -> Tuple[int, float, Optional[Path]]:
    """Simulate ``req`` into ``output`` (KITTI layout, ``simulation.yaml``, optionally a bag): (scans, seconds,
    bag path). ``prebuilt``: the (simulator, indices) of :func:`build_simulator`, when the caller has them.
    Raises FileExistsError when ``output`` exists and not ``overwrite``."""
    from .writer import SequenceWriter

    sim, indices = prebuilt if prebuilt is not None else build_simulator(req)
    meta = {"sensor": req.sensor, "seed": req.seed, "trajectory": req.trajectory, "start_index": req.start_index,
            "stride": req.stride, "motion_distortion": bool(req.motion_distortion), "frame_id": req.frame_id,
            "moving_cars_per_km": float(req.moving_cars_per_km), "max_grade": req.max_grade,
            "scene_primitives": sim.scene.num_primitives}
    if req.scene != "street":  # street outputs keep their simulation.yaml byte for byte
        meta = {"scene": req.scene, **meta}
    writer = SequenceWriter(output, bag=bag, overwrite=overwrite, metadata=meta)
    runs = sim.run(indices)
    if progress:
        from tqdm import tqdm

        runs = tqdm(runs, total=len(indices), desc="simulate", unit="scan")
    t0 = time.perf_counter()
    with writer:
        for s in runs:
            writer.write(s)
    return len(indices), time.perf_counter() - t0, writer.bag_path

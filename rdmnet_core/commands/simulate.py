"""``rdmnet simulate``: LiDAR sequences with exact ground truth (KITTI folder + rosbag2), benchmark, real-vs-sim plot.

Examples::

    rdmnet simulate --output sim/kitti00 --scans 500 --sensor hdl64 --trajectory kitti-00 --seed 1
    rdmnet simulate --benchmark --scans 10                       # HDL-64E scans per second on this machine
    rdmnet simulate --shared ../shared --compare-real ../shared/data/kitti_09_frames_0010-0014 --plot real.png
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from ..resources import add_shared_argument
from ..sim.sequence import SimulationRequest, build_simulator, write_sequence
from ..sim.trajectory import MAX_GRADE

LOG = logging.getLogger("rdmnet.simulate")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..sim.indoor import INDOOR_SCENES, PATROL, SCENES, STREET
    from ..sim.sensors import SENSORS
    from ..sim.trajectory import GENERATED, KITTI_SEQUENCES

    parser.add_argument("--output", type=Path, help="output folder (KITTI layout + bag/)")
    parser.add_argument("--scans", type=int, default=None,
                        help="number of scans (default 100; 10 with --benchmark; the real folder's with --compare-real)")
    parser.add_argument("--sensor", choices=sorted(SENSORS), default="hdl64", help="sensor preset (default hdl64)")
    parser.add_argument("--seed", type=int, default=0, help="scene / noise seed: same seed, same output")
    parser.add_argument("--trajectory", default=None,
                        help=f"{', '.join(KITTI_SEQUENCES[:2])} .. {KITTI_SEQUENCES[-1]}, {', '.join(GENERATED)} "
                             "or a KITTI pose file (default kitti-00; kitti-09 for --compare-real on the KITTI 09 "
                             "frames)")
    parser.add_argument("--scene", choices=SCENES, default=STREET,
                        help="street (default: roads and roadside along --trajectory) or a closed indoor scene "
                             f"({', '.join(INDOOR_SCENES)}) driven along its own path, --trajectory {PATROL}")
    parser.add_argument("--trajectory-dir", type=Path, default=None,
                        help="folder of the KITTI GT pose files (default: data/kitti_odometry_gt_poses in the shared "
                             "data folder, see --shared)")
    add_shared_argument(parser)
    parser.add_argument("--start-index", type=int, default=None,
                        help="first trajectory sample (default 0; the real folder's first frame with --compare-real)")
    parser.add_argument("--stride", type=int, default=1, help="trajectory samples per scan (default 1 = 10 Hz)")
    parser.add_argument("--speed", type=float, default=None, help="speed of generated trajectories [m/s]")
    parser.add_argument("--motion-distortion", action="store_true",
                        help="fire each column from its own pose; adds per-point time to the PointCloud2")
    parser.add_argument("--moving-cars", type=float, default=0.0, metavar="PER_KM",
                        help="oncoming traffic density in cars per km of road (default 0: static world)")
    parser.add_argument("--max-grade", type=float, default=MAX_GRADE,
                        help=f"height steps of recorded paths beyond this grade (a ground-truth artefact, e.g. "
                             f"KITTI 08's first 60 frames) removed: no ramp streets (default {MAX_GRADE:g}; "
                             f"0 = the heights as recorded)")
    parser.add_argument("--no-bag", action="store_true", help="write only the KITTI layout")
    parser.add_argument("--frame-id", default="lidar", help="frame_id of the clouds (default lidar)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")
    parser.add_argument("--benchmark", action="store_true",
                        help="time --scans sweeps (ray casting + returns, no writing) and print scans/s")
    parser.add_argument("--compare-real", type=Path, default=None, metavar="KITTI_DIR",
                        help="simulate the same trajectory stretch as a real KITTI folder and plot statistics")
    parser.add_argument("--plot", type=Path, default=Path("sim_vs_real.png"), help="output of --compare-real")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def request_from_args(args, num_scans: int) -> SimulationRequest:
    return SimulationRequest(sensor=args.sensor, trajectory=args.trajectory, scans=num_scans, seed=args.seed,
                             start_index=args.start_index, stride=args.stride, speed=args.speed,
                             motion_distortion=bool(args.motion_distortion), moving_cars_per_km=float(args.moving_cars),
                             frame_id=args.frame_id, trajectory_dir=args.trajectory_dir, shared=args.shared,
                             max_grade=args.max_grade if args.max_grade > 0 else None, scene=args.scene)


def build(args, num_scans: int):
    """(simulator, scan indices into its trajectory) from the parsed options."""
    return build_simulator(request_from_args(args, num_scans))


def run_benchmark(args) -> int:
    n = max(args.scans or 10, 2)
    t0 = time.perf_counter()
    sim, indices = build(args, n)
    t_scene = time.perf_counter() - t0
    sim.scan_at(float(sim.trajectory.times[indices[0]]), 0)  # warm-up (imports, caches)
    t0, c0 = time.perf_counter(), time.process_time()
    points = pairs = 0
    for s in sim.run(indices):
        points += len(s.scan)
        pairs += s.num_pairs
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"sensor {sim.sensor.name}: {sim.sensor.num_rays} rays/scan, scene {sim.scene.num_primitives} primitives "
          f"built in {t_scene:.2f} s")
    print(f"{n} scans in {dt:.2f} s wall: {n / dt:.2f} scans/s, {dt / n * 1e3:.0f} ms/scan "
          f"(CPU {cpu / n * 1e3:.0f} ms/scan: {n / max(cpu, 1e-9):.2f} scans/s per core), "
          f"{points / n:.0f} points/scan, {pairs / n:.0f} ray-primitive tests/scan")
    return 0


def run_compare(args) -> int:
    from ..sim.compare import plot_comparison
    from ..sim.sensors import get_sensor
    from ..sources.kitti import KittiSource

    src = KittiSource(args.compare_real)
    real = [np.column_stack([s.points, s.intensity]) for s in src]
    if args.trajectory is None:
        if "kitti_09" not in src.root.resolve().name:
            raise ValueError("--compare-real: name the drive of the real scans with --trajectory")
        args.trajectory = "kitti-09"  # the shipped real frames come from KITTI 09
    if args.start_index is None:
        args.start_index = int((src.frame_ids or [0])[0])
    sim, indices = build(args, min(args.scans or len(real), len(real)))
    real = real[:len(indices)]
    simulated = [np.column_stack([s.scan.points, s.scan.intensity]) for s in sim.run(indices)]
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    stats = plot_comparison(real, simulated, get_sensor(args.sensor),
                            args.plot, real_label=f"real {src.name}",
                            sim_label=f"sim {args.trajectory}@{args.start_index} seed {args.seed}")
    for name, st in stats.items():
        print(f"{name}: {st.num_points:.0f} points/scan, median range {st.median_range:.1f} m")
    print(f"wrote {args.plot}")
    return 0


def main(args) -> int:
    from ..sim.trajectory import TrajectoryError
    from ..sources.base import SourceError

    if args.compare_real is None:
        args.trajectory = args.trajectory or ("kitti-00" if args.scene == "street" else "patrol")
        args.start_index = args.start_index or 0
        args.scans = args.scans if args.scans is not None else (10 if args.benchmark else 100)
    try:
        if args.benchmark:
            return run_benchmark(args)
        if args.compare_real is not None:
            if args.scene != "street":
                raise ValueError("--compare-real simulates the real KITTI drive's street; drop --scene")
            return run_compare(args)
        if args.output is None:
            LOG.error("--output is required (or use --benchmark / --compare-real)")
            return 2
        request = request_from_args(args, args.scans)
        built = build_simulator(request)
    except (TrajectoryError, ValueError, FileNotFoundError, SourceError) as exc:
        LOG.error("%s", exc)
        return 2
    try:
        n, dt, bag_path = write_sequence(request, args.output, bag=not args.no_bag, overwrite=args.overwrite,
                                         progress=not args.no_progress, prebuilt=built)
    except FileExistsError as exc:
        LOG.error("%s", exc)
        return 2
    LOG.info("%d scans in %.1f s (%.2f scans/s) -> %s%s", n, dt, n / dt, args.output,
             f" and {bag_path}" if bag_path else "")
    return 0

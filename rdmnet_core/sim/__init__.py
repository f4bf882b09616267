"""LiDAR simulator: procedural street scenes, sensor models, batched ray casting, exact ground truth.

Typical use (what ``rdmnet simulate`` does)::

    traj = make_trajectory("kitti-00", 0)       # LiDAR poses in the frame of KITTI frame 0
    sim = Simulator(traj, get_sensor("hdl64"), seed=1, scene_span=(0, 300))  # streets along samples 0..300
    with SequenceWriter("out") as w:
        for s in sim.run(traj.subset(0, 100, 1)):
            w.write(s)          # s.scan (rdmnet_core.types.Scan), s.pose (4x4 T_world_lidar), s.label
"""
from .scene import Scene, SceneConfig, generate_scene
from .sensors import SENSORS, SensorModel, get_sensor
from .simulator import Simulator, SimScan
from .trajectory import KITTI_TR, Trajectory, TrajectoryError, load_kitti_gt, make_trajectory
from .writer import SequenceWriter

__all__ = ["Scene", "SceneConfig", "generate_scene", "SENSORS", "SensorModel", "get_sensor", "Simulator", "SimScan",
           "KITTI_TR", "Trajectory", "TrajectoryError", "load_kitti_gt", "make_trajectory", "SequenceWriter"]

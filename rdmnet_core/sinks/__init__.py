"""Where odometry results go: pose files (KITTI, TUM) and rosbag2 recordings.

Pipeline sinks expose ``write(estimate)`` and ``close()``: KittiPoseSink, TumPoseSink, BagOdometrySink,
RegistrationLogSink (registrations.csv).
"""
from .bag_writer import BagOdometrySink, OdometryBagWriter, write_pointcloud_bag
from .pose_files import (KittiPoseSink, TumPoseSink, read_kitti_poses, read_tum_poses, write_kitti_poses,
                         write_tum_poses)
from .registration_log import RegistrationLogSink, read_registration_log

__all__ = ["OdometryBagWriter", "BagOdometrySink", "write_pointcloud_bag", "KittiPoseSink", "TumPoseSink",
           "write_kitti_poses", "write_tum_poses", "read_kitti_poses", "read_tum_poses", "RegistrationLogSink",
           "read_registration_log"]

"""The odometry engine: scan-to-keyframe registration with a motion prior, chained into REP-105 odometry.

Each accepted scan is registered against the current keyframe; the registrar's src -> ref transform is the scan's
pose in the keyframe's LiDAR frame, so ``pose = keyframe pose * registration``. The initial guess comes from a
constant-velocity motion prior, given to the registrar as ``initial_guess`` (every registrar takes one:
:mod:`rdmnet_core.registration.base`); ``prior_mode: pretransform`` moves the scan by it instead.

A scan becomes the next keyframe once it is ``keyframe_distance`` (10 m, the spacing of the pairs RDMNet is trained
on) or ``keyframe_rotation_deg`` away from the current keyframe. With ``keyframe_lookahead`` it is promoted one scan
earlier when the prior predicts the next scan would pass the threshold, mirroring the KITTI pair rule ("first frame
farther than 10 m, minus one") so that no registered pair is longer than the model's training pairs.

Failure handling: a registration that failed, has too few inliers, too low a confidence, or implies motion that is
implausible against the prior (or physically: ``max_speed``, ``max_angular_rate_deg``) is rejected. The scan then gets
the prior's pose with status DEGRADED and inflated covariance, is never promoted to keyframe and never moves the
trajectory by more than the prior does; the next good registration recovers. If the prior carries the vehicle too
far from the keyframe while degraded, the keyframe is re-anchored on the prior so that registration can resume.

Frames: poses are computed in the LiDAR frame and conjugated by the extrinsic ``T_base_lidar`` (base_link ->
LiDAR), ``T_odom_base = T_bl * T_lidar0_lidar * inv(T_bl)``, so odom is the base frame at the first scan.
Covariances are 6x6 over (x, y, z, rot_x, rot_y, rot_z) of a left perturbation in the odom frame, propagated along
the keyframe chain with the SE(3) adjoint. Twists are body-frame (base_link) velocities from the SE(3) logarithm of
the pose delta over the stamp delta.

Memory is bounded: the keyframe clouds live in a deque of ``keyframe_buffer_size``; the optional pose and keyframe
histories are capped deques; everything else is a fixed number of 4x4 matrices.

Modules, one concept each: ``names`` (reasons and pose sources), ``config`` (settings, extrinsic), ``preprocess``
(the voxel filter), ``motion`` (prior, stamp gate, gating), ``matching`` (registration against a keyframe),
``keyframes`` (the chain, late corrections, covariance propagation), ``arbitration``, ``recovery``, ``lost`` (the
lost-tracking policy), ``healing`` (healing a re-anchored chain, lost episodes), ``late`` (keyframe edges now,
deferred or late; late recoveries), ``jobs`` (where the network runs), ``estimates``, ``stats`` and ``engine``
(:class:`OdometryEngine`, the algorithm).
"""
from ..geometry import adjoint, twist_exp, twist_log
from .config import OdometryConfig, parse_extrinsic
from .engine import OdometryEngine
from .estimates import ProcessResult
from .keyframes import Keyframe
from .motion import Motion
from .names import (DEG_CONFIDENCE, DEG_ERROR, DEG_FAILED, DEG_FIT, DEG_GAP, DEG_INLIERS, DEG_NO_PRIOR, DEG_PRIOR,
                    DEG_SPEED, DEG_STAMP_JUMP, EDGE_MODES, POSE_SOURCES, PRIOR_MODES, SKIP_EMPTY, SKIP_NON_FINITE,
                    SKIP_OUT_OF_BOUNDS, SKIP_STAMP, SKIP_TOO_FEW, SRC_EDGE, SRC_INIT, SRC_NETWORK, SRC_PRIOR,
                    SRC_RECOVERY, SRC_REANCHOR, SRC_TRACKING, DegradedReason, PoseSource, SkipReason)
from .preprocess import voxel_downsample
from .stats import EngineStats

# The names of the single-module engine that tests and tools import: se3_log / se3_exp are the exact SE(3) log / exp
# (geometry.twist_log / twist_exp; not geometry.log_se3_vector), _Motion the motion state.
se3_log, se3_exp, _Motion = twist_log, twist_exp, Motion

__all__ = [
    "DEG_CONFIDENCE", "DEG_ERROR", "DEG_FAILED", "DEG_FIT", "DEG_GAP", "DEG_INLIERS", "DEG_NO_PRIOR", "DEG_PRIOR",
    "DEG_SPEED", "DEG_STAMP_JUMP", "EDGE_MODES", "POSE_SOURCES", "PRIOR_MODES", "SKIP_EMPTY", "SKIP_NON_FINITE",
    "SKIP_OUT_OF_BOUNDS", "SKIP_STAMP", "SKIP_TOO_FEW", "SRC_EDGE", "SRC_INIT", "SRC_NETWORK", "SRC_PRIOR",
    "SRC_RECOVERY", "SRC_REANCHOR", "SRC_TRACKING", "DegradedReason", "EngineStats", "Keyframe", "Motion",
    "OdometryConfig", "OdometryEngine", "PoseSource", "ProcessResult", "SkipReason", "adjoint", "parse_extrinsic",
    "se3_exp", "se3_log", "twist_exp", "twist_log", "voxel_downsample",
]

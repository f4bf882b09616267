"""The engine's settings (:class:`OdometryConfig`, every number with its allowed range) and the extrinsic's parsing.

settings.py writes config/odometry.yaml from this class's source, comments included (inspect / ast): the comment
above or beside each field is its documentation there.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Dict, Optional, Sequence, Tuple, Union

import numpy as np
from scipy.spatial.transform import Rotation

from ..config_io import Range, check_ranges
from ..deskew import DeskewConfig
from ..geometry import from_quaternion_xyzw, make_transform
from ..tracking.tracker import LocalMapTrackerConfig
from .names import EDGE_MODES, PRIOR_MODES, TRACKERS


@dataclass
class OdometryConfig:
    # Keyframes
    keyframe_distance: float = 10.0  # m (the paper's pair spacing)
    keyframe_rotation_deg: float = 30.0
    keyframe_lookahead: bool = True  # promote one scan early when the next would exceed the distance
    keyframe_buffer_size: int = 3  # keyframe clouds kept (only the newest is registered against)
    keyframe_history: int = 100000  # keyframe poses kept for keyframe_poses() (4x4 each; capped)
    pose_history: int = 0  # scan poses kept for trajectory(); 0 = none (sinks stream them instead)
    # Preprocessing of every scan before registration (the keyframe cloud is kept in this form)
    voxel_size: float = 0.3  # m; 0 = no downsampling
    min_range: float = 0.0  # m; 0 = no near crop
    max_range: float = 0.0  # m; 0 = no far crop
    # m; points with any |coordinate| beyond it are dropped (counted in stats "points_dropped") before the voxel
    # filter: finite garbage (a corrupt driver packet, 3e38) must not reach the voxel keys or the registrar.
    # 1000 m is 4x the range of any automotive LiDAR; 0 = no bound (except 1e12 m, which the voxel keys need).
    max_abs_coordinate: float = 1000.0
    min_points: int = 100  # after preprocessing; fewer -> skip "too_few_points"
    # Motion prior
    prior_mode: str = "auto"  # auto: the prior as initial_guess | pretransform: the scan moved by it | none
    # Failure detection
    min_inliers: int = 10
    min_confidence: float = 0.0  # in [0, 1]
    # Deviation from the prior allowed: tolerance (registration noise + velocity noise) plus what the vehicle can
    # do on its own over the time t since the last good estimate, a t^2 / 2 (so recovery after a long degraded
    # stretch, when the prior has drifted, is not itself rejected).
    prior_translation_tolerance: float = 0.5  # m
    prior_rotation_tolerance_deg: float = 2.0
    max_acceleration: float = 10.0  # m/s^2 (~1 g)
    max_angular_acceleration_deg: float = 180.0  # deg/s^2
    # A local-map answer rejected only by that tolerance (a turn begun harder than max_angular_acceleration_deg:
    # a handheld sensor, a robot spinning up) is kept when the network's recovery of the scan lands within these
    # of it: the pose is then the map's registration, not the recovery's scan-to-scan one, and no keyframe is
    # forced (replay / sync; live, the scan waits for no recovery). Right answers agreed within 2.5 cm / 0.09 deg
    # (real seq 00 under a far too tight prior, the simulated indoor turns); at a real seq 00 turn after a 0.8 s
    # gap a tracked answer 8.9 cm / 0.18 deg from the network's ended 0.30 m / 1.1 deg off once its keyframe edge
    # was registered again (the recovery's: 5 cm / 0.38 deg). 0 = off.
    confirm_translation: float = 0.05  # m
    confirm_rotation_deg: float = 0.25
    velocity_smoothing: float = 0.5  # prior velocity = s * previous + (1 - s) * latest pose delta; 0 = latest only
    max_speed: float = 60.0  # m/s, physical plausibility check applied even before the prior is established
    max_angular_rate_deg: float = 180.0  # deg/s
    # While degraded, re-anchor the keyframe on the prior's pose after this many consecutive degraded scans, or
    # once the prior is this x keyframe_distance from the keyframe: registration then resumes against a recent
    # cloud, over a short step that also re-measures the velocity the prior runs on.
    degraded_reanchor_after: int = 3
    degraded_keyframe_stretch: float = 1.5
    # Motion compensation of every scan before tracking and the network (rdmnet_core.deskew): per-point time from
    # the message's time field, else from the beam azimuth; the pose is at the sweep's reference instant
    # (``deskew.reference``: the message stamp by default, so every output keeps the input stamp; start / middle /
    # end move it into the sweep). ``deskew: false`` in YAML switches it off.
    deskew: Union[DeskewConfig, bool] = field(default_factory=DeskewConfig)
    # Engine v2 (see the module docstring): a tracker tracks every scan; the network registers keyframe pairs and
    # recovers.
    # network_every_scan: the registrar registers every scan instead (the v1 engine; for GPUs that keep up).
    network_every_scan: bool = False
    # What tracks every scan (issue #31). local_map: rdmnet_core.tracking.LocalMapTracker, the scan against a voxel
    # map of the recent tracked scans (sizes from the scan's median range), seeded by the motion prior; its "still"
    # state (the sensor standing) stops keyframe promotion and recovery. keyframe: GICP of the scan against the
    # newest keyframe's cloud (the default before issue #31: docs/engine.md "Which tracker" has both measured).
    # Keyframes, the network's edges and the acceptance checks are the same. Unused with network_every_scan.
    tracker: str = "local_map"
    # tracker local_map: its settings (rdmnet_core.tracking.LocalMapTrackerConfig; a size of 0 is derived from the
    # first scan's median range).
    local_map: LocalMapTrackerConfig = field(default_factory=LocalMapTrackerConfig)
    # A new keyframe's tracked edge is registered again by GICP of the scan against the previous keyframe at full
    # resolution, from the tracked answer; it replaces the tracked edge unless it fits worse (matching.py). Measured
    # with local_map (KITTI drift %): the real seq 00 scans 0.85 against 1.11 (elevation-corrected 0.52 against
    # 0.71), simulated KITTI 06 at 10 Hz 0.077 against 0.052, VLP-16 0.38 against 0.20; the tracker keyframe
    # needs it (its source is coarse). Live it goes with the network's edge job (not on the tracking thread; without
    # a network, after the pose is published).
    full_resolution_edges: bool = True
    # tracker local_map: the full-resolution edges only in scenes of at least this tracking scale (the first scan's,
    # by the rule below; 1 = street-sized, a median range of scale_reference_range or more; 0 = everywhere). In
    # smaller scenes the local map holds the whole scene and its chain of scan-to-map poses is the better edge.
    # Against the exact poses of the simulated room, per keyframe edge (median rotation error, worst translation):
    # OS1-64 tracked 0.015 deg / 0.40 cm, full resolution 0.035 deg / 1.7 cm; VLP-16 0.057 / 1.2 against 0.109 /
    # 3.7. 10 m-segment RPE without (with) them: room VLP-16 0.11 (0.36) %, OS1-64 0.03 (0.10) %, corridor VLP-16
    # 0.35 (0.44) %, OS1-64 0.04 (0.11) %. The real seq 00 scans (scale 1) keep them: 0.85 % with, 1.24 % without
    # (0.97 % with the two answers averaged).
    full_resolution_min_scale: float = 1.0
    # Scale (issue #31): GICP sizes tuned on KITTI streets (registrar.icp downsampling and source resolution,
    # correspondence distance; with tracker keyframe also voxel_size) times the first scan's median range over
    # scale_reference_range, to the power scale_exponent, at most 1 and at least min_scale. tracker keyframe: its
    # tracking GICP; tracker local_map: the GICP of its full-resolution keyframe edges (the map's own sizes follow
    # the range already). The medians of the real KITTI seq 00 scans span 6.5-9.8 m, so 6 m leaves every street as
    # it was (keyframe tracker, a reference of 10 m, 0.97 x on seq 00's first scan, already moved its drift 0.84 ->
    # 0.86 %, every-5th 1.27 -> 1.30 %, sim kitti-06 10 Hz 0.08 -> 0.10 %; 15 m: 1.08 / 1.35 / 0.10 %; the local
    # map's edges on seq 00: 0.85 % at 1 x, 0.89 at 0.82 x, 1.01 at 0.67 x). Indoors the sizes want to shrink
    # faster than the range (measured, issue #31, 150-scan simulated scenes, 10 m-segment drift, keyframe tracker):
    # the 4 m room (VLP-16 / OS1-64) 0.88 / 0.92 % at 0.68 x, 0.34 / 0.21 % at 0.46 x (this rule), 0.36-0.84 /
    # 0.08-0.23 % anywhere in 0.2-0.5 x; hence the square, 0.46 x there. The floor: the 1.6 m corridor's VLP-16
    # drifts 2.2 % at 0.15 x and 1.9 % at 0.2 x (the correspondence distance, 1 m x scale, near the 0.14 m it moves
    # per scan), 0.40 / 0.21 % at 0.25 x (0.66 / 0.19 % at 0.27 x); the local map's edges there at 0.25 x: OS1-64
    # 0.33 -> 0.11 %. The garage (median 7.2 m, like a street) is not scaled. 0 = off.
    scale_reference_range: float = 6.0  # m
    scale_exponent: float = 2.0
    min_scale: float = 0.25
    # tracker keyframe, still: still_window registered poses within still_range_ratio x the median range (clamped
    # to [1, 5] cm) and still_rotation_deg of the first are a sensor standing still, until one leaves those bounds
    # around where it stopped (rdmnet_core.tracking.StillState). While still the pose is the mean of the window's
    # registrations, nothing is promoted, and a failed registration keeps that pose instead of starting a recovery.
    # still_window 0 = off.
    still_window: int = 5
    still_range_ratio: float = 0.005
    still_rotation_deg: float = 0.2
    # sync: keyframe edges and recoveries run inside process() (replay: deterministic, nothing dropped);
    # async: on a worker thread, applied when they finish; process: the same in a child process holding its own
    # copy of the network (the live node: tracking never waits for the network, nor for the interpreter lock).
    edge_mode: str = "sync"
    max_pending_jobs: int = 4  # async / process backlog bound; an edge beyond it keeps the tracking edge (counted)
    # async / process: niceness (0-19) of the network's thread or process. Tracking is the real-time path and gets
    # the CPU first; the network takes what is left (on a CPU that is short of cores, edges then lag or are skipped,
    # counted, instead of every scan waiting). 0 = the engine's own priority. Live node on the 2-core CPU measured:
    # 65 % of the scans answered at 0, 78 % at 10, 89 % at 19 (README, "Live node at sensor rate").
    network_niceness: int = 19
    fit_radius: float = 0.3  # m, rdmnet_core.fit: the one measure of fit every candidate is scored by
    min_fit: float = 0.2  # below it a registration is no alignment at all (lost tracking, failed recovery)
    # A network edge replaces the tracking edge only when it fits better by this much (noise of the score between
    # two answers in the same basin: ~0.005; on the real seq 00 scans a +0.013 win made the chain slightly worse).
    edge_fit_margin: float = 0.02
    # Tracking and network edges further apart than this are a disagreement (counted and reported).
    disagreement_m: float = 0.3
    disagreement_deg: float = 1.0
    # Recovery accepts a network answer only when GICP from it moves it less than this (two methods agree).
    recovery_max_correction_m: float = 1.0
    recovery_max_correction_deg: float = 3.0
    # Against the newest keyframe, recovery also tries the keyframe pre-rotated by these yaws (deg): turns beyond
    # the network's +-45 deg training range, one network call each.
    recovery_yaw_hypotheses_deg: Tuple[float, ...] = (35.0, -35.0)
    # When those tries fail, global registration (rdmnet_core.recovery: KISS-Matcher, then the network from yaw
    # hypotheses round the circle, each verified by GICP and the fit) against the last accepted scan and the newest
    # keyframe: the heading no longer matters (real seq 00: 82 deg over 14 m inside a 1.7 s gap).
    recovery_global: bool = True
    recovery_global_methods: Tuple[str, ...] = ("kiss_matcher", "network")  # "network" only with one
    # Healing: when recovery failed and the keyframe was re-anchored on the prior, the last keyframes (and the last
    # accepted scan) from before the gap are kept, up to this many, and later keyframes are registered against them
    # globally; an answer moves the chain after the gap in one step. 0 = no healing.
    heal_references: int = 3
    heal_max_attempts: int = 10  # new keyframes tried per gap before the old references are given up
    heal_min_interval_s: float = 1.0  # stream time between two attempts (each costs ~0.5-2 s of CPU)
    # A gap in the data: a stamp step over gap_factor x the typical step of the stream (the median of the last
    # steps; so a regular 1.25 Hz log is no gap) and over min_gap_s. Over a gap the network recovers without the
    # prior. The prior is never extrapolated over more than max_prior_dt.
    gap_factor: float = 3.0
    min_gap_s: float = 0.5
    max_prior_dt: float = 3.0  # s
    # A stamp this far before the last one is a restarted stream (recovery); a smaller step back is out of order
    # and skipped.
    stamp_jump_back_s: float = 1.0
    # The prior tolerance's growth with time (a t^2 / 2 term) is capped: a wrong answer of metres and tens of
    # degrees never passes, whatever dt.
    prior_tolerance_cap_m: float = 1.5
    prior_tolerance_cap_deg: float = 8.0
    # Covariance model (registration of a scan against its keyframe at confidence 1)
    sigma_translation: float = 0.05  # m
    sigma_rotation_deg: float = 0.2
    min_quality: float = 0.05  # floor of the quality factor (variance grows as 1 / quality)
    degraded_inflation: float = 100.0  # variance factor of a degraded step
    # T_base_lidar: [x, y, z, roll, pitch, yaw] (m, rad, fixed axes XYZ), [x, y, z, qx, qy, qz, qw] or 16 row-major
    # numbers ([] is the identity too, but cannot be a ROS parameter)
    extrinsic_base_lidar: Tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    # Allowed values (rdmnet_core.config_io; every one also finite). 0 only where a comment above gives it a meaning
    # ("0 = none / no crop / no bound / off"); elsewhere 0 would silently disable what the setting controls.
    RANGES: ClassVar[Dict[str, Range]] = {
        "keyframe_distance": Range(gt=0),
        "keyframe_rotation_deg": Range(gt=0, le=180),  # a rotation angle is at most 180 deg: above, never reached
        "keyframe_buffer_size": Range(ge=1),
        "keyframe_history": Range(ge=1),  # the deque keeps at least one anyway
        "pose_history": Range(ge=0),
        "voxel_size": Range(ge=0),
        "min_range": Range(ge=0),
        "max_range": Range(ge=0),
        "max_abs_coordinate": Range(ge=0, le=1e12),  # the voxel keys' own bound
        "min_points": Range(ge=1),  # an empty cloud is never registered
        "min_inliers": Range(ge=0),  # 0: no inlier check
        "min_confidence": Range(ge=0, le=1),
        "prior_translation_tolerance": Range(gt=0),
        "prior_rotation_tolerance_deg": Range(gt=0),
        "max_acceleration": Range(ge=0),  # 0: the tolerance does not grow with time
        "max_angular_acceleration_deg": Range(ge=0),
        "confirm_translation": Range(ge=0),  # 0: recoveries never confirm a rejected tracked answer
        "confirm_rotation_deg": Range(ge=0),
        "velocity_smoothing": Range(ge=0, lt=1),  # 1 would freeze the prior's velocity forever
        "max_speed": Range(gt=0),
        "max_angular_rate_deg": Range(gt=0),
        "degraded_reanchor_after": Range(ge=0),  # 0: re-anchor by distance only
        "degraded_keyframe_stretch": Range(gt=0),
        "scale_reference_range": Range(ge=0),  # 0: off
        "scale_exponent": Range(ge=1, le=4),  # below 1 a small scene would shrink less than its range
        "min_scale": Range(gt=0, le=1),  # the sizes are never scaled up
        "full_resolution_min_scale": Range(ge=0, le=1),  # a scale is at most 1
        "still_window": Range(ge=0),  # 0: off; 1 would call every single step still (StillDetector needs 2)
        "still_range_ratio": Range(gt=0, le=0.1),
        "still_rotation_deg": Range(gt=0, le=10),
        "max_pending_jobs": Range(ge=1),  # 0 would skip every network edge
        "network_niceness": Range(ge=0, le=19),  # nice(2)'s range
        "fit_radius": Range(gt=0),
        "min_fit": Range(ge=0, le=1),  # a fraction of points; 0: any fit
        "edge_fit_margin": Range(ge=0, le=1),  # 0: any better fit wins
        "disagreement_m": Range(gt=0),
        "disagreement_deg": Range(gt=0),
        "recovery_max_correction_m": Range(gt=0),
        "recovery_max_correction_deg": Range(gt=0),
        "recovery_yaw_hypotheses_deg": Range(ge=-180, le=180),  # each; () = none
        "heal_references": Range(ge=0, le=20),  # each a kept cloud (~30k points): memory stays bounded
        "heal_max_attempts": Range(ge=1),
        "heal_min_interval_s": Range(ge=0),  # 0: every new keyframe
        "gap_factor": Range(gt=1),  # <= 1 would make every step above the median a gap
        "min_gap_s": Range(ge=0),  # 0: gap_factor alone decides
        "max_prior_dt": Range(gt=0),
        "stamp_jump_back_s": Range(gt=0),
        "prior_tolerance_cap_m": Range(ge=0),  # 0: no growth, as max_acceleration 0
        "prior_tolerance_cap_deg": Range(ge=0),
        "sigma_translation": Range(gt=0),  # a covariance must stay positive definite
        "sigma_rotation_deg": Range(gt=0),
        "min_quality": Range(gt=0, le=1),  # variance / quality: 0 would be infinite
        "degraded_inflation": Range(ge=1),  # a degraded step is never more certain than a good one
        "extrinsic_base_lidar": Range(),  # each number; its shape is parse_extrinsic's
    }

    def __post_init__(self) -> None:
        check_ranges(self)  # first: the checks below assume finite numbers
        if self.prior_mode not in PRIOR_MODES:
            raise ValueError(f"prior_mode {self.prior_mode!r} not in {PRIOR_MODES}")
        parse_extrinsic(self.extrinsic_base_lidar)  # validate early
        if isinstance(self.deskew, bool):
            self.deskew = DeskewConfig(enabled=self.deskew)
        elif isinstance(self.deskew, dict):  # dataclasses.asdict() round trips
            self.deskew = DeskewConfig(**self.deskew)
        if isinstance(self.local_map, dict):
            self.local_map = LocalMapTrackerConfig(**self.local_map)
        if self.edge_mode not in EDGE_MODES:
            raise ValueError(f"edge_mode {self.edge_mode!r} not in {EDGE_MODES}")
        if self.tracker not in TRACKERS:
            raise ValueError(f"tracker {self.tracker!r} not in {TRACKERS}")
        if self.still_window == 1:  # one pose says nothing of still vs slow
            raise ValueError("still_window must be 0 (off) or >= 2 scans")
        from ..recovery import GLOBAL_METHODS  # (imports neither torch nor KISS-Matcher)

        self.recovery_global_methods = tuple(self.recovery_global_methods)
        bad = [m for m in self.recovery_global_methods if m not in GLOBAL_METHODS]
        if bad or not self.recovery_global_methods:
            raise ValueError(f"recovery_global_methods must be a non-empty list of {GLOBAL_METHODS}, "
                             f"got {list(self.recovery_global_methods)}")


def parse_extrinsic(values: Optional[Sequence[float]]) -> np.ndarray:
    """4x4 ``T_base_lidar`` from 0, 6 (x y z roll pitch yaw, rad), 7 (x y z qx qy qz qw) or 16 (row-major) numbers."""
    if values is None or len(values) == 0:
        return np.eye(4)
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 6:
        return make_transform(Rotation.from_euler("xyz", v[3:]).as_matrix(), v[:3])
    if v.size == 7:
        if not np.isclose(np.linalg.norm(v[3:]), 1.0, atol=1e-3):
            raise ValueError(f"extrinsic quaternion {v[3:].tolist()} is not unit length")
        return from_quaternion_xyzw(v[3:] / np.linalg.norm(v[3:]), v[:3])
    if v.size == 16:
        T = v.reshape(4, 4)
        R = T[:3, :3]
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
                and np.allclose(T[3], [0, 0, 0, 1])):
            raise ValueError("extrinsic 4x4 is not a rigid transform")
        return T.copy()
    raise ValueError(f"extrinsic needs 0, 6, 7 or 16 numbers, got {v.size}")


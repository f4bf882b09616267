# Parameters of rdmnet_node, every one with its default: `rdmnet config --node` prints this file,
# generated from the code's dataclasses (`rdmnet config --write` rewrites it). Use:
# ros2 run rdmnet_ros rdmnet_node --ros-args --params-file config/rdmnet_ros.yaml
# Groups are dotted ROS names (odometry.keyframe_distance, registrar.icp.max_iterations, ...).
# Units: metres, radians unless a name says _deg, seconds (REP-103). Every number must be finite and
# within its [range: ...]; the node refuses to start otherwise, naming every bad parameter.
rdmnet_node:
  ros__parameters:
    input_topic: /points  # sensor_msgs/PointCloud2, sensor-data QoS (best effort)
    odom_frame: odom  # REP-105 parent of the published pose and of the TF
    base_frame: base_link  # REP-105 child: the robot body
    publish_tf: true  # broadcast odom -> base_link on /tf (needs tf2_ros; logged when absent)
    invert_tf: false  # broadcast base_link -> odom instead (when another node owns base_link's parent)
    queue_depth: 1  # scans waiting for inference; when full the oldest is dropped and counted [range: >= 1]
    path_max_poses: 10000  # rdmnet/path keeps the newest N poses [range: >= 1]
    # s between rdmnet/path messages (steady clock; only when the path changed). A 10000-pose Path costs ~75 ms to
    # build and serialize in Python, too much to repeat for every scan.
    path_period: 0.5  # [range: > 0]
    diagnostics_period: 1.0  # s between /diagnostics messages (steady clock, also under use_sim_time) [range: > 0]
    stale_timeout: 5.0  # s without a cloud before diagnostics report STALE [range: > 0]
    # With use_sim_time: a /clock jump backwards (the bag is played again) resets the odometry, instead of every
    # following scan being skipped as "stamp_not_increasing".
    reset_on_time_jump: true
    # numpy / scipy OpenBLAS threads of the node process (0: the library default, every core). The per-scan math is
    # small and OpenBLAS's idle workers spin: 144 -> 71 ms of CPU per scan with 1, the same wall time
    # (rdmnet_core/threads.py); that spinning core is the one the network's process and the driver need.
    blas_threads: 1  # [range: >= 0]
    odometry:
      # Keyframes
      keyframe_distance: 10.0  # m (the paper's pair spacing) [range: > 0]
      keyframe_rotation_deg: 30.0  # [range: (0, 180]]
      keyframe_lookahead: true  # promote one scan early when the next would exceed the distance
      keyframe_buffer_size: 3  # keyframe clouds kept (only the newest is registered against) [range: >= 1]
      keyframe_history: 100000  # keyframe poses kept for keyframe_poses() (4x4 each; capped) [range: >= 1]
      pose_history: 0  # scan poses kept for trajectory(); 0 = none (sinks stream them instead) [range: >= 0]
      # Preprocessing of every scan before registration (the keyframe cloud is kept in this form)
      voxel_size: 0.3  # m; 0 = no downsampling [range: >= 0]
      min_range: 0.0  # m; 0 = no near crop [range: >= 0]
      max_range: 0.0  # m; 0 = no far crop [range: >= 0]
      # m; points with any |coordinate| beyond it are dropped (counted in stats "points_dropped") before the voxel
      # filter: finite garbage (a corrupt driver packet, 3e38) must not reach the voxel keys or the registrar.
      # 1000 m is 4x the range of any automotive LiDAR; 0 = no bound (except 1e12 m, which the voxel keys need).
      max_abs_coordinate: 1000.0  # [range: [0, 1e+12]]
      min_points: 100  # after preprocessing; fewer -> skip "too_few_points" [range: >= 1]
      # Motion prior
      prior_mode: auto  # auto: the prior as initial_guess | pretransform: the scan moved by it | none
      # Failure detection
      min_inliers: 10  # [range: >= 0]
      min_confidence: 0.0  # in [0, 1] [range: [0, 1]]
      # Deviation from the prior allowed: tolerance (registration noise + velocity noise) plus what the vehicle can
      # do on its own over the time t since the last good estimate, a t^2 / 2 (so recovery after a long degraded
      # stretch, when the prior has drifted, is not itself rejected).
      prior_translation_tolerance: 0.5  # m [range: > 0]
      prior_rotation_tolerance_deg: 2.0  # [range: > 0]
      max_acceleration: 10.0  # m/s^2 (~1 g) [range: >= 0]
      max_angular_acceleration_deg: 180.0  # deg/s^2 [range: >= 0]
      # A local-map answer rejected only by that tolerance (a turn begun harder than max_angular_acceleration_deg:
      # a handheld sensor, a robot spinning up) is kept when the network's recovery of the scan lands within these
      # of it: the pose is then the map's registration, not the recovery's scan-to-scan one, and no keyframe is
      # forced (replay / sync; live, the scan waits for no recovery). Right answers agreed within 2.5 cm / 0.09 deg
      # (real seq 00 under a far too tight prior, the simulated indoor turns); at a real seq 00 turn after a 0.8 s
      # gap a tracked answer 8.9 cm / 0.18 deg from the network's ended 0.30 m / 1.1 deg off once its keyframe edge
      # was registered again (the recovery's: 5 cm / 0.38 deg). 0 = off.
      confirm_translation: 0.05  # m [range: >= 0]
      confirm_rotation_deg: 0.25  # [range: >= 0]
      velocity_smoothing: 0.5  # prior velocity = s * previous + (1 - s) * latest pose delta; 0 = latest only [range: [0, 1)]
      max_speed: 60.0  # m/s, physical plausibility check applied even before the prior is established [range: > 0]
      max_angular_rate_deg: 180.0  # deg/s [range: > 0]
      # While degraded, re-anchor the keyframe on the prior's pose after this many consecutive degraded scans, or
      # once the prior is this x keyframe_distance from the keyframe: registration then resumes against a recent
      # cloud, over a short step that also re-measures the velocity the prior runs on.
      degraded_reanchor_after: 3  # [range: >= 0]
      degraded_keyframe_stretch: 1.5  # [range: > 0]
      # Motion compensation of every scan before tracking and the network (rdmnet_core.deskew): per-point time from
      # the message's time field, else from the beam azimuth; the pose is at the sweep's reference instant
      # (``deskew.reference``: the message stamp by default, so every output keeps the input stamp; start / middle /
      # end move it into the sweep). ``deskew: false`` in YAML switches it off.
      deskew:
        enabled: true
        time_source: auto
        reference: stamp
        sweep_period: 0.1  # [range: (0, 1]]
        rotation: cw
        start_angle_deg: 180.0  # [range: [-360, 360]]
        stamp_angle_deg: 0.0  # [range: [-360, 360]]
        min_field_span: 0.0001  # [range: >= 0]
        max_field_span: 1.0  # [range: > 0]
        refine: false
        rotation_rate: auto
        last_step_max_interval: 0.2  # [range: > 0]
      # Engine v2 (see the module docstring): a tracker tracks every scan; the network registers keyframe pairs and
      # recovers.
      # network_every_scan: the registrar registers every scan instead (the v1 engine; for GPUs that keep up).
      network_every_scan: false
      # What tracks every scan (issue #31). local_map: rdmnet_core.tracking.LocalMapTracker, the scan against a voxel
      # map of the recent tracked scans (sizes from the scan's median range), seeded by the motion prior; its "still"
      # state (the sensor standing) stops keyframe promotion and recovery. keyframe: GICP of the scan against the
      # newest keyframe's cloud (the default before issue #31: docs/engine.md "Which tracker" has both measured).
      # Keyframes, the network's edges and the acceptance checks are the same. Unused with network_every_scan.
      tracker: local_map
      # tracker local_map: its settings (rdmnet_core.tracking.LocalMapTrackerConfig; a size of 0 is derived from the
      # first scan's median range).
      local_map:
        voxel_size: 0.0  # m, map voxels; 0 = voxel_range_ratio x the first scan's median range [range: [0, 20]]
        voxel_range_ratio: 0.32  # 3.1 m on KITTI streets, 1.2 m in the 3.8 m-median indoor pair [range: (0, 2]]
        min_voxel_size: 0.05  # m, clamp of the derived voxel [range: > 0]
        max_voxel_size: 4.0  # m [range: > 0]
        source_resolution: 0.0  # m, voxel grid of each registered scan; 0 = voxel x source_voxel_ratio [range: >= 0]
        source_voxel_ratio: 0.1  # >= the refinement's resolution (0.15 x 0.5): one cloud for both steps [range: (0, 1]]
        num_neighbors: 20  # points per covariance [range: >= 3]
        max_source_points: 12000  # the derived source resolution grows until the first scan keeps this many [range: >= 0]
        min_range: 0.3  # m, nearer points dropped (and min_range_ratio x median range) [range: >= 0]
        max_range: 0.0  # m, farther points dropped; 0 = no limit [range: >= 0]
        max_correspondence_distance: 0.0  # m; 0 = adaptive, from the recent corrections [range: >= 0]
        adaptive_window: 20  # corrections kept for the adaptive distance [range: >= 1]
        adaptive_multiplier: 3.0  # sigmas of the adaptive distance [range: > 0]
        max_correspondence_voxels: 2.0  # ceiling of the adaptive distance, in voxels [range: >= 1]
        max_iterations: 30  # [range: >= 1]
        num_threads: 1  # one: deterministic reductions, and the 2-core target machine is shared [range: >= 1]
        map_horizon: 50  # insertions after which an unobserved voxel is dropped [range: >= 1]
        map_clear_cycle: 10  # insertions between two passes dropping such voxels (1: exact, ~4x the cost) [range: >= 1]
        still_window: 5  # scans of the still detector (0.5 s at 10 Hz) [range: >= 2]
        still_translation: 0.0  # m over the window; 0 = still_range_ratio x median range, clamped to [1, 5] cm [range: >= 0]
        still_range_ratio: 0.005  # [range: (0, 0.1]]
        still_rotation_deg: 0.2  # deg over the window [range: (0, 10]]
        update_map_while_still: false  # insert still scans anyway
        min_points: 100  # valid points below which a scan is skipped (counted, logged) [range: >= 3]
        min_range_ratio: 0.1  # x median range: a robot's own body within ~2 m [range: [0, 0.5]]
        refine_voxel_ratio: 0.15  # fine map voxel / voxel; 0 = no refinement [range: [0, 1]]
        refine_source_ratio: 0.5  # fine source resolution / fine voxel [range: (0, 1]]
        refine_always: true  # refine every scan (false: only while the sensor is slow)
      # A new keyframe's tracked edge is registered again by GICP of the scan against the previous keyframe at full
      # resolution, from the tracked answer; it replaces the tracked edge unless it fits worse (matching.py). Measured
      # with local_map (KITTI drift %): the real seq 00 scans 0.85 against 1.11 (elevation-corrected 0.52 against
      # 0.71), simulated KITTI 06 at 10 Hz 0.077 against 0.052, VLP-16 0.38 against 0.20; the tracker keyframe
      # needs it (its source is coarse). Live it goes with the network's edge job (not on the tracking thread; without
      # a network, after the pose is published).
      full_resolution_edges: true
      # tracker local_map: the full-resolution edges only in scenes of at least this tracking scale (the first scan's,
      # by the rule below; 1 = street-sized, a median range of scale_reference_range or more; 0 = everywhere). In
      # smaller scenes the local map holds the whole scene and its chain of scan-to-map poses is the better edge.
      # Against the exact poses of the simulated room, per keyframe edge (median rotation error, worst translation):
      # OS1-64 tracked 0.015 deg / 0.40 cm, full resolution 0.035 deg / 1.7 cm; VLP-16 0.057 / 1.2 against 0.109 /
      # 3.7. 10 m-segment RPE without (with) them: room VLP-16 0.11 (0.36) %, OS1-64 0.03 (0.10) %, corridor VLP-16
      # 0.35 (0.44) %, OS1-64 0.04 (0.11) %. The real seq 00 scans (scale 1) keep them: 0.85 % with, 1.24 % without
      # (0.97 % with the two answers averaged).
      full_resolution_min_scale: 1.0  # [range: [0, 1]]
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
      scale_reference_range: 6.0  # m [range: >= 0]
      scale_exponent: 2.0  # [range: [1, 4]]
      min_scale: 0.25  # [range: (0, 1]]
      # tracker keyframe, still: still_window registered poses within still_range_ratio x the median range (clamped
      # to [1, 5] cm) and still_rotation_deg of the first are a sensor standing still, until one leaves those bounds
      # around where it stopped (rdmnet_core.tracking.StillState). While still the pose is the mean of the window's
      # registrations, nothing is promoted, and a failed registration keeps that pose instead of starting a recovery.
      # still_window 0 = off.
      still_window: 5  # [range: >= 0]
      still_range_ratio: 0.005  # [range: (0, 0.1]]
      still_rotation_deg: 0.2  # [range: (0, 10]]
      # sync: keyframe edges and recoveries run inside process() (replay: deterministic, nothing dropped);
      # async: on a worker thread, applied when they finish; process: the same in a child process holding its own
      # copy of the network (the live node: tracking never waits for the network, nor for the interpreter lock).
      edge_mode: process
      max_pending_jobs: 4  # async / process backlog bound; an edge beyond it keeps the tracking edge (counted) [range: >= 1]
      # async / process: niceness (0-19) of the network's thread or process. Tracking is the real-time path and gets
      # the CPU first; the network takes what is left (on a CPU that is short of cores, edges then lag or are skipped,
      # counted, instead of every scan waiting). 0 = the engine's own priority. Live node on the 2-core CPU measured:
      # 65 % of the scans answered at 0, 78 % at 10, 89 % at 19 (README, "Live node at sensor rate").
      network_niceness: 19  # [range: [0, 19]]
      fit_radius: 0.3  # m, rdmnet_core.fit: the one measure of fit every candidate is scored by [range: > 0]
      min_fit: 0.2  # below it a registration is no alignment at all (lost tracking, failed recovery) [range: [0, 1]]
      # A network edge replaces the tracking edge only when it fits better by this much (noise of the score between
      # two answers in the same basin: ~0.005; on the real seq 00 scans a +0.013 win made the chain slightly worse).
      edge_fit_margin: 0.02  # [range: [0, 1]]
      # Tracking and network edges further apart than this are a disagreement (counted and reported).
      disagreement_m: 0.3  # [range: > 0]
      disagreement_deg: 1.0  # [range: > 0]
      # Recovery accepts a network answer only when GICP from it moves it less than this (two methods agree).
      recovery_max_correction_m: 1.0  # [range: > 0]
      recovery_max_correction_deg: 3.0  # [range: > 0]
      # Against the newest keyframe, recovery also tries the keyframe pre-rotated by these yaws (deg): turns beyond
      # the network's +-45 deg training range, one network call each.
      recovery_yaw_hypotheses_deg: [35.0, -35.0]  # [range: [-180, 180]]
      # When those tries fail, global registration (rdmnet_core.recovery: KISS-Matcher, then the network from yaw
      # hypotheses round the circle, each verified by GICP and the fit) against the last accepted scan and the newest
      # keyframe: the heading no longer matters (real seq 00: 82 deg over 14 m inside a 1.7 s gap).
      recovery_global: true
      recovery_global_methods: [kiss_matcher, network]  # "network" only with one
      # Healing: when recovery failed and the keyframe was re-anchored on the prior, the last keyframes (and the last
      # accepted scan) from before the gap are kept, up to this many, and later keyframes are registered against them
      # globally; an answer moves the chain after the gap in one step. 0 = no healing.
      heal_references: 3  # [range: [0, 20]]
      heal_max_attempts: 10  # new keyframes tried per gap before the old references are given up [range: >= 1]
      heal_min_interval_s: 1.0  # stream time between two attempts (each costs ~0.5-2 s of CPU) [range: >= 0]
      # A gap in the data: a stamp step over gap_factor x the typical step of the stream (the median of the last
      # steps; so a regular 1.25 Hz log is no gap) and over min_gap_s. Over a gap the network recovers without the
      # prior. The prior is never extrapolated over more than max_prior_dt.
      gap_factor: 3.0  # [range: > 1]
      min_gap_s: 0.5  # [range: >= 0]
      max_prior_dt: 3.0  # s [range: > 0]
      # A stamp this far before the last one is a restarted stream (recovery); a smaller step back is out of order
      # and skipped.
      stamp_jump_back_s: 1.0  # [range: > 0]
      # The prior tolerance's growth with time (a t^2 / 2 term) is capped: a wrong answer of metres and tens of
      # degrees never passes, whatever dt.
      prior_tolerance_cap_m: 1.5  # [range: >= 0]
      prior_tolerance_cap_deg: 8.0  # [range: >= 0]
      # Covariance model (registration of a scan against its keyframe at confidence 1)
      sigma_translation: 0.05  # m [range: > 0]
      sigma_rotation_deg: 0.2  # [range: > 0]
      min_quality: 0.05  # floor of the quality factor (variance grows as 1 / quality) [range: (0, 1]]
      degraded_inflation: 100.0  # variance factor of a degraded step [range: >= 1]
      # T_base_lidar: [x, y, z, roll, pitch, yaw] (m, rad, fixed axes XYZ), [x, y, z, qx, qy, qz, qw] or 16 row-major
      # numbers ([] is the identity too, but cannot be a ROS parameter)
      extrinsic_base_lidar: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # [range: finite]
    registrar:
      kind: rdmnet  # rdmnet | icp
      checkpoint: ''  # RDMNet weights; empty = the shipped default model
      model_config: ''  # RDMNet architecture YAML; empty = inferred from the checkpoint
      device: auto  # auto | cpu | cuda | cuda:N (RDMNet only)
      # The GICP that tracks every scan (make_tracker), and the registrar itself when kind: icp. Its source is
      # downsampled to 1 m (26k points at 0.3 m, 5.8k at 1 m: ~110 -> ~35 ms per HDL-64E scan on the 2-core CPU
      # measured); the engine registers each new keyframe's edge again at full resolution, and only those edges
      # chain, so the drift stays that of full-resolution tracking (README, "Tracking at sensor rate").
      icp:
        registration_type: GICP  # GICP | PLANE_ICP | ICP
        downsampling_resolution: 0.3  # m; the 0.3 m voxels of the RDMNet KITTI setting [range: > 0]
        source_resolution: 1.0  # m; a source coarser than the reference (0: the same; see registrar.icp) [range: >= 0]
        max_correspondence_distance: 1.0  # m [range: > 0]
        num_neighbors: 20  # for covariance / normal estimation [range: >= 3]
        max_iterations: 50  # [range: >= 1]
        # One thread keeps the optimisation's reductions in a fixed order: the engine is deterministic for a given input.
        num_threads: 1  # [range: >= 1]
        # Threads of the k-d tree and the per-point covariances (0 = every core). Each point's covariance is computed on
        # its own, so the result is the same for any count (tested); the downsampling, whose point order would change,
        # always runs on one thread. One by default: on the 2-core CPU measured, with the player and the network busy,
        # two OpenMP threads made the live node's tracking slower (p50 73 -> 120 ms), not faster.
        preprocess_threads: 1  # [range: >= 0]
      refine:
        enabled: true
        gicp:
          registration_type: GICP  # GICP | PLANE_ICP | ICP
          downsampling_resolution: 0.3  # m; the 0.3 m voxels of the RDMNet KITTI setting [range: > 0]
          source_resolution: 0.0  # m; a source coarser than the reference (0: the same; see registrar.icp) [range: >= 0]
          max_correspondence_distance: 0.5  # m [range: > 0]
          num_neighbors: 20  # for covariance / normal estimation [range: >= 3]
          max_iterations: 30  # [range: >= 1]
          # One thread keeps the optimisation's reductions in a fixed order: the engine is deterministic for a given input.
          num_threads: 1  # [range: >= 1]
          # Threads of the k-d tree and the per-point covariances (0 = every core). Each point's covariance is computed on
          # its own, so the result is the same for any count (tested); the downsampling, whose point order would change,
          # always runs on one thread. One by default: on the 2-core CPU measured, with the player and the network busy,
          # two OpenMP threads made the live node's tracking slower (p50 73 -> 120 ms), not faster.
          preprocess_threads: 1  # [range: >= 0]
        # A refinement that moves the seed further than this did not converge to the same basin: keep the seed.
        max_correction_m: 1.0  # [range: > 0]
        max_correction_deg: 5.0  # [range: (0, 180]]

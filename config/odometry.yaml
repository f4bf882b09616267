# Odometry engine defaults (rdmnet_core.odometry.OdometryConfig and rdmnet_core.registrars.RegistrarConfig).
# `rdmnet replay --config FILE` and the ROS node read the same two sections; unknown keys are rejected.
odometry:
  keyframe_distance: 10.0          # m: the ~10 m pair spacing RDMNet is trained on
  keyframe_rotation_deg: 30.0      # also promote after this much rotation
  keyframe_lookahead: true         # promote one scan early so no pair exceeds keyframe_distance (KITTI "minus one")
  keyframe_buffer_size: 3          # keyframe clouds kept in memory
  keyframe_history: 100000         # keyframe poses kept (4x4 each)
  pose_history: 0                  # scan poses kept in the engine (0: sinks stream them)
  voxel_size: 0.3                  # m: the KITTI preprocessing of RDMNet (0 = off)
  min_range: 0.0                   # m (0 = off)
  max_range: 0.0                   # m (0 = off)
  max_abs_coordinate: 1000.0       # m: points beyond it are dropped and counted (finite garbage); 0 = only the voxel-key bound
  min_points: 100                  # after preprocessing; fewer -> skipped "too_few_points"
  prior_mode: auto                 # auto | pretransform | none
  min_inliers: 10
  min_confidence: 0.0
  # allowed deviation from the constant-velocity prior: tolerance + a t^2 / 2, t = time since the last good estimate
  prior_translation_tolerance: 0.5 # m
  prior_rotation_tolerance_deg: 2.0
  max_acceleration: 10.0           # m/s^2
  max_angular_acceleration_deg: 180.0  # deg/s^2
  velocity_smoothing: 0.5          # prior velocity = s * previous + (1 - s) * latest
  max_speed: 60.0                  # m/s
  max_angular_rate_deg: 180.0      # deg/s
  degraded_reanchor_after: 3        # consecutive degraded scans before the keyframe is re-anchored on the prior
  degraded_keyframe_stretch: 1.5   # ... or once the prior is this x keyframe_distance from the keyframe
  sigma_translation: 0.05          # m, scan-to-keyframe registration at confidence 1
  sigma_rotation_deg: 0.2
  min_quality: 0.05
  degraded_inflation: 100.0
  deskew:                          # motion compensation of every scan (rdmnet_core.deskew); `deskew: false` = off
    enabled: true
    time_source: auto              # auto: the time field, else the azimuth (unless the source's scans are compensated) | field | azimuth | off
    reference: middle              # pose instant within the sweep: start | middle | end (KITTI, the simulator: middle = the stamp)
    sweep_period: 0.1              # s, for azimuth-derived times
    rotation: cw                   # the head's turn seen from above (Velodyne, Ouster: cw)
    start_angle_deg: 180.0         # azimuth where the sweep starts (behind the vehicle)
    stamp_angle_deg: 0.0           # azimuth the head faces at the scan stamp
    min_field_span: 0.0001         # s: a time field spanning less (zeros) or more is treated as absent
    max_field_span: 1.0
    refine: true                   # deskew again with the sweep's own tracked motion and track once more (+1 GICP per scan)
  network_every_scan: false        # true: the network registers every scan (the v1 engine; GPUs that keep up)
  edge_mode: sync                 # sync: in line (deterministic) | async: worker thread | process: the network in its own process
  max_pending_jobs: 4              # async backlog bound; an edge beyond it keeps the tracking edge (counted)
  fit_radius: 0.3                  # m: the measure of fit every candidate edge is scored by (rdmnet_core.fit)
  min_fit: 0.2                     # below it a registration is no alignment at all
  edge_fit_margin: 0.02            # a network edge must fit this much better to replace the tracking edge
  disagreement_m: 0.3              # tracking vs network edge beyond this: a disagreement (counted); within it tracking is kept
  disagreement_deg: 1.0
  recovery_max_correction_m: 1.0   # recovery: GICP from the network answer must agree within this
  recovery_max_correction_deg: 3.0
  recovery_yaw_hypotheses_deg: [35.0, -35.0]  # recovery: yaw pre-rotations tried against the newest keyframe
  gap_factor: 3.0                  # a stamp step over gap_factor x the stream's typical step (and min_gap_s) is a gap
  min_gap_s: 0.5                   # s
  max_prior_dt: 3.0                # s: the prior is never extrapolated further
  stamp_jump_back_s: 1.0           # s: a stamp this far back is a restarted stream (recovery), less is skipped
  prior_tolerance_cap_m: 1.5       # m: cap of the t^2 / 2 growth of the prior tolerance
  prior_tolerance_cap_deg: 8.0
  extrinsic_base_lidar: []         # [] | [x,y,z,roll,pitch,yaw] | [x,y,z,qx,qy,qz,qw] | 16 row-major
registrar:
  kind: rdmnet                     # rdmnet (the product) | icp (small_gicp baseline)
  checkpoint: ""                   # empty: the shipped default model
  model_config: ""
  device: auto
  icp:
    registration_type: GICP
    downsampling_resolution: 0.3
    max_correspondence_distance: 1.0
    num_neighbors: 20
    max_iterations: 50
    num_threads: 1                 # 1 keeps results bit-identical run to run
  refine:
    enabled: true                  # GICP from the network's answer (network registrar only); replay reports both
    gicp:
      registration_type: GICP
      downsampling_resolution: 0.3
      max_correspondence_distance: 0.5
      num_neighbors: 20
      max_iterations: 30
      num_threads: 1
    max_correction_m: 1.0
    max_correction_deg: 5.0

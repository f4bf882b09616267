# Parameters of rdmnet_node, every one with its default (ros2 run rdmnet_ros rdmnet_node --ros-args
# --params-file config/rdmnet_ros.yaml). Units: metres, radians unless a name says _deg, seconds (REP-103).
# Nested groups are dotted ROS parameter names: odometry.keyframe_distance, icp.max_iterations, ...
rdmnet_node:
  ros__parameters:
    # --- topics and frames (REP-105) ---
    input_topic: /points          # sensor_msgs/PointCloud2, sensor-data QoS (best effort)
    odom_frame: odom              # parent frame of rdmnet/odometry and of the TF
    base_frame: base_link         # child frame: the robot body
    # T_base_lidar: [x, y, z, roll, pitch, yaw] (fixed axes XYZ), [x, y, z, qx, qy, qz, qw] or 16 row-major numbers
    base_to_lidar: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    publish_tf: true              # broadcast odom -> base_link (needs tf2_ros; logged when absent)
    invert_tf: false              # broadcast base_link -> odom instead (base_link already has a parent)
    # --- live behaviour ---
    queue_depth: 1                # scans waiting for inference; when full the oldest is dropped and counted
    path_max_poses: 10000         # rdmnet/path keeps the newest N poses
    path_period: 0.5              # s between rdmnet/path messages (when it changed; steady clock)
    diagnostics_period: 1.0       # s between /diagnostics messages (steady clock, also under use_sim_time)
    stale_timeout: 5.0            # s without a cloud before diagnostics report STALE
    reset_on_time_jump: true      # use_sim_time: /clock jumping back (bag played again) resets the odometry
    # --- registration ---
    registrar: rdmnet             # rdmnet (learned network) | icp (small_gicp baseline, needs no weights)
    checkpoint: ''                # RDMNet weights (.pth); empty = the shipped default model
    model_config: ''              # RDMNet architecture YAML; empty = inferred from the checkpoint
    device: auto                  # auto (CUDA when available) | cpu | cuda | cuda:N
    icp:                          # the "icp" registrar
      registration_type: GICP     # GICP | PLANE_ICP | ICP
      downsampling_resolution: 0.3
      max_correspondence_distance: 1.0
      num_neighbors: 20
      max_iterations: 50
      num_threads: 1              # 1 = deterministic (fixed reduction order)
    refine:                       # GICP refinement of each network registration (not of registrar icp)
      enabled: true
      gicp:
        registration_type: GICP
        downsampling_resolution: 0.3
        max_correspondence_distance: 0.5
        num_neighbors: 20
        max_iterations: 30
        num_threads: 1
      max_correction_m: 1.0       # a larger correction left the seed's basin: the seed is kept
      max_correction_deg: 5.0
    # --- odometry engine (rdmnet_core.odometry.OdometryConfig) ---
    odometry:
      keyframe_distance: 10.0     # m: a scan this far from the keyframe becomes the next keyframe (paper: 10 m pairs)
      keyframe_rotation_deg: 30.0
      keyframe_lookahead: true    # promote one scan early when the next would pass keyframe_distance
      keyframe_buffer_size: 3
      keyframe_history: 100000    # keyframe poses kept for rdmnet/keyframes
      pose_history: 0
      voxel_size: 0.3             # m, preprocessing of every scan; 0 = none
      min_range: 0.0              # m; 0 = no near crop
      max_range: 0.0              # m; 0 = no far crop
      max_abs_coordinate: 1000.0       # m: points beyond it are dropped and counted (finite garbage); 0 = only the voxel-key bound
      min_points: 100             # fewer after preprocessing -> skipped as too_few_points
      prior_mode: auto            # auto | pretransform | none (constant-velocity motion prior)
      min_inliers: 10
      min_confidence: 0.0
      prior_translation_tolerance: 0.5  # m deviation from the constant-velocity prior ...
      prior_rotation_tolerance_deg: 2.0
      max_acceleration: 10.0      # ... plus a t^2 / 2 since the last good estimate (m/s^2)
      max_angular_acceleration_deg: 180.0  # deg/s^2
      velocity_smoothing: 0.5     # prior velocity = s * previous + (1 - s) * latest; 0 = latest only
      max_speed: 60.0             # m/s
      max_angular_rate_deg: 180.0
      degraded_reanchor_after: 3  # consecutive degraded scans before the keyframe is re-anchored on the prior
      degraded_keyframe_stretch: 1.5
      sigma_translation: 0.05     # m, covariance of a registration at confidence 1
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
        refine: false                  # the node: off, so that tracking keeps the sensor rate on a CPU (replay: true)
      network_every_scan: false        # true: the network registers every scan (the v1 engine; GPUs that keep up)
      edge_mode: process              # sync: in line (deterministic) | async: worker thread | process: the network in its own process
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

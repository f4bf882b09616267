# Small RDMNet: the architecture proposed for the shipped default model (trained by `rdmnet train`; it does NOT load
# the official weights). Same network structure as rdmnet_kitti.yaml; what changes and why (CPU budget < 1 s/pair):
#   * init_voxel_size 0.45 m (official 0.3): ~2x fewer stage-1 points; every stage voxel, conv radius and KPConv
#     sigma scales with it (0.9/1.8/3.6/7.2 m grids, 1.91 m first conv radius), so the receptive fields relative to
#     the grid are the official ones. Raw scans are voxelized at 0.45 m by the Registrar (inference.voxel_size null).
#   * widths of the golden reduced model (init_dim 16, RoFormer hidden 32, outputs 64): 16x fewer conv FLOPs.
#   * 2 (self, cross) pairs per RoFormer instead of 4.
#   * matching: 128 coarse correspondences (official 256), 64 points per patch (official 128), 50 Sinkhorn
#     iterations (official 100): 8x less fine-matching work, which dominates a CPU run at the official settings.
# Superpoints: ~200 per KITTI scan (stage-5 grid 7.2 m) instead of ~400; NMS radius scaled by 1.5 as the grid.
model:
  backbone:
    num_stages: 5
    init_voxel_size: 0.45
    kernel_size: 15
    base_radius: 4.25
    base_sigma: 2.0
    group_norm: 8
    input_dim: 1
    init_dim: 16
    output_dim: 64
    neighbor_limits: [65, 62, 68, 70, 80]  # radius / voxel ratio as official: similar neighbour counts
  roformer:
    input_dim: 512
    hidden_dim: 32
    output_dim: 64
    num_heads: 4
    num_layers: 2
    input_dim2: 64
    num_layers2: 2
    k2: null
  vote:
    enabled: true
    mlps: [128, 64]
    max_translate_range: [4.5, 4.5, 4.5]
    nms_radius: 3.6
    nms_neighbor_limit: null
  coarse_matching:
    num_correspondences: 128
    dual_normalization: true
  fine_matching:
    num_points_in_patch: 64
    num_sinkhorn_iterations: 50
    topk: 1
    acceptance_radius: 0.6
    mutual: false
    confidence_threshold: 0.0
    use_dustbin: true
    correspondence_threshold: 3
    num_refinement_steps: 5
    selection_radius: 0.9    # coarse-to-fine LGR: hypothesis chosen (and refined twice) at 0.9 m = the 0.6 m radius
    selection_steps: 2       # scaled with the voxel, as the training radii; then 4 steps at 0.6 m (model/lgr.py)
    plane_steps: 6           # then plane-to-plane Gauss-Newton over the same correspondences: removes the pull of
    plane_neighbours: 8      # sensor-fixed sampling on planes toward zero motion (model/lgr.py)
    plane_epsilon: 0.001
    plane_kernel: 0.1        # Geman-McClure at 0.1 m off the plane: a few wrong matches cannot decide the pose
inference:
  voxel_size: null
  estimator: lgr
  ransac:
    distance_threshold: 0.3
    num_points: 4
    num_iterations: 50000
    seed: 0
  min_points: 100
  min_nodes: 3
  inlier_radius: 0.6
  confidence_count_scale: 30.0
  min_inliers: 10
  num_threads: 0
  symmetric: true          # also register the swapped order, keep the likelier answer (2 network passes)
  yaw_hypotheses_deg: [60.0, -60.0]  # answers below the calibrated threshold: the source turned by these, again
  shift_hypotheses_m: [8.0, -8.0]    # and moved forward by these (a 10 m pair -> 2 m, a 0 m one -> 8 m: trained range)
  refine_passes: 1         # then the pair again from the answer (2 more passes): precise on nearly aligned pairs

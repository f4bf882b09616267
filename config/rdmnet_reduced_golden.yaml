# The reduced-width RDMNet of ../shared/golden (config_reduced.json, rdmnet_reduced_seed0.pth.tar): the official
# KITTI config with only the widths changed (marked "official ..."); voxel sizes, radii, depths, matching and LGR
# settings are unchanged. Used by the golden tests; 497 state-dict keys, 1,598,855 parameters.
model:
  backbone:
    num_stages: 5
    init_voxel_size: 0.3      # official data.voxel_size / backbone.init_voxel_size
    kernel_size: 15
    base_radius: 4.25         # conv radius stage 1 = 4.25 * 0.3 = 1.275 m (doubles per stage)
    base_sigma: 2.0           # KPConv sigma stage 1 = 2.0 * 0.3 = 0.6 m (doubles per stage)
    group_norm: 8             # official 32
    input_dim: 1
    init_dim: 16              # official 64
    output_dim: 64            # official 256
    # The official code calibrates these on its training set at start-up (80 % quantile of neighbour counts);
    # these are what that calibration gives on the KITTI demo scans, and what the golden data was made with.
    neighbor_limits: [65, 62, 68, 70, 80]
  roformer:                   # official section "thdroformer"
    input_dim: 512            # official 2048
    hidden_dim: 32            # official 128 (4 heads x 8 channels)
    output_dim: 64            # official 256
    num_heads: 4
    num_layers: 4             # 4 x (self, cross) in RoFormer #1
    input_dim2: 64            # official 256
    num_layers2: 4            # 4 x (self, cross) in RoFormer #2
    k2: null
  vote:                       # official section "Vote"
    enabled: true             # inference_use_vote
    mlps: [128, 64]           # official [512, 256]
    max_translate_range: [3.0, 3.0, 3.0]
    nms_radius: 2.4
    nms_neighbor_limit: null  # = neighbor_limits[-1], as the official NMS
  coarse_matching:
    num_correspondences: 256
    dual_normalization: true
  fine_matching:
    num_points_in_patch: 128
    num_sinkhorn_iterations: 100
    topk: 1
    acceptance_radius: 0.6
    mutual: false
    confidence_threshold: 0.0
    use_dustbin: true
    correspondence_threshold: 3
    num_refinement_steps: 5
inference:
  voxel_size: null            # initial voxelization of raw scans; null = backbone.init_voxel_size (0.3 m)
  estimator: lgr              # lgr | ransac
  ransac:                     # official "ransac" section (Open3D RANSAC of the reference evaluation)
    distance_threshold: 0.3
    num_points: 4
    num_iterations: 50000
    seed: 0
  min_points: 100
  min_nodes: 3
  inlier_radius: 0.6          # official eval.acceptance_radius
  confidence_count_scale: 30.0
  min_inliers: 10
  num_threads: 0

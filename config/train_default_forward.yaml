# Forward fine-tune (`tools/make_default_model.sh`): rdmnet_small.yaml from the previous release's weights (trained
# on simulated HDL-64E only), on simulated sequences of three sensors and the real KITTI seq 00 scans 0-69 (one pair
# in three, their ground truth refined by ICP), pairs in the training order only (earlier scan as source) at 6 / 10 /
# 12 m. The registrar covers the other order by symmetric registration (inference.symmetric); the bidirectional
# stages (train_default.yaml, train_default_stage2.yaml) registered both orders alike but coarser.
train:
  model_config: rdmnet_small.yaml
  data:
    train: []                  # sequence folders (KITTI layout, e.g. `rdmnet simulate` output); or --train
    val: []                    # or --val
    kitti_root: ""             # KITTI odometry root: sequences 00-05 train, 06-07 val
    cache_dir: ""              # "" = <output>/cache
    voxel_size: null           # null = the model's input voxel (0.45 m for rdmnet_small)
    pair_distance: 10.0
    pair_start_stride: 2       # training pairs start at every 2nd frame (overlapping): ~4x the official chain's
    bidirectional: false       # the training order only; Registrar.register covers the other (symmetric)
    extra_pair_distances: [6.0, 12.0]  # recovery registers pairs closer or farther than the 10 m keyframe spacing
    point_limit: 12000         # per cloud (official 30000): a 0.45 m KITTI scan has ~10-13k points
    val_point_limit: null
    icp_refine: measured       # real sequences: GT refined by ICP on the raw scans; simulated ones are exact
    num_workers: 1             # one worker builds the next pyramid while the step runs
  augment:
    enabled: true
    noise: 0.01
    rotation_factor: 0.125     # yaw U(0, 45 deg), signed by the ref/src choice: +-45 deg, beyond the rotation of
                               # any 10 m KITTI pair; the odometry engine pre-aligns with its motion prior anyway
    yaw_only: true             # official: any 3D rotation; LiDAR pairs only need yaw, cheaper to learn
    scale_min: 0.8
    scale_max: 1.2
    shift: 2.0
  loss:
    coarse_weight: 1.0
    gap_weight: 5.0
    n2p_weight: 1.0
    p2p_weight: 1.0
    n2n_weight: 1.0
    vote_weight: 1.0
    positive_overlap: 0.1
    positive_margin: 0.1
    negative_margin: 1.4
    positive_optimal: 0.1
    negative_optimal: 1.4
    log_scale: 40.0
    gap_gamma: 0.5
    positive_radius: 0.9       # official 0.6 = 2 x 0.3 m voxel; scaled with the 0.45 m voxel of rdmnet_small
    n2n_radius: 1.8            # official 1.2, same scaling
    vote_mask_sq_distance: 5.4 # official 2.4 m^2, x 1.5^2
  targets:
    num_targets: 64            # GT patch pairs per step into Sinkhorn (official 128)
    overlap_threshold: 0.1
  optim:
    lr: 1.0e-4                 # half of the bidirectional stage 1's; new sensors and real scans, not new skills
    weight_decay: 1.0e-6
    lr_decay: 0.95
    lr_decay_steps: 500        # short CPU runs: decay per 500 steps (official: per 4 epochs)
    grad_clip: 0.0
    scale_lr_by_world_size: true
  seed: 7351
  max_epochs: 1000
  max_steps: 0
  time_budget_s: 0.0
  checkpoint_every: 25
  val_every: 500
  val_max_pairs: 40
  log_every: 1
  sinkhorn_iterations: null    # null = the model's (50)

# Override for `rdmnet replay --config` / `rdmnet compare --config`: track every scan against a rolling local map
# (rdmnet_core.tracking.LocalMapTracker, small_gicp's Gaussian voxel map) instead of the newest keyframe's cloud.
# Measured (docs/results/tracker_choice.json, docs/engine.md "Which tracker"): better with sparse sensors (VLP-16
# streets 0.23 % against 0.53 %) and in enclosed scenes (a parking garage 0.05-0.20 % against 0.29-0.57 %), worse
# on 64-beam streets (simulated KITTI 06 at 10 Hz 0.098 % against 0.080 %, the real KITTI seq 00 scans 1.03 %
# against 0.84 %). Everything else keeps its default.
odometry:
  tracker: local_map

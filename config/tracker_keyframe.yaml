# Override for `rdmnet replay --config` / `rdmnet compare --config`: track every scan against the newest keyframe's
# cloud by GICP (the default before issue #31) instead of the rolling local map. Measured (docs/results/
# tracker_choice.json, docs/engine.md "Which tracker"): a little better on 64-beam streets (simulated KITTI 06 at
# 10 Hz 0.080 % against 0.098 %, the real KITTI seq 00 scans 0.84 % against 1.03 %), worse with sparse sensors
# (VLP-16 streets 0.53 % against 0.23 %) and in enclosed scenes (a parking garage 0.29-0.57 % against 0.05-0.20 %).
# Everything else keeps its default.
odometry:
  tracker: keyframe

"""Scan-to-local-map tracking (issue #31): a small_gicp voxel map of recent scans, sizes derived from the scan's
range, an adaptive correspondence threshold, and a still state."""
from .adaptive_threshold import AdaptiveThreshold, model_deviation
from .local_map import LocalMap
from .scale import DerivedSizes, ScanScale, derive_sizes, median_range, scaled_gicp_config, tracker_scale
from .still import StillDetector, StillState, mean_pose
from .tracker import LocalMapTracker, LocalMapTrackerConfig, TrackerStats, TrackResult

__all__ = ["AdaptiveThreshold", "model_deviation", "LocalMap", "DerivedSizes", "ScanScale", "derive_sizes",
           "median_range", "scaled_gicp_config", "tracker_scale", "StillDetector", "StillState", "mean_pose",
           "LocalMapTracker", "LocalMapTrackerConfig", "TrackerStats", "TrackResult"]

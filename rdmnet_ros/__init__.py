"""rdmnet_ros: the thin ROS 2 shell (node, message conversions, bag playback) around rdmnet_core."""

"""Launch the RDMNet odometry node (and optionally rviz2) on a full ROS 2 install.

    ros2 launch rdmnet_ros rdmnet.launch.py input_topic:=/velodyne_points use_sim_time:=true rviz:=true

Parameters come from ``params_file`` (default: the package's config/rdmnet_ros.yaml). The launch arguments in
``LAUNCH_PARAMETERS`` override single parameters; left empty (the default) they keep the file's value, so a
custom params file is never silently overridden by a launch-argument default.
"""
import os

# launch argument -> node parameter it overrides; every name must be a parameter of rdmnet_node (tested).
LAUNCH_PARAMETERS = {
    "input_topic": "input_topic",
    "registrar": "registrar.kind",
    "checkpoint": "registrar.checkpoint",
    "device": "registrar.device",
    "odom_frame": "odom_frame",
    "base_frame": "base_frame",
    "publish_tf": "publish_tf",
    "queue_depth": "queue_depth",
}
# Parameters of type string: passed through verbatim (a topic like "123" or a path must not become a number).
STRING_PARAMETERS = ("input_topic", "registrar.kind", "registrar.checkpoint", "registrar.device", "odom_frame",
                     "base_frame")
PACKAGE = "rdmnet_ros"
EXECUTABLE = "rdmnet_node"
NODE_NAME = "rdmnet_node"
RVIZ_CONFIG = os.path.join("rviz", "rdmnet.rviz")
PARAMS_FILE = os.path.join("config", "rdmnet_ros.yaml")


def _typed(text):
    """Launch arguments are strings; give the node YAML-typed values (true -> bool, 2 -> int)."""
    import yaml

    value = yaml.safe_load(text)
    return text if value is None else value


def _node_actions(context):
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    overrides = {}
    for arg, param in LAUNCH_PARAMETERS.items():
        text = LaunchConfiguration(arg).perform(context)
        if text != "":
            overrides[param] = text if param in STRING_PARAMETERS else _typed(text)
    overrides["use_sim_time"] = bool(_typed(LaunchConfiguration("use_sim_time").perform(context)))
    return [
        Node(
            package=PACKAGE,
            executable=EXECUTABLE,
            name=NODE_NAME,
            output="screen",
            emulate_tty=True,
            parameters=[LaunchConfiguration("params_file").perform(context), overrides],
        )
    ]


def generate_launch_description():
    from ament_index_python.packages import get_package_share_directory
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.conditions import IfCondition
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    share = get_package_share_directory(PACKAGE)
    args = [
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, PARAMS_FILE),
                              description="node parameters (YAML, rdmnet_node: ros__parameters:)"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="use /clock (bag playback: ros2 bag play --clock, or rdmnet play)"),
        DeclareLaunchArgument("rviz", default_value="false", description="start rviz2 with rviz/rdmnet.rviz"),
    ]
    args += [
        DeclareLaunchArgument(name, default_value="", description=f"override parameter {param} (empty: params_file)")
        for name, param in LAUNCH_PARAMETERS.items()
    ]
    rviz = Node(
        package="rviz2",
        executable="rviz2",
        name="rviz2",
        arguments=["-d", os.path.join(share, RVIZ_CONFIG)],
        parameters=[{"use_sim_time": LaunchConfiguration("use_sim_time")}],
        condition=IfCondition(LaunchConfiguration("rviz")),
    )
    return LaunchDescription([*args, OpaqueFunction(function=_node_actions), rviz])

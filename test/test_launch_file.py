"""The node's parameter surface as shipped: config/rdmnet_ros.yaml, launch/rdmnet.launch.py and rviz/rdmnet.rviz.

``launch`` / ``launch_ros`` are not on PyPI, so here the launch file is checked for what can be checked without
them: it compiles, imports (its ROS imports are deferred), names only parameters the node declares, an executable
that setup.py installs and files that exist. On a full ROS install the last test also builds the description.
"""
from __future__ import annotations

import ast
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import require_module

require_module("rclpy")  # the '.[ros]' install provides it: missing in CI is a failure, not a skip

from rdmnet_ros import node as rdmnet_node  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "rdmnet.launch.py"
RVIZ = REPO / "rviz" / "rdmnet.rviz"
PARAMS = REPO / "config" / "rdmnet_ros.yaml"


def _flatten(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _load_launch_module():
    spec = importlib.util.spec_from_file_location("rdmnet_launch", LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_params_file_lists_every_parameter_with_its_default():
    data = yaml.safe_load(PARAMS.read_text())
    assert list(data) == ["rdmnet_node"] and list(data["rdmnet_node"]) == ["ros__parameters"]
    listed = _flatten(data["rdmnet_node"]["ros__parameters"])
    declared = rdmnet_node.default_parameters()
    assert sorted(listed) == sorted(declared), (
        f"missing in yaml: {sorted(set(declared) - set(listed))}; "
        f"unknown in yaml: {sorted(set(listed) - set(declared))}")
    for name, default in declared.items():
        assert listed[name] == default and type(listed[name]) is type(default), (name, listed[name], default)
    # The parameters, by name and default.
    for name, value in {"input_topic": "/points", "odom_frame": "odom", "base_frame": "base_link",
                        "publish_tf": True, "invert_tf": False, "registrar.checkpoint": "",
                        "registrar.device": "auto", "registrar.kind": "rdmnet", "odometry.keyframe_distance": 10.0,
                        "odometry.edge_mode": "process", "odometry.deskew.refine": False}.items():
        assert declared[name] == value
    assert "queue_depth" in declared and len(declared["odometry.extrinsic_base_lidar"]) == 6


def test_launch_file_names_only_real_parameters_and_files():
    ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))  # valid Python
    module = _load_launch_module()  # no launch import at module level
    declared = rdmnet_node.default_parameters()
    unknown = sorted(set(module.LAUNCH_PARAMETERS.values()) - set(declared))
    assert not unknown, f"launch file overrides parameters the node does not have: {unknown}"
    assert module.NODE_NAME == rdmnet_node.NODE_NAME  # so the params file's `rdmnet_node:` section applies
    assert (REPO / module.PARAMS_FILE).is_file() and (REPO / module.RVIZ_CONFIG).is_file()
    # The executable is a console script that points at the node's main, installed under lib/rdmnet_ros.
    setup = (REPO / "setup.py").read_text()
    match = re.search(rf'"{module.EXECUTABLE}\s*=\s*([\w.]+):(\w+)"', setup)
    assert match, f"{module.EXECUTABLE} is not a console script in setup.py"
    target = importlib.import_module(match.group(1))
    assert getattr(target, match.group(2)) is rdmnet_node.main
    assert "script_dir=$base/lib/rdmnet_ros" in (REPO / "setup.cfg").read_text()
    # The data files the launch file finds in share/ are installed by setup.py's globs.
    for pattern in ('glob("config/*.yaml")', 'glob("launch/*.py")', 'glob("rviz/*.rviz")'):
        assert pattern in setup
    # String parameters are passed verbatim, the others YAML-typed: the split must follow the node's types.
    strings = {p for p in module.LAUNCH_PARAMETERS.values() if isinstance(declared[p], str)}
    assert set(module.STRING_PARAMETERS) == strings
    assert module._typed("true") is True and module._typed("2") == 2 and module._typed("0.5") == 0.5


def test_rviz_config_shows_the_node_outputs():
    cfg = yaml.safe_load(RVIZ.read_text())
    manager = cfg["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == rdmnet_node.NodeConfig().odom_frame
    topics = {d["Class"]: d["Topic"]["Value"] for d in manager["Displays"] if "Topic" in d}
    assert topics["rviz_default_plugins/Odometry"] == "/" + rdmnet_node.TOPIC_ODOMETRY
    assert topics["rviz_default_plugins/Path"] == "/" + rdmnet_node.TOPIC_PATH
    assert topics["rviz_default_plugins/PoseArray"] == "/" + rdmnet_node.TOPIC_KEYFRAMES
    assert topics["rviz_default_plugins/PointCloud2"] == rdmnet_node.NodeConfig().input_topic
    # Path and keyframes are latched by the node (transient local): rviz must ask for it to get them late.
    for d in manager["Displays"]:
        if d["Class"] in ("rviz_default_plugins/Path", "rviz_default_plugins/PoseArray"):
            assert d["Topic"]["Durability Policy"] == "Transient Local"
        if d["Class"] == "rviz_default_plugins/PointCloud2":
            assert d["Topic"]["Reliability Policy"] == "Best Effort"  # matches sensor-data publishers


def test_node_refuses_unknown_parameter(tmp_path):
    """A misspelt parameter (missing its group prefix) stops the node with a hint instead of being ignored."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(1 + (os.getpid() * 3 + 41) % 100)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cmd = [sys.executable, "-m", "rdmnet_ros.node", "--ros-args", "--params-file", str(PARAMS),
           "-p", "registrar.kind:=icp", "-p", "keyframe_distance:=5.0"]
    done = subprocess.run(cmd, env=env, cwd=str(REPO), capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert "unknown parameter(s) ['keyframe_distance']" in done.stderr + done.stdout
    assert "odometry.keyframe_distance" in done.stderr + done.stdout


def test_launch_description_builds_on_a_full_ros_install():
    pytest.importorskip("launch")
    pytest.importorskip("launch_ros")
    module = _load_launch_module()
    try:
        description = module.generate_launch_description()
    except Exception as err:  # package not installed in the ament index (source checkout)
        if "PackageNotFoundError" in type(err).__name__:
            pytest.skip("rdmnet_ros not installed in the ament index")
        raise
    names = {getattr(a, "name", None) for a in description.entities}
    assert {"params_file", "use_sim_time", "rviz", *module.LAUNCH_PARAMETERS} <= names

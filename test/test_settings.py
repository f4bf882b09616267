"""The one configuration tree (rdmnet_core.settings): YAML views, types, old names, `rdmnet config`, shared data."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from rdmnet_core import settings as st
from rdmnet_core.cli import main as cli_main
from rdmnet_core.config_io import ConfigTypeError, load_yaml
from rdmnet_core.odometry import OdometryConfig
from rdmnet_core.registration import RegistrarConfig
from rdmnet_core.resources import SharedDataError, shared_data, shared_dir

REPO = Path(__file__).resolve().parents[1]


def test_shipped_yaml_files_are_the_generated_views_of_the_tree():
    # Byte for byte: a default changed in a dataclass without `rdmnet config --write config` fails here.
    assert (REPO / "config" / "odometry.yaml").read_text() == st.engine_yaml()
    assert (REPO / "config" / "rdmnet_ros.yaml").read_text() == st.node_yaml()
    # ... and they load back to the defaults (the engine's file through the ROS-free loader).
    engine = st.load_settings(REPO / "config" / "odometry.yaml")
    assert engine.odometry == OdometryConfig() and engine.registrar == RegistrarConfig()
    ros = load_yaml(REPO / "config" / "rdmnet_ros.yaml")["rdmnet_node"]["ros__parameters"]
    assert st.settings_from_dict(st.NodeSettings, ros) == st.NodeSettings()
    # Comments come from the code: a field's trailing comment is in the file.
    assert "keyframe_distance: 10.0  # m (the paper's pair spacing)" in st.engine_yaml()


def test_every_leaf_of_the_node_tree_is_a_ros_parameter():
    flat = st.flatten(st.NodeSettings())
    nested = st.flatten_mapping(dataclasses.asdict(st.NodeSettings()))
    assert sorted(flat) == sorted(nested)  # no setting left out of the parameters
    # the node's two overrides: edges on the worker thread, no deskew refinement
    assert flat["odometry.edge_mode"] == "process" and OdometryConfig().edge_mode == "sync"
    assert flat["odometry.deskew.refine"] is False and OdometryConfig().deskew.refine is True
    assert flat["registrar.kind"] == "rdmnet" and flat["odometry.extrinsic_base_lidar"] == [0.0] * 6
    assert st.is_float_parameter(flat["odometry.recovery_yaw_hypotheses_deg"])
    # Built back from its own flat parameters, the tree is unchanged.
    assert st.settings_from_dict(st.NodeSettings, flat) == st.NodeSettings()


def test_round_trip_of_a_non_default_tree(tmp_path):
    tree = st.EngineSettings()
    tree.odometry = OdometryConfig(keyframe_distance=7.5, extrinsic_base_lidar=(1.0, 0.0, 1.7, 0.0, 0.01, -0.02))
    tree.odometry.deskew.min_field_span = 1e-5  # an exponent float: written so that YAML 1.1 reads a number
    tree.registrar = RegistrarConfig(kind="icp")
    tree.replay = st.ReplayRecord(source="/data/x", max_scans=3)
    p = tmp_path / "t.yaml"
    p.write_text(st.to_yaml(tree))
    assert st.load_settings(p) == tree
    assert yaml.safe_load(p.read_text())["odometry"]["deskew"]["min_field_span"] == 1e-5  # plain PyYAML agrees


@pytest.mark.parametrize("data, key", [({"odometry": {"voxel_size": "0.3m"}}, "odometry.voxel_size"),
                                       ({"odometry": {"deskew": {"enabled": "yes"}}}, "odometry.deskew.enabled"),
                                       ({"registrar": {"refine": {"gicp": {"num_threads": 1.5}}}},
                                        "registrar.refine.gicp.num_threads"),
                                       ({"odometry": {"extrinsic_base_lidar": [0, 0, "z", 0, 0, 0]}},
                                        "odometry.extrinsic_base_lidar[2]")])
def test_wrong_types_are_rejected_naming_the_dotted_key(data, key):
    with pytest.raises(ConfigTypeError, match=key.replace(".", r"\.").replace("[", r"\[")):
        st.settings_from_dict(st.EngineSettings, data, where="f.yaml")


def test_unknown_keys_and_bad_values_are_rejected():
    with pytest.raises(ValueError, match="keyframe_distanse"):
        st.settings_from_dict(st.EngineSettings, {"odometry": {"keyframe_distanse": 5.0}})
    with pytest.raises(ValueError, match="registrar kind 'ndt'"):
        st.settings_from_dict(st.EngineSettings, {"registrar": {"kind": "ndt"}})
    with pytest.raises(ValueError, match="queue_depth must be >= 1"):
        st.settings_from_dict(st.NodeSettings, {"queue_depth": 0})


def test_deprecated_names_load_with_a_warning_and_clash_with_the_new_ones():
    old = {"registrar": "icp", "icp": {"max_iterations": 7}, "base_to_lidar": [1.0, 0, 0, 0, 0, 0],
           "device": "cpu"}
    with pytest.warns(DeprecationWarning,
                      match="'icp.max_iterations' is deprecated; use 'registrar.icp.max_iterations'"):
        tree = st.settings_from_dict(st.NodeSettings, old)
    assert tree.registrar.kind == "icp" and tree.registrar.icp.max_iterations == 7 and tree.registrar.device == "cpu"
    assert tree.odometry.extrinsic_base_lidar == (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="keep only 'registrar.kind'"):
        st.settings_from_dict(st.NodeSettings, {"registrar": "icp", "registrar.kind": "rdmnet"})
    assert st.check_parameter_names(["icp.num_threads", "queue_depth"], st.flatten(st.NodeSettings())) == \
        ["icp.num_threads"]
    with pytest.raises(ValueError, match=r"did you mean: keyframe_distance -> odometry.keyframe_distance"):
        st.check_parameter_names(["keyframe_distance"], st.flatten(st.NodeSettings()))


def test_replay_config_loads_back_unchanged(kitti09, tmp_path):
    out = tmp_path / "run"
    assert cli_main(["replay", str(kitti09), "-o", str(out), "--registrar", "icp", "--keyframe-distance", "4",
                     "--max-scans", "3", "--no-progress"]) == 0
    tree = st.load_settings(out / "config.yaml")
    assert tree.registrar.kind == "icp" and tree.odometry.keyframe_distance == 4.0 and tree.replay.max_scans == 3
    assert st.to_yaml(tree) == (out / "config.yaml").read_text()  # the file is the tree, nothing lost or added
    # ... and is a valid --config: the next run's effective tree is the same engine and registrar.
    again = tmp_path / "again"
    assert cli_main(["replay", str(kitti09), "-o", str(again), "--config", str(out / "config.yaml"),
                     "--max-scans", "3", "--no-progress"]) == 0
    second = st.load_settings(again / "config.yaml")
    assert (second.odometry, second.registrar) == (tree.odometry, tree.registrar)
    assert (again / "poses_tum.txt").read_text() == (out / "poses_tum.txt").read_text()


def test_rdmnet_config_command(tmp_path, capsys):
    assert cli_main(["config"]) == 0
    assert capsys.readouterr().out == st.engine_yaml()
    assert cli_main(["config", "--node"]) == 0
    assert capsys.readouterr().out == st.node_yaml()
    mine = tmp_path / "mine.yaml"
    mine.write_text("odometry:\n  keyframe_distance: 6\nregistrar:\n  kind: icp\n")
    assert cli_main(["config", "--effective", str(mine)]) == 0
    effective = yaml.safe_load(capsys.readouterr().out)
    assert effective["odometry"]["keyframe_distance"] == 6.0 and effective["registrar"]["kind"] == "icp"
    assert effective["odometry"]["voxel_size"] == 0.3  # the rest: defaults
    params = tmp_path / "p.yaml"
    params.write_text("rdmnet_node:\n  ros__parameters:\n    registrar: icp\n    queue_depth: 2\n")
    assert cli_main(["config", "--node", "--effective", str(params)]) == 0
    captured = capsys.readouterr()
    node = yaml.safe_load(captured.out)["rdmnet_node"]["ros__parameters"]
    assert node["registrar"]["kind"] == "icp" and node["queue_depth"] == 2
    assert "'registrar' is deprecated; use 'registrar.kind'" in captured.err
    mine.write_text("odometry:\n  voxel_size: fine\n")
    assert cli_main(["config", "--effective", str(mine)]) == 2
    assert "odometry.voxel_size" in capsys.readouterr().err
    assert cli_main(["config", "--effective", str(tmp_path / "absent.yaml")]) == 2
    assert cli_main(["config", "--write", str(tmp_path)]) == 0
    assert (tmp_path / "odometry.yaml").read_text() == st.engine_yaml()


def test_shared_data_is_located_only_explicitly(tmp_path, monkeypatch):
    monkeypatch.delenv("RDMNET_SHARED", raising=False)
    with pytest.raises(SharedDataError, match="pass --shared DIR or set RDMNET_SHARED"):
        shared_dir()
    with pytest.raises(SharedDataError, match="does not exist"):
        shared_dir(tmp_path / "nowhere")
    (tmp_path / "data" / "set").mkdir(parents=True)
    assert shared_data("set", tmp_path) == tmp_path / "data" / "set"
    monkeypatch.setenv("RDMNET_SHARED", str(tmp_path))
    assert shared_dir() == tmp_path
    with pytest.raises(SharedDataError, match="other not found"):
        shared_data("other")
    # A command that needs the shared data says so instead of looking next to its install location.
    monkeypatch.delenv("RDMNET_SHARED")
    assert cli_main(["benchmark", "--runs", "1"]) == 2
    assert cli_main(["compare", "--no-sim", "--methods", "icp", "--work-dir", str(tmp_path / "w")]) == 2
    assert cli_main(["simulate", "--output", str(tmp_path / "s"), "--scans", "1", "--trajectory", "kitti-00"]) == 2

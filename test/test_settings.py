"""The one configuration tree (rdmnet_core.settings): YAML views, types, old names, `rdmnet config`, shared data."""
from __future__ import annotations

import dataclasses
import logging
import math
import os
import typing
from pathlib import Path

import pytest
import yaml

from conftest import require_module
from rdmnet_core import settings as st
from rdmnet_core.cli import main as cli_main
from rdmnet_core.config_io import ConfigError, ConfigTypeError, load_yaml, ranges_of
from rdmnet_core.odometry import OdometryConfig
from rdmnet_core.registration import GicpConfig, RegistrarConfig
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
    with pytest.raises(ValueError, match=r"'queue_depth' = 0: out of range \(allowed: finite, >= 1\)"):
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


# ------------------------------------------------------------------------------------------------ value ranges
def _write(tmp_path, text: str, name: str = "bad.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# The cases of issue #33: each was accepted and silently disabled what it controls (NaN compares false with every
# threshold; 0 pending jobs skips every network edge).
@pytest.mark.parametrize("key, text", [("keyframe_distance", ".nan"), ("max_pending_jobs", "0"),
                                       ("voxel_size", "-1"), ("max_speed", "-1"), ("min_fit", ".nan")])
def test_out_of_range_values_are_rejected_naming_the_key(tmp_path, key, text):
    p = _write(tmp_path, f"odometry:\n  {key}: {text}\n")
    with pytest.raises(ConfigError) as err:
        st.load_settings(p)
    assert not isinstance(err.value, ConfigTypeError)  # the type is right; the value is not
    assert len(err.value.problems) == 1
    message = str(err.value)
    assert message.startswith(f"{p}: config key 'odometry.{key}' = ")
    assert ("not finite" if "nan" in text else "out of range") in message and "allowed: finite" in message
    # The node builds its tree from the flat ROS names the same way.
    with pytest.raises(ConfigError, match=rf"node parameters: config key 'odometry\.{key}'"):
        st.settings_from_dict(st.NodeSettings, {f"odometry.{key}": yaml.safe_load(text)}, where="node parameters")


def test_all_bad_keys_of_a_file_are_named_in_one_error(tmp_path):
    p = _write(tmp_path, "odometry:\n  keyframe_distance: .inf\n  deskew:\n    sweep_period: 0\n"
                         "registrar:\n  icp:\n    max_iterations: 0\n")
    with pytest.raises(ConfigError) as err:
        st.load_settings(p)
    assert err.value.problems == [
        "config key 'odometry.keyframe_distance' = inf: not finite (allowed: finite, > 0)",
        "config key 'odometry.deskew.sweep_period' = 0.0: out of range (allowed: finite, (0, 1])",
        "config key 'registrar.icp.max_iterations' = 0: out of range (allowed: finite, >= 1)"]
    assert str(err.value).startswith(f"{p}: 3 bad config values:\n  config key 'odometry.keyframe_distance'")
    # A wrong type among them: still one error with all of them, and a ConfigTypeError (also a TypeError).
    p.write_text("queue_depth: 0\nodometry:\n  min_points: 1.5\n  min_confidence: 2\n")
    with pytest.raises(ConfigTypeError) as err:
        st.load_settings(p, st.NodeSettings)
    assert [m.split("'")[1] for m in err.value.problems] == ["queue_depth", "odometry.min_points",
                                                            "odometry.min_confidence"]
    # `rdmnet replay --config FILE` stops before opening anything, naming every key.
    p.write_text("odometry:\n  max_speed: -1\n  min_fit: .nan\n")
    assert cli_main(["config", "--effective", str(p)]) == 2


def test_replay_refuses_an_out_of_range_config(kitti09, tmp_path, caplog):
    bad = _write(tmp_path, "odometry:\n  max_pending_jobs: 0\n  voxel_size: -1\n")
    with caplog.at_level(logging.ERROR):
        assert cli_main(["replay", str(kitti09), "-o", str(tmp_path / "run"), "--config", str(bad),
                         "--registrar", "icp", "--no-progress"]) == 2
    assert "'odometry.max_pending_jobs' = 0" in caplog.text and "'odometry.voxel_size' = -1" in caplog.text
    assert not (tmp_path / "run").exists()


def test_node_refuses_out_of_range_parameters():
    rclpy = require_module("rclpy")
    from rclpy.parameter import Parameter

    from rdmnet_ros.node import RdmnetNode

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=1 + os.getpid() % 100)  # no message is sent: the node never starts
    try:
        with pytest.raises(ConfigError) as err:
            RdmnetNode(context=context, parameter_overrides=[
                Parameter("registrar.kind", value="icp"),
                Parameter("odometry.keyframe_distance", value=math.nan),
                Parameter("odometry.max_pending_jobs", value=0),
                Parameter("stale_timeout", value=-1.0)])
        assert str(err.value).startswith("node parameters: 3 bad config values")
        assert {m.split("'")[1] for m in err.value.problems} == {"odometry.keyframe_distance",
                                                                 "odometry.max_pending_jobs", "stale_timeout"}
    finally:
        rclpy.try_shutdown(context=context)


def test_bools_are_not_numbers_and_trees_built_in_code_are_checked_too():
    with pytest.raises(ConfigError, match="'max_pending_jobs': expected a number"):
        OdometryConfig(max_pending_jobs=True)
    with pytest.raises(ConfigError, match=r"'num_threads' = 0: out of range"):
        GicpConfig(num_threads=0)
    with pytest.raises(ConfigError, match=r"'deskew\.start_angle_deg' = nan: not finite"):
        OdometryConfig(deskew={"start_angle_deg": math.nan})
    with pytest.raises(ConfigError, match=r"'extrinsic_base_lidar\[2\]' = inf"):
        OdometryConfig(extrinsic_base_lidar=(0.0, 0.0, math.inf, 0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="'path_max_poses' = 0"):
        st.NodeSettings(path_max_poses=0)


def _loader_of(path: Path):
    top = set(load_yaml(path))
    if top <= {"odometry", "registrar", "replay"}:
        return lambda p: st.load_settings(p)
    if top == {"rdmnet_node"}:
        return lambda p: st.settings_from_dict(st.NodeSettings, load_yaml(p)["rdmnet_node"]["ros__parameters"],
                                               where=str(p))
    if top == {"train"}:
        from rdmnet_core.train.trainer import load_train_config
        return load_train_config
    if top <= {"model", "inference"}:
        from rdmnet_core.model.config import load_rdmnet_config
        return load_rdmnet_config
    raise AssertionError(f"{path.name}: no loader for top-level keys {sorted(top)}")


@pytest.mark.parametrize("path", sorted((REPO / "config").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_file_loads(path):
    loaded = _loader_of(path)(path)
    if isinstance(loaded, st.EngineSettings):
        # The overrides change what they say and nothing else (the rest stays the default).
        expected = dataclasses.replace(OdometryConfig(), tracker="keyframe") \
            if path.name == "tracker_keyframe.yaml" else OdometryConfig()
        assert (loaded.odometry, loaded.registrar) == (expected, RegistrarConfig())
    if isinstance(loaded, st.NodeSettings):
        assert loaded == st.NodeSettings()
    # The YAML views say what the loader accepts, next to each number.
    if path.name == "odometry.yaml":
        assert "  voxel_size: 0.3  # m; 0 = no downsampling [range: >= 0]\n" in path.read_text()
        assert "  max_pending_jobs: 4  # async / process backlog bound" in path.read_text()
    if path.name == "rdmnet_ros.yaml":
        assert "    queue_depth: 1  # " in path.read_text() and " [range: >= 1]\n    path_max_poses" in path.read_text()


def _is_number_type(hint) -> bool:
    args = [a for a in typing.get_args(hint) if a is not type(None) and a is not Ellipsis]
    if typing.get_origin(hint) in (typing.Union, tuple, list):
        return any(_is_number_type(a) for a in args)
    return hint in (int, float)  # bool is neither


def _numeric_fields(obj, prefix=""):
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _numeric_fields(value, f"{prefix}{f.name}.")
        elif _is_number_type(hints[f.name]):
            yield type(obj), f.name, f"{prefix}{f.name}", value


NUMERIC = [pytest.param(tree, cls, key, default, id=f"{tree.__name__}:{key}")
           for tree in (st.EngineSettings, st.NodeSettings) for cls, _, key, default in _numeric_fields(tree())]

# Both trees walked into every group (a broken walk would leave the test below with nothing to check).
assert len(NUMERIC) > 100 and {p.values[2] for p in NUMERIC} >= {
    "queue_depth", "replay.max_scans", "odometry.deskew.sweep_period", "registrar.refine.gicp.num_threads",
    "odometry.extrinsic_base_lidar"}


@pytest.mark.parametrize("tree, cls, key, default", NUMERIC)
def test_every_numeric_setting_has_a_range(tree, cls, key, default):
    name = key.rsplit(".", 1)[-1]
    assert name in ranges_of(cls), f"{cls.__name__}.{name} ({key}) has no entry in {cls.__name__}.RANGES"
    # ... that its default passes and NaN does not (given through the loader, as a file or the node would).
    nan = [math.nan] * len(default) if isinstance(default, tuple) else math.nan
    with pytest.raises(ConfigError, match=rf"config key '{key.replace('.', '[.]')}(\[0\])?'"):
        st.settings_from_dict(tree, st.unflatten({key: nan}))

"""The bad-input matrix of the README ("Bad input"): every input here gives a clear error or a counted, reported
skip; nothing is collapsed or lost silently, and `rdmnet replay`'s exit status says when data was lost."""
import json
import logging
import shutil

import numpy as np
import pytest
import torch
import yaml

from rdmnet_core import cli
from rdmnet_core.checkpoints import CheckpointError, read_checkpoint
from rdmnet_core.commands.replay import EXIT_DATA_LOST, EXIT_OK, EXIT_USAGE
from rdmnet_core.config_io import ConfigTypeError, from_dict, load_yaml
from rdmnet_core.odometry import OdometryConfig, OdometryEngine, voxel_downsample
from rdmnet_core.registration import Registrar
from rdmnet_core.sinks import read_kitti_poses, write_pointcloud_bag
from rdmnet_core.sources import open_source
from rdmnet_core.types import Scan


def replay(*args):
    return cli.main(["replay", *map(str, args), "--no-progress"])


def _kitti_copy(kitti09, dst, *, drop=(), garbage_every=0):
    """Copy of the KITTI 09 folder without the files in ``drop``; with ``garbage_every`` every n-th point of every
    scan is set to 3e38 (finite garbage)."""
    shutil.copytree(kitti09, dst, ignore=shutil.ignore_patterns(*drop) if drop else None)
    if garbage_every:
        for f in sorted((dst / "velodyne").glob("*.bin")):
            pts = np.fromfile(f, np.float32).reshape(-1, 4)
            pts[::garbage_every, :3] = 3e38
            pts.tofile(f)
    return dst


@pytest.fixture(scope="module")
def clean_run(kitti09, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "out"
    assert replay(kitti09, "--output", out, "--registrar", "icp") == EXIT_OK
    return out


# ---------------------------------------------------------------------------------------------------- points
def test_voxel_downsample_never_merges_cells_of_a_huge_cloud():
    """A cloud spanning 1e9 m (finite): one int64 key per cell would overflow and merge distinct cells."""
    rng = np.random.default_rng(0)
    near = rng.uniform(-50, 50, (20000, 3)).astype(np.float32)
    far = np.array([[1e9, -1e9, 1e9], [-1e9, 1e9, 3.0]], np.float32)
    expected = len(voxel_downsample(near, 0.3)) + 2
    assert expected > 19000
    assert len(voxel_downsample(np.concatenate([near, far]), 0.3)) == expected
    with pytest.raises(ValueError, match="non-finite or beyond"):
        voxel_downsample(np.concatenate([near, [[3e38, 0, 0]]]).astype(np.float32), 0.3)


def test_finite_garbage_coordinates_are_dropped_and_counted(kitti09, tmp_path, clean_run):
    """The five real KITTI 09 scans with every 50th point at 3e38: every scan is registered, the garbage points
    are counted in summary.json (engine_stats.points_dropped.out_of_bounds), poses as without the garbage."""
    src = _kitti_copy(kitti09, tmp_path / "garbage", garbage_every=50)
    n_garbage = sum(len(range(0, len(s.points), 50)) for s in open_source(kitti09))
    out = tmp_path / "out"
    assert replay(src, "--output", out, "--registrar", "icp") == EXIT_OK
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == 5 and summary["skipped_total"] == 0
    assert summary["engine_stats"]["points_dropped"]["out_of_bounds"] == n_garbage
    poses, clean = read_kitti_poses(out / "poses_kitti.txt"), read_kitti_poses(clean_run / "poses_kitti.txt")
    # 2 % of the points fewer: the same poses within the tracker's noise. These five scans (1.6 m) are tracked
    # against the first one from the 1 m source (no keyframe edge yet): measured 2.6 cm (1.3 mm when the source
    # was at full resolution); a garbage point that reached GICP would move them metres.
    assert np.abs(poses[:, :3, 3] - clean[:, :3, 3]).max() < 0.05


def test_a_scan_of_garbage_is_a_counted_skip_with_its_reason():
    engine = OdometryEngine(OdometryConfig(min_points=10), make_registrar_stub())
    pts = np.full((500, 3), 3e38, np.float32)
    res = engine.process(Scan(1, pts, frame_id="l"))
    assert res.estimate is None and res.skipped_reason == "too_few_points_within_max_abs_coordinate"
    assert engine.stats["points_dropped"]["out_of_bounds"] == 500
    assert engine.stats["skipped"] == {"too_few_points_within_max_abs_coordinate": 1}


def make_registrar_stub():
    class _Never:
        accepts_initial_guess = True

        def register(self, *a, **k):  # pragma: no cover - the scan above never reaches registration
            raise AssertionError("garbage reached the registrar")

    return _Never()


# ---------------------------------------------------------------------------------------------------- weights
@pytest.fixture(scope="module")
def golden_sd(golden_dir):
    return dict(read_checkpoint(golden_dir / "rdmnet_reduced_seed0.pth.tar").state_dict)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_naming_the_key(golden_sd, tmp_path, value):
    sd = dict(golden_sd)
    w = sd["decoder.decoder2.mlp.weight"].clone()
    w[0, 0] = value
    sd["decoder.decoder2.mlp.weight"] = w
    torch.save({"model": sd}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match=r"non-finite.*decoder\.decoder2\.mlp\.weight \(\d NaN, \d Inf"):
        Registrar.from_checkpoint(tmp_path / "bad.pth", device="cpu")


def test_wrongly_shaped_first_kpconv_weight_is_reported_by_key(golden_sd, tmp_path):
    sd = dict(golden_sd)
    sd["encoder.encoder1_1.KPConv.weights"] = sd["encoder.encoder1_1.KPConv.weights"][0]  # 2-D
    torch.save({"model": sd}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match=r"'encoder\.encoder1_1\.KPConv\.weights' has shape \(1, 16\), "
                                              r"expected 3 dimensions"):
        Registrar.from_checkpoint(tmp_path / "bad.pth", device="cpu")
    out = tmp_path / "out"
    assert replay(open_kitti_placeholder(tmp_path), "--output", out, "--checkpoint", tmp_path / "bad.pth") == \
        EXIT_USAGE


def open_kitti_placeholder(tmp_path):
    """The replay must refuse the weights before it reads any data: any existing folder will do."""
    d = tmp_path / "kitti"
    (d / "velodyne").mkdir(parents=True, exist_ok=True)
    np.zeros((200, 4), np.float32).tofile(d / "velodyne" / "000000.bin")
    return d


# ---------------------------------------------------------------------------------------------------- sources
def test_source_warnings_reach_summary_json(kitti09, tmp_path):
    """No times.txt (synthetic stamps) and poses without calib.txt (no ground truth): both in summary.json."""
    src = _kitti_copy(kitti09, tmp_path / "k", drop=("times.txt", "calib.txt"))
    out = tmp_path / "out"
    assert replay(src, "--output", out, "--registrar", "icp") == EXIT_OK
    warnings = json.loads((out / "summary.json").read_text())["source_warnings"]
    assert any("synthetic 10 Hz stamps" in w for w in warnings), warnings
    assert any("no calib.txt: ground truth unavailable" in w for w in warnings), warnings
    assert not (out / "metrics.json").exists()


def test_truncated_bag_exits_data_lost(kitti09, tmp_path):
    """A bag cut at 60 %: the readable scans are registered, the damage is in summary.json and the exit status
    is EXIT_DATA_LOST (4), not 0, although scans registered."""
    bag = write_pointcloud_bag(tmp_path / "bag", list(open_source(kitti09)), topic="/points")
    f = next(bag.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "out"
    assert replay(bag, "--output", out, "--registrar", "icp") == EXIT_DATA_LOST
    summary = json.loads((out / "summary.json").read_text())
    assert 1 <= summary["registered"] < 5
    assert summary["source_errors"] and any("ends early" in e for e in summary["source_errors"])


def test_skipped_scans_exit_data_lost(kitti09, tmp_path):
    scans = list(open_source(kitti09))
    empty = Scan(scans[1].stamp_ns + 10_000_000, np.zeros((0, 3), np.float32), frame_id="velodyne")
    bag = write_pointcloud_bag(tmp_path / "bag", scans[:2] + [empty] + scans[2:3], topic="/points")
    out = tmp_path / "out"
    assert replay(bag, "--output", out, "--registrar", "icp") == EXIT_DATA_LOST
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == 3 and summary["skipped_total"] == 1


def test_replay_help_documents_exit_codes(capsys):
    with pytest.raises(SystemExit):
        cli.main(["replay", "--help"])
    text = capsys.readouterr().out
    assert "exit status:" in text and "  4    results written, but scans were skipped" in text


# ---------------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize("key, value, expected", [
    ("voxel_size", "0.3", "expected float, got str '0.3'"),
    ("keyframe_lookahead", "no", "expected bool, got str 'no'"),
    ("keyframe_lookahead", 1, "expected bool, got int 1"),
    ("min_points", 100.0, "expected int, got float 100.0"),
    ("min_points", True, "expected int, got bool True"),
    ("extrinsic_base_lidar", [0, 0, "x"], "extrinsic_base_lidar[2]': expected float"),
])
def test_config_values_of_the_wrong_type_are_rejected_by_key(key, value, expected):
    with pytest.raises(ConfigTypeError, match=r"'f\.yaml:odometry\." + key) as err:
        from_dict(OdometryConfig, {key: value}, where="f.yaml:odometry")
    assert expected in str(err.value)
    assert isinstance(err.value, ValueError) and isinstance(err.value, TypeError)


def test_config_type_rules_for_nested_optional_and_sequences():
    from dataclasses import dataclass, field
    from typing import List, Optional, Tuple

    @dataclass
    class Inner:
        n: int = 1

    @dataclass
    class Outer:
        inner: Inner = field(default_factory=Inner)
        x: float = 0.0
        maybe: Optional[int] = None
        fixed: Tuple[float, float] = (0.0, 0.0)
        names: List[str] = field(default_factory=list)

    o = from_dict(Outer, {"inner": {"n": 3}, "x": 2, "maybe": None, "fixed": [1, 2.5], "names": ["a"]})
    assert o.inner.n == 3 and o.x == 2.0 and isinstance(o.x, float) and o.fixed == (1.0, 2.5) and o.names == ["a"]
    assert from_dict(Outer, {"maybe": 4}).maybe == 4
    for data, msg in (({"inner": {"n": "3"}}, "'inner.n'"), ({"maybe": "4"}, "'maybe'"),
                      ({"fixed": [1, 2, 3]}, "expected 2 items"), ({"names": "a"}, "'names'"),
                      ({"inner": 5}, "'inner'")):
        with pytest.raises(ConfigTypeError, match=msg):
            from_dict(Outer, data)


def test_yaml_exponent_floats_are_numbers_and_quoted_strings_stay_strings(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("a: 1e-4\nb: '0.3'\nc: 3\n")
    assert load_yaml(p) == {"a": 1e-4, "b": "0.3", "c": 3}


@pytest.mark.parametrize("text, key", [("odometry:\n  voxel_size: \"0.3\"\n", "odometry.voxel_size"),
                                       ("odometry:\n  keyframe_lookahead: \"no\"\n", "odometry.keyframe_lookahead"),
                                       ("registrar:\n  icp:\n    max_iterations: 5.5\n",
                                        "registrar.icp.max_iterations")])
def test_replay_rejects_wrongly_typed_config_naming_the_key(kitti09, tmp_path, caplog, text, key):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    with caplog.at_level(logging.ERROR):
        assert replay(kitti09, "--output", tmp_path / "o", "--registrar", "icp", "--config", cfg) == EXIT_USAGE
    assert key.split(".", 1)[1] in caplog.text and "expected" in caplog.text
    assert not (tmp_path / "o").exists()
    yaml.safe_load(text)  # the file itself is valid YAML: the refusal is the type check's


# ---------------------------------------------------------------------------------------------------- install
def test_an_absent_command_module_fails_instead_of_hiding(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "replay", ("rdmnet_core.commands.no_such_module", "gone"))
    with pytest.raises(cli.CommandModuleError, match="'replay'.*no_such_module"):
        cli.build_parser()
    assert cli.main(["--help"]) == 3
    assert "installation is incomplete" in capsys.readouterr().err


def test_every_command_is_listed():
    text = cli.build_parser().format_help()
    for name in cli.COMMANDS:
        assert name in text


def test_non_finite_points_are_dropped_and_counted():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-30, 30, (3000, 3)).astype(np.float32)
    pts[::100, 1] = np.nan
    pts[1::100, 2] = np.inf
    engine = OdometryEngine(OdometryConfig(), make_registrar_stub())
    res = engine.process(Scan(1, pts, frame_id="l"))  # the first scan: initialisation, no registration
    assert res.estimate is not None
    assert engine.stats["points_dropped"] == {"non_finite": 60, "out_of_bounds": 0}

"""Checkpoint loading: official format and bare state dicts, weights-only safety, strict key/shape reports,
architecture inference from tensor shapes, the shipped-default lookup."""
import argparse
import json

import pytest
import torch

from rdmnet_core import checkpoints
from rdmnet_core.checkpoints import (CheckpointError, CheckpointMismatchError, compare_state_dict,
                                     default_checkpoint_path, infer_config_from_state_dict, load_checkpoint,
                                     load_model, read_checkpoint)
from rdmnet_core.model.config import config_to_dict, load_rdmnet_config, official_kitti_config

import rdmnet_core.model.backbone  # noqa: E402,F401  (a broken install fails, never skips)

REDUCED = "rdmnet_reduced_seed0.pth.tar"


@pytest.fixture(scope="module")
def reduced_sd(golden_dir):
    return torch.load(golden_dir / REDUCED, map_location="cpu", weights_only=True)["model"]


def test_reduced_golden_checkpoint_loads_without_config(golden_dir, reduced_sd):
    model, cfg, meta = load_model(golden_dir / REDUCED)
    assert cfg.model == load_rdmnet_config("rdmnet_reduced_golden.yaml").model
    assert meta == {"epoch": 0, "iteration": 0}
    assert not model.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, reduced_sd[k]), k
    sd, report = load_checkpoint(golden_dir / REDUCED)
    assert report.ok and report.num_matched == 497 and "matches" in str(report)


def test_official_architecture_is_inferred_from_manifest_shapes(golden_dir):
    """A state dict with the shapes of the published rdmnet.pth.tar gives the official config (meta tensors:
    25 M parameters without allocating them)."""
    with open(golden_dir / "manifest_full.json") as fh:
        manifest = json.load(fh)
    sd = {e["key"]: torch.empty(e["shape"], device="meta") for e in manifest["state_dict"]}
    cfg = infer_config_from_state_dict(sd)
    assert cfg.model == official_kitti_config().model
    expected = checkpoints.expected_state_dict_shapes(cfg)
    assert compare_state_dict(expected, sd).ok


def test_bare_state_dict_training_snapshot_and_ddp_prefix(tmp_path, reduced_sd):
    bare = tmp_path / "bare.pth"
    torch.save(reduced_sd, bare)
    snap = tmp_path / "snapshot.pth.tar"
    torch.save({"epoch": 3, "iteration": 99, "model": reduced_sd, "optimizer": {"state": {}, "param_groups": []}},
               snap)
    ddp = tmp_path / "ddp.pth"
    torch.save({"model": {"module." + k: v for k, v in reduced_sd.items()}}, ddp)
    for p in (bare, snap, ddp):
        model, cfg, meta = load_model(p)
        assert cfg.model.backbone.init_dim == 16
        assert torch.equal(model.state_dict()["optimal_transport.alpha"], reduced_sd["optimal_transport.alpha"])
    assert read_checkpoint(snap).meta == {"epoch": 3, "iteration": 99}


def test_non_weights_pickle_is_refused_with_a_readable_error(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"model": {}, "args": argparse.Namespace(lr=1.0)}, path)
    with pytest.raises(CheckpointError, match="not a plain weights file"):
        read_checkpoint(path)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"this is not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        read_checkpoint(junk)
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "absent.pth")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(CheckpointError, match="expected a dict"):
        read_checkpoint(tmp_path / "list.pth")


def test_mismatch_report_lists_missing_unexpected_and_shapes(tmp_path, golden_dir, reduced_sd):
    # Reduced weights forced into the official architecture: every width differs.
    with pytest.raises(CheckpointMismatchError) as err:
        load_model(golden_dir / REDUCED, config="rdmnet_kitti.yaml")
    rep = err.value.report
    assert not rep.missing and not rep.unexpected
    shapes = {k: (a, b) for k, a, b in rep.mismatched}
    assert shapes["encoder.encoder1_1.KPConv.weights"] == ((15, 1, 16), (15, 1, 64))
    assert "encoder.encoder1_1.KPConv.weights: (15, 1, 16) vs (15, 1, 64)" in str(err.value)
    assert "... and" in str(err.value)  # long lists are truncated, with the count
    # Renamed / removed keys.
    sd = dict(reduced_sd)
    sd["vote.ctr_reg.weightt"] = sd.pop("vote.ctr_reg.weight")
    del sd["proj_n2p_score.bias"]
    path = tmp_path / "broken.pth"
    torch.save({"model": sd}, path)
    with pytest.raises(CheckpointMismatchError) as err:
        load_model(path, config="rdmnet_reduced_golden.yaml")
    rep = err.value.report
    assert rep.missing == ["vote.ctr_reg.weight", "proj_n2p_score.bias"]
    assert rep.unexpected == ["vote.ctr_reg.weightt"]
    assert "missing from the checkpoint (2)" in str(rep) and "unexpected in the checkpoint (1)" in str(rep)
    # Without a config the shapes alone are not enough to build a model when a needed key is gone.
    del sd["transformer.in_proj.weight"]
    torch.save(sd, path)
    with pytest.raises(CheckpointError, match="transformer.in_proj.weight"):
        load_model(path)


def test_config_stored_in_checkpoint_or_sidecar_wins_over_inference(tmp_path, reduced_sd):
    cfg = load_rdmnet_config("rdmnet_reduced_golden.yaml")
    d = config_to_dict(cfg)
    d["model"]["vote"]["nms_radius"] = 3.0  # not visible in any shape
    d["inference"]["voxel_size"] = 0.4
    path = tmp_path / "with_cfg.pth.tar"
    torch.save({"model": reduced_sd, "config": d}, path)
    _, got, _ = load_model(path)
    assert got.model.vote.nms_radius == 3.0 and got.input_voxel_size == 0.4
    side = tmp_path / "plain.pth.tar"
    torch.save({"model": reduced_sd}, side)
    with open(tmp_path / "plain.json", "w") as fh:
        json.dump(d, fh)
    _, got, _ = load_model(side)
    assert got.model.vote.nms_radius == 3.0


def test_default_checkpoint_lookup(tmp_path, monkeypatch, golden_dir):
    monkeypatch.setattr(checkpoints, "weights_dir", lambda: tmp_path / "weights")
    with pytest.raises(CheckpointError) as err:
        default_checkpoint_path()
    msg = str(err.value)
    assert "does not exist" in msg and "from_checkpoint(" in msg and str(tmp_path / "weights") in msg
    from rdmnet_core import Registrar

    with pytest.raises(CheckpointError, match="no shipped default"):
        Registrar.from_checkpoint(None, device="cpu")
    (tmp_path / "weights").mkdir()
    with pytest.raises(CheckpointError, match="has no"):
        default_checkpoint_path()
    target = tmp_path / "weights" / checkpoints.DEFAULT_CHECKPOINT_NAME
    target.write_bytes((golden_dir / REDUCED).read_bytes())
    assert default_checkpoint_path() == target
    reg = Registrar.from_checkpoint(device="cpu")
    assert reg.checkpoint == target and reg.config.model.backbone.init_dim == 16


def test_export_drops_training_state_and_keeps_architecture(tmp_path):
    """`rdmnet export`: a training snapshot (with Adam state) -> weights + embedded config + provenance that load
    with weights_only and no config argument, bit-identical weights; the small config's 0.45 m voxel survives
    (it cannot be inferred from tensor shapes)."""
    from rdmnet_core import Registrar
    from rdmnet_core.cli import main as cli_main
    from rdmnet_core.model.rdmnet import RDMNet

    cfg = load_rdmnet_config("rdmnet_small.yaml")
    torch.manual_seed(0)
    model = RDMNet(cfg.model)
    opt = torch.optim.Adam(model.parameters())
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    snap = tmp_path / "last.pth"
    torch.save({"epoch": 3, "iteration": 1234, "model": model.state_dict(), "optimizer": opt.state_dict(),
                "config": config_to_dict(cfg), "train_config": {"data": {"train": ["/x/sim00", "/x/sim05"]}}}, snap)
    out = tmp_path / "weights" / "model.pth"
    assert cli_main(["export", str(snap), str(out), "--note", "unit test"]) == 0
    assert out.stat().st_size < 0.6 * snap.stat().st_size  # no Adam moments
    raw = torch.load(out, map_location="cpu", weights_only=True)
    assert set(raw) == {"epoch", "iteration", "model", "config", "provenance"}
    assert raw["provenance"]["train_sequences"] == ["sim00", "sim05"] and raw["provenance"]["note"] == "unit test"
    reg = Registrar.from_checkpoint(out, device="cpu")
    assert reg.config.input_voxel_size == pytest.approx(0.45)
    for k, v in reg.model.state_dict().items():
        assert torch.equal(v, model.state_dict()[k]), k
    # --matching-config: the LGR / inference settings of a YAML replace the snapshot's; the architecture may not
    import yaml

    plain = dict(cfg.model.fine_matching.__dict__)
    from rdmnet_core.resources import config_path

    tuned = yaml.safe_load(config_path("rdmnet_small.yaml").read_text())
    tuned["model"]["fine_matching"].update(selection_radius=1.1, selection_steps=3)
    tuned["inference"]["min_inliers"] = 7
    (tmp_path / "tuned.yaml").write_text(yaml.safe_dump(tuned))
    snap_plain = tmp_path / "plain.pth"
    torch.save({"model": model.state_dict(), "config": config_to_dict(cfg), "epoch": 0, "iteration": 0}, snap_plain)
    out2 = tmp_path / "tuned.pth"
    assert cli_main(["export", str(snap_plain), str(out2), "--matching-config", str(tmp_path / "tuned.yaml")]) == 0
    reg2 = Registrar.from_checkpoint(out2, device="cpu")
    fm = reg2.config.model.fine_matching
    assert (fm.selection_radius, fm.selection_steps, reg2.config.inference.min_inliers) == (1.1, 3, 7)
    assert reg2.model.fine_matching.selection_radius == 1.1 and reg2.model.fine_matching.selection_steps == 3
    assert plain["selection_steps"] == 2 and reg2.config.input_voxel_size == pytest.approx(0.45)
    tuned["model"]["backbone"]["init_voxel_size"] = 0.3  # another architecture for the same tensor shapes
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(tuned))
    assert cli_main(["export", str(snap_plain), str(out2), "--matching-config", str(tmp_path / "other.yaml")]) == 2
    assert cli_main(["export", str(tmp_path / "missing.pth"), str(out)]) == 2
    torch.save({"model": model.state_dict()}, tmp_path / "bare.pth")  # no config: not a training snapshot
    assert cli_main(["export", str(tmp_path / "bare.pth"), str(tmp_path / "x.pth")]) == 2

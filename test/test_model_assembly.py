"""RDMNet assembly: typed configs, and the state dict of the official / reduced model against the golden manifests
(key for key, in order, shape for shape), so official weights load unchanged."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from rdmnet_core import config_io
from rdmnet_core.model.config import (RDMNetConfig, config_from_dict, config_to_dict, load_rdmnet_config,
                                      official_kitti_config)

import rdmnet_core.model.backbone  # noqa: E402,F401  (a broken install fails, never skips)
from rdmnet_core.model.rdmnet import RDMNet, StageTimer  # noqa: E402


def _manifest(golden_dir, name):
    with open(golden_dir / name) as fh:
        return json.load(fh)


def _assert_matches_manifest(model, manifest):
    params = dict(model.named_parameters())
    buffers = dict(model.named_buffers())
    sd = model.state_dict()
    expected = [(e["key"], tuple(e["shape"]), e["dtype"], e["kind"]) for e in manifest["state_dict"]]
    actual = [(k, tuple(v.shape), str(v.dtype).replace("torch.", ""), "parameter" if k in params else "buffer")
              for k, v in sd.items()]
    missing = sorted({e[0] for e in expected} - {a[0] for a in actual})
    unexpected = sorted({a[0] for a in actual} - {e[0] for e in expected})
    assert not missing and not unexpected, f"missing {missing[:10]}, unexpected {unexpected[:10]}"
    diff = [(e, a) for e, a in zip(expected, actual) if e != a]
    assert not diff, f"{len(diff)} entries differ (key order, shape, dtype or kind), first: {diff[:3]}"
    assert len(sd) == manifest["num_keys"]
    assert sum(p.numel() for p in params.values()) == manifest["total_trainable_parameters"]
    assert len(buffers) == manifest["num_buffers"]
    assert sum(b.numel() for b in buffers.values()) == manifest["total_buffer_elements"]
    per_module = {}
    for k, p in params.items():
        per_module[k.split(".")[0]] = per_module.get(k.split(".")[0], 0) + p.numel()
    assert per_module == manifest["parameters_per_top_level_module"]


def test_official_kitti_model_matches_manifest_full(golden_dir):
    model = RDMNet(official_kitti_config().model)
    _assert_matches_manifest(model, _manifest(golden_dir, "manifest_full.json"))


def test_reduced_model_matches_manifest_reduced(golden_dir):
    model = RDMNet(load_rdmnet_config("rdmnet_reduced_golden.yaml").model)
    _assert_matches_manifest(model, _manifest(golden_dir, "manifest_reduced.json"))
    # The reduced golden checkpoint loads strictly into the model built from the YAML.
    ckpt = torch.load(golden_dir / "rdmnet_reduced_seed0.pth.tar", map_location="cpu", weights_only=True)
    model.load_state_dict(ckpt["model"], strict=True)


def test_reduced_yaml_equals_golden_config_json(golden_dir):
    """Every network value of config/rdmnet_reduced_golden.yaml is the value the golden data was produced with."""
    ref = _manifest(golden_dir, "config_reduced.json")["cfg"]
    m = load_rdmnet_config("rdmnet_reduced_golden.yaml").model
    bb, ro, vo = ref["backbone"], ref["thdroformer"], ref["Vote"]
    for name in ("num_stages", "init_voxel_size", "kernel_size", "base_radius", "base_sigma", "group_norm",
                 "input_dim", "init_dim", "output_dim"):
        assert getattr(m.backbone, name) == bb[name], name
    assert m.backbone.init_radius == pytest.approx(bb["init_radius"])
    assert m.backbone.init_sigma == pytest.approx(bb["init_sigma"])
    assert list(m.backbone.neighbor_limits) == ref["neighbor_limits"]
    for name in ("input_dim", "hidden_dim", "output_dim", "num_heads", "num_layers", "input_dim2", "num_layers2",
                 "k2"):
        assert getattr(m.roformer, name) == ro[name], name
    assert list(m.vote.mlps) == vo["MLPS"]
    assert list(m.vote.max_translate_range) == vo["MAX_TRANSLATE_RANGE"]
    assert m.vote.nms_radius == vo["NMS_radius"] and m.vote.enabled == vo["inference_use_vote"]
    assert m.roformer.output_dim == vo["input_feats_dim"]
    cm, fm, mo = ref["coarse_matching"], ref["fine_matching"], ref["model"]
    assert m.coarse_matching.num_correspondences == cm["num_correspondences"]
    assert m.coarse_matching.dual_normalization == cm["dual_normalization"]
    assert m.fine_matching.num_points_in_patch == mo["num_points_in_patch"]
    assert m.fine_matching.num_sinkhorn_iterations == mo["num_sinkhorn_iterations"]
    for name in ("topk", "acceptance_radius", "mutual", "confidence_threshold", "use_dustbin",
                 "correspondence_threshold", "num_refinement_steps"):
        assert getattr(m.fine_matching, name) == fm[name], name
    # The official YAML differs from the reduced one exactly in the widths listed by the golden config.
    off = official_kitti_config().model
    diff = {(sec, f) for sec in ("backbone", "roformer", "vote") for f in config_to_dict(off)[sec]
            if config_to_dict(off)[sec][f] != config_to_dict(m)[sec][f]}
    assert diff == {("backbone", "group_norm"), ("backbone", "init_dim"), ("backbone", "output_dim"),
                    ("roformer", "input_dim"), ("roformer", "hidden_dim"), ("roformer", "output_dim"),
                    ("roformer", "input_dim2"), ("vote", "mlps")}


def test_config_rejects_typos_and_impossible_widths(tmp_path):
    data = config_to_dict(official_kitti_config())
    data["model"]["backbone"]["init_dimm"] = 32
    with pytest.raises(ValueError, match="init_dimm"):
        config_from_dict(data)
    data = config_to_dict(official_kitti_config())
    data["model"]["roformer"]["input_dim"] = 1024  # encoder ends at 32 * 64 = 2048
    with pytest.raises(ValueError, match="roformer.input_dim"):
        config_from_dict(data)
    data = config_to_dict(official_kitti_config())
    data["model"]["backbone"]["group_norm"] = 5
    with pytest.raises(ValueError, match="group_norm"):
        config_from_dict(data)
    # A round trip through YAML keeps every value (tuples included).
    path = tmp_path / "c.yaml"
    config_io.dump_yaml(official_kitti_config(), path)
    assert load_rdmnet_config(path) == official_kitti_config()


@pytest.mark.parametrize("name", ["rdmnet_kitti.yaml", "rdmnet_reduced_golden.yaml", "rdmnet_small.yaml"])
def test_shipped_configs_build(name):
    try:
        cfg = load_rdmnet_config(name)
    except FileNotFoundError:
        pytest.skip(f"{name} not present")
    model = RDMNet(cfg.model)
    assert isinstance(cfg, RDMNetConfig)
    # Widths and depths are recoverable from the state dict alone (the non-shape values come from `base`).
    from rdmnet_core.checkpoints import infer_config_from_state_dict

    assert infer_config_from_state_dict(model.state_dict(), base=cfg) == cfg


def test_forward_without_vote_uses_nodes_as_superpoints(golden_dir):
    """inference_use_vote=False (official MulRan setting): every stage-5 node becomes a superpoint."""
    from golden_utils import load_golden
    from rdmnet_core.ops import build_pyramid

    cfg = load_rdmnet_config("rdmnet_reduced_golden.yaml")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, vote=dataclasses.replace(cfg.model.vote, enabled=False)))
    model = RDMNet(cfg.model).eval()
    ckpt = torch.load(golden_dir / "rdmnet_reduced_seed0.pth.tar", map_location="cpu", weights_only=True)
    model.load_state_dict(ckpt["model"])
    g = load_golden(golden_dir, "B")
    pts = torch.from_numpy(np.array(g["points_s1"]))
    n_ref = int(g["lengths_s1"][0])
    # A 60 m x 60 m crop keeps the test fast; the crop is a valid pair of clouds on its own.
    keep = (pts[:, :2].abs() < 30).all(1)
    ref, src = pts[:n_ref][keep[:n_ref]], pts[n_ref:][keep[n_ref:]]
    bb = cfg.model.backbone
    pyr = build_pyramid(ref, src, 5, bb.init_voxel_size, bb.init_radius, list(bb.neighbor_limits))
    timer = StageTimer()
    with torch.inference_mode():
        out = model(pyr, torch.ones(pyr.points[0].shape[0], 1), timer=timer)
    assert out["nms_mask"].all()
    n5 = pyr.lengths[-1].tolist()
    assert out["superpoints_ref"].shape[0] == n5[0] and out["superpoints_src"].shape[0] == n5[1]
    torch.testing.assert_close(out["superpoints_ref"], pyr.points[-1][:n5[0]])
    assert set(timer.times) == {"encoder", "roformer1", "decoder", "vote_nms", "roformer2", "point_to_node",
                                "coarse_matching", "sinkhorn", "lgr"}
    T = out["estimated_transform"].double()
    assert torch.allclose(T[:3, :3] @ T[:3, :3].T, torch.eye(3, dtype=torch.float64), atol=1e-5)

"""A per-cloud encoder (issue #32, ``backbone.norm_scope: cloud``): GroupNorm statistics per cloud, so that a cloud's
encoding does not depend on its partner and an odometry keyframe is encoded once, when it is prepared, for both of
its edges. Shown on real KITTI 09 scans with the shipped weights: the encoding of a cloud alone is its rows of the
pair's encoding bit for bit, and registering prepared (encoded) clouds gives the raw call's answer bit for bit."""
import dataclasses

import numpy as np
import pytest
import torch

from rdmnet_core import Registrar
from rdmnet_core.checkpoints import default_checkpoint_path
from rdmnet_core.model.config import ModelConfig
from rdmnet_core.ops import stack_pyramids


def _scan(kitti09, frame):
    return np.fromfile(kitti09 / "velodyne" / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]


def _with_norm_scope(tmp_path, scope):
    ckpt = torch.load(default_checkpoint_path(), map_location="cpu", weights_only=True)
    ckpt["config"]["model"]["backbone"]["norm_scope"] = scope
    path = tmp_path / f"shipped_{scope}.pth"
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="module")
def per_cloud(tmp_path_factory):
    path = _with_norm_scope(tmp_path_factory.mktemp("model"), "cloud")
    return Registrar.from_checkpoint(path, device="cpu").ordered()


def test_a_cloud_encoded_alone_is_its_rows_of_the_pair(per_cloud, kitti09):
    ref, src = per_cloud.prepare(_scan(kitti09, 14)), per_cloud.prepare(_scan(kitti09, 10))
    assert per_cloud.model.per_cloud_encoder and ref.encoding is not None and src.encoding is not None
    pyramid = stack_pyramids(ref.pyramid, src.pyramid)
    with torch.inference_mode():
        pair = per_cloud.model.encoder(torch.ones((pyramid.points[0].shape[0], 1)), pyramid, per_cloud=True)
        shared_stats = per_cloud.model.encoder(torch.ones((pyramid.points[0].shape[0], 1)), pyramid)
    for stage, (p, r, s) in enumerate(zip(pair, ref.encoding, src.encoding)):
        n = r.shape[0]
        assert p.shape[0] == n + s.shape[0]
        assert torch.equal(p[:n], r) and torch.equal(p[n:], s), stage
    # the official statistics over both clouds give other features: the split is what makes the reuse possible
    assert not torch.equal(shared_stats[-1], pair[-1])


@pytest.mark.parametrize("symmetric", [False, True])
def test_encoded_clouds_give_the_raw_answer(per_cloud, kitti09, symmetric):
    src, ref = _scan(kitti09, 10), _scan(kitti09, 14)
    direct = per_cloud.register(src, ref, symmetric=symmetric)
    # KITTI 09 frames 10 -> 14 (about 1.6 m forward): the network registers them right
    assert direct.success and abs(np.linalg.norm(direct.transform[:3, 3]) - 1.6) < 0.3, direct.message
    p_src, p_ref = per_cloud.prepare(src), per_cloud.prepare(ref)
    for s, r in ((src, p_ref), (p_src, p_ref), (p_src, ref)):
        res = per_cloud.register(s, r, symmetric=symmetric)
        assert np.array_equal(res.transform, direct.transform)
        assert np.array_equal(res.src_corr_points, direct.src_corr_points)
        assert res.confidence == direct.confidence
    # the keyframe's encoding is reused, not recomputed: no encoder stage in a call with two encoded clouds
    assert per_cloud.register(p_src, p_ref, symmetric=symmetric).timings.get("encoder", 0.0) == 0.0


def test_encodings_belong_to_their_model(per_cloud, kitti09, tmp_path):
    pair_scope = Registrar.from_checkpoint(_with_norm_scope(tmp_path, "pair"), device="cpu").ordered()
    prepared = pair_scope.prepare(_scan(kitti09, 14))
    assert prepared.encoding is None  # the official encoder: nothing per cloud to keep
    with pytest.raises(ValueError, match="prepared with settings"):  # another model's prepared cloud is refused
        per_cloud.register(_scan(kitti09, 10), prepared)
    enc = per_cloud.prepare(_scan(kitti09, 14))
    pyramid = stack_pyramids(enc.pyramid, enc.pyramid)
    with pytest.raises(ValueError, match="per-cloud encoder"):
        pair_scope.model(pyramid, torch.ones((pyramid.points[0].shape[0], 1)), encodings=(enc.encoding, enc.encoding))
    with pytest.raises(ValueError, match="norm_scope"):
        cfg = ModelConfig()
        dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, norm_scope="batch")).validate()

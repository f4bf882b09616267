"""Per-cloud caching (issue #32): a cloud's pyramid depends on that cloud alone, so `Registrar.prepare` builds it
once and `register` accepts the prepared cloud in place of the array, with the same answers bit for bit."""
import dataclasses

import numpy as np
import pytest
import torch

from rdmnet_core import Registrar
from rdmnet_core.model.config import load_rdmnet_config
from rdmnet_core.ops import build_cloud_pyramid, build_pyramid, grid_subsample, stack_pyramids
from rdmnet_core.registration.rdmnet import PreparedCloud
from rdmnet_core.types import FailureReason

REDUCED = "rdmnet_reduced_seed0.pth.tar"


def _scan(kitti09, frame, half=15.0):
    p = np.fromfile(kitti09 / "velodyne" / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)
    return p[(np.abs(p[:, 0]) < half) & (np.abs(p[:, 1]) < half)]  # a 30 m crop keeps the network run short


@pytest.fixture(scope="module")
def registrar(golden_dir):
    cfg = load_rdmnet_config("rdmnet_reduced_golden.yaml")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, coarse_matching=dataclasses.replace(
        cfg.model.coarse_matching, num_correspondences=64)))
    return Registrar.from_checkpoint(golden_dir / REDUCED, config=cfg, device="cpu")


def _voxelized(kitti09, frame, half=15.0):
    p = torch.from_numpy(np.ascontiguousarray(_scan(kitti09, frame, half)[:, :3]))
    return grid_subsample(p, torch.tensor([p.shape[0]]), 0.3)[0]


def test_stacked_cloud_pyramids_equal_the_pair_pyramid(kitti09):
    # clouds of very different sizes (30 m and 12 m crops): the narrower tables are padded to the wider
    ref, src = _voxelized(kitti09, 10), _voxelized(kitti09, 14, half=6.0)
    settings = (5, 0.3, 1.275, (65, 62, 68, 70, 80))
    pair = build_pyramid(ref, src, *settings)
    one_ref, one_src = build_cloud_pyramid(ref, *settings), build_cloud_pyramid(src, *settings)
    one_ref.nearest_upsampling(2)  # nearest columns cached on both clouds are stacked, not searched again
    one_src.nearest_upsampling(2)
    stacked = stack_pyramids(one_ref, one_src)
    assert 2 in stacked._nearest
    for name in ("points", "lengths", "neighbors", "subsampling"):
        for i, (a, b) in enumerate(zip(getattr(pair, name), getattr(stacked, name))):
            assert a.dtype == b.dtype and torch.equal(a, b), f"{name}[{i}]"
    for i in range(4):
        assert torch.equal(pair.nearest_upsampling(i), stacked.nearest_upsampling(i)), i
    for i, (a, b) in enumerate(zip(pair.upsampling, stack_pyramids(one_ref, one_src).upsampling)):
        assert torch.equal(a, b), f"upsampling[{i}]"
    # the swapped order from the same two (the symmetric pass) is the swapped pair's pyramid
    assert all(torch.equal(a, b) for a, b in zip(build_pyramid(src, ref, *settings).neighbors,
                                                 stack_pyramids(one_src, one_ref).neighbors))
    with pytest.raises(ValueError, match="one-cloud"):
        stack_pyramids(pair, one_src)


@pytest.mark.parametrize("symmetric", [False, True])
def test_prepared_clouds_give_the_same_registration(registrar, kitti09, symmetric):
    src, ref = _scan(kitti09, 10), _scan(kitti09, 14)
    direct, out_direct = registrar.register_with_outputs(src, ref, symmetric=symmetric)
    # the reduced random golden model answers wrongly here; what matters is that the network ran on real
    # correspondences, and every prepared variant must reproduce them bit for bit
    assert out_direct and len(direct.src_corr_points) > 0, direct.message
    prepared_ref = registrar.prepare(ref)
    assert isinstance(prepared_ref, PreparedCloud) and prepared_ref.failure is None
    for s, r in ((src, prepared_ref), (registrar.prepare(src), prepared_ref), (registrar.prepare(src), ref)):
        res, out = registrar.register_with_outputs(s, r, symmetric=symmetric)
        assert np.array_equal(res.transform, direct.transform)
        assert np.array_equal(res.src_corr_points, direct.src_corr_points)
        assert np.array_equal(res.ref_corr_points, direct.ref_corr_points)
        assert res.confidence == direct.confidence and res.message == direct.message
        assert torch.equal(out["dec_feats_s2"], out_direct["dec_feats_s2"])
    # the prepared cloud is reused unchanged: a second edge against it gives the same answer again
    assert np.array_equal(registrar.register(src, prepared_ref, symmetric=symmetric).transform, direct.transform)


def test_prepared_cloud_problems_and_misuse(registrar, kitti09):
    src, ref = _scan(kitti09, 10), _scan(kitti09, 14)
    tiny = ref[:40]  # 40 raw points: fewer than inference.min_points after voxelization
    raw = registrar.register(src, tiny)
    prepared = registrar.prepare(tiny)
    assert prepared.failure is FailureReason.TOO_FEW_POINTS and prepared.pyramid is None
    res = registrar.register(src, prepared)
    assert not res.success and res.failure is raw.failure and res.message == raw.message
    far = registrar.prepare(ref * np.float32(1e4))
    assert far.failure is FailureReason.OUT_OF_RANGE
    assert registrar.register(src, far).message.startswith("ref has coordinates beyond")
    # prepared without voxelization: another input, refused with the reason
    with pytest.raises(ValueError, match="prepared with settings"):
        registrar.register(src, registrar.prepare(ref, voxelize=False))
    guess = np.eye(4)
    guess[0, 3] = 1.0
    with pytest.raises(ValueError, match="initial_guess"):
        registrar.register(registrar.prepare(src), ref, initial_guess=guess)
    # a guess moves the raw src only: a prepared ref takes it, same answer as the raw ref
    assert np.array_equal(registrar.register(src, registrar.prepare(ref), initial_guess=guess).transform,
                          registrar.register(src, ref, initial_guess=guess).transform)

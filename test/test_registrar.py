"""Registrar on real KITTI scans: raw-scan voxelization, result contract, bad inputs, RANSAC option, threads.

The weights are the golden reduced random model, so transforms are not meant to be accurate here (accuracy against
the official code is test_golden_end_to_end.py); what is tested is the data path around the network.
"""
import numpy as np
import pytest
import torch

import rdmnet_core.model.backbone  # noqa: E402,F401  (a broken install fails, never skips)
from rdmnet_core import Registrar, Registration  # noqa: E402
from rdmnet_core.ops import grid_subsample  # noqa: E402
from rdmnet_core.registration import RegistrationInputError, compute_confidence, resolve_device  # noqa: E402

REDUCED = "rdmnet_reduced_seed0.pth.tar"


def _scan(kitti09, frame):
    return np.fromfile(kitti09 / "velodyne" / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)


@pytest.fixture(scope="module")
def registrar(golden_dir):
    # 64 instead of 256 coarse correspondences (a matching setting, not part of the weights): 4x less Sinkhorn
    # work, which dominates a CPU run; everything under test here is independent of it.
    import dataclasses

    from rdmnet_core.model.config import load_rdmnet_config

    cfg = load_rdmnet_config("rdmnet_reduced_golden.yaml")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, coarse_matching=dataclasses.replace(
        cfg.model.coarse_matching, num_correspondences=64)))
    return Registrar.from_checkpoint(golden_dir / REDUCED, config=cfg, device="auto")


@pytest.fixture(scope="module")
def raw_pair(kitti09):
    # A 30 m x 30 m crop around the sensor keeps the network run short; the clouds are still real scans
    # (~95k raw points each, ~8k after the 0.3 m voxelization).
    src, ref = _scan(kitti09, 10), _scan(kitti09, 14)
    crop = lambda p: p[(np.abs(p[:, 0]) < 15) & (np.abs(p[:, 1]) < 15)]  # noqa: E731
    return crop(src), crop(ref)


@pytest.fixture(scope="module")
def raw_result(registrar, raw_pair):
    src, ref = raw_pair
    return registrar.register_with_outputs(src, ref)  # (N, 4) x, y, z, intensity: extra columns ignored


def test_device_auto_and_eval_mode(registrar):
    assert registrar.device == resolve_device("auto")
    assert registrar.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert not registrar.model.training
    assert registrar.config.model.coarse_matching.num_correspondences == 64  # the explicit config is used


def test_raw_scans_are_voxelized_at_0p3_m(registrar, raw_pair, raw_result):
    src, ref = raw_pair
    result, out = raw_result
    lengths = torch.tensor([len(ref), len(src)])
    expected, exp_len = grid_subsample(torch.from_numpy(np.concatenate([ref[:, :3], src[:, :3]])), lengths, 0.3)
    assert out["lengths_s1"].tolist() == exp_len.tolist()
    assert len(ref) > 3 * int(exp_len[0])  # raw KITTI density: a real reduction
    # The same clouds voxelized by the caller and fed with voxelize=False give the identical result.
    n = int(exp_len[0])
    pre = registrar.register(expected[n:].numpy(), expected[:n].numpy(), voxelize=False)
    np.testing.assert_array_equal(pre.transform, result.transform)
    np.testing.assert_array_equal(pre.ref_corr_points, result.ref_corr_points)


def test_result_contract(raw_result):
    result, out = raw_result
    assert isinstance(result, Registration)
    T = result.transform
    assert T.dtype == np.float64 and T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    assert not np.allclose(T, np.eye(4), atol=1e-3)  # the pose comes from the matches, not a fallback identity
    c = result.num_correspondences
    assert c > 0 and result.ref_corr_points.shape == (c, 3) and result.src_corr_points.shape == (c, 3)
    # Inliers and confidence from the definition (registration.py module docstring), written out here: inliers =
    # correspondences that T maps within 0.6 m; confidence = inlier ratio x (1 - exp(-inliers / 30)).
    src_c, ref_c = result.src_corr_points.astype(np.float64), result.ref_corr_points.astype(np.float64)
    inliers = int((np.linalg.norm(src_c @ T[:3, :3].T + T[:3, 3] - ref_c, axis=1) < 0.6).sum())
    assert result.num_inliers == inliers > 0
    assert result.confidence == pytest.approx(inliers / c * (1 - np.exp(-inliers / 30.0)), rel=1e-12)
    assert result.success == (result.num_inliers >= 10)
    for k in ("voxelize", "pyramid", "encoder", "roformer1", "decoder", "vote_nms", "roformer2", "point_to_node",
              "coarse_matching", "sinkhorn", "lgr", "total"):
        assert result.timings[k] > 0.0, k  # every stage ran (perf_counter differences of real work)
    assert result.timings["total"] >= sum(v for k, v in result.timings.items() if k != "total") * 0.99


def test_confidence_definition():
    rng = np.random.default_rng(0)
    src = rng.uniform(-20, 20, (200, 3))
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 0.5]
    ref = src + T[:3, 3]
    ref[150:] += 5.0  # 50 outliers
    n, conf = compute_confidence(ref, src, T, 0.6, 30.0)
    assert n == 150
    assert conf == pytest.approx(0.75 * (1 - np.exp(-5.0)))
    assert compute_confidence(ref[:0], src[:0], T, 0.6, 30.0) == (0, 0.0)
    T_bad = T.copy()
    T_bad[0, 0] = np.nan
    assert compute_confidence(ref, src, T_bad, 0.6, 30.0) == (0, 0.0)


def test_nan_rows_are_dropped_and_reported(registrar, raw_pair, raw_result):
    src, ref = raw_pair
    bad = np.full((40, 4), np.nan, np.float32)
    bad[::3, :3] = np.inf
    bad[1::3, :2] = 1.0  # NaN only in z
    src_nan = np.insert(src, np.arange(0, 40 * 500, 500), bad, axis=0)  # spread through the cloud
    result = registrar.register(src_nan, ref)
    np.testing.assert_array_equal(result.transform, raw_result[0].transform)  # same finite points, same order
    assert "non-finite points: src 40, ref 0" in result.message


@pytest.mark.parametrize("bad, match", [
    (np.zeros((100, 2), np.float32), "shape"),
    (np.zeros(300, np.float32), "shape"),
    (np.array([["a", "b", "c"]] * 200), "numeric"),
])
def test_malformed_arrays_raise_typed_errors(registrar, raw_pair, bad, match):
    with pytest.raises(RegistrationInputError, match=match):
        registrar.register(bad, raw_pair[1])
    with pytest.raises(RegistrationInputError, match=match):
        registrar.register(raw_pair[0], bad)


def test_unusable_clouds_give_a_failed_result(registrar, raw_pair):
    src, ref = raw_pair
    rng = np.random.default_rng(1)
    line = np.zeros((5000, 3), np.float32)
    line[:, 0] = np.linspace(-40, 40, 5000)
    tiny = rng.uniform(0.1, 2.9, (5000, 3)).astype(np.float32)  # inside one 4.8 m stage-5 cell: one node
    cases = {
        "all NaN": (np.full((1000, 3), np.nan, np.float32), "no finite points"),
        "empty": (np.zeros((0, 3), np.float32), "no finite points"),
        "too few": (src[:50], "fewer than inference.min_points"),
        "collinear": (line, "collinear"),
        "one point repeated": (np.repeat(src[:1, :3], 5000, 0), "fewer than inference.min_points"),
        "small extent": (tiny, "too few coarse nodes"),
        "not metres": (src[:, :3] * np.float32(1e6), "coordinates beyond"),
    }
    for name, (cloud, match) in cases.items():
        result = registrar.register(cloud, ref)
        assert not result.success, name
        assert match in result.message, (name, result.message)
        np.testing.assert_array_equal(result.transform, np.eye(4))
        assert result.num_correspondences == 0 and result.confidence == 0.0


def test_ransac_estimator_over_the_same_correspondences(registrar, raw_pair, raw_result):
    src, ref = raw_pair
    lgr_result, _ = raw_result
    import dataclasses

    ransac = registrar.with_estimator("ransac")
    assert ransac.model is registrar.model and ransac.config.inference.ransac.num_iterations == 50000
    # Fewer iterations than the official 50 000 keep the test short; the option path is the same.
    inf = ransac.config.inference
    ransac.config = dataclasses.replace(ransac.config, inference=dataclasses.replace(
        inf, ransac=dataclasses.replace(inf.ransac, num_iterations=5000)))
    r1 = ransac.register(src, ref)
    np.testing.assert_array_equal(r1.ref_corr_points, lgr_result.ref_corr_points)
    T = r1.transform
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert "ransac" in r1.timings
    # RANSAC maximises the consensus at its 0.3 m threshold over these correspondences: it finds at least as many
    # as LGR's pose does (measured on this pair: 5 against 3; the identity: 0).
    src_c, ref_c = r1.src_corr_points.astype(np.float64), r1.ref_corr_points.astype(np.float64)

    def consensus(M):
        return int((np.linalg.norm(src_c @ M[:3, :3].T + M[:3, 3] - ref_c, axis=1) < 0.3).sum())

    assert consensus(T) >= max(consensus(lgr_result.transform), 3)
    assert not np.array_equal(T, lgr_result.transform)
    with pytest.raises(ValueError, match="estimator"):
        registrar.with_estimator("teaser")


def test_threads_are_restored(golden_dir, raw_pair):
    import dataclasses

    reg = Registrar.from_checkpoint(golden_dir / REDUCED, device="cpu")
    reg.config = dataclasses.replace(reg.config, inference=dataclasses.replace(reg.config.inference, num_threads=1))
    before = torch.get_num_threads()
    reg.register(raw_pair[0][:50], raw_pair[1])  # fails fast (too few points), still inside the thread scope
    assert torch.get_num_threads() == before


def test_inference_settings_are_checked_when_a_registrar_is_made(registrar):
    """A negative number of refinement passes or an unknown estimator is a clear error at construction (and in
    with_inference), not a silently skipped step."""
    with pytest.raises(ValueError, match="refine_passes"):
        registrar.with_inference(refine_passes=-1)
    with pytest.raises(ValueError, match="estimator"):
        registrar.with_inference(estimator="icp")
    assert registrar.with_inference(refine_passes=2).config.inference.refine_passes == 2
    assert registrar.with_inference(refine_passes=2).ordered().config.inference.refine_passes == 0

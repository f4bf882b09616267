"""The registration package: one protocol (every registrar takes an initial guess), one place that applies a guess
by moving the points, failures with an enum reason. Real registrars on real KITTI scans."""
from __future__ import annotations

import numpy as np
import pytest

from rdmnet_core.geometry import make_transform
from rdmnet_core.registration import (FailureReason, GicpConfig, GicpRegistrar, PairRegistrar, RefineConfig,
                                      RefinedRegistrar, Refiner, Registration, RegistrarConfig, make_registrar, register_pretransformed)
from rdmnet_core.registration.base import moved
from rdmnet_core.sources.kitti import read_velodyne_bin
from scipy.spatial.transform import Rotation


@pytest.fixture(scope="module")
def pair(kitti09):
    src = read_velodyne_bin(kitti09 / "velodyne" / "000011.bin")[:, :3]
    ref = read_velodyne_bin(kitti09 / "velodyne" / "000010.bin")[:, :3]
    return src, ref


def test_registration_results_say_whether_and_why_they_failed():
    with pytest.raises(TypeError):
        Registration(transform=np.eye(4))  # no default success
    with pytest.raises(ValueError, match="needs its FailureReason"):
        Registration(transform=np.eye(4), success=False)
    with pytest.raises(ValueError, match="no failure reason"):
        Registration(transform=np.eye(4), success=True, failure=FailureReason.DEGENERATE)
    few = GicpRegistrar().register(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32))
    assert not few.success and few.failure is FailureReason.TOO_FEW_POINTS


def test_every_registrar_is_the_protocol_and_says_its_role(shipped_model):
    gicp = make_registrar(RegistrarConfig(kind="icp"))
    net = make_registrar(RegistrarConfig(kind="rdmnet", device="cpu"))
    for reg in (gicp, net, net.base):
        assert isinstance(reg, PairRegistrar)
    assert not gicp.is_learned and net.is_learned and net.base.is_learned
    assert isinstance(net, RefinedRegistrar)  # refinement on by default, for the network only
    import rdmnet_core.registrars as old  # the deprecated module name still resolves to the same classes

    assert old.GicpRegistrar is GicpRegistrar and not hasattr(old, "accepts_initial_guess")


def test_the_network_applies_a_guess_by_moving_the_source(pair, shipped_model):
    """Registrar.register(src, ref, initial_guess=T) is the answer for src moved by T, composed with T."""
    src, ref = pair
    net = make_registrar(RegistrarConfig(kind="rdmnet", device="cpu", refine=RefineConfig(enabled=False)))
    T = make_transform(Rotation.from_euler("z", 2.0, degrees=True).as_matrix(), [0.4, -0.1, 0.0])
    guessed = net.register(src, ref, initial_guess=T)
    by_hand = net.register(moved(src, T), ref)
    assert guessed.success and by_hand.success
    np.testing.assert_array_equal(guessed.transform, np.asarray(by_hand.transform) @ T)
    # An identity guess moves nothing: the same answer as no guess, bit for bit.
    np.testing.assert_array_equal(net.register(src, ref, initial_guess=np.eye(4)).transform,
                                  net.register(src, ref).transform)


def test_gicp_takes_the_guess_natively_and_refinement_passes_it_on(pair):
    src, ref = pair
    gicp = GicpRegistrar()
    T = make_transform(np.eye(3), [0.9, 0.0, 0.0])  # ~ the true step between frames 10 and 11
    native = gicp.register(src, ref, initial_guess=T)
    refined = RefinedRegistrar(GicpRegistrar(), Refiner(RefineConfig())).register(src, ref, initial_guess=T)
    np.testing.assert_array_equal(refined.seed_transform, native.transform)  # the base got the same guess
    # pretransform: the same alignment reached from the moved points (a local method: close, not bit-identical)
    pre = register_pretransformed(gicp.register, src, ref, T)
    assert np.abs(pre.transform[:3, 3] - native.transform[:3, 3]).max() < 0.02


def test_coarse_source_tracks_and_a_full_resolution_edge_is_the_full_registration(pair):
    """``source_resolution``: the source downsampled coarser (fewer points, close answer); ``full_resolution=True``
    is the registration of a tracker without it, bit for bit, and leaves the source preprocessed as the next
    reference (reused, not recomputed)."""
    src, ref = pair
    T = make_transform(np.eye(3), [0.9, 0.0, 0.0])
    full = GicpRegistrar().register(src, ref, initial_guess=T)
    coarse_tracker = GicpRegistrar(GicpConfig(source_resolution=1.0))
    assert coarse_tracker.coarse_source and not GicpRegistrar().coarse_source
    coarse = coarse_tracker.register(src, ref, initial_guess=T)
    assert coarse.success and np.abs(coarse.transform[:3, 3] - full.transform[:3, 3]).max() < 0.05
    # Ground truth of frames 10 -> 11 is ~0.9 m forward; the coarse source lands within centimetres of the full one
    # but not on it (a different cloud), so the two are told apart.
    assert not np.array_equal(coarse.transform, full.transform)
    edge = coarse_tracker.register(src, ref, initial_guess=coarse.transform, full_resolution=True)
    again = GicpRegistrar().register(src, ref, initial_guess=coarse.transform)
    np.testing.assert_array_equal(edge.transform, again.transform)
    # The edge's source is now a cached reference: registering onto it preprocesses nothing at full resolution.
    resolutions = []
    preprocess = coarse_tracker._preprocess
    coarse_tracker._preprocess = lambda points, resolution: (resolutions.append(resolution),
                                                             preprocess(points, resolution))[1]
    onto_new = coarse_tracker.register(ref, src, initial_guess=np.linalg.inv(edge.transform))
    assert onto_new.success and resolutions == [1.0]


def test_registrars_that_preprocess_alike_share_their_clouds(pair):
    """The edge job's full-resolution GICP (the tracker's config) and the network's refinement (another distance and
    iteration count, the same voxels and neighbours) register one pair: sharing the cache, the second preprocesses
    nothing, and each answer is the one it gives alone, bit for bit. Other voxels never share."""
    src, ref = pair
    T = make_transform(np.eye(3), [0.9, 0.0, 0.0])
    refine_config = GicpConfig(max_correspondence_distance=0.5, max_iterations=30)
    alone = GicpRegistrar(refine_config).register(src, ref, initial_guess=T, full_resolution=True)
    edge_gicp, refine = GicpRegistrar(GicpConfig(source_resolution=1.0)), GicpRegistrar(refine_config)
    assert edge_gicp.share_references(refine)
    first = edge_gicp.register(src, ref, initial_guess=T, full_resolution=True)
    np.testing.assert_array_equal(first.transform, GicpRegistrar().register(src, ref, initial_guess=T).transform)
    built = []
    preprocess = refine._preprocess
    refine._preprocess = lambda points, resolution: (built.append(resolution), preprocess(points, resolution))[1]
    second = refine.register(src, ref, initial_guess=T, full_resolution=True)
    assert built == [] and second.timings["preprocess"] < first.timings["preprocess"]
    np.testing.assert_array_equal(second.transform, alone.transform)
    assert not GicpRegistrar(GicpConfig(downsampling_resolution=0.5)).share_references(refine)


@pytest.mark.parametrize("resolution", [0.2, 0.3, -1.0])
def test_a_source_resolution_not_coarser_than_the_reference_is_refused(resolution):
    """0 means the reference's voxels; anything else must be coarser, else it would be ignored without a word."""
    with pytest.raises(ValueError, match="source_resolution"):
        GicpRegistrar(GicpConfig(downsampling_resolution=0.3, source_resolution=resolution))
    assert not GicpRegistrar(GicpConfig(downsampling_resolution=0.3, source_resolution=0.0)).coarse_source


def test_gicp_preprocessing_is_the_same_on_any_number_of_threads(pair):
    """The k-d tree and covariances run on every core; the result is bit-identical to one thread (so the engine
    stays deterministic across machines with different core counts)."""
    src, ref = pair
    T = make_transform(np.eye(3), [0.9, 0.0, 0.0])
    one = GicpRegistrar(GicpConfig(preprocess_threads=1)).register(src, ref, initial_guess=T)
    two = GicpRegistrar(GicpConfig(preprocess_threads=2)).register(src, ref, initial_guess=T)
    np.testing.assert_array_equal(one.transform, two.transform)
    a, _ = GicpRegistrar(GicpConfig(preprocess_threads=1))._preprocess(ref, 0.3)
    b, _ = GicpRegistrar(GicpConfig(preprocess_threads=2))._preprocess(ref, 0.3)
    np.testing.assert_array_equal(a.covs(), b.covs())
    np.testing.assert_array_equal(a.normals(), b.normals())

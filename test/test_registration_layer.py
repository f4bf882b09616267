"""The registration package: one protocol (every registrar takes an initial guess), one place that applies a guess
by moving the points, failures with an enum reason. Real registrars on real KITTI scans."""
from __future__ import annotations

import numpy as np
import pytest

from rdmnet_core.geometry import make_transform
from rdmnet_core.registration import (FailureReason, GicpRegistrar, PairRegistrar, RefineConfig, RefinedRegistrar,
                                      Refiner, Registration, RegistrarConfig, make_registrar, register_pretransformed)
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

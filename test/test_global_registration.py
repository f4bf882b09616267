"""Global, prior-free registration (rdmnet_core.recovery) on real KITTI scans: any heading, and refusals.

Real pairs: seq 00 key frames 71 -> 80 (the second turn: 82 deg of yaw over 14.3 m; GICP's own optimum, on these
raw, not deskewed scans, lies 0.28 m / 0.79 deg from the official ground truth) and 10 -> 15 (straight, 10 m)
with its source turned about z by 150 / 180 deg: an honest construction for a rotation-invariant method, and for
the network's hypotheses over the whole circle. Pairs without overlap: seq 00 scans 90 m apart, a seq 09 scan
against a seq 00 one.
"""
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rdmnet_core.config_io import ConfigError, from_dict
from rdmnet_core.geometry import make_transform, relative_errors
from rdmnet_core.recovery import (GlobalRegistrationConfig, KissMatcherConfig, VerificationConfig, Verifier,
                                  global_register)
from rdmnet_core.recovery.global_registration import GlobalRegistration, TOO_FEW_POINTS
from rdmnet_core.recovery.verification import REFUSED_CORRECTION, REFUSED_FIT, REFUSED_STRUCTURE
from rdmnet_core.sources.kitti import KittiSource

KISS_ONLY = GlobalRegistrationConfig(methods=("kiss_matcher",))


def _scan(source: KittiSource, i: int) -> np.ndarray:
    return np.fromfile(source.files[i], np.float32).reshape(-1, 4)[:, :3]


@pytest.fixture(scope="module")
def turn(kitti00):
    """Key frames 70..81 of seq 00 (the second turn)."""
    return KittiSource(kitti00(70, 12))


@pytest.fixture(scope="module")
def straight(kitti00):
    """Key frames 10..15 of seq 00 (straight road)."""
    return KittiSource(kitti00(10, 6))


def _turned(source: KittiSource, i: int, j: int, yaw_deg: float):
    """(src j turned by yaw about z, ref i, ground truth src -> ref of the turned source)."""
    A = make_transform(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), np.zeros(3))
    src = (_scan(source, j).astype(np.float64) @ A[:3, :3].T).astype(np.float32)
    return src, _scan(source, i), source.ground_truth.relative(i, j) @ np.linalg.inv(A)


def test_kiss_matcher_registers_a_real_turn_beyond_80_deg(turn):
    T_gt = turn.ground_truth.relative(1, 10)  # key frames 71 -> 80
    assert np.degrees(np.arctan2(T_gt[1, 0], T_gt[0, 0])) > 80
    res = global_register(_scan(turn, 10), _scan(turn, 1), KISS_ONLY)
    rre, rte = relative_errors(res.T, T_gt)
    assert res.valid and res.method == "kiss_matcher", res
    assert rte <= 0.5 and rre <= 1.0, (rte, rre)
    assert res.inliers >= KISS_ONLY.kiss_matcher.min_inliers and res.fit >= KISS_ONLY.verification.min_fit
    assert 0 < res.cost_s == pytest.approx(sum(res.method_cost_s.values()), abs=0.5)


def test_kiss_matcher_registers_a_real_pair_turned_by_150_deg(straight):
    src, ref, T_gt = _turned(straight, 0, 5, 150.0)
    res = global_register(src, ref, KISS_ONLY)
    rre, rte = relative_errors(res.T, T_gt)
    assert res.valid, res
    assert rte <= 0.5 and rre <= 1.0, (rte, rre)


def test_network_with_full_circle_yaw_registers_a_pair_turned_by_180_deg(straight, shipped_model, test_device):
    from rdmnet_core.registration import RegistrarConfig, make_registrar

    network = make_registrar(RegistrarConfig(checkpoint=str(shipped_model), device=test_device))
    src, ref, T_gt = _turned(straight, 0, 5, 180.0)
    config = GlobalRegistrationConfig(methods=("network",), network_yaw_step_deg=90.0)
    res = global_register(src, ref, config, network=network)
    rre, rte = relative_errors(res.T, T_gt)
    assert res.valid and res.method == "network", res
    assert rte <= 0.5 and rre <= 1.0, (rte, rre)
    assert [a.yaw_deg for a in res.attempts] == [0.0, 90.0, 180.0, 270.0]
    # the network is trained within +-45 deg: the hypothesis that undoes the turn is among the accepted ones
    assert 180.0 in [a.yaw_deg for a in res.attempts if not a.reason]


def test_pairs_without_overlap_are_refused(turn, straight, kitti09):
    # KISS-Matcher's answer for seq 00 key frames 80 onto 10 (90 m apart) keeps 4 final inliers: with the
    # inlier floor lowered to 3, the verification is what refuses it
    verified = GlobalRegistrationConfig(methods=("kiss_matcher",), kiss_matcher=KissMatcherConfig(min_inliers=3))
    far = global_register(_scan(turn, 10), _scan(straight, 0), verified)
    verdict = far.attempts[0].verdict
    assert verdict is not None and far.reason in (REFUSED_CORRECTION, REFUSED_FIT, REFUSED_STRUCTURE), far
    assert verdict.structure_fit < 0.2  # refused by the fit too, had GICP stayed near the seed
    other = global_register(np.fromfile(kitti09 / "velodyne/000010.bin", np.float32).reshape(-1, 4),
                            _scan(turn, 1), KISS_ONLY)  # seq 09 onto seq 00
    for res in (far, other):
        assert not res.valid and res.method == "" and res.reason, res
        assert np.array_equal(res.T, np.eye(4))


def test_verification_refuses_wrong_answers_and_accepts_the_truth(turn, straight):
    """The verification itself, on seeds of known quality: the truth of the turn pair; the same pair flipped by
    180 deg (a wrong answer on overlapping scans); the truth applied to a reference 90 m away (no overlap)."""
    g = GlobalRegistration(KISS_ONLY)  # its 0.3 m voxels: the clouds the thresholds were measured on
    src, ref, far = (g._downsample(_scan(s, k).astype(np.float64)) for s, k in ((turn, 10), (turn, 1),
                                                                                 (straight, 0)))
    verifier = Verifier(VerificationConfig())
    T_gt = turn.ground_truth.relative(1, 10)
    right = verifier.verify(src, verifier.reference(ref), T_gt)
    assert right.accepted and right.correction_m < 0.5 and right.structure_fit >= 0.3, right
    flip = make_transform(Rotation.from_euler("z", 180, degrees=True).as_matrix(), np.zeros(3))
    flipped = verifier.verify(src, verifier.reference(ref), flip @ T_gt)
    elsewhere = verifier.verify(src, verifier.reference(far), T_gt)
    for wrong in (flipped, elsewhere):
        assert not wrong.accepted and wrong.reason, wrong
        assert wrong.structure_fit < 0.2  # what no fit threshold of the ground alone could tell (module doc)


def test_bad_input_is_an_error_or_a_counted_skip(turn):
    ref = _scan(turn, 1)
    with pytest.raises(ValueError, match="src must be an"):
        global_register(np.zeros((100, 2)), ref, KISS_ONLY)
    few = np.concatenate([ref[:40], np.full((7, 3), np.nan, np.float32)])
    res = global_register(few, ref, KISS_ONLY)
    assert not res.valid and res.reason == TOO_FEW_POINTS and res.dropped_points == 7 and not res.attempts
    with pytest.raises(ValueError, match="needs a network registrar"):
        GlobalRegistration(GlobalRegistrationConfig(methods=("network",)))
    # recovery tries a subset of the methods early: one not configured is an error, never silently nothing
    for methods in (("network",), ()):
        with pytest.raises(ValueError, match="non-empty subset"):
            GlobalRegistration(KISS_ONLY).register(ref, ref, methods=methods)


def test_config_ranges_and_names():
    with pytest.raises(ConfigError, match="network_yaw_step_deg"):
        GlobalRegistrationConfig(network_yaw_step_deg=120.0)  # headings 45-75 deg off every hypothesis
    with pytest.raises(ConfigError, match="min_fit"):
        VerificationConfig(min_fit=1.5)
    with pytest.raises(ConfigError, match="voxel_size"):
        KissMatcherConfig(voxel_size=0.0)
    with pytest.raises(ValueError, match="methods"):
        GlobalRegistrationConfig(methods=("ransac",))
    with pytest.raises(ConfigError, match="verification.max_correction_deg"):
        from_dict(GlobalRegistrationConfig, {"verification": {"max_correction_deg": float("nan")}})
    cfg = from_dict(GlobalRegistrationConfig, {"methods": ["network"], "kiss_matcher": {"voxel_size": 0.3}})
    assert cfg.methods == ("network",) and cfg.kiss_matcher.voxel_size == 0.3


TWO_CPUS = pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                              reason="needs CPU affinity and two CPUs")


@TWO_CPUS
def test_kiss_matcher_runs_on_one_cpu_and_the_mask_comes_back(turn, monkeypatch):
    """KISS-Matcher's TBB/OpenMP answers depend on the scheduling when they run on several CPUs (a replay with GICP
    of the hard suite's VLP-16 drive: 0.22 % drift in one run, 77 % in another), so every call runs with the
    calling thread on one CPU (KissMatcherConfig.deterministic); the thread's own mask is restored afterwards. The
    real matcher runs; the wrapper only records the mask it ran under."""
    import kiss_matcher as km

    seen = []
    estimate = km.KISSMatcher.estimate

    def recording(self, *args):
        seen.append(os.sched_getaffinity(0))
        return estimate(self, *args)

    monkeypatch.setattr(km.KISSMatcher, "estimate", recording)
    before = os.sched_getaffinity(0)
    res = global_register(_scan(turn, 10), _scan(turn, 1), KISS_ONLY)
    assert res.valid and seen and all(len(mask) == 1 and mask <= before for mask in seen), seen
    assert os.sched_getaffinity(0) == before
    free = GlobalRegistrationConfig(methods=("kiss_matcher",), kiss_matcher=KissMatcherConfig(deterministic=False))
    seen.clear()
    global_register(_scan(turn, 10), _scan(turn, 1), free)
    assert seen == [before]


def test_on_one_cpu_restores_the_mask_after_an_error():
    from rdmnet_core.threads import on_one_cpu

    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    with pytest.raises(RuntimeError):
        with on_one_cpu() as narrowed:
            if before is not None and len(before) > 1:
                assert narrowed and len(os.sched_getaffinity(0)) == 1
            raise RuntimeError("inside")
    if before is not None:
        assert os.sched_getaffinity(0) == before


@TWO_CPUS
def test_on_one_cpu_runs_the_body_where_the_affinity_cannot_be_set(monkeypatch):
    """A sandbox may refuse sched_setaffinity (EPERM): the body then runs on the CPUs it has, not an error."""
    from rdmnet_core import threads

    def refuse(pid, mask):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(threads.os, "sched_setaffinity", refuse)
    ran = []
    with threads.on_one_cpu() as narrowed:
        ran.append(narrowed)
    assert ran == [False]

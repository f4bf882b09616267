"""The shipped default model (``rdmnet_core/weights/rdmnet_default.pth``): what every command uses when no
checkpoint is given. Checked as a user meets it: it loads with no arguments, is small, and registers real KITTI
scans and a held-out simulated 10 m pair (a trajectory and seed it was not trained on) against exact ground truth.

Tolerances: the real pairs are 0.4-1.6 m apart (KITTI 09 frames 10-14, official ground truth, which is itself good
to a few cm): the default registrar (network + GICP refinement) and the network alone each within about 1.5x of
their worst measured pair (below), far inside the issue's targets (RTE 10 cm, RRE 0.3 deg). The simulated 10 m pair: within 3.4x of
its measured error (5.8 cm / 0.147 deg): RTE < 0.2 m, RRE < 0.5 deg.
"""
import numpy as np
import pytest

from rdmnet_core.geometry import inverse, rotation_angle


@pytest.fixture(scope="module")
def registrar(shipped_model):
    from rdmnet_core import Registrar

    return Registrar.from_checkpoint(device="cpu")


# Bounds on the real pairs, from the worst measured pair (rdmnet evaluate --all-pairs --refine --per-pair, official
# ground truth): model only (plane-to-plane LGR and a refinement pass) 3.3 cm / 0.092 deg -> 5 cm / 0.15 deg
# (1.5x / 1.6x; the Procrustes LGR of the release before: 21.2 cm / 0.268 deg); refined 2.6 cm / 0.068 deg -> 4 cm
# / 0.12 deg (1.5x / 1.8x). A regression of the network or the refiner that moves any pair by a few cm or a tenth
# of a degree fails.
MODEL_ONLY_RTE_M = 0.05
MODEL_ONLY_RRE_DEG = 0.15
REFINED_RTE_M = 0.04
REFINED_RRE_DEG = 0.12


def _errors(T, T_gt):
    return float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3])), float(np.degrees(rotation_angle(inverse(T_gt) @ T)))


def test_default_model_file_is_small_safe_and_self_describing(registrar, shipped_model):
    import torch

    assert shipped_model.stat().st_size < 20e6
    raw = torch.load(shipped_model, map_location="cpu", weights_only=True)
    assert {"model", "config", "provenance"} <= set(raw)
    assert raw["provenance"]["train_sequences"], "the file says what it was trained on"
    assert registrar.checkpoint == shipped_model
    assert registrar.config.input_voxel_size == pytest.approx(0.45)  # from the embedded config, not the shapes


def test_default_model_on_real_kitti_pairs(registrar, kitti09, shipped_model):
    """Every pair of the 5 real frames. The network alone is as fine as GICP here (measured: up to 3.3 cm /
    0.09 deg against the official ground truth); the default registrar (network + GICP refinement, what replay and the node run) meets
    the issue's targets for real pairs: RTE <= 10 cm, RRE <= 0.3 deg."""
    from rdmnet_core.registration import RegistrarConfig, make_registrar
    from rdmnet_core.sources import open_source

    source = open_source(kitti09)
    scans = list(source)
    gt = source.ground_truth.poses
    assert len(scans) == 5
    default = make_registrar(RegistrarConfig())  # as configured out of the box
    assert default.base.checkpoint == shipped_model
    for i in range(5):
        for j in range(i + 1, 5):
            T_gt = inverse(gt[j]) @ gt[i]
            reg = default.register(scans[i].points, scans[j].points)
            assert reg.success, reg.message
            rte, rre = _errors(reg.seed_transform, T_gt)  # the network's own answer
            assert rte < MODEL_ONLY_RTE_M and rre < MODEL_ONLY_RRE_DEG, f"model {i}->{j}: {rte:.3f} m, {rre:.3f} deg"
            rte, rre = _errors(reg.transform, T_gt)
            assert rte < REFINED_RTE_M and rre < REFINED_RRE_DEG, f"refined {i}->{j}: RTE {rte:.3f} m, RRE {rre:.3f} deg"


def test_default_model_on_held_out_simulated_10m_pair(registrar, tmp_path):
    from rdmnet_core.cli import main as rdmnet
    from rdmnet_core.pair_metrics import kitti_pair_indices
    from rdmnet_core.sources import open_source

    seq = tmp_path / "sim"
    # KITTI 09 path from frame 100 at 5 Hz (~2.3 m per scan): scans 0 and 4 are the first 10 m pair
    assert rdmnet(["simulate", "--output", str(seq), "--scans", "7", "--stride", "2", "--start-index", "100",
                   "--trajectory", "kitti-09", "--seed", "4242", "--motion-distortion", "--no-bag",
                   "--no-progress"]) == 0
    source = open_source(seq)
    scans = list(source)
    gt = source.ground_truth.poses
    pairs = kitti_pair_indices(gt, 10.0)
    assert pairs, "the simulated stretch holds a 10 m pair"
    i, j = pairs[0]
    reg = registrar.register(scans[i].points, scans[j].points)
    T_gt = inverse(gt[j]) @ gt[i]
    assert np.linalg.norm(T_gt[:3, 3]) > 7.0
    rte, rre = _errors(reg.transform, T_gt)
    # measured 5.8 cm / 0.147 deg; bounds 3.4x that (the RR criterion is 2 m / 5 deg)
    assert reg.success and rte < 0.20 and rre < 0.50, f"pair {i}->{j}: RTE {rte:.3f} m, RRE {rre:.3f} deg"


def test_default_model_registers_real_pairs_in_either_order(registrar, kitti00):
    """The network learned the direction of travel of its training pairs (earlier scan as source): with the later
    scan as source it puts the car on the wrong side of the pair, e.g. 17 m off on seq 00 scans 16 -> 21, where the
    earlier scan as source is right to 8 cm. The shipped registrar is symmetric (inference.symmetric: it also runs
    the swapped order and keeps the likelier answer), so both orders of a real 9 m pair come out right and, before
    the refinement pass (which starts each order from its own frame), as each other's inverse. Truth: KITTI's poses refined by ICP of the raw scans (the benchmark's ground truth;
    the raw poses are off by ~15 cm here). Bounds: the RR criterion would be 2 m / 5 deg; the given-order answer
    measured 8 cm / 0.15 deg, bounded at 0.3 m / 0.5 deg (3.7x / 3.3x)."""
    from rdmnet_core.pair_metrics import icp_refined_ground_truth
    from rdmnet_core.sources import open_source

    assert registrar.config.inference.symmetric, "the shipped model file sets inference.symmetric"
    source = open_source(kitti00(16, 6))  # scans 16-21 of the shared stretch
    scans = list(source)
    gt = source.ground_truth.poses
    i, j = 0, 5
    T_ij = icp_refined_ground_truth(scans[j].points, scans[i].points, inverse(gt[j]) @ gt[i])  # i -> j
    assert np.linalg.norm(T_ij[:3, 3]) > 8.0
    forward = registrar.register(scans[i].points, scans[j].points)
    reverse = registrar.register(scans[j].points, scans[i].points)
    for name, reg, T_gt in (("earlier onto later", forward, T_ij), ("later onto earlier", reverse, inverse(T_ij))):
        rte, rre = _errors(reg.transform, T_gt)
        assert reg.success and rte < 0.30 and rre < 0.50, f"{name}: {rte:.3f} m, {rre:.3f} deg ({reg.message})"
    # Before the refinement pass both orders hold the same two network passes and keep the same one
    symmetric = registrar.with_inference(refine_passes=0)
    unrefined = symmetric.register(scans[i].points, scans[j].points)
    rte, rre = _errors(symmetric.register(scans[j].points, scans[i].points).transform, inverse(unrefined.transform))
    assert rte < 0.02 and rre < 0.05, "the two orders give the same answer"
    # The engine orders its pairs itself: one network pass, the given order, no refinement pass
    ordered = registrar.ordered().register(scans[i].points, scans[j].points)
    assert "symmetric" not in ordered.message and "refined by" not in ordered.message
    assert "symmetric" in unrefined.message
    assert np.allclose(ordered.transform, unrefined.transform, atol=1e-9) or "swapped order kept" in unrefined.message


def test_default_model_registers_a_real_pair_beyond_its_training_yaw(registrar, kitti00):
    """Real seq 00 scans 72 -> 77 turn 57 deg between them, beyond the +-45 deg yaw of the training augmentation:
    in one pass the network is 37 deg off, with a calibrated confidence (0.055) below the threshold. Below the
    threshold the shipped registrar tries the source turned by +-60 deg (inference.yaw_hypotheses_deg) and keeps
    the likeliest answer, in the untouched source frame. Measured 0.21 m / 0.11 deg against the ICP-refined truth;
    bounds 0.5 m / 0.5 deg (the RR criterion would be 2 m / 5 deg)."""
    from rdmnet_core.pair_metrics import icp_refined_ground_truth
    from rdmnet_core.sources import open_source

    assert registrar.config.inference.yaw_hypotheses_deg, "the shipped model file sets inference.yaw_hypotheses_deg"
    source = open_source(kitti00(72, 6))  # scans 72-77 of the shared stretch
    scans = list(source)
    gt = source.ground_truth.poses
    T_gt = icp_refined_ground_truth(scans[5].points, scans[0].points, inverse(gt[5]) @ gt[0])
    assert abs(np.degrees(rotation_angle(T_gt))) > 50.0
    one_pass = registrar.ordered().register(scans[0].points, scans[5].points)
    assert one_pass.confidence < registrar.confidence_threshold, "the single pass is flagged, which triggers them"
    reg = registrar.register(scans[0].points, scans[5].points)
    rte, rre = _errors(reg.transform, T_gt)
    assert reg.success and rte < 0.5 and rre < 0.5, f"{rte:.3f} m, {rre:.3f} deg ({reg.message})"
    assert reg.confidence >= registrar.confidence_threshold and "hypotheses: " in reg.message


def test_a_refinement_pass_from_the_answer_registers_a_real_turn_finely(registrar, kitti00):
    """Real seq 00 scans 76 -> 81 (8.6 m inside the 57 deg turn of the held-out stretch): in one pass the network
    answers 2.4 deg / 32 cm off (84 inliers). The shipped registrar then runs a refinement pass
    (inference.refine_passes: the source moved by the answer, registered again, composed): the nearly aligned pair
    comes out 0.38 deg / 24 cm off with 290 inliers. Bounds 1.0 deg / 0.5 m (2.6x / 2x the measurement); the
    answer must beat the single pass, and its correspondences, mapped back into the caller's source frame, have
    the inliers the registrar counted in the moved one (+-2 at the radius; unmapped they would be 8.6 m off)."""
    from rdmnet_core.pair_metrics import icp_refined_ground_truth
    from rdmnet_core.sources import open_source

    assert registrar.config.inference.refine_passes == 1, "the shipped model file sets inference.refine_passes"
    assert registrar.ordered().config.inference.refine_passes == 0, "the engine refines with GICP instead"
    source = open_source(kitti00(76, 6))  # scans 76-81 of the shared stretch
    scans = list(source)
    gt = source.ground_truth.poses
    T_gt = icp_refined_ground_truth(scans[5].points, scans[0].points, inverse(gt[5]) @ gt[0])
    one_pass = registrar.ordered()
    refined = one_pass.with_inference(refine_passes=1)
    first = one_pass.register(scans[0].points, scans[5].points)
    reg = refined.register(scans[0].points, scans[5].points)
    assert reg.success and "refined by a pass from the answer" in reg.message, reg.message
    rte, rre = _errors(reg.transform, T_gt)
    assert rte < 0.5 and rre < 1.0, f"{rte:.3f} m, {rre:.3f} deg"
    assert rre < _errors(first.transform, T_gt)[1] and reg.confidence >= first.confidence
    residual = np.linalg.norm(reg.ref_corr_points - (reg.src_corr_points @ reg.transform[:3, :3].T
                                                     + reg.transform[:3, 3]), axis=1)
    inliers = int((residual < refined.config.inference.inlier_radius).sum())
    assert reg.num_inliers > 100 and abs(inliers - reg.num_inliers) <= 2, (inliers, reg.num_inliers)


def test_a_forward_shift_hypothesis_answers_in_the_untouched_source_frame(registrar, kitti09):
    """The hypotheses move the source before the network sees it; the answer must come back in the caller's frame.
    Real KITTI 09 frames 10 -> 14 (1.6 m): from a previous answer that failed, the source moved 8 m forward
    (inference.shift_hypotheses_m) is a 9.6 m pair the network registers in one pass; mapped back, the transform
    is within 10 cm / 0.2 deg of the truth (measured 4.1 cm / 0.086 deg; 8 m unmapped), and its correspondences, mapped back too, have the inliers counted in the shifted
    frame (a rigid map keeps residuals; unmapped source points would be 8 m off: no inliers; +-2 for float32
    rounding at the radius)."""
    import torch

    from rdmnet_core.model.rdmnet import StageTimer
    from rdmnet_core.ops.grid_subsample import grid_subsample_cloud_numpy
    from rdmnet_core.sources import open_source
    from rdmnet_core.types import FailureReason, Registration

    assert tuple(registrar.config.inference.shift_hypotheses_m) == (8.0, -8.0), "the shipped file sets them"
    source = open_source(kitti09)
    scans = list(source)
    gt = source.ground_truth.poses
    T_gt = inverse(gt[4]) @ gt[0]
    shifted = registrar.with_inference(symmetric=False, yaw_hypotheses_deg=(), shift_hypotheses_m=(8.0,))
    assert [label for label, _ in shifted._hypotheses()] == ["+8 m"]
    voxel = shifted.config.input_voxel_size
    src_t, ref_t = (torch.from_numpy(grid_subsample_cloud_numpy(s.points[:, :3].astype(np.float32), voxel))
                    for s in (scans[0], scans[4]))
    failed = Registration(transform=np.eye(4), success=False, failure=FailureReason.TOO_FEW_INLIERS)
    with torch.inference_mode():
        reg = shifted._try_hypotheses(ref_t, src_t, StageTimer(), [], False, failed)
    assert reg.success and "hypothesis +8 m kept" in reg.message, reg.message
    rte, rre = _errors(reg.transform, T_gt)
    assert rte < 0.10 and rre < 0.20, f"{rte:.3f} m, {rre:.3f} deg"  # one pass from 9.6 m: 4.1 cm / 0.086 deg
    residual = np.linalg.norm(reg.ref_corr_points - (reg.src_corr_points @ reg.transform[:3, :3].T
                                                     + reg.transform[:3, 3]), axis=1)
    inliers = int((residual < shifted.config.inference.inlier_radius).sum())
    assert reg.num_inliers > 100 and abs(inliers - reg.num_inliers) <= 2, (inliers, reg.num_inliers)

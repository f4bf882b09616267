"""rdmnet evaluate and the registration-set metrics (RR, RRE, RTE, IR, FMR), on real KITTI data."""
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rdmnet_core.cli import main as cli_main
from rdmnet_core.evaluation import pose_error, trajectory_metrics
from rdmnet_core.geometry import inverse
from rdmnet_core.pair_metrics import (inlier_ratio, kitti_pair_indices, pair_errors, registration_set_metrics,
                                      translation_bias)
from rdmnet_core.sinks.pose_files import read_kitti_poses, write_kitti_poses, write_tum_poses
from rdmnet_core.sources import open_source
from rdmnet_core.sources.kitti import read_velodyne_bin

# Pairs per sequence of the GeoTransformer / RDMNet KITTI metadata (train 00-05, val 06-07 = 180, test 08-10).
PUBLISHED_PAIRS = {"00": 354, "01": 228, "02": 478, "03": 53, "04": 36, "05": 209, "09": 162, "10": 87}


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


# ------------------------------------------------------------------------------------------------ pair rule
@pytest.mark.parametrize("seq", sorted(PUBLISHED_PAIRS))
def test_kitti_pair_rule_reproduces_published_pair_counts(shared_data, seq):
    poses = read_kitti_poses(shared_data / "kitti_odometry_gt_poses" / f"{seq}.txt")  # camera centres, as official
    pairs = kitti_pair_indices(poses)
    assert len(pairs) == PUBLISHED_PAIRS[seq]
    src, ref = np.array(pairs).T
    d = np.linalg.norm(poses[ref, :3, 3] - poses[src, :3, 3], axis=1)
    assert (d <= 10.0).all() and (src[1:] > ref[:-1]).all()  # "minus one", non-overlapping chain


def test_kitti_pair_rule_seq08_and_validation_split(shared_data):
    gt = shared_data / "kitti_odometry_gt_poses"
    pairs08 = kitti_pair_indices(read_kitti_poses(gt / "08.txt"))
    # The loaders (FCGF, GeoTransformer) drop (8, 15, 58) for its wrong ground truth: 307 - 1 = the published 306.
    assert (15, 58) in pairs08 and len(pairs08) == 307
    val = sum(len(kitti_pair_indices(read_kitti_poses(gt / f"{s}.txt"))) for s in ("06", "07"))
    assert val == 180


# ------------------------------------------------------------------------------------------------ pair metrics
def test_pair_errors_match_evaluation_pose_error_and_rr_thresholds():
    rng = np.random.default_rng(0)
    gts, ests = [], []
    for k, (deg, dt) in enumerate([(0.3, 0.05), (4.9, 1.9), (5.1, 0.1), (1.0, 2.1), (30.0, 12.0)]):
        G = np.eye(4)
        G[:3, :3] = _rot(rng.normal(size=3) / np.sqrt(3), rng.uniform(0, 20))
        G[:3, 3] = rng.normal(size=3) * 5
        axis = rng.normal(size=3)
        E = G.copy()
        E[:3, :3] = G[:3, :3] @ _rot(axis / np.linalg.norm(axis), deg)
        direction = rng.normal(size=3)
        E[:3, 3] = G[:3, 3] + dt * direction / np.linalg.norm(direction)
        gts.append(G)
        ests.append(E)
    rre, rte = pair_errors(np.array(ests), np.array(gts))
    ref = np.array([pose_error(e, g) for e, g in zip(ests, gts)])
    np.testing.assert_allclose(rre, ref[:, 0], atol=1e-9)
    np.testing.assert_allclose(rte, ref[:, 1], atol=1e-12)
    np.testing.assert_allclose(rre, [0.3, 4.9, 5.1, 1.0, 30.0], atol=1e-6)
    m = registration_set_metrics(np.array(ests), np.array(gts))
    assert m["rr"] == pytest.approx(2 / 5) and m["successful"] == 2
    assert m["rre_deg"] == pytest.approx((0.3 + 4.9) / 2, abs=1e-6)  # successful pairs only
    assert m["rte_m"] == pytest.approx((0.05 + 1.9) / 2, abs=1e-9)
    assert m["rre_all_mean_deg"] == pytest.approx(np.mean([0.3, 4.9, 5.1, 1.0, 30.0]), abs=1e-6)
    assert m["ir"] is None and m["fmr"] is None and "no correspondences" in m["ir_note"]
    assert registration_set_metrics(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))["pairs"] == 0
    with pytest.raises(ValueError):
        pair_errors(np.zeros((2, 4, 4)), np.zeros((3, 4, 4)))


def test_translation_bias_is_the_signed_error_along_the_motion():
    """Estimates 12 cm short of 10 m forward / 9 m sideways motions (plus errors across them, which must not count)
    give -12 cm; a pair that failed (5 m short) and a pair that did not move stay out."""
    G = np.tile(np.eye(4), (4, 1, 1))
    G[0, :3, 3] = [10.0, 0.0, 0.0]
    G[1, :3, 3] = [0.0, -9.0, 0.0]
    G[2, :3, 3] = [8.0, 0.0, 0.0]
    E = G.copy()
    E[0, :3, 3] = [9.88, 0.3, -0.1]
    E[1, :3, 3] = [-0.2, -8.88, 0.05]
    E[2, :3, 3] = [3.0, 0.0, 0.0]   # 5 m short: not a successful registration
    E[3, :3, 3] = [0.04, 0.0, 0.0]  # no motion: no direction to be short of
    m = registration_set_metrics(E, G)
    assert m["successful"] == 3
    assert m["translation_bias_m"] == pytest.approx(-0.12, abs=1e-9)
    assert translation_bias(E, G) == pytest.approx((-0.12 - 0.12 - 5.0) / 3, abs=1e-9)
    assert np.isnan(translation_bias(E[3:], G[3:]))


def test_inlier_ratio_and_fmr_on_real_kitti_correspondences(kitti09):
    src_all = open_source(kitti09)
    gt = src_all.ground_truth
    T = gt.relative(4, 0)  # src = frame 10 -> ref = frame 14
    src = read_velodyne_bin(kitti09 / "velodyne" / "000010.bin")[::20, :3].astype(np.float64)
    ref = read_velodyne_bin(kitti09 / "velodyne" / "000014.bin")[:, :3].astype(np.float64)
    moved = src @ T[:3, :3].T + T[:3, 3]
    d, j = cKDTree(ref).query(moved)
    good = d < 0.1  # true matches: real points of the other scan, 10 cm from the GT-moved source point
    ref_c, src_c = ref[j[good]], src[good]
    assert len(src_c) > 500
    assert inlier_ratio(ref_c, src_c, T) == 1.0
    # Replace a known fraction with wrong partners, far from the truth (another point of the cloud, > 5 m away).
    rng = np.random.default_rng(0)
    k = int(0.3 * len(ref_c))
    bad = rng.choice(len(ref_c), k, replace=False)
    wrong = ref_c.copy()
    wrong[bad] = ref_c[bad] + np.array([6.0, 0.0, 0.0])
    assert inlier_ratio(wrong, src_c, T) == pytest.approx(1 - k / len(ref_c))
    # The same correspondences are not inliers under a 1 m wrong ground truth.
    T_off = T.copy()
    T_off[:3, 3] += [1.0, 0.0, 0.0]
    assert inlier_ratio(ref_c, src_c, T_off) == 0.0
    # FMR counts pairs with IR >= 5 %; an empty correspondence set is IR 0 for a correspondence registrar.
    corr = [(ref_c, src_c), (wrong, src_c), (ref_c[:0], src_c[:0]), (ref_c, src_c)]
    gts = np.array([T, T, T, T_off])
    m = registration_set_metrics(gts, gts, corr)
    # pair 4: true matches, but scored against a ground truth 1 m off -> IR 0
    np.testing.assert_allclose(m["ir_per_pair"], [1.0, 1 - k / len(ref_c), 0.0, 0.0])
    assert m["ir"] == pytest.approx((1.0 + (1 - k / len(ref_c))) / 4)
    assert m["fmr"] == pytest.approx(2 / 4)
    assert np.isnan(inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T))
    with pytest.raises(ValueError):
        inlier_ratio(ref_c[:3], src_c[:4], T)


# ------------------------------------------------------------------------------------------------ CLI
def _replay_icp(kitti09, out):
    assert cli_main(["replay", str(kitti09), "-o", str(out), "--registrar", "icp", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def replay_folder(kitti09, tmp_path_factory):
    return _replay_icp(kitti09, tmp_path_factory.mktemp("replay") / "res")


def test_evaluate_results_folder_matches_replay_metrics(replay_folder, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert cli_main(["evaluate", str(replay_folder), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ATE" in text and "KITTI drift: n/a" in text and "scan-to-keyframe registrations (final)" in text
    got = json.loads(out.read_text())
    ref = json.loads((replay_folder / "metrics.json").read_text())
    assert got["trajectory"] == ref["trajectory"]
    assert got["registration"]["final"]["rr"] == 1.0
    end = got["trajectory"]["end_pose_error"]
    assert end["trans_m"] < 0.1 and end["rot_deg"] < 0.2  # GICP over 1.6 m of real KITTI


def test_evaluate_pose_files_in_every_format_agree(replay_folder, kitti09, tmp_path):
    """TUM vs KITTI folder, KITTI (stamp-less) vs KITTI folder, and vs the bare cam0 pose file + calib: same ATE."""
    from rdmnet_core.benchmarks.trajectories import evaluate_pose_file
    from rdmnet_core.sinks.pose_files import read_tum_poses

    stamps, poses = read_tum_poses(replay_folder / "poses_tum.txt")
    a = evaluate_pose_file(replay_folder / "poses_tum.txt", kitti09)["trajectory"]
    kitti_est = write_kitti_poses(tmp_path / "est.txt", poses)
    b = evaluate_pose_file(kitti_est, kitti09)["trajectory"]
    c = evaluate_pose_file(kitti_est, kitti09 / "poses.txt", calib=kitti09 / "calib.txt")["trajectory"]
    d = evaluate_pose_file(replay_folder / "poses_tum.txt", kitti09 / "poses.txt", calib=kitti09 / "calib.txt",
                           times=kitti09 / "times.txt")["trajectory"]
    for m in (b, c, d):
        assert m["matched_poses"] == a["matched_poses"] == 5
        assert m["ate"]["rmse_m"] == pytest.approx(a["ate"]["rmse_m"], rel=1e-6, abs=1e-9)
        assert m["end_pose_error"]["rot_deg"] == pytest.approx(a["end_pose_error"]["rot_deg"], abs=1e-6)
    # Without the calibration the cam0 poses are another body: the rotation error changes frame, not the path.
    e = evaluate_pose_file(kitti_est, kitti09 / "poses.txt")["trajectory"]
    assert e["path_length_m"] == pytest.approx(a["path_length_m"], rel=0.01)


def test_evaluate_ground_truth_against_itself_is_zero_and_drift_on_long_sequence(shared_data, tmp_path):
    """A real 4.5 km KITTI 00 ground truth: itself gives 0; a 1 % scale error gives ~1 % drift, ~0 deg/100 m."""
    from rdmnet_core.benchmarks.trajectories import evaluate_pose_file

    gt = shared_data / "kitti_odometry_gt_poses" / "00.txt"
    poses = read_kitti_poses(gt)
    same = evaluate_pose_file(gt, gt)["trajectory"]
    # 0.1 mm: the SE(3) alignment of a nearly planar 4.5 km path is conditioned at ~1e-7 rad
    assert same["ate"]["rmse_m"] < 1e-4 and same["kitti_drift"]["trans_percent"] < 1e-4
    scaled = poses.copy()
    scaled[:, :3, 3] *= 1.01
    f = write_kitti_poses(tmp_path / "scaled.txt", scaled)
    m = evaluate_pose_file(f, gt)["trajectory"]
    # A 1 % scale error is 1 % of each segment's displacement, which is shorter than its path on curves:
    # expected drift = mean over the devkit's segments of 1 % x displacement / length (loop, as the devkit).
    pos = poses[:, :3, 3]
    dist = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    ratios = []
    for first in range(0, len(pos), 10):
        for length in range(100, 900, 100):
            last = next((j for j in range(first, len(pos)) if dist[j] > dist[first] + length), None)
            if last is not None:
                ratios.append(np.linalg.norm(pos[last] - pos[first]) / length)
    assert m["kitti_drift"]["segments"] == len(ratios)
    assert m["kitti_drift"]["trans_percent"] == pytest.approx(np.mean(ratios), rel=1e-3)
    assert m["kitti_drift"]["rot_deg_per_100m"] < 1e-3
    assert m["kitti_drift"]["segments"] > 3000


def test_evaluate_pairs_icp_on_real_kitti(kitti09, tmp_path, capsys):
    out = tmp_path / "pairs.json"
    rc = cli_main(["evaluate", str(kitti09), "--pairs", "--pair-gap", "2", "--registrar", "icp", "--no-progress",
                   "--json", str(out)])
    assert rc == 0
    m = json.loads(out.read_text())
    assert m["pairs"] == 3 and m["pair_indices"] == [[0, 2], [1, 3], [2, 4]]
    assert m["rr"] == 1.0 and m["rte_m"] < 0.1 and m["rre_deg"] < 0.2
    assert m["ir"] is None and "IR / FMR: n/a" in capsys.readouterr().out
    # A real recording is scored against the benchmark's ICP-refined pair truth unless told otherwise.
    assert m["gt"] == "ICP-refined" and m["gt_choice"] == "default (auto)" and not m["simulated"]
    assert m["gt_icp_correction"]["max_rte_m"] < 0.05  # 0.8 m pairs: the recorded poses are good to cm
    # The 10 m KITTI rule finds no pair in 1.6 m of driving: a clear error, not an empty table.
    assert cli_main(["evaluate", str(kitti09), "--pairs", "--registrar", "icp", "--no-progress"]) == 2


def test_evaluate_pairs_scores_simulations_against_their_exact_poses(kitti09, tmp_path, capsys):
    """The default ground truth: exact poses for a folder `rdmnet simulate` wrote, ICP-refined for a recording;
    --gt-recorded takes the recorded poses of either."""
    sim = tmp_path / "sim"
    assert cli_main(["simulate", "--output", str(sim), "--scans", "3", "--sensor", "vlp16", "--trajectory", "straight",
                     "--seed", "2", "--stride", "2", "--no-bag", "--no-progress"]) == 0
    out = tmp_path / "sim.json"
    assert cli_main(["evaluate", str(sim), "--pairs", "--pair-gap", "1", "--registrar", "icp", "--no-progress",
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["simulated"] and m["gt"] == "recorded" and "gt_icp_correction" not in m
    assert m["rr"] == 1.0 and m["rte_m"] < 0.1  # 2 m pairs of a straight drive, exact truth
    assert "a simulation: exact" in capsys.readouterr().out
    out = tmp_path / "rec.json"
    assert cli_main(["evaluate", str(kitti09), "--pairs", "--pair-gap", "2", "--registrar", "icp", "--gt-recorded",
                     "--no-progress", "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["gt"] == "recorded" and m["gt_choice"] == "given" and "gt_icp_correction" not in m
    assert "a recording: --gt-icp" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # one ground truth or the other
        cli_main(["evaluate", str(kitti09), "--pairs", "--gt-icp", "--gt-recorded"])


def test_evaluate_pairs_both_directions_against_icp_refined_ground_truth(kitti09, kitti00, tmp_path, capsys):
    """--direction both registers every pair both ways and scores each direction apart; --gt-icp scores against the
    benchmark's ICP-refined pair ground truth and says how far the recorded poses were from it."""
    out = tmp_path / "both.json"
    assert cli_main(["evaluate", str(kitti09), "--pairs", "--pair-gap", "2", "--registrar", "icp", "--direction",
                     "both", "--gt-icp", "--no-progress", "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["pair_indices"] == [[0, 2], [1, 3], [2, 4], [2, 0], [3, 1], [4, 2]]
    assert m["directions"]["forward"]["pairs"] == m["directions"]["reverse"]["pairs"] == 3
    # GICP from the identity on 0.8 m real pairs, both ways: right against the refined truth to a few cm
    assert m["directions"]["forward"]["rr"] == m["directions"]["reverse"]["rr"] == 1.0
    assert m["rte_m"] < 0.05 and m["rre_deg"] < 0.2
    # On 0.8 m pairs the official poses are good: ICP moves them by centimetres
    assert m["gt_icp_correction"]["max_rte_m"] < 0.05
    text = capsys.readouterr().out
    assert "forward: 3 pairs" in text and "reverse: 3 pairs" in text and "refined by ICP" in text
    # Real 9 m pairs of seq 00: the recorded GPS/INS poses are off by about a decimetre (measured median 11-15 cm
    # on these scans), which is why the benchmark refines them; bounds 3-50 cm.
    out = tmp_path / "k00.json"
    assert cli_main(["evaluate", str(kitti00(70, 30)), "--pairs", "--pair-gap", "5", "--max-pairs", "4",
                     "--registrar", "icp", "--gt-icp", "--direction", "reverse", "--no-progress",
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["direction"] == "reverse" and all(a > b for a, b in m["pair_indices"])
    assert 0.03 < m["gt_icp_correction"]["median_rte_m"] < 0.5, m["gt_icp_correction"]


def test_evaluate_all_pairs_with_refinement_reports_both(kitti09, tmp_path, capsys, shipped_model):
    """--all-pairs on the 5 real frames: 10 pairs; --refine keeps the shipped network's (model-only) metrics beside
    the refined ones, pair by pair, each against the official ground truth."""
    out = tmp_path / "pairs.json"
    rc = cli_main(["evaluate", str(kitti09), "--pairs", "--all-pairs", "--refine", "--gt-recorded",
                   "--per-pair", "--no-progress", "--json", str(out)])
    assert rc == 0
    m = json.loads(out.read_text())
    assert m["pairs"] == 10 and m["refine"] and m["rule"] == "every pair"
    assert [(r["src"], r["ref"]) for r in m["per_pair"]] == [(i, j) for i in range(5) for j in range(i + 1, 5)]
    assert m["unrefined"]["pairs"] == 10
    # 0.4-1.6 m real pairs. Measured (README per-pair table; the same on AVX2 and AVX-512 kernels to 0.1 mm):
    # refined max 2.6 cm / 0.068 deg, mean 1.5 cm / 0.052 deg; model only max 21.2 cm / 0.268 deg, mean
    # 11.3 cm / 0.154 deg. Bounds: about 1.5x the measured max / mean, so a network or refiner regression that
    # moves any pair by a few cm or a tenth of a degree fails, while kernel rounding (< 1 mm) does not.
    rte = np.array([r["rte_m"] for r in m["per_pair"]])
    rre = np.array([r["rre_deg"] for r in m["per_pair"]])
    urte = np.array([r["unrefined_rte_m"] for r in m["per_pair"]])
    urre = np.array([r["unrefined_rre_deg"] for r in m["per_pair"]])
    assert rte.max() < 0.04 and rre.max() < 0.10, (rte.max(), rre.max())
    assert rte.mean() < 0.025 and rre.mean() < 0.08, (rte.mean(), rre.mean())
    assert urte.max() < 0.30 and urre.max() < 0.40, (urte.max(), urre.max())
    assert urte.mean() < 0.17 and urre.mean() < 0.23, (urte.mean(), urre.mean())
    assert m["ir"] is not None  # the network's correspondences give IR / FMR
    text = capsys.readouterr().out
    assert "model only: 10 pairs" in text and "refined (GICP): 10 pairs" in text and "pair 3 -> 4" in text


def test_evaluate_bad_inputs_are_clear_errors(kitti09, tmp_path, caplog):
    est = write_tum_poses(tmp_path / "e.txt", np.arange(3) * 100_000_000, np.tile(np.eye(4), (3, 1, 1)))
    assert cli_main(["evaluate", str(est)]) == 2
    assert "needs --gt" in caplog.text
    assert cli_main(["evaluate", str(tmp_path / "missing.txt"), "--gt", str(kitti09)]) == 2
    assert cli_main(["evaluate", str(tmp_path), "--gt", str(kitti09)]) == 2  # folder without poses
    too_long = write_kitti_poses(tmp_path / "long.txt", np.tile(np.eye(4), (9, 1, 1)))
    assert cli_main(["evaluate", str(too_long), "--gt", str(kitti09)]) == 2
    assert "one to one" in caplog.text
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert cli_main(["evaluate", str(tmp_path / "bad.txt"), "--gt", str(kitti09)]) == 2
    assert cli_main(["evaluate", str(est), "--gt", str(kitti09 / "velodyne")]) == 2  # no ground truth there


def test_trajectory_metrics_cross_checked_against_evo(shared_data):
    """ATE and RPE of a perturbed real trajectory, against evo (the reference library; in the [test] extra, so
    this cross-check always runs: a missing evo is an import error, not a skip)."""
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    gt = read_kitti_poses(shared_data / "kitti_odometry_gt_poses" / "07.txt")[:400]
    rng = np.random.default_rng(1)
    est = gt.copy()
    est[:, :3, 3] += np.cumsum(rng.normal(scale=0.02, size=(len(gt), 3)), axis=0)
    from scipy.spatial.transform import Rotation

    est[:, :3, :3] = est[:, :3, :3] @ Rotation.from_rotvec(rng.normal(scale=0.002, size=(len(gt), 3))).as_matrix()
    stamps = np.arange(len(gt)) * 100_000_000
    ours = trajectory_metrics(stamps, est, stamps, gt)
    t = stamps * 1e-9
    traj_est = PoseTrajectory3D(poses_se3=list(inverse(est[0])[None] @ est), timestamps=t)
    traj_ref = PoseTrajectory3D(poses_se3=list(inverse(gt[0])[None] @ gt), timestamps=t)
    traj_est.align(traj_ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    assert ours["ate"]["rmse_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    for relation, key in ((metrics.PoseRelation.translation_part, "trans_rmse_m"),
                          (metrics.PoseRelation.rotation_angle_deg, "rot_rmse_deg")):
        rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((traj_ref, traj_est))
        assert ours["rpe_per_frame"][key] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.rmse),
                                                           rel=1e-4, abs=1e-9)
    assert ours["ate"]["rmse_m"] > 0.05  # the perturbation is large enough for the comparison to mean something

"""KittiSource on the real KITTI seq 09 frames 10-14 and on small synthetic folders."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from rdmnet_core.geometry import exp_se3_vector, inverse, rotation_angle, transform_points
from rdmnet_core.sinks.pose_files import write_kitti_poses
from rdmnet_core.sources import KittiSource, SourceError, open_source
from rdmnet_core.sources.kitti import KITTI_PERIOD_NS


@pytest.fixture(scope="module")
def kitti(kitti09):
    src = open_source(kitti09)
    return src, list(src)


def test_kitti09_scans_and_stamps(kitti):
    src, scans = kitti
    assert isinstance(src, KittiSource) and src.num_scans == 5 and len(scans) == 5
    assert [s.index for s in scans] == list(range(5))
    for s in scans:
        assert 126_000 < len(s) < 127_500  # ~126.7k HDL-64E returns per scan
        assert s.points.dtype == np.float32 and np.isfinite(s.points).all()
        assert s.intensity.min() >= 0.0 and s.intensity.max() <= 1.0  # KITTI reflectance
        assert s.frame_id == "velodyne"
    # times.txt: 1.036104 s ... (frame 10 of seq 09), ~10 Hz
    assert scans[0].stamp_ns == 1_036_104_000
    np.testing.assert_allclose(np.diff([s.stamp_ns for s in scans]) * 1e-9, 0.1037, atol=0.001)
    assert src.errors == [] and src.skipped == []


def test_kitti09_ground_truth_in_lidar_frame(kitti):
    src, _ = kitti
    gt = src.ground_truth
    assert gt is not None and len(gt) == 5 and gt.frame == "lidar"
    np.testing.assert_allclose(gt.poses[0], np.eye(4), atol=1e-6)  # 7-digit rotations in poses.txt
    for i in range(4):
        T = gt.relative(i, i + 1)
        step = np.linalg.norm(T[:3, 3])
        assert 0.38 < step < 0.43
        # LiDAR frame (x forward, z up): the car drives along +x and turns about z, ~1 deg per frame
        assert T[0, 3] > 0.95 * step and abs(T[2, 3]) < 0.02
        assert 0.8 < np.degrees(rotation_angle(T)) < 1.3


def test_official_13_column_gt_file_matches_extracted_poses(kitti09, shared_data, kitti):
    """The full seq 09 file (time + 3x4 per line, 1591 lines) is indexed by frame number 10..14."""
    full = KittiSource(kitti09, poses_path=shared_data / "kitti_odometry_gt_poses" / "09.txt")
    np.testing.assert_allclose(full.ground_truth.poses, kitti[0].ground_truth.poses, atol=1e-6)
    np.testing.assert_array_equal(full.stamps_ns, kitti[0].stamps_ns)


def _median_nn(ref, src, T):
    tree = cKDTree(ref.points)
    d, _ = tree.query(transform_points(T, src.points[::10]))
    return float(np.median(d))


def test_ground_truth_aligns_consecutive_scans(kitti):
    """GT maps scan j into scan i: better than identity, than the inverse, and than nearby perturbations.

    Measured on these frames: median NN distance 0.072-0.076 m at identity, 0.050-0.053 m with GT, 0.105-0.109 m
    with the inverted GT. The floor (~5 cm) is the ring sampling of the HDL-64E, not GT error.
    """
    src, scans = kitti
    gt = src.ground_truth
    for i in range(4):
        G = gt.relative(i, i + 1)
        aligned = _median_nn(scans[i], scans[i + 1], G)
        assert aligned < 0.8 * _median_nn(scans[i], scans[i + 1], np.eye(4))
        assert aligned < 0.6 * _median_nn(scans[i], scans[i + 1], inverse(G))
        # GT is a local minimum: 10 cm or 0.5 deg away is worse
        for delta in ([0.1, 0, 0, 0, 0, 0], [0, 0.1, 0, 0, 0, 0], [0, 0, 0, 0, 0, np.radians(0.5)]):
            for sign in (1, -1):
                assert aligned < _median_nn(scans[i], scans[i + 1], G @ exp_se3_vector(sign * np.array(delta)))


# --------------------------------------------------------------------------------------------------------------
# Synthetic folders: formula, file matching, fallbacks
# --------------------------------------------------------------------------------------------------------------
def _folder(tmp_path, frames=(0, 1, 2), points=100):
    velo = tmp_path / "velodyne"
    velo.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for f in frames:
        rng.random((points, 4)).astype(np.float32).tofile(velo / f"{f:06d}.bin")
    return tmp_path


def test_conjugation_formula(tmp_path):
    root = _folder(tmp_path)
    Tr = exp_se3_vector(np.array([0.1, -0.2, 0.3, 1.2, -1.1, 0.4]))  # any rigid velodyne -> cam0
    P = np.stack([exp_se3_vector(np.array([0.0, 0.1 * k, 1.0 * k, 0.01 * k, 0.02 * k, 0.0])) for k in range(3)])
    (root / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, Tr[:3].ravel())) + "\n")
    write_kitti_poses(root / "poses.txt", P)
    gt = KittiSource(root).ground_truth
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        want = inverse(Tr) @ inverse(P[i]) @ P[j] @ Tr
        np.testing.assert_allclose(gt.relative(i, j), want, atol=1e-8)


def test_synthetic_stamps_and_missing_calibration(tmp_path):
    root = _folder(tmp_path, frames=(5, 6, 7))
    write_kitti_poses(root / "poses.txt", np.tile(np.eye(4), (3, 1, 1)))
    src = KittiSource(root)
    np.testing.assert_array_equal(src.stamps_ns, np.array([5, 6, 7]) * KITTI_PERIOD_NS)
    assert src.ground_truth is None  # cam0-frame poses are useless without Tr
    assert any("calib" in w for w in src.warnings) and any("10 Hz" in w for w in src.warnings)


def test_bad_scan_file_is_a_counted_skip(tmp_path):
    root = _folder(tmp_path)
    (root / "velodyne" / "000001.bin").write_bytes(b"\x00" * 18)  # not a whole number of 16-byte points
    nan_scan = np.ones((10, 4), np.float32)
    nan_scan[3, 0] = np.nan
    nan_scan.tofile(root / "velodyne" / "000002.bin")
    src = KittiSource(root)
    scans = list(src)
    assert [s.index for s in scans] == [0, 2]
    assert len(scans[1]) == 9  # the NaN point is dropped
    assert len(src.skipped) == 1 and src.skipped[0].index == 1 and "16-byte" in src.skipped[0].reason


def test_rows_that_do_not_match_the_scans(tmp_path):
    root = _folder(tmp_path, frames=(0, 1, 2))
    (root / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(SourceError, match="cannot be matched"):
        KittiSource(root)


def test_not_a_kitti_folder_and_bag_options(tmp_path, kitti09):
    with pytest.raises(SourceError, match="velodyne"):
        KittiSource(tmp_path)
    with pytest.raises(SourceError, match="KITTI folder"):
        open_source(kitti09, topic="/points")


def test_folder_without_ground_truth(shared_data):
    """kitti_unknown_6scans has only chained-ICP poses (poses_icp_lidar.txt): they must not pass for ground truth."""
    src = open_source(shared_data / "kitti_unknown_6scans")
    scans = list(src)
    assert len(scans) == 6 and all(120_000 < len(s) < 128_000 for s in scans)
    assert src.ground_truth is None
    np.testing.assert_array_equal([s.stamp_ns for s in scans], np.arange(6) * KITTI_PERIOD_NS)

"""The MAD-ICP peer (rdmnet_core.peers.MadIcpOdometry) on real KITTI frames.

MAD-ICP is not part of any install of this package (it builds from C++ source and pins rosbags==0.9.23 against our
rosbags>=0.11; tools/install_mad_icp.sh adds it, docs/benchmarks.md), so this file skips where ``mad_icp`` is absent.
"""
import numpy as np
import pytest

mad_icp = pytest.importorskip("mad_icp.src.pybind.pypeline", reason="MAD-ICP not installed (docs/benchmarks.md)")

from rdmnet_core.evaluation import pose_error  # noqa: E402
from rdmnet_core.geometry import inverse  # noqa: E402
from rdmnet_core.sources.kitti import KittiSource  # noqa: E402
from rdmnet_core.types import Scan  # noqa: E402


def test_mad_icp_peer_on_real_kitti_frames(kitti09):
    """MAD-ICP 0.0.10 with its own KITTI configuration and default parameters over the five real KITTI 09 frames
    (1.6 m). Measured here: 2.7 cm / 0.087 deg end-pose error (the same with 1, 2 and 4 threads); the bound is
    about 2.5x that."""
    from rdmnet_core.peers import MadIcpOdometry, mad_icp_version

    src = KittiSource(kitti09)
    odo = MadIcpOdometry()
    s = odo.settings  # its kitti.cfg and default.cfg, not ours
    assert (s["min_range"], s["max_range"], s["sensor_hz"], s["deskew"], s["apply_correction"]) == \
        (0.7, 120.0, 10.0, False, True)
    assert (s["b_max"], s["b_min"], s["p_th"], s["rho_ker"]) == (0.2, 0.1, 0.8, 0.1)
    scans = list(src)
    poses = [odo.process(sc) for sc in scans]
    assert odo.processed == 5 and odo.empty_skipped == 0
    assert odo.last_stamp_ns == scans[-1].stamp_ns  # no deskewing with the KITTI configuration: the header stamp
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    gt = src.ground_truth.poses
    rre, rte = pose_error(inverse(poses[0]) @ poses[-1], inverse(gt[0]) @ gt[-1])
    assert np.linalg.norm(gt[-1][:3, 3] - gt[0][:3, 3]) > 1.5
    assert rte < 0.07 and rre < 0.25, (rte, rre)
    assert mad_icp_version() == "0.0.10"


def test_kitti_correction_matches_mad_icps_own_reader(kitti09):
    """Our vectorised KITTI beam-angle correction is the one MAD-ICP's KITTI reader applies (its code, on a real
    scan): a wrong sign or axis would move far points by ~0.4 m at 120 m."""
    reader = pytest.importorskip("mad_icp.apps.utils.kitti_reader")
    from rdmnet_core.peers import _kitti_vertical_correction

    pts = next(iter(KittiSource(kitti09))).points.astype(np.float64)
    pts = pts[np.linalg.norm(pts[:, :2], axis=1) > 0.1]
    theirs = reader.KittiReader.apply_rotation_correction(
        type("R", (), {"vertical_angle_offset": np.radians(0.205)})(), pts)
    ours = _kitti_vertical_correction(pts)
    assert np.abs(ours - pts).max() > 0.05  # it does move the points
    np.testing.assert_allclose(ours, theirs, atol=1e-9)
    on_axis = _kitti_vertical_correction(np.array([[0.0, 0.0, 2.0]]))
    np.testing.assert_array_equal(on_axis, [[0.0, 0.0, 2.0]])  # no NaN where the axis is undefined


def test_scan_outside_the_range_window_is_a_counted_skip_and_bad_presets_are_clear_errors(kitti09):
    from rdmnet_core.peers import MadIcpConfig, MadIcpOdometry

    first, second = list(KittiSource(kitti09))[:2]
    odo = MadIcpOdometry()
    odo.process(first)
    far = Scan(second.stamp_ns, np.full((10, 3), 500.0, np.float32), index=1)  # every point beyond 120 m
    assert odo.process(far) is None
    assert (odo.processed, odo.empty_skipped) == (1, 1)
    assert odo.process(second) is not None and odo.processed == 2  # the stream goes on
    with pytest.raises(ValueError, match="kitty"):
        MadIcpOdometry(MadIcpConfig(dataset="kitty"))

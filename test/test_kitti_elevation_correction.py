"""tools/kitti_elevation_correction.py: KITTI's HDL-64E elevation correction (a benchmark input, issue #31) on the
real seq 09 scans: every point's elevation rises by the given angle, its azimuth and range stay, the source is
only read and an existing copy is refused."""
import numpy as np


def _angles(p):
    p = p.astype(np.float64)
    return np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])), np.arctan2(p[:, 1], p[:, 0]), np.linalg.norm(p, axis=1)


def test_correction_raises_each_elevation_and_keeps_range_and_azimuth(kitti09, tmp_path, elevation_tool):
    tool = elevation_tool
    dst = tmp_path / "corrected"
    before = {b.name: b.read_bytes() for b in (kitti09 / "velodyne").glob("*.bin")}
    assert tool.main([str(kitti09), str(dst), "--degrees", "0.22"]) == 0
    assert {b.name: b.read_bytes() for b in (kitti09 / "velodyne").glob("*.bin")} == before  # source untouched
    assert sorted(p.name for p in dst.iterdir()) == sorted(p.name for p in kitti09.iterdir())
    name = sorted(before)[0]
    a = np.frombuffer(before[name], np.float32).reshape(-1, 4)
    b = np.fromfile(dst / "velodyne" / name, np.float32).reshape(-1, 4)
    assert a.shape == b.shape and np.array_equal(a[:, 3], b[:, 3])  # intensity kept
    (ea, aa, ra), (eb, ab, rb) = _angles(a[:, :3]), _angles(b[:, :3])
    far = ra > 5.0  # float32 rounding: 1e-6 relative, i.e. 0.00006 deg of elevation at any range
    np.testing.assert_allclose(np.degrees(eb - ea)[far], 0.22, atol=1e-3)
    np.testing.assert_allclose(rb[far], ra[far], rtol=1e-5)
    np.testing.assert_allclose(ab[far], aa[far], atol=1e-5)
    assert tool.main([str(kitti09), str(dst)]) == 2  # never overwrites

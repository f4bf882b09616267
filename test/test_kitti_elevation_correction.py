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
    # The source's files plus the marker that tells MAD-ICP's kitti preset not to correct the copy again.
    assert sorted(p.name for p in dst.iterdir()) == sorted([p.name for p in kitti09.iterdir()]
                                                           + ["elevation_correction.txt"])
    from rdmnet_core.peers import kitti_beam_error_expected

    assert kitti_beam_error_expected(kitti09) and not kitti_beam_error_expected(dst)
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


def test_mad_icps_kitti_correction_only_where_the_scans_carry_kittis_error(kitti09, tmp_path):
    """MAD-ICP's kitti preset raises every elevation by 0.205 deg (KITTI's beam error); `rdmnet compare` applies it
    to real KITTI folders only: a simulated drive has exact beam angles (one written here, 2 scans), a bag is not
    KITTI's."""
    from rdmnet_core.peers import kitti_beam_error_expected
    from rdmnet_core.sim.sequence import SimulationRequest, write_sequence

    sim = tmp_path / "sim"
    write_sequence(SimulationRequest(scans=2, sensor="vlp16"), sim, bag=True)
    assert (sim / "velodyne").is_dir() and (sim / "simulation.yaml").is_file()
    assert kitti_beam_error_expected(kitti09)
    assert not kitti_beam_error_expected(sim)
    bags = [p for p in sim.rglob("*") if p.suffix in (".mcap", ".db3")]
    assert bags and not kitti_beam_error_expected(bags[0].parent)

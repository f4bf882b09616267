"""rdmnet compare (this product vs KISS-ICP on the same scans), the KISS-ICP adapter and the scaling sweeps."""
import json
import subprocess
import sys

import numpy as np
import pytest

from rdmnet_core.cli import main as cli_main
from conftest import require_module
from rdmnet_core.benchmarks.compare import SimSpec, ensure_simulated, format_table
from rdmnet_core.resources import peak_rss_mb
from rdmnet_core.evaluation import trajectory_metrics
from rdmnet_core.sources import open_source


@pytest.fixture(scope="module")
def kiss():
    return require_module("kiss_icp")


def test_kiss_icp_adapter_reproduces_reference_measurement(kiss, kitti09):
    """KISS-ICP 1.3.0 on the real KITTI 09 frames 10-14: end-pose error 8.6 cm / 0.127 deg (MEASUREMENTS.md)."""
    from rdmnet_core.peers import KissIcpOdometry

    source = open_source(kitti09)
    odom = KissIcpOdometry()
    stamps, poses = [], []
    for scan in source:
        poses.append(odom.process(scan))
        stamps.append(scan.stamp_ns)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    m = trajectory_metrics(np.array(stamps), np.array(poses), source.ground_truth.stamps_ns,
                           source.ground_truth.poses)
    assert m["matched_poses"] == 5
    assert m["end_pose_error"]["trans_m"] == pytest.approx(0.086, abs=0.005)
    assert m["end_pose_error"]["rot_deg"] == pytest.approx(0.127, abs=0.01)


@pytest.mark.parametrize("peer", ["kiss", "genz"])
def test_peer_deskewed_pose_belongs_to_the_instant_its_preprocessor_deskews_to(peer):
    """KISS-ICP 1.x deskews a sweep to its last point, GenZ-ICP to mid-sweep: the adapters' ``last_stamp_ns`` must
    name that instant, or the deskew benchmark scores the peers' poses against ground truth 50 ms away. The
    peer's own preprocessor, fed the sweep's motion, must give this package's exact deskewing to that instant."""
    from rdmnet_core.deskew import deskew
    from rdmnet_core.odometry import se3_exp, se3_log
    from rdmnet_core.peers import GenZIcpConfig, GenZIcpOdometry, KissIcpConfig, KissIcpOdometry
    from rdmnet_core.peers import _sweep_stamps
    from rdmnet_core.types import Scan

    if peer == "kiss":
        require_module("kiss_icp")
        from kiss_icp.preprocess import Preprocessor
    else:
        require_module("genz_icp")
        from genz_icp.preprocess import Preprocessor
    rng = np.random.default_rng(3)
    n = 2000
    az = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(5.0, 50.0, n)
    pts = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-2, 2, n)], 1).astype(np.float32)
    t = np.linspace(-0.05, 0.05, n)  # seconds relative to the header stamp
    scan = Scan(stamp_ns=10**9, points=pts, time=t)
    delta = se3_exp(np.array([2.5, 0.1, 0.0, 0.0, 0.01, 0.05]))  # the motion over one sweep: 25 m/s, 29 deg/s
    odom = (KissIcpOdometry(KissIcpConfig(deskew=True, max_num_threads=1)) if peer == "kiss"
            else GenZIcpOdometry(GenZIcpConfig(deskew=True)))
    odom.process(scan)
    ref_s = (odom.last_stamp_ns - scan.stamp_ns) * 1e-9
    assert ref_s == pytest.approx(0.05 if peer == "kiss" else 0.0, abs=1e-9)
    theirs = Preprocessor(100.0, 0.0, True, 1).preprocess(pts.astype(np.float64), _sweep_stamps(scan, True), delta)
    ours = deskew(pts, t - ref_s, se3_log(delta) / 0.1)
    assert theirs.shape == ours.shape
    assert np.abs(theirs - ours).max() < 1e-3  # m; an instant 50 ms off moves points by up to 1.25 m


def test_peak_memory_is_the_workers_own_not_inherited_from_the_parent():
    """ru_maxrss survives fork + exec; the workers' VmHWM must not report the parent's 400 MB."""
    ballast = np.ones(400 * 2**20 // 8)  # 400 MB resident in this (parent) process
    ballast[::512] += 1.0
    code = "from rdmnet_core.resources import peak_rss_mb; print(peak_rss_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True).stdout)
    assert peak_rss_mb() > 400
    assert child < 200
    del ballast


def test_sim_spec_parsing():
    s = SimSpec.parse("vlp16:kitti-05:500:2")
    assert (s.sensor, s.trajectory, s.scans, s.seed) == ("vlp16", "kitti-05", 500, 2)
    assert SimSpec.parse("hdl64:kitti-00:10").seed == 0
    for bad in ("hdl64", "hdl64:kitti-00:many", "a:b:1:2:3"):
        with pytest.raises(ValueError):
            SimSpec.parse(bad)


@pytest.fixture(scope="module")
def compare_run(kiss, kitti09, tmp_path_factory):
    """One tiny comparison: a 12-scan simulated VLP-16 sequence + the real KITTI frames; icp, kiss-icp, and an
    rdmnet row whose checkpoint does not exist (the failure must be a row, not a lost table)."""
    work = tmp_path_factory.mktemp("compare")
    out = work / "rows.json"
    md = work / "table.md"
    rc = cli_main(["compare", "--sim", "vlp16:kitti-00:12:3", "--methods", "icp", "kiss-icp", "rdmnet",
                   "--checkpoint", str(work / "missing.pth"), "--work-dir", str(work), "--json", str(out),
                   "--markdown", str(md)])
    data = json.loads(out.read_text())
    prov = data["provenance"]  # the result file says what produced it
    assert prov["command"].startswith("rdmnet compare --sim vlp16:kitti-00:12:3")
    assert prov["machine"]["cores"] >= 1 and prov["date_utc"].startswith("20")
    return rc, data["rows"], md.read_text(), work


def test_compare_table_rows_and_metrics(compare_run, capsys):
    rc, rows, md, work = compare_run
    assert rc == 1  # the rdmnet rows failed (missing checkpoint): the table is written, the command fails
    assert [(r["sequence"].split()[0], r["method"]) for r in rows] == [
        ("sim-vlp16-kitti-00-12-s3", "icp"), ("sim-vlp16-kitti-00-12-s3", "kiss-icp"),
        ("sim-vlp16-kitti-00-12-s3", "rdmnet"), ("kitti09-frames10-14", "icp"),
        ("kitti09-frames10-14", "kiss-icp"), ("kitti09-frames10-14", "rdmnet")]
    for r in rows:
        if r["method"] == "rdmnet":
            assert "error" in r and "missing.pth" in r["error"]
            continue
        assert r["scans_in"] == r["estimates"] == (12 if r["sequence"].startswith("sim") else 5)
        m = r["metrics"]
        assert m["matched_poses"] == r["estimates"]
        assert m["ate"]["rmse_m"] < 0.2 and m["end_pose_error"]["trans_m"] < 0.3
        assert 20 < r["peak_rss_mb"] < 1500 and r["peak_rss_mb"] >= r["baseline_rss_mb"]
        assert r["scans_per_s"] > 0 and r["device"].startswith("cpu")
    kiss_real = next(r for r in rows if r["method"] == "kiss-icp" and "kitti09" in r["sequence"])
    assert kiss_real["metrics"]["end_pose_error"]["trans_m"] == pytest.approx(0.086, abs=0.005)
    assert md.startswith("| sequence | method |") and md.count("\n") == 2 + len(rows)
    assert "failed: " in md
    # The written poses are evaluable again with rdmnet evaluate (same numbers).
    icp_sim = rows[0]
    assert cli_main(["evaluate", icp_sim["poses"], "--gt", icp_sim["source"], "--json", str(work / "e.json")]) == 0
    again = json.loads((work / "e.json").read_text())["trajectory"]
    assert again["ate"]["rmse_m"] == pytest.approx(icp_sim["metrics"]["ate"]["rmse_m"], rel=1e-9)


def test_simulated_sequence_is_reused(compare_run):
    _, rows, _, work = compare_run
    folder = ensure_simulated(SimSpec.parse("vlp16:kitti-00:12:3"), work, progress=False)
    assert folder == work / "sim-vlp16-kitti-00-12-s3"
    first = (folder / "velodyne" / "000000.bin").stat().st_mtime_ns
    ensure_simulated(SimSpec.parse("vlp16:kitti-00:12:3"), work, progress=False)
    assert (folder / "velodyne" / "000000.bin").stat().st_mtime_ns == first  # not simulated again
    assert len(open_source(folder).ground_truth) == 12


def test_format_table_shows_missing_drift_as_dash():
    row = {"sequence": "s", "label": "m", "scans_in": 3, "scans_per_s": 2.0, "peak_rss_mb": 100.0, "device": "cpu",
           "metrics": {"path_length_m": 5.0, "kitti_drift": None, "ate": {"rmse_m": 0.01},
                       "end_pose_error": {"trans_m": 0.02, "rot_deg": 0.1}}}
    text = format_table([row, {"sequence": "s", "label": "x", "error": "boom. details"}])
    lines = text.splitlines()
    assert lines[1].split()[3:6] == ["5", "-", "-"] and "failed: boom" in lines[2]


def test_compare_bad_arguments(tmp_path):
    assert cli_main(["compare", "--no-sim", "--no-real", "--sequence", "nopath", "--work-dir", str(tmp_path)]) == 2
    assert cli_main(["compare", "--sim", "hdl64:x", "--work-dir", str(tmp_path)]) == 2


def test_compare_exit_status_is_nonzero_when_one_row_fails(kitti09, tmp_path, capsys):
    """One good sequence (real KITTI 09 frames, icp) beside one that does not exist: the table shows both rows,
    the good one with its metrics, and the command exits 1 (it used to exit 0 when any row succeeded)."""
    rows_json = tmp_path / "rows.json"
    rc = cli_main(["compare", "--no-sim", "--no-real", "--methods", "icp", "--threads", "1",
                   "--sequence", f"real={kitti09}", "--sequence", f"gone={tmp_path / 'no_such_sequence'}",
                   "--work-dir", str(tmp_path / "w"), "--json", str(rows_json)])
    assert rc == 1
    rows = {r["sequence"]: r for r in json.loads(rows_json.read_text())["rows"]}
    assert set(rows) == {"real", "gone"}
    assert "error" not in rows["real"] and rows["real"]["scans_in"] == 5
    assert rows["real"]["metrics"]["end_pose_error"]["trans_m"] < 0.3
    assert "error" in rows["gone"] and "no_such_sequence" in rows["gone"]["error"]
    table = capsys.readouterr().out
    assert "real" in table and "gone" in table and "failed: " in table  # still printed in full


def test_scaling_icp_points_sweep_and_plot(tmp_path, kitti09):
    from rdmnet_core.scaling import plot_sweep, points_sweep, subsample

    rows = points_sweep([10000, 120000], ["icp"], runs=1, pair_dir=kitti09 / "velodyne", progress=False)
    assert [r["raw_points"] for r in rows] == [10000, 120000]
    assert rows[1]["latency_ms"] > rows[0]["latency_ms"]  # 12x the points: GICP preprocessing grows with them
    assert all(30 < r["peak_rss_mb"] < 1000 for r in rows)
    png = plot_sweep(rows, "raw_points", "raw points", tmp_path / "p.png", "test")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pts = np.arange(30.0).reshape(10, 3)
    assert len(np.unique(subsample(pts, 7), axis=0)) == 7
    with pytest.raises(ValueError):
        subsample(pts, 11)


def test_scaling_rdmnet_point_runs_the_network_and_reports_cpu_time(kitti09, golden_dir):
    """One RDMNet point of the sweep with the reduced golden checkpoint (random weights): the product path runs in
    its subprocess, with CPU time, stage counts and memory."""
    from rdmnet_core.scaling import points_sweep

    (row,) = points_sweep([10000], ["rdmnet"], runs=1, threads=1, pair_dir=kitti09 / "velodyne", progress=False,
                          checkpoint=str(golden_dir / "rdmnet_reduced_seed0.pth.tar"))
    assert row["raw_points"] == 10000 and row["threads"] == 1 and row["device"] == "cpu"
    assert all(1000 < n < 10000 for n in row["network_input_points"])  # after the 0.3 m voxelization
    assert all(n > 10 for n in row["superpoints"])
    assert 0 < row["cpu_ms"] and 0 < row["latency_ms"]
    assert row["stages_ms"]["total"] == pytest.approx(row["latency_ms"])
    assert 200 < row["peak_rss_mb"] < 3000  # torch + model + one registration


def test_compare_runs_the_product_rdmnet_method(kitti09, tmp_path, shipped_model):
    """The product row of `rdmnet compare`: the shipped default model, GICP-refined, in the engine, on the real
    KITTI 09 frames. Measured (README comparison table; here 1 thread): ATE 0.006 m, end-pose error 0.025 m /
    0.032-0.051 deg; bounds about 3x / 2x that, below what KISS-ICP misses by on the same frames (0.037 m ATE)."""
    out = tmp_path / "rows.json"
    rc = cli_main(["compare", "--no-sim", "--methods", "rdmnet", "--work-dir", str(tmp_path / "w"),
                   "--json", str(out), "--threads", "1"])
    assert rc == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["method"] for r in rows] == ["rdmnet"]
    r = rows[0]
    assert "error" not in r, r.get("error")
    assert r["scans_in"] == r["estimates"] == 5
    m = r["metrics"]
    assert m["matched_poses"] == 5
    assert m["ate"]["rmse_m"] < 0.02 and m["end_pose_error"]["trans_m"] < 0.05
    assert m["end_pose_error"]["rot_deg"] < 0.10
    assert r["device"].startswith("cpu") and r["peak_rss_mb"] > r["baseline_rss_mb"]

"""``rdmnet batch``: fleet replay of several small logs (simulated KITTI folder, simulated rosbag2, the real KITTI 09
frames, a truncated and a garbage bag) in the local process pool and on a local Ray with 2 workers: every good log's
results equal `rdmnet replay`'s, the corrupt ones are reported without stopping the batch, a rerun skips finished
logs, a crashed worker is retried once. ICP registrar for speed, plus one short run of the default network."""
import csv
import json
import shutil
import sys

import pytest

from rdmnet_core import fleet
from rdmnet_core.cli import main as cli_main

RESULT_FILES = {"poses_kitti.txt", "poses_tum.txt", "odometry.mcap", "registrations.csv", "config.yaml",
                "summary.json", "trajectory.png"}
GOOD = ("simA", "driveB", "kitti_09_frames_0010-0014")
TIMING_KEYS = {"seconds", "mean_ms_per_scan"}


def run(*args):
    return cli_main([*map(str, args), "--no-progress"])


@pytest.fixture(scope="module")
def logs(tmp_path_factory, kitti09):
    """A folder to scan (KITTI folder, rosbag2 folder, truncated .mcap, garbage .mcap) and the real KITTI folder."""
    root = tmp_path_factory.mktemp("fleet")
    sim = root / "sim"
    for name, traj, seed in (("simA", "kitti-00", 1), ("simB", "kitti-05", 2)):
        assert run("simulate", "--output", sim / name, "--scans", "8", "--sensor", "vlp16", "--trajectory", traj,
                   "--seed", seed) == 0
    folder = root / "logs"
    folder.mkdir()
    shutil.copytree(sim / "simA", folder / "simA", ignore=shutil.ignore_patterns("bag"))  # KITTI layout only
    shutil.copytree(sim / "simB" / "bag", folder / "driveB")  # rosbag2 (mcap) folder with /ground_truth
    data = (sim / "simB" / "bag" / "bag.mcap").read_bytes()
    (folder / "trunc.mcap").write_bytes(data[: len(data) * 2 // 3])  # recording cut off part-way
    (folder / "garbage.mcap").write_bytes(b"\x00not an mcap file" * 100)
    return {"folder": folder, "kitti09": kitti09, "paths": {"simA": folder / "simA", "driveB": folder / "driveB",
                                                             "kitti_09_frames_0010-0014": kitti09}}


@pytest.fixture(scope="module")
def references(logs, tmp_path_factory):
    """`rdmnet replay --registrar icp` of each good log: what batch must reproduce."""
    root = tmp_path_factory.mktemp("replay_refs")
    for name, path in logs["paths"].items():
        assert run("replay", path, "--output", root / name, "--registrar", "icp") == 0
    return root


def assert_same_results(ref, got):
    assert RESULT_FILES <= {p.name for p in got.iterdir()}
    assert {p.name for p in ref.iterdir()} == {p.name for p in got.iterdir()}
    for name in ("poses_kitti.txt", "poses_tum.txt"):
        assert (ref / name).read_bytes() == (got / name).read_bytes(), name

    def rows(folder):  # registration_ms is a timing; everything else must match exactly
        with open(folder / "registrations.csv", newline="") as fh:
            return [{k: v for k, v in r.items() if k != "registration_ms"} for r in csv.DictReader(fh)]

    assert rows(ref) == rows(got)
    a, b = (json.loads((f / "summary.json").read_text()) for f in (ref, got))
    for d in (a, b):
        for k in TIMING_KEYS:
            d.pop(k)
        d["engine_stats"] = {k: v for k, v in d["engine_stats"].items() if "ms" not in k and "time" not in k}
        for section in (d, d["engine_stats"]):  # the deskew section's mean_ms is a timing too
            if isinstance(section.get("deskew"), dict):
                section["deskew"].pop("mean_ms", None)
    assert a == b
    if (ref / "metrics.json").exists():
        assert (ref / "metrics.json").read_text() == (got / "metrics.json").read_text()
    cfg_a, cfg_b = ((f / "config.yaml").read_text().splitlines() for f in (ref, got))
    assert [ln for ln in cfg_a if "source:" not in ln] == [ln for ln in cfg_b if "source:" not in ln]


def table_of(out):
    table = json.loads((out / fleet.SUMMARY_JSON).read_text())
    assert (out / fleet.SUMMARY_MD).read_text().startswith("| log | status |")
    return table, {r["name"]: r for r in table["logs"]}


def check_first_run(out, logs, references):
    table, rows = table_of(out)
    assert set(rows) == set(GOOD) | {"trunc", "garbage"}
    for name in GOOD:
        assert rows[name]["status"] == "ok" and rows[name]["error"] is None
        assert rows[name]["ate_m"] is not None and rows[name]["wall_s"] > 0 and rows[name]["cpu_s"] > 0
        assert_same_results(references / name, out / name)
    assert rows["driveB"]["scans_in"] == 8 and rows["kitti_09_frames_0010-0014"]["scans_in"] == 5
    # The truncated bag: results from its readable part, reported as data lost with the reader's error.
    assert rows["trunc"]["status"] == "data_lost" and "ends early" in rows["trunc"]["error"]
    assert 0 < rows["trunc"]["registered"] < 8 and fleet.is_complete(out / "trunc")
    # The garbage file: no results folder, the open error in its row.
    assert rows["garbage"]["status"] == "failed" and "cannot open" in rows["garbage"]["error"]
    assert not (out / "garbage").exists()
    t = table["totals"]
    assert (t["logs"], t["ok"], t["data_lost"], t["failed"], t["resumed"]) == (5, 3, 1, 1, 0)
    assert t["scans_per_second"] > 0 and t["logs_per_minute"] > 0
    assert not any((out / fleet.WORK_DIR / "partial").iterdir())
    return rows


def check_rerun(out, first_rows):
    table, rows = table_of(out)
    for name in GOOD + ("trunc",):
        assert rows[name]["resumed"] is True and rows[name]["status"] == first_rows[name]["status"]
        assert rows[name]["wall_s"] == first_rows[name]["wall_s"]  # timings of the run that made the folder
    assert rows["garbage"]["status"] == "failed" and not rows["garbage"].get("resumed")  # failed ones are retried
    assert table["totals"]["resumed"] == 4 and table["totals"]["processed_logs"] == 1


def test_discovery_and_names(logs, tmp_path):
    found = fleet.discover_logs([logs["folder"], logs["kitti09"], logs["folder"] / "simA"])
    assert [p.name for p in found] == ["driveB", "garbage.mcap", "simA", "trunc.mcap", "kitti_09_frames_0010-0014"]
    assert fleet.result_names([tmp_path / "a" / "bag", tmp_path / "b" / "bag", tmp_path / "c.mcap"]) == \
        ["a__bag", "b__bag", "c"]
    # An output folder inside a searched folder is not taken for logs (its results hold odometry.mcap files).
    (tmp_path / "data" / "out" / "x").mkdir(parents=True)
    for f in ("summary.json", "poses_tum.txt", "odometry.mcap"):
        (tmp_path / "data" / "out" / "x" / f).write_text("")
    (tmp_path / "data" / "drive.mcap").write_text("")
    assert fleet.discover_logs([tmp_path / "data"]) == [tmp_path / "data" / "drive.mcap"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(fleet.FleetError, match="no logs found"):
        fleet.discover_logs([tmp_path / "empty"])
    assert run("batch", tmp_path / "empty", "--output", tmp_path / "out") == 2


def test_local_pool(logs, references, tmp_path):
    out = tmp_path / "batch"
    args = ("batch", logs["folder"], logs["kitti09"], "--output", out, "--registrar", "icp", "--workers", 2)
    assert run(*args) == 1  # one log failed (and one lost data)
    first = check_first_run(out, logs, references)
    assert {first[n]["threads"] for n in GOOD} == {max(1, fleet_cores() // 2)}
    stamp = (out / "simA" / "summary.json").stat().st_mtime_ns
    assert run(*args) == 1
    check_rerun(out, first)
    assert (out / "simA" / "summary.json").stat().st_mtime_ns == stamp  # untouched

    # --force redoes a finished log; same results again.
    assert run("batch", logs["paths"]["simA"], "--output", out, "--registrar", "icp", "--force") == 0
    _, rows = table_of(out)
    assert set(rows) == {"simA"} and not rows["simA"].get("resumed")
    assert_same_results(references / "simA", out / "simA")
    # Only data lost (the truncated log, done before): exit status 4 as `rdmnet replay` gives for it.
    assert run("batch", logs["folder"] / "trunc.mcap", "--output", out, "--registrar", "icp") == 4


def fleet_cores():
    from rdmnet_core.commands.batch import _cores

    return _cores()


def test_local_worker_crash_is_retried_once(logs, references, tmp_path, monkeypatch):
    """One worker dies once (retried: ok), one dies on every attempt (failed after one retry); the third log and
    the retried one still give replay's results."""
    marker = tmp_path / "crash-marker"
    marker.touch()
    monkeypatch.setenv(fleet.FAULT_ENV, f"crash-once:kitti_09_frames_0010-0014:{marker};crash-always:simA")
    out = tmp_path / "crash"
    assert run("batch", logs["kitti09"], logs["paths"]["simA"], logs["paths"]["driveB"], "--output", out,
               "--registrar", "icp", "--workers", 2) == 1
    _, rows = table_of(out)
    row = rows["kitti_09_frames_0010-0014"]
    assert row["status"] == "ok" and row["attempts"] == 2 and not marker.exists()
    assert_same_results(references / "kitti_09_frames_0010-0014", out / "kitti_09_frames_0010-0014")
    assert rows["simA"]["status"] == "failed" and "died twice" in rows["simA"]["error"]
    assert rows["simA"]["attempts"] == 2 and not (out / "simA").exists()
    assert rows["driveB"]["status"] == "ok" and rows["driveB"]["attempts"] == 1
    assert_same_results(references / "driveB", out / "driveB")


def test_ray_missing_is_a_clear_error(logs, tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    assert run("batch", logs["kitti09"], "--output", tmp_path / "o", "--ray") == 2
    assert "pip install 'rdmnet_ros[fleet]'" in caplog.text and "Traceback" not in caplog.text
    assert not (tmp_path / "o").exists()


def test_local_ray_two_workers(logs, references, tmp_path):
    """Ray as the CLI starts it (local, 2 CPUs): a worker crash is retried by Ray, a rerun skips finished logs."""
    from conftest import require_module

    require_module("ray")  # the '.[test]' install provides it (and '.[fleet]'): missing in CI fails
    marker = tmp_path / "crash-marker"
    marker.touch()
    out = tmp_path / "ray"
    args = ("batch", logs["folder"], logs["kitti09"], "--output", out, "--registrar", "icp", "--ray", "--workers", 2)
    mp = pytest.MonkeyPatch()
    mp.setenv(fleet.FAULT_ENV, f"crash-once:driveB:{marker}")  # handed to the Ray workers via runtime_env
    try:
        assert run(*args) == 1
    finally:
        mp.undo()
    first = check_first_run(out, logs, references)
    assert not marker.exists()  # driveB's first worker died; Ray's retry produced the results checked above
    assert "Ray" in json.loads((out / fleet.SUMMARY_JSON).read_text())["totals"]["executor"]
    import ray

    assert not ray.is_initialized()  # the batch shut down the Ray it started
    assert run(*args) == 1
    check_rerun(out, first)


def test_network_default_under_batch(logs, tmp_path):
    """The default registrar (shipped network + GICP refinement), 2 scans: batch equals replay."""
    ref = tmp_path / "ref"
    assert run("replay", logs["kitti09"], "--output", ref, "--max-scans", "2") == 0
    out = tmp_path / "batch"
    assert run("batch", logs["kitti09"], "--output", out, "--max-scans", "2", "--workers", "1") == 0
    _, rows = table_of(out)
    row = rows["kitti_09_frames_0010-0014"]
    assert row["status"] == "ok" and row["registrar"] == "rdmnet" and row["refine"] is True
    assert row["registered"] == 2
    assert_same_results(ref, out / "kitti_09_frames_0010-0014")

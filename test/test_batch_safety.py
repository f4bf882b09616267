"""``rdmnet batch`` safety (issue #33): the batch folder must never replace a recording or a folder it did not
write, the work folder's name is reserved, a stalled log times out while the others complete (local pool and
Ray), and a row claiming results is checked against the batch folder. Real KITTI 09 frames (copied to tmp),
ICP registrar for speed."""
import json
import os
import shutil
import stat
import time
from pathlib import Path

import pytest

from rdmnet_core import fleet
from rdmnet_core.cli import main as cli_main

KITTI_NAME = "kitti_09_frames_0010-0014"


def run(*args):
    return cli_main([*map(str, args), "--no-progress"])


def copy_log(src: Path, dst: Path) -> Path:
    """A writable copy of a KITTI folder (the shared data is read-only and copytree copies the modes)."""
    shutil.copytree(src, dst)
    for p in [dst, *dst.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)
    return dst


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def table_rows(out: Path) -> dict:
    table = json.loads((out / fleet.SUMMARY_JSON).read_text())
    return table, {r["name"]: r for r in table["logs"]}


def test_output_over_the_recordings_is_refused(kitti09, tmp_path, caplog):
    """`batch data --output data` on data/drive1/ (a KITTI log) used to exit 0 with drive1's scans replaced by its
    results. Every overlap of --output with an input is refused before any work: the scans stay byte for byte."""
    data = tmp_path / "data"
    drive = copy_log(kitti09, data / "drive1")
    before = snapshot(data)
    (tmp_path / "link").symlink_to(data)
    for logs, out, word in ((data, data, "is"),                        # the searched folder itself
                            (drive, data, "contains"),                 # a folder holding the log
                            (drive, drive, "is"),                      # the log itself
                            (drive, drive / "results", "lies inside"),  # a folder inside the log
                            (data, tmp_path / "link", "is"),           # the same folder through a symlink
                            (tmp_path / "link" / "drive1", data, "contains")):
        caplog.clear()
        assert run("batch", logs, "--output", out, "--registrar", "icp") == 2, (logs, out)
        assert f"--output {out} {word} the" in caplog.text and "Traceback" not in caplog.text
        assert snapshot(data) == before  # nothing written, nothing removed
    assert not (data / fleet.WORK_DIR).exists() and not (data / fleet.SUMMARY_JSON).exists()
    # A batch folder inside a searched folder that is no log itself stays allowed (discover_logs skips it).
    fleet.check_output_apart(data / "batches", [data], [drive])


def test_a_folder_that_is_not_ours_is_not_replaced(kitti09, tmp_path):
    """DIR/NAME exists but holds something else (a user's notes; a results folder with a foreign file in it):
    that log fails with a clear message and the folder is left as it was (it used to be rmtree'd)."""
    out = tmp_path / "out"
    (out / KITTI_NAME).mkdir(parents=True)
    (out / KITTI_NAME / "notes.txt").write_text("my notes, not results\n")
    assert run("batch", kitti09, "--output", out, "--registrar", "icp", "--workers", 1) == 1
    _, rows = table_rows(out)
    row = rows[KITTI_NAME]
    assert row["status"] == "failed" and "is not a results folder written by rdmnet" in row["error"]
    assert snapshot(out / KITTI_NAME) == {"notes.txt": b"my notes, not results\n"}
    assert not any((out / fleet.WORK_DIR / "partial").iterdir())

    # Our own results are recognised (a rerun with --force replaces them) ...
    (out / KITTI_NAME / "notes.txt").unlink()
    (out / KITTI_NAME).rmdir()
    assert run("batch", kitti09, "--output", out, "--registrar", "icp", "--workers", 1) == 0
    assert fleet.is_replay_results(out / KITTI_NAME) and fleet.is_complete(out / KITTI_NAME)
    # ... but not once someone else's file sits among them: not complete (redone), and not deleted either.
    (out / KITTI_NAME / "mine.txt").write_text("keep me")
    assert not fleet.is_replay_results(out / KITTI_NAME) and not fleet.is_complete(out / KITTI_NAME)
    assert run("batch", kitti09, "--output", out, "--registrar", "icp", "--workers", 1, "--force") == 1
    assert (out / KITTI_NAME / "mine.txt").read_text() == "keep me"
    assert (out / KITTI_NAME / "summary.json").is_file()  # the earlier results are still there too


def test_a_log_named_like_the_work_folder_gets_another_name(kitti09, tmp_path):
    """A log named `_batch` used to get DIR/_batch, the work folder, as its results folder (removed on the move,
    so the log failed and the work folder with it). It gets its parent's name prepended instead."""
    assert fleet.result_names([Path("/_batch")]) == ["log___batch"]
    assert fleet.result_names([tmp_path / "x" / "batch_summary.json.mcap"]) == ["x__batch_summary.json"]
    log = copy_log(kitti09, tmp_path / "src" / fleet.WORK_DIR)
    out = tmp_path / "out"
    assert run("batch", log, "--output", out, "--registrar", "icp", "--workers", 1, "--max-scans", 3) == 0
    _, rows = table_rows(out)
    assert list(rows) == ["src___batch"] and rows["src___batch"]["status"] == "ok"
    assert rows["src___batch"]["registered"] == 3
    assert fleet.is_complete(out / "src___batch")
    assert (out / fleet.WORK_DIR / "logs" / "src___batch.log").is_file()  # the work folder is intact

    # The driver-side check of a worker's "ok" (Ray workers may write to their own disk): here it holds, seen
    # from another batch folder it does not.
    assert fleet.check_results_present(rows["src___batch"], out)["status"] == "ok"
    missing = fleet.check_results_present(rows["src___batch"], tmp_path / "elsewhere")
    assert missing["status"] == "failed" and missing["reason"] == "results_missing"
    assert "holds no complete results" in missing["error"]


@pytest.fixture
def stalled_and_good(kitti09, tmp_path):
    """Two logs: the real frames, and a copy whose third scan file is a FIFO nobody writes to (opening it blocks,
    like a read on a hung mount)."""
    good = copy_log(kitti09, tmp_path / "logs" / "good")
    stalled = copy_log(kitti09, tmp_path / "logs" / "stalled")
    (stalled / "velodyne" / "000012.bin").unlink()
    os.mkfifo(stalled / "velodyne" / "000012.bin")
    return good, stalled


# Long enough for the good log (5 scans of ICP, worker start-up included: ~5-10 s on a loaded 2-core machine),
# short enough to keep the test brief.
TIMEOUT_S = 30


def check_timeout_run(out: Path, rc: int, wall: float) -> None:
    assert rc == 1
    table, rows = table_rows(out)
    assert rows["good"]["status"] == "ok" and fleet.is_complete(out / "good")
    row = rows["stalled"]
    assert row["status"] == "failed" and row["reason"] == fleet.TIMEOUT and row["error"].startswith("timeout")
    assert row["wall_s"] >= TIMEOUT_S
    assert not (out / "stalled").exists()
    assert table["totals"]["failed"] == 1 and table["totals"]["timeout"] == 1
    assert "1 timed out" in (out / fleet.SUMMARY_MD).read_text()
    assert wall < TIMEOUT_S + 60  # stopped, not waited for


def test_a_stalled_log_times_out_while_the_other_completes(stalled_and_good, tmp_path):
    good, stalled = stalled_and_good
    out = tmp_path / "out"
    t0 = time.monotonic()
    rc = run("batch", stalled, good, "--output", out, "--registrar", "icp", "--workers", 2,
             "--log-timeout", TIMEOUT_S)
    check_timeout_run(out, rc, time.monotonic() - t0)
    assert run("batch", good, "--output", tmp_path / "o2", "--log-timeout", -1) == 2


def test_a_stalled_log_times_out_on_ray(stalled_and_good, tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[fleet]')")
    good, stalled = stalled_and_good
    out = tmp_path / "out"
    t0 = time.monotonic()
    rc = run("batch", stalled, good, "--output", out, "--registrar", "icp", "--ray", "--workers", 2,
             "--threads", 1, "--log-timeout", TIMEOUT_S)
    check_timeout_run(out, rc, time.monotonic() - t0)

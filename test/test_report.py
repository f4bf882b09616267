"""`rdmnet report`: the committed README / BENCHMARKS tables are what the committed JSON gives; a changed figure
in a result file changes the table, a hand-edited table fails the check, and the provenance block is real."""
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from rdmnet_core.cli import main as cli_main
from rdmnet_core.provenance import provenance, result_rows, with_provenance
from rdmnet_core.report import DOCS, RESULTS, ReportError, regenerate, run_report

REPO = Path(__file__).resolve().parents[1]


def test_committed_markdown_matches_committed_results(capsys):
    assert cli_main(["report", "--check"]) == 0
    out = capsys.readouterr().out
    for rel in DOCS:
        assert f"{rel}: " in out and "up to date" in out
    # The README really has generated blocks (the check is not vacuous).
    _, names = regenerate((REPO / "README.md").read_text(), REPO / RESULTS)
    assert {"engine_v2_compare", "engine_v2_gaps", "node_realtime"} <= set(names)


@pytest.fixture()
def copy_root(tmp_path):
    for rel in DOCS:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / rel, tmp_path / rel)
    shutil.copytree(REPO / RESULTS, tmp_path / RESULTS)
    return tmp_path


def test_a_changed_result_changes_only_its_table(copy_root, capsys):
    path = copy_root / RESULTS / "engine_v2_compare.json"
    data = json.loads(path.read_text())
    rows = result_rows(data)
    row = next(r for r in rows if r["sequence"] == "k06_10hz" and r["method"] == "icp")
    row["metrics"]["ate"]["rmse_m"] = 9.8765
    path.write_text(json.dumps(data))
    before = (copy_root / "README.md").read_text()
    assert "9.877" not in before

    assert cli_main(["report", "--check", "--root", str(copy_root)]) == 1
    assert "+| KITTI 06 path, 10 Hz" in capsys.readouterr().out  # the diff shows the new line

    assert cli_main(["report", "--root", str(copy_root)]) == 0
    after = (copy_root / "README.md").read_text()
    assert "| 0.037 | 9.877 |" in after
    changed = [(a, b) for a, b in zip(before.splitlines(), after.splitlines()) if a != b]
    assert len(changed) == 1 and changed[0][0].startswith("| KITTI 06 path, 10 Hz")  # nothing else moved
    assert cli_main(["report", "--check", "--root", str(copy_root)]) == 0


def test_a_hand_edited_table_fails_the_check(copy_root):
    readme = copy_root / "README.md"
    text = readme.read_text()
    # A generated row (the gap suite's summary), edited by hand: one figure changed.
    row = next(line for line in text.splitlines() if line.lstrip().startswith("| all: recovered, median error |"))
    edited = row.replace("|", "| 0.1 cm,", 2).replace("| 0.1 cm,", "|", 1)
    assert edited != row
    readme.write_text(text.replace(row, edited))
    ok, msgs = run_report(copy_root, ["README.md"], check=True)
    assert not ok and edited.strip() in msgs[0]  # the diff shows the hand-edited line
    assert readme.read_text() != text  # --check wrote nothing


def test_bad_blocks_are_refused(tmp_path):
    with pytest.raises(ReportError, match="unknown report block 'nope'"):
        regenerate("a\n<!-- report:nope -->\nx\n<!-- /report -->\n", tmp_path)
    with pytest.raises(ReportError, match="closed"):
        regenerate("a\n<!-- report:engine_v2_gaps -->\nx\n", REPO / RESULTS)
    with pytest.raises(ReportError, match="missing"):
        regenerate("<!-- report:engine_v2_gaps -->\n<!-- /report -->\n", tmp_path)


def test_provenance_names_this_checkout_and_machine():
    prov = provenance(["rdmnet", "compare", "--suite", "hard"], device="cpu", threads=1)
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        assert prov["git_commit"].split("-")[0] == head.stdout.strip()
    assert prov["command"] == "rdmnet compare --suite hard"
    m = prov["machine"]
    assert m["cores"] == os.cpu_count() and m["torch_threads"] == 1 and m["device"] == "cpu" and m["cpu_model"]
    wrapped = with_provenance([{"a": 1}])
    assert result_rows(wrapped) == [{"a": 1}] and result_rows([{"a": 1}]) == [{"a": 1}]
    assert with_provenance({"x": 2})["x"] == 2


def test_scaling_and_fleet_blocks_come_from_their_json(copy_root):
    """The scaling tables and the fleet throughput table, its costs and the on-paper arithmetic are generated from
    docs/results/scaling.json and fleet_throughput.json, both with a provenance block naming the command."""
    _, bench = regenerate((REPO / "docs/BENCHMARKS.md").read_text(), REPO / RESULTS)
    _, readme = regenerate((REPO / "README.md").read_text(), REPO / RESULTS)
    assert {"scaling_points", "scaling_superpoints"} <= set(bench)
    assert {"fleet_throughput", "fleet_on_paper"} <= set(readme)
    scaling = json.loads((REPO / RESULTS / "scaling.json").read_text())
    fleet_data = json.loads((REPO / RESULTS / "fleet_throughput.json").read_text())
    assert scaling["provenance"]["command"].startswith("rdmnet compare --scaling")
    assert fleet_data["provenance"]["command"].startswith("python tools/bench_fleet.py")

    # A changed CPU time of a middle point of the sweep changes that line of BENCHMARKS.md and nothing else.
    path = copy_root / RESULTS / "scaling.json"
    data = json.loads(path.read_text())
    row = next(r for r in data["points"] if r["method"] == "rdmnet" and r["raw_points"] == 30000)
    row["cpu_ms"] = 98765.4
    path.write_text(json.dumps(data))
    before = (copy_root / "docs/BENCHMARKS.md").read_text()
    assert run_report(copy_root, ["docs/BENCHMARKS.md"])[0] is False  # rewritten
    after = (copy_root / "docs/BENCHMARKS.md").read_text()
    changed = [(a, b) for a, b in zip(before.splitlines(), after.splitlines()) if a != b]
    assert len(changed) == 1 and changed[0][1].startswith("| rdmnet | 30000 ") and "| 98765 |" in changed[0][1]

    # The fleet: the per-scan ICP cost is the slope between the 20-scan and the 5-scan logs, and the on-paper
    # arithmetic follows it (6,000 scans of a 10-minute log, 300 logs a day on 128 tasks).
    path = copy_root / RESULTS / "fleet_throughput.json"
    data = json.loads(path.read_text())
    rows = {r["id"]: r for r in data["rows"]}
    full, short = rows["icp_w1"]["summary"]["totals"], rows["icp_w1_5scans"]["summary"]["totals"]
    assert (full["processed_logs"], full["processed_scans"], short["processed_scans"]) == (4, 80, 20)
    full["cpu_s"] = short["cpu_s"] + 4 * 15 * 0.5  # 0.5 s per scan
    path.write_text(json.dumps(data))
    assert run_report(copy_root, ["README.md"])[0] is False
    text = (copy_root / "README.md").read_text()
    assert f"| {full['cpu_s']:.1f} s | {full['cpu_s'] / 4:.1f} s |" in text
    assert "so about 0.50 s of CPU per HDL-64E scan" in text
    assert "With ICP it costs about 50 CPU-minutes." in text  # 6000 x 0.5 s
    assert f"with ICP it takes about {300 * 50 / 128:.0f} min" in text

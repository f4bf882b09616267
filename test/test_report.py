"""`rdmnet report`: the committed README / docs tables are what the committed JSON gives; a changed figure
in a result file changes the table, a hand-edited table fails the check, and the provenance block is real. Also
the documentation's shape: a short README whose set-up commands CI runs, relative links that resolve, result
files whose recorded commands rerun from a checkout."""
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from rdmnet_core.cli import main as cli_main
from rdmnet_core.provenance import portable_command, provenance, result_rows, with_provenance
from rdmnet_core.report import RESULTS, ReportError, doc_files, find_repo, regenerate, render, run_report

REPO = Path(__file__).resolve().parents[1]
BENCH = "docs/benchmarks.md"


def test_committed_markdown_matches_committed_results(capsys):
    assert cli_main(["report", "--check", "--repo", str(REPO)]) == 0
    out = capsys.readouterr().out
    for rel in doc_files(REPO):
        assert f"{rel}: " in out and "up to date" in out
    # The README and the benchmarks page really have generated blocks (the check is not vacuous).
    _, readme = regenerate((REPO / "README.md").read_text(), REPO / RESULTS)
    _, bench = regenerate((REPO / BENCH).read_text(), REPO / RESULTS)
    assert readme == ["headline"]
    assert {"engine_v3_compare", "engine_v2_gaps", "node_realtime", "hard_suite", "pairs_same_set"} <= set(bench)


@pytest.fixture()
def copy_root(tmp_path):
    for rel in doc_files(REPO):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / rel, tmp_path / rel)
    shutil.copytree(REPO / RESULTS, tmp_path / RESULTS)
    return tmp_path


def _changed_lines(root, rel, before):
    after = (root / rel).read_text()
    return [(a, b) for a, b in zip(before.splitlines(), after.splitlines()) if a != b]


def test_a_changed_result_changes_only_its_table(copy_root, capsys):
    """One figure of engine_v3_compare.json: the ATE of the engine with GICP shows in the benchmarks table only,
    GenZ-ICP's drift in the README's headline only; each changes one line of one file."""
    path = copy_root / RESULTS / "engine_v3_compare.json"
    data = json.loads(path.read_text())
    rows = result_rows(data)
    row = next(r for r in rows if r["sequence"] == "k06_10hz" and r["method"] == "icp")
    row["metrics"]["ate"]["rmse_m"] = 9.8765
    genz = next(r for r in rows if r["sequence"] == "k06_10hz" and r["method"] == "genz-icp")
    genz["metrics"]["kitti_drift"]["trans_percent"] = 0.0123  # now the lowest drift of its row
    path.write_text(json.dumps(data))
    readme, bench = (copy_root / "README.md").read_text(), (copy_root / BENCH).read_text()
    assert "9.877" not in bench and "0.01 (" not in readme

    assert cli_main(["report", "--check", "--repo", str(copy_root)]) == 1
    out = capsys.readouterr().out
    assert "+| KITTI 06 path, 10 Hz" in out and "+| sim HDL-64E, KITTI 06 path, 10 Hz |" in out  # the new lines

    assert cli_main(["report", "--repo", str(copy_root)]) == 0
    changed = _changed_lines(copy_root, BENCH, bench)
    assert len(changed) == 1 and changed[0][0].startswith("| KITTI 06 path, 10 Hz")  # nothing else moved
    assert "| 0.030 | 9.877 |" in changed[0][1]
    changed = _changed_lines(copy_root, "README.md", readme)
    assert len(changed) == 1 and changed[0][1].startswith("| sim HDL-64E, KITTI 06 path, 10 Hz | ")
    assert "| **0.01 (0.082)** |" in changed[0][1]  # the bold moved to the new lowest drift
    assert changed[0][1].count("**") == 2 and "**" in changed[0][0]  # from wherever it was before
    assert cli_main(["report", "--check", "--repo", str(copy_root)]) == 0


def test_a_hand_edited_table_fails_the_check(copy_root):
    readme = copy_root / BENCH
    text = readme.read_text()
    # A generated row (the gap suite's summary), edited by hand: one figure changed.
    row = next(line for line in text.splitlines() if line.lstrip().startswith("| all: recovered, median error |"))
    edited = row.replace("|", "| 0.1 cm,", 2).replace("| 0.1 cm,", "|", 1)
    assert edited != row
    readme.write_text(text.replace(row, edited))
    ok, msgs = run_report(copy_root, [BENCH], check=True)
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
    _, bench = regenerate((REPO / BENCH).read_text(), REPO / RESULTS)
    _, fleet = regenerate((REPO / "docs/fleet.md").read_text(), REPO / RESULTS)
    assert {"scaling_points", "scaling_superpoints", "fleet_throughput"} <= set(bench)
    assert fleet == ["fleet_on_paper"]
    scaling = json.loads((REPO / RESULTS / "scaling.json").read_text())
    fleet_data = json.loads((REPO / RESULTS / "fleet_throughput.json").read_text())
    assert scaling["provenance"]["command"].startswith("rdmnet compare --scaling")
    assert fleet_data["provenance"]["command"].startswith("python tools/bench_fleet.py")

    # A changed CPU time of a middle point of the sweep changes that line of benchmarks.md and nothing else.
    path = copy_root / RESULTS / "scaling.json"
    data = json.loads(path.read_text())
    row = next(r for r in data["points"] if r["method"] == "rdmnet" and r["raw_points"] == 30000)
    row["cpu_ms"] = 98765.4
    path.write_text(json.dumps(data))
    before = (copy_root / BENCH).read_text()
    assert run_report(copy_root, [BENCH])[0] is False  # rewritten
    after = (copy_root / BENCH).read_text()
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
    assert run_report(copy_root, [BENCH, "docs/fleet.md"])[0] is False
    text = (copy_root / BENCH).read_text()
    assert f"| {full['cpu_s']:.1f} s | {full['cpu_s'] / 4:.1f} s |" in text
    assert "so about 0.50 s of CPU per HDL-64E scan" in text
    text = (copy_root / "docs/fleet.md").read_text()
    assert "With ICP it costs about 50 CPU-minutes." in text  # 6000 x 0.5 s
    assert f"with ICP it takes about {300 * 50 / 128:.0f} min" in text


def test_report_finds_the_checkout_it_runs_in_not_its_install(copy_root, tmp_path_factory, monkeypatch, capsys):
    """`rdmnet report` checks the checkout holding the working directory (or --repo), never the folder the package
    is installed from: a stale table in a copied checkout fails the check run inside it."""
    bench = copy_root / BENCH
    row = next(line for line in bench.read_text().splitlines() if line.startswith("| KITTI 06 path, 10 Hz"))
    bench.write_text(bench.read_text().replace(row, row.replace("| 272 |", "| 273 |", 1)))
    monkeypatch.chdir(copy_root / "docs")  # a subfolder of the checkout
    assert find_repo() == copy_root.resolve()
    assert cli_main(["report", "--check"]) == 1
    assert "-| KITTI 06 path, 10 Hz, 250 scans | 273 |" in capsys.readouterr().out
    assert cli_main(["report"]) == 0 and cli_main(["report", "--check"]) == 0  # rewritten in the copy

    outside = tmp_path_factory.mktemp("not_a_checkout")
    monkeypatch.chdir(outside)
    assert cli_main(["report", "--check"]) == 2
    assert "not inside a checkout" in capsys.readouterr().err
    assert cli_main(["report", "--check", "--repo", str(copy_root)]) == 0


def test_headline_has_every_peer_and_says_which_are_not_run(tmp_path):
    """The README's headline: the default, the engine with GICP, KISS-ICP and GenZ-ICP from engine_v3_compare.json
    and MAD-ICP from mad_icp_compare.json, on all nine sequences; a sequence MAD-ICP has no row for says "not yet
    run" (not a vanished column)."""
    lines = render("headline", REPO / RESULTS)
    header = next(line for line in lines if line.startswith("| sequence"))
    for title in ("default", "engine + GICP", "KISS-ICP", "GenZ-ICP", "MAD-ICP"):
        assert f"| {title} drift % (deg/100 m) |" in header
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| sequence")]
    assert len(rows) == 9  # five simulated, the two real and the same two with KITTI's elevation correction
    assert not [line for line in rows if "not yet run" in line]  # MAD-ICP on every sequence
    real = next(line for line in rows if line.startswith("| real KITTI 00, every 5th scan"))
    # The 9 m real log: the default is the bold lowest (1.27 %), the four peers are lost.
    cells = real.split(" | ")[1:6]
    assert cells[0].startswith("**1.") and all(c.endswith("(lost)") for c in cells[1:]), cells
    # Without MAD-ICP's simulated rows, those cells say so.
    shutil.copytree(REPO / RESULTS, tmp_path / "results")
    mad = json.loads((tmp_path / "results" / "mad_icp_compare.json").read_text())
    mad["rows"] = [r for r in mad["rows"] if r["sequence"].startswith("real00")]
    (tmp_path / "results" / "mad_icp_compare.json").write_text(json.dumps(mad))
    rows = [line for line in render("headline", tmp_path / "results") if line.startswith("| sim ")]
    assert len(rows) == 5 and all(line.split(" | ")[5] == "not yet run" for line in rows)


def test_recorded_commands_rerun_from_a_checkout(monkeypatch, tmp_path):
    """A result's command names paths relative to the repository and $RDMNET_SHARED, not this machine's."""
    shared = tmp_path / "shared"
    (shared / "data").mkdir(parents=True)
    monkeypatch.setenv("RDMNET_SHARED", str(shared))
    argv = [str(REPO / "tools" / "bench_model.py"), "--model", f"shipped={REPO}/rdmnet_core/weights/rdmnet_default.pth",
            "--set", f"real09={shared}/data/kitti_09=all,icp", "--json", str(tmp_path / "scratch" / "out.json")]
    assert portable_command(argv, cwd=REPO) == (
        "python tools/bench_model.py --model shipped=rdmnet_core/weights/rdmnet_default.pth "
        f"--set real09=$RDMNET_SHARED/data/kitti_09=all,icp --json {tmp_path}/scratch/out.json")
    # --shared names the folder when the variable does not; an installed entry point is named by its name.
    monkeypatch.delenv("RDMNET_SHARED")
    prov = provenance([str(REPO / ".venv" / "bin" / "rdmnet"), "benchmark", "--shared", str(shared), "--json",
                       str(REPO / "docs" / "results" / "x.json")])
    assert prov["command"] == "rdmnet benchmark --shared $RDMNET_SHARED --json docs/results/x.json"


def _commands(obj):
    if isinstance(obj, dict):
        for key, value in obj.items():
            if key == "command" and isinstance(value, str):
                yield value
            else:
                yield from _commands(value)
    elif isinstance(obj, list):
        for value in obj:
            yield from _commands(value)


def test_committed_result_commands_have_no_machine_paths():
    """Every command recorded in docs/results/*.json reruns from a checkout: no absolute path (also not inside
    NAME=PATH arguments), and a repository script it names exists."""
    seen = 0
    for path in sorted((REPO / RESULTS).glob("*.json")):
        for cmd in _commands(json.loads(path.read_text())):
            seen += 1
            parts = [p for token in cmd.split(" ") for p in token.split("=")]
            assert not [p for p in parts if p.startswith("/")], f"{path.name}: {cmd}"
            script = re.match(r"python (tools/\S+\.py)", cmd)
            assert script is None or (REPO / script.group(1)).is_file(), f"{path.name}: {cmd}"
    assert seen >= 40  # the provenance of every result file and the per-row commands


def test_readme_is_a_front_door_and_every_link_resolves():
    """README.md stays short, starts with the two set-up commands .ci/run extracts (the same regex) and shows how to
    run the node on its first screen; every relative link of README.md and docs/*.md points at a file (and a heading
    or named anchor) that exists."""
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    section = text.split("## Install and run", 1)[1]
    cmds = re.findall(r"```bash\n(.*?)```", section, flags=re.S)[:2]
    assert cmds[0].startswith("python3.11 -m venv .venv && .venv/bin/pip install '.[ros,test]'")
    assert cmds[1].strip() == ".venv/bin/python -m pytest -q -ra test"
    assert "rdmnet_node --ros-args" in "\n".join(text.splitlines()[:60])

    def slug(heading):  # GitHub's anchor of a heading
        return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")

    broken, checked = [], 0
    for rel in doc_files(REPO):
        doc = REPO / rel
        body = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", body):
            if re.match(r"^[a-z]+://", target):
                continue
            checked += 1
            file, _, anchor = target.partition("#")
            dest = (doc.parent / file).resolve() if file else doc
            if not dest.exists():
                broken.append(f"{rel}: {target}")
            elif anchor and dest.suffix == ".md":
                t = dest.read_text()
                names = {slug(h) for h in re.findall(r"^#+ (.*)$", t, re.M)} | set(re.findall(r'<a name="([^"]+)"', t))
                if anchor not in names:
                    broken.append(f"{rel}: {target}")
    assert checked > 20 and not broken, broken

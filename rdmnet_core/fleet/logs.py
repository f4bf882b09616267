"""The logs of a batch and the folders it writes: finding the logs, a unique results-folder name per log, and the
checks that keep the batch from replacing anything that is not its own (see :mod:`rdmnet_core.fleet`)."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, Iterable, List, Sequence

LOG_SUFFIXES = (".mcap", ".db3", ".bag")
SUMMARY_JSON = "batch_summary.json"
SUMMARY_MD = "batch_summary.md"
WORK_DIR = "_batch"


class FleetError(RuntimeError):
    """The batch cannot run at all (no logs found, Ray missing or unreachable, bad options)."""


def _is_log_dir(path: Path) -> bool:
    from ..sources.kitti import is_kitti_folder

    return is_kitti_folder(path) or (path / "metadata.yaml").is_file()


# Names a log's results folder must not take: they are the batch's own entries in DIR (see the layout above).
RESERVED_NAMES = (WORK_DIR, SUMMARY_JSON, SUMMARY_MD)
# The keys every summary.json a replay writes holds (rdmnet_core.replay_run.run_replay): how a results folder of
# this package is told apart from anything else before it is replaced.
_REPLAY_SUMMARY_KEYS = ("outputs", "registrar", "scans_in", "engine_stats")


def _is_results_dir(path: Path) -> bool:
    return (path / SUMMARY_JSON).is_file() or ((path / "summary.json").is_file() and
                                              (path / "poses_tum.txt").is_file())


def discover_logs(paths: Iterable) -> List[Path]:
    """The logs named by ``paths``: each a log itself (bag file, rosbag2 directory, KITTI folder), or a folder
    searched recursively for logs (a folder that is a log is not searched further; batch and results folders are
    left out, so an output folder inside a searched one is not taken for logs). Order: as given, then sorted."""
    found: List[Path] = []
    seen = set()

    def add(p: Path) -> None:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            found.append(p)

    def walk(d: Path) -> None:
        for child in sorted(d.iterdir()):
            if child.name.startswith(".") or child.name == WORK_DIR:
                continue
            if child.is_dir():
                if _is_results_dir(child):
                    continue  # our own output (a batch folder or a results folder with its odometry.mcap)
                if _is_log_dir(child):
                    add(child)
                else:
                    walk(child)
            elif child.suffix in LOG_SUFFIXES:
                add(child)

    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise FleetError(f"no such log or folder: {p}")
        if p.is_file() or _is_log_dir(p):
            add(p)  # named explicitly: a log, whatever its suffix (a bad one fails in its own row)
            continue
        before = len(found)
        walk(p)
        if len(found) == before:
            raise FleetError(f"{p}: no logs found (bags .mcap/.db3/.bag, rosbag2 folders, KITTI folders)")
    return found


def result_names(logs: Sequence[Path]) -> List[str]:
    """A unique results-folder name per log: its name without the bag suffix, with as many parent folders
    prepended (joined by '__') as it takes to tell logs of the same name apart."""
    parts = [list(Path(os.path.abspath(p)).parts[1:]) or ["log"] for p in logs]
    for ps in parts:
        if Path(ps[-1]).suffix in LOG_SUFFIXES:
            ps[-1] = Path(ps[-1]).stem
    depth = [1] * len(logs)

    def name(i: int) -> str:
        return "__".join(parts[i][-depth[i]:])

    while True:
        groups: Dict[str, List[int]] = {}
        for i in range(len(logs)):
            groups.setdefault(name(i), []).append(i)
        # A log named like the batch's own entries (DIR/_batch is the work folder) clashes with them: it gets
        # its parent folders prepended as any clash does, so its results never land on the work folder.
        clashes = [ids for n, ids in groups.items() if len(ids) > 1 or n in RESERVED_NAMES]
        grown = False
        for ids in clashes:
            for i in ids:
                if depth[i] < len(parts[i]):
                    depth[i] += 1
                    grown = True
        if not clashes or not grown:
            break
    names = [name(i) for i in range(len(logs))]
    counts: Dict[str, int] = {}
    for i, n in enumerate(names):  # still equal (same path given twice in other spellings): number them
        if names.count(n) > 1:
            counts[n] = counts.get(n, 0) + 1
            names[i] = f"{n}__{counts[n]}"
    for i, n in enumerate(names):  # reserved and no parent left to prepend (a log at the file-system root)
        if n in RESERVED_NAMES:
            names[i] = f"log__{n}"
    return names


def is_complete(folder: Path) -> bool:
    """A results folder that `rdmnet replay` finished: summary.json (written last) and every output it lists."""
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    if not is_replay_results(folder):  # someone else's folder with a summary.json is no finished log of ours
        return False
    return all((folder / name).exists() for name in summary["outputs"])


def is_replay_results(folder: Path) -> bool:
    """Whether ``folder`` holds only a results folder this package wrote (so replacing it loses nothing else): a
    real directory (not a link) whose summary.json is a replay's (its keys) and lists every entry in it.
    Missing outputs are allowed (an earlier run's folder someone pruned); foreign entries are not."""
    if folder.is_symlink() or not folder.is_dir():
        return False
    try:
        summary = json.loads((folder / "summary.json").read_text())
        entries = {p.name for p in folder.iterdir()}
    except (OSError, ValueError):
        return False
    if not isinstance(summary, dict) or not all(k in summary for k in _REPLAY_SUMMARY_KEYS):
        return False
    outputs = summary["outputs"]
    return isinstance(outputs, list) and "summary.json" in outputs and entries <= set(map(str, outputs))


def _under(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies inside it (both resolved)."""
    return a == b or b in a.parents


def check_output_apart(output: Path, named: Iterable, logs: Iterable) -> None:
    """FleetError unless the batch folder ``output`` is apart from its inputs (symlinks resolved): it must not be,
    contain or lie inside any log, nor be or contain a folder named on the command line. Writing DIR/NAME where a
    recording lies would replace it (``batch data --output data`` on data/drive1/ would put drive1's results
    over its scans). An output inside a searched folder that is no log itself is fine (discover_logs leaves
    results and batch folders out)."""
    out = Path(output).resolve()
    for kind, paths in (("input", named), ("log", logs)):
        for raw in paths:
            p = Path(raw).resolve()
            inside = _under(out, p) if kind == "log" else out == p
            if inside or _under(p, out):
                where = "is" if out == p else "lies inside" if inside else "contains"
                resolved = f" (resolved: {out} / {p})" if (str(out), str(p)) != (str(output), str(raw)) else ""
                raise FleetError(f"--output {output} {where} the {kind} {raw}{resolved}: choose a batch folder "
                                 "apart from the recordings (its results folders would "
                                 "replace them)")

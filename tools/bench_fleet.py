#!/usr/bin/env python3
"""Fleet throughput of ``rdmnet batch`` (the README's table "Throughput on this 2-core VM"), as one result file.

    python tools/bench_fleet.py --json docs/results/fleet_throughput.json [--work-dir /tmp/bench_fleet]

It simulates the README's 4 logs (HDL-64E, 20 scans each)::

    rdmnet simulate --output WORK/logs/driveN --scans 20 --seed 1N --trajectory kitti-0N --no-bag   # N = 1..4

then runs each row below into a fresh ``WORK/out_ROW`` and keeps that run's ``batch_summary.json`` with the exact
command line (one row at a time: the rows are timed against each other):

- ``icp_w1``, ``icp_w2``, ``icp_ray``: the 4 logs with ``--registrar icp`` on 1 worker x 2 threads, 2 workers x 1
  thread, local Ray (2 tasks at a time). ``icp_ray`` is recorded as skipped when ray is not installed
  (``pip install ray``, or the package's ``[fleet]`` extra).
- ``icp_w1_5scans``: the same logs cut to 5 scans (``--max-scans 5``): with ``icp_w1`` it splits the ICP cost of a
  log into a cost per scan and a fixed cost per log.
- ``network_drive1``: drive1 with the default registrar (shipped model + GICP refinement), 1 worker: the network's
  cost per scan.

It also records the CPU time a fresh worker spends importing what it needs before its first log (paid once per
worker, outside the per-log CPU of the table) and the mean size of a raw scan file (for the read-bandwidth
estimate). Rendered into the README by ``rdmnet report`` (``rdmnet_core.report.render_fleet_throughput``).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from rdmnet_core.provenance import provenance, with_provenance

LOGS = [(f"drive{n}", ["--scans", "20", "--seed", f"1{n}", "--trajectory", f"kitti-0{n}", "--no-bag"])
        for n in range(1, 5)]
ICP = ["--registrar", "icp"]
# (row id, batch arguments, only these logs (None: all), what it is for)
ROWS = [
    ("icp_w1", ICP + ["--workers", "1"], None, "ICP, 1 worker x 2 threads"),
    ("icp_w2", ICP + ["--workers", "2"], None, "ICP, 2 workers x 1 thread"),
    ("icp_ray", ICP + ["--workers", "2", "--ray"], None, "ICP, local Ray, 2 tasks at a time"),
    ("icp_w1_5scans", ICP + ["--workers", "1", "--max-scans", "5"], None, "ICP, logs cut to 5 scans"),
    ("network_drive1", ["--workers", "1"], ["drive1"], "default registrar (network + GICP refinement), one log"),
]
# What a local worker imports before it times its first log (rdmnet_core.fleet.process_log).
WORKER_IMPORTS = "import torch, rdmnet_core.fleet, rdmnet_core.replay_run"


def rdmnet(args: Sequence[str]) -> List[str]:
    return [sys.executable, "-m", "rdmnet_core.cli", *args]


def child_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def simulate(logs_dir: Path, reuse: bool) -> None:
    """The 4 logs; an existing log folder is kept only with ``reuse`` (its simulator may be older otherwise)."""
    for name, args in LOGS:
        out = logs_dir / name
        if reuse and (out / "velodyne").is_dir():
            continue
        subprocess.run(rdmnet(["simulate", "--output", str(out), *args, "--overwrite", "--no-progress"]), check=True)


def worker_import_cpu_s() -> float:
    """CPU seconds (user + system) of a fresh interpreter importing what a batch worker imports."""
    before = child_cpu_s()
    subprocess.run([sys.executable, "-c", WORKER_IMPORTS], check=True)
    return child_cpu_s() - before


def run_row(row_id: str, batch_args: List[str], only: Optional[List[str]], logs_dir: Path,
            work: Path) -> Dict[str, Any]:
    """One ``rdmnet batch`` into a fresh folder; its summary and the command (with placeholders LOGS, OUT)."""
    out = work / f"out_{row_id}"
    shutil.rmtree(out, ignore_errors=True)
    inputs = [str(logs_dir / n) for n in only] if only else [str(logs_dir)]
    shown = ["rdmnet", "batch", *([f"LOGS/{n}" for n in only] if only else ["LOGS"]), "--output", "OUT", *batch_args]
    t0 = time.perf_counter()
    proc = subprocess.run(rdmnet(["batch", *inputs, "--output", str(out), *batch_args, "--no-progress"]),
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    row: Dict[str, Any] = {"id": row_id, "args": batch_args, "command": " ".join(shown), "exit_status": proc.returncode,
                           "process_wall_s": wall, "load_avg_1m_after": round(os.getloadavg()[0], 2)}
    summary = out / "batch_summary.json"
    if summary.is_file():
        row["summary"] = json.loads(summary.read_text())
    else:
        row["error"] = proc.stderr[-2000:]
    return row


def have_ray() -> bool:
    return subprocess.run([sys.executable, "-c", "import ray"], capture_output=True).returncode == 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, required=True, help="result file, e.g. docs/results/fleet_throughput.json")
    ap.add_argument("--work-dir", type=Path, default=Path("/tmp/bench_fleet"),
                    help="logs and batch outputs (default /tmp/bench_fleet)")
    ap.add_argument("--reuse-logs", action="store_true", help="keep logs already simulated under --work-dir")
    ap.add_argument("--rows", nargs="+", choices=[r[0] for r in ROWS], default=[r[0] for r in ROWS],
                    help="rows to run (default all)")
    a = ap.parse_args()
    prov = provenance(argv=["python", "tools/bench_fleet.py", *sys.argv[1:]], device="cpu")  # this run's code, time
    logs_dir = a.work_dir / "logs"
    simulate(logs_dir, a.reuse_logs)
    scan_files = sorted(logs_dir.glob("drive*/velodyne/*.bin"))
    rows = []
    for row_id, batch_args, only, what in ROWS:
        if row_id not in a.rows:
            continue
        if "--ray" in batch_args and not have_ray():
            rows.append({"id": row_id, "args": batch_args, "what": what, "skipped": "ray is not installed "
                         "(pip install ray)"})
            continue
        row = run_row(row_id, batch_args, only, logs_dir, a.work_dir)
        row["what"] = what
        t = (row.get("summary") or {}).get("totals") or {}
        print(f"{row_id}: exit {row['exit_status']}, wall {t.get('wall_s', float('nan')):.1f} s, "
              f"worker CPU {t.get('cpu_s', float('nan')):.1f} s", flush=True)
        rows.append(row)
    result = {"logs": [{"name": n, "simulate": " ".join(["rdmnet", "simulate", "--output", f"LOGS/{n}", *args])}
                       for n, args in LOGS],
              "scan_file_mb": sum(f.stat().st_size for f in scan_files) / len(scan_files) / 1e6 if scan_files else None,
              "worker_import_cpu_s": worker_import_cpu_s(), "rows": rows}
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(with_provenance(result, prov), indent=1))
    print(f"written {a.json}")
    return 0 if all(r.get("exit_status", 0) == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

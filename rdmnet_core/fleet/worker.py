"""One log of a batch: replay it into its results folder and make its table row (the same call in a local worker
process and in a Ray task); a bad log is a row with its error, never an exception."""
from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from .logs import WORK_DIR, is_replay_results

# Test hook: "crash-once:NAME:MARKER" makes the worker of log NAME die (os._exit) if MARKER exists (removing it
# first), "crash-always:NAME" on every attempt (several joined by ';'): the retry of a crashed worker is tested without a real crash.
FAULT_ENV = "RDMNET_BATCH_FAULT"
TIMEOUT = "timeout"  # the row "reason" of a log stopped by --log-timeout


def log_status(result: Optional[Dict[str, Any]], error: Optional[str] = None) -> str:
    """The log's status from its summary.json, by the exit status `rdmnet replay` gives the same run: ``ok`` (0),
    ``data_lost`` (4: results written, but scans were skipped or the recording is truncated / corrupt), ``failed``
    (no results: cannot open, crashed, nothing registered, interrupted)."""
    if error is not None or result is None:
        return "failed"
    from types import SimpleNamespace

    from ..replay_run import EXIT_DATA_LOST, EXIT_OK, exit_status

    code = exit_status(SimpleNamespace(interrupted=bool(result.get("interrupted")),
                                       registered=int(result.get("registered") or 0),
                                       skipped_total=int(result.get("skipped_total") or 0),
                                       source_errors=list(result.get("source_errors") or [])))
    return {EXIT_OK: "ok", EXIT_DATA_LOST: "data_lost"}.get(code, "failed")


def row_from_results(name: str, source: str, folder: Path) -> Dict[str, Any]:
    """The table row of a complete results folder (from its summary.json and metrics.json)."""
    result = json.loads((folder / "summary.json").read_text())
    metrics = None
    if (folder / "metrics.json").is_file():
        metrics = json.loads((folder / "metrics.json").read_text())
    return _row(name, source, result, metrics)


def _row(name: str, source: str, result: Optional[Dict[str, Any]], metrics: Optional[Dict[str, Any]],
         error: Optional[str] = None) -> Dict[str, Any]:
    row: Dict[str, Any] = {"name": name, "source": source, "status": log_status(result, error), "error": error}
    if result is not None:
        row.update({k: result.get(k) for k in ("scans_in", "registered", "ok", "degraded", "keyframes",
                                                "skipped_total", "skipped_by_reason", "degraded_by_reason",
                                                "source_errors", "registrar", "refine")})
        row["replay_seconds"] = result.get("seconds")
        if error is None and row["status"] == "failed":
            row["error"] = "interrupted" if result.get("interrupted") else "no scan registered"
        elif error is None and row["status"] == "data_lost":
            row["error"] = "; ".join(result.get("source_errors") or []) or \
                f"{result.get('skipped_total')} scans skipped"
    traj = (metrics or {}).get("trajectory") or {}
    if "ate" in traj:
        drift = traj.get("kitti_drift") or {}
        path = traj.get("path_length_m") or 0.0
        end = traj.get("end_pose_error") or {}
        row.update({"ate_m": (traj.get("ate") or {}).get("rmse_m"), "path_m": path,
                    "end_error_m": end.get("trans_m"), "end_error_deg": end.get("rot_deg"),
                    "end_error_percent": 100.0 * end["trans_m"] / path if path and end.get("trans_m") is not None
                    else None,
                    "drift_percent": drift.get("trans_percent"), "drift_deg_per_100m": drift.get("rot_deg_per_100m")})
    return row


def _set_threads(threads: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    from ..threads import limit_blas_threads

    # One OpenBLAS thread whatever ``threads`` (as in every engine process, rdmnet_core/threads.py): numpy is
    # imported by now, so the variables above no longer reach this process's OpenBLAS.
    limit_blas_threads(1)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def _maybe_inject_fault(name: str) -> None:
    for spec in os.environ.get(FAULT_ENV, "").split(";"):
        if spec.startswith("crash-once:"):
            _, target, marker = spec.split(":", 2)
            if target == name and os.path.exists(marker):
                os.remove(marker)
                os._exit(70)
        elif spec == f"crash-always:{name}":
            os._exit(70)


class _NotOurs(RuntimeError):
    """DIR/NAME exists and is not a results folder of this package: the log fails rather than delete it."""


def _check_replaceable(final: Path) -> None:
    if os.path.lexists(final) and not is_replay_results(final):
        raise _NotOurs(f"{final} exists and is not a results folder written by rdmnet (no replay summary.json "
                       "listing all it holds, or a link / file): left untouched; move it away or choose another "
                       "--output")


def process_log(spec: Dict[str, Any], on_scan: Optional[Callable[[], None]] = None) -> Dict[str, Any]:
    """Replay one log into ``spec['out_root']/spec['name']`` and return its table row; never raises for a bad log.

    ``spec``: index, name, path, out_root, odom_cfg, reg_cfg, topic, gt_topic, max_scans, threads, force.
    """
    from ..replay_run import ReplayError, run_replay

    name, out_root = spec["name"], Path(spec["out_root"])
    final = out_root / name
    partial = out_root / WORK_DIR / "partial" / name
    log_file = out_root / WORK_DIR / "logs" / f"{name}.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    if partial.exists():
        shutil.rmtree(partial)  # a crashed earlier attempt
    partial.parent.mkdir(parents=True, exist_ok=True)
    _set_threads(int(spec["threads"]))
    _maybe_inject_fault(name)

    handler = logging.FileHandler(log_file, mode="w", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s [%(levelname)s] %(name)s: %(message)s"))
    handler.setLevel(logging.INFO)
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(min(old_level or logging.INFO, logging.INFO))
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    error = tb = None
    result = metrics = None
    try:
        _check_replaceable(final)  # before the work: a folder that is not ours fails this log at once
        run = run_replay(spec["path"], partial, spec["odom_cfg"], spec["reg_cfg"], topic=spec.get("topic"),
                         gt_topic=spec.get("gt_topic"), max_scans=spec.get("max_scans"), progress=False,
                         on_scan=on_scan)
        result, metrics = run.result, run.metrics
        _check_replaceable(final)  # again: something may have appeared there while the log ran
        if os.path.lexists(final):
            shutil.rmtree(final)  # --force, or an incomplete results folder of an earlier run: ours only
        partial.replace(final)
    except (ReplayError, _NotOurs) as exc:
        error = str(exc)
    except Exception as exc:  # noqa: BLE001 - a bad log must not stop the batch; its row carries the error
        error = f"{type(exc).__name__}: {exc}"
        tb = traceback.format_exc()
        logging.getLogger("rdmnet.batch").error("%s failed:\n%s", name, tb)
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
        if partial.exists():
            shutil.rmtree(partial, ignore_errors=True)
    row = _row(name, str(spec["path"]), result, metrics, error)
    row.update({"wall_s": time.perf_counter() - t_wall, "cpu_s": time.process_time() - t_cpu,
                "threads": int(spec["threads"]), "host": socket.gethostname(), "pid": os.getpid(),
                "log_file": str(log_file)})
    if tb:
        row["traceback"] = tb
    return row


def _crash_row(spec: Dict[str, Any], what: str) -> Dict[str, Any]:
    row = _row(spec["name"], str(spec["path"]), None, None, what)
    row.update({"wall_s": None, "cpu_s": None, "threads": spec["threads"]})
    return row


def _timeout_row(spec: Dict[str, Any], log_timeout: float, elapsed: float) -> Dict[str, Any]:
    row = _crash_row(spec, f"timeout: no result after {elapsed:.0f} s (--log-timeout {log_timeout:g}); its "
                           "worker was stopped (a stalled read, e.g. a hung mount, or a log longer than the limit)")
    row.update({"reason": TIMEOUT, "wall_s": elapsed})
    return row

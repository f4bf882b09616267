"""Fleet replay: many logs through the replay engine, in a local process pool or as Ray tasks.

Every log runs :func:`rdmnet_core.replay_run.run_replay`, the call behind ``rdmnet replay``, with one shared
configuration, so a log's results folder is the same whether ``replay``, a local ``batch`` worker or a Ray task
wrote it. Layout of the batch output folder::

    DIR/NAME/                 one results folder per log, exactly as `rdmnet replay` writes it
    DIR/batch_summary.json    the aggregated table (one row per log, totals, throughput)
    DIR/batch_summary.md      the same as a Markdown table
    DIR/_batch/logs/NAME.log  each log's replay log
    DIR/_batch/partial/NAME/  a log in progress (moved to DIR/NAME when complete, so DIR/NAME is never half written)

Failures stay with their log: a log that cannot be opened or raises (``failed``), or whose recording ends early
or has undecodable scans (``data_lost``, as `rdmnet replay`'s exit status 4) gets its row with the error, and the
batch goes on. A worker process that dies is replaced and its log retried
once (Ray: ``max_retries=1``). A rerun skips every log whose results folder is complete (``force`` redoes them).

Safety: the batch folder must lie apart from the recordings (:func:`check_output_apart`); DIR/NAME is replaced
only when it holds nothing but an earlier replay's results (:func:`is_replay_results`), else that log fails;
a log named like the batch's own entries (``_batch``) gets its parent folder's name prepended. A log running
past ``log_timeout`` fails with reason ``timeout`` and the others go on.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence

LOG = logging.getLogger("rdmnet.batch")

LOG_SUFFIXES = (".mcap", ".db3", ".bag")
SUMMARY_JSON = "batch_summary.json"
SUMMARY_MD = "batch_summary.md"
WORK_DIR = "_batch"
# Test hook: "crash-once:NAME:MARKER" makes the worker of log NAME die (os._exit) if MARKER exists (removing it
# first), "crash-always:NAME" on every attempt (several joined by ';'): the retry of a crashed worker is tested without a real crash.
FAULT_ENV = "RDMNET_BATCH_FAULT"


class FleetError(RuntimeError):
    """The batch cannot run at all (no logs found, Ray missing or unreachable, bad options)."""


# ---------------------------------------------------------------------------------------------------------- logs


def _is_log_dir(path: Path) -> bool:
    from .sources.kitti import is_kitti_folder

    return is_kitti_folder(path) or (path / "metadata.yaml").is_file()


# Names a log's results folder must not take: they are the batch's own entries in DIR (see the layout above).
RESERVED_NAMES = (WORK_DIR, SUMMARY_JSON, SUMMARY_MD)
# The keys every summary.json a replay writes holds (rdmnet_core.replay_run.run_replay): how a results folder of
# this package is told apart from anything else before it is replaced.
_REPLAY_SUMMARY_KEYS = ("outputs", "registrar", "scans_in", "engine_stats")
TIMEOUT = "timeout"  # the row "reason" of a log stopped by --log-timeout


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


# ------------------------------------------------------------------------------------------------------ one log


def log_status(result: Optional[Dict[str, Any]], error: Optional[str] = None) -> str:
    """The log's status from its summary.json, by the exit status `rdmnet replay` gives the same run: ``ok`` (0),
    ``data_lost`` (4: results written, but scans were skipped or the recording is truncated / corrupt), ``failed``
    (no results: cannot open, crashed, nothing registered, interrupted)."""
    if error is not None or result is None:
        return "failed"
    from types import SimpleNamespace

    from .replay_run import EXIT_DATA_LOST, EXIT_OK, exit_status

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

    from .threads import limit_blas_threads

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
    from .replay_run import ReplayError, run_replay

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


# ------------------------------------------------------------------------------------------------ local pool


def _local_worker(conn, verbose: bool) -> None:
    # The console gets warnings (INFO with -v); each log's full replay log goes to its own file (process_log).
    console = logging.StreamHandler()
    console.setLevel(logging.INFO if verbose else logging.WARNING)
    console.setFormatter(logging.Formatter("[%(levelname)s] %(name)s: %(message)s"))
    logging.getLogger().addHandler(console)
    logging.getLogger().setLevel(logging.INFO)
    while True:
        try:
            spec = conn.recv()
        except (EOFError, KeyboardInterrupt):
            return
        if spec is None:
            return
        index = spec["index"]
        try:
            row = process_log(spec, on_scan=lambda: conn.send(("scan", index)))
        except KeyboardInterrupt:
            return
        conn.send(("done", index, row))


@dataclass
class _Worker:
    proc: Any
    conn: Any
    task: Optional[Dict[str, Any]] = None


@dataclass
class _Progress:
    enabled: bool
    total_logs: int
    bars: List[Any] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.enabled:
            from tqdm import tqdm

            self.bars = [tqdm(total=self.total_logs, unit="log", desc="logs", position=0, dynamic_ncols=True),
                         tqdm(unit="scan", desc="scans", position=1, dynamic_ncols=True)]

    def scans(self, n: int = 1) -> None:
        if self.bars and n:
            self.bars[1].update(n)

    def log_done(self, row: Dict[str, Any]) -> None:
        if self.bars:
            self.bars[0].update(1)
            self.bars[0].set_postfix_str(f"{row['name']}: {row['status']}", refresh=True)

    def write(self, text: str) -> None:
        if self.bars:
            from tqdm import tqdm

            tqdm.write(text)
        else:
            LOG.warning("%s", text)

    def close(self) -> None:
        for bar in reversed(self.bars):
            bar.close()


def _crash_row(spec: Dict[str, Any], what: str) -> Dict[str, Any]:
    row = _row(spec["name"], str(spec["path"]), None, None, what)
    row.update({"wall_s": None, "cpu_s": None, "threads": spec["threads"]})
    return row


def _timeout_row(spec: Dict[str, Any], log_timeout: float, elapsed: float) -> Dict[str, Any]:
    row = _crash_row(spec, f"timeout: no result after {elapsed:.0f} s (--log-timeout {log_timeout:g}); its "
                           "worker was stopped (a stalled read, e.g. a hung mount, or a log longer than the limit)")
    row.update({"reason": TIMEOUT, "wall_s": elapsed})
    return row


def _stop(proc) -> None:
    """Terminate, then kill ``proc``; a process stuck in the kernel (a dead NFS mount) is left behind as a daemon
    rather than waited for: the batch must go on."""
    proc.terminate()
    proc.join(timeout=5)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=5)


def run_local(specs: List[Dict[str, Any]], workers: int, progress: _Progress, verbose: bool = False,
              on_row: Optional[Callable[[Dict[str, Any]], None]] = None,
              log_timeout: float = 0.0) -> Dict[int, Dict[str, Any]]:
    """Run ``specs`` on ``workers`` spawned processes; a worker that dies is replaced and its log retried once.
    A log running longer than ``log_timeout`` seconds (0: no limit) has its worker stopped and fails with reason
    ``timeout`` (not retried: a stalled source stalls again); a fresh worker takes the next log."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")  # no fork of a process that may hold torch / OpenMP threads
    pending = deque(specs)
    attempts: Dict[int, int] = {}
    started: Dict[int, float] = {}  # monotonic start of each log's current attempt
    rows: Dict[int, Dict[str, Any]] = {}
    pool: List[_Worker] = []

    def start() -> _Worker:
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_local_worker, args=(child, verbose), daemon=True, name="rdmnet-batch-worker")
        proc.start()
        child.close()
        w = _Worker(proc, parent)
        pool.append(w)
        return w

    def assign(w: _Worker) -> None:
        if pending:
            w.task = pending.popleft()
            attempts[w.task["index"]] = attempts.get(w.task["index"], 0) + 1
            started[w.task["index"]] = time.monotonic()
            w.conn.send(w.task)
        else:
            w.task = None
            try:
                w.conn.send(None)
            except OSError:
                pass

    def finish(index: int, row: Dict[str, Any]) -> None:
        row["attempts"] = attempts.get(index, 1)
        rows[index] = row
        progress.log_done(row)
        if on_row is not None:
            on_row(row)

    try:
        for _ in range(min(workers, len(pending))):
            assign(start())
        while any(w.task is not None for w in pool):
            busy = [w for w in pool if w.task is not None]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=1.0)
            for w in busy:
                dead = False
                try:
                    while w.task is not None and w.conn.poll():
                        msg = w.conn.recv()
                        if msg[0] == "scan":
                            progress.scans(1)
                        elif msg[0] == "done":
                            finish(msg[1], msg[2])
                            assign(w)
                except (EOFError, OSError):
                    dead = True
                if w.task is not None and (dead or w.proc.sentinel in ready) and not w.proc.is_alive():
                    w.proc.join()
                    spec, code = w.task, w.proc.exitcode
                    pool.remove(w)
                    if attempts[spec["index"]] < 2:
                        progress.write(f"worker running {spec['name']} died (exit code {code}); retrying it once")
                        pending.appendleft(spec)
                    else:
                        finish(spec["index"], _crash_row(spec, f"worker process died twice (exit code {code})"))
                    if pending:
                        assign(start())
                elif w.task is not None and log_timeout > 0 and \
                        time.monotonic() - started[w.task["index"]] > log_timeout:
                    spec, elapsed = w.task, time.monotonic() - started[w.task["index"]]
                    _stop(w.proc)
                    w.conn.close()
                    pool.remove(w)
                    progress.write(f"{spec['name']}: no result after {elapsed:.0f} s: stopped (--log-timeout)")
                    finish(spec["index"], _timeout_row(spec, log_timeout, elapsed))
                    if pending:
                        assign(start())
    finally:
        for w in pool:
            if w.proc.is_alive() and w.task is not None:
                w.proc.terminate()
            w.proc.join(timeout=10)
            if w.proc.is_alive():
                w.proc.kill()
            w.conn.close()
    return rows


# --------------------------------------------------------------------------------------------------------- Ray


def _ray_process_log(spec: Dict[str, Any], counter=None) -> Dict[str, Any]:
    """The Ray task: :func:`process_log`, counting scans on the progress actor (fire and forget); it tells the
    actor when it starts, so the driver times a log from its start, not from its submission (tasks queue)."""
    if counter is not None:
        counter.started.remote(spec["index"])
    on_scan = (lambda: counter.add.remote(1)) if counter is not None else None
    return process_log(spec, on_scan=on_scan)


class _ScanCounter:
    def __init__(self) -> None:
        self.total = 0
        self.attempts: Dict[int, int] = {}  # log index -> attempts started (a retry starts the clock again)

    def add(self, n: int) -> None:
        self.total += n

    def get(self) -> int:
        return self.total

    def started(self, index: int) -> None:
        self.attempts[index] = self.attempts.get(index, 0) + 1

    def starts(self) -> Dict[int, int]:
        return dict(self.attempts)


def check_results_present(row: Dict[str, Any], out_root: Path) -> Dict[str, Any]:
    """``row`` as reported by a worker, failed unless the results it claims (ok / data_lost) are a complete
    results folder where this process looks (a Ray worker on another node writes to its own disk unless the
    batch folder is on storage shared by every node)."""
    folder = Path(out_root) / row["name"]
    if row.get("status") in ("ok", "data_lost") and not is_complete(folder):
        row = dict(row, status="failed", reason="results_missing",
                   error=f"the worker on {row.get('host') or 'another host'} reported {row['status']}, but "
                         f"{folder} holds no complete results (summary.json) on {socket.gethostname()}, where "
                         "this batch looks: put the batch folder on storage every Ray node shares")
    return row


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise FleetError("Ray is not installed: install the fleet extra, pip install 'rdmnet_ros[fleet]' "
                         f"(or pip install ray), or run without --ray / --ray-address ({exc})") from None
    return ray


def run_ray(specs: List[Dict[str, Any]], address: Optional[str], num_cpus: Optional[int], threads: int,
            progress: _Progress, on_row: Optional[Callable[[Dict[str, Any]], None]] = None,
            log_timeout: float = 0.0) -> Dict[int, Dict[str, Any]]:
    """One Ray task per log (``num_cpus=threads``, retried once when its worker dies). Connects to ``address``, or
    starts a local Ray with ``num_cpus`` CPUs, unless this process already has Ray initialized (then uses it).
    A task running longer than ``log_timeout`` seconds (0: no limit) from its start is cancelled (its worker
    killed, no retry) and its log fails with reason ``timeout``. Every row claiming results is checked against
    the batch folder as this process sees it (:func:`check_results_present`)."""
    ray = import_ray()
    started = False
    if not ray.is_initialized():
        env = {FAULT_ENV: os.environ[FAULT_ENV]} if FAULT_ENV in os.environ else {}
        kwargs: Dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if env:
            kwargs["runtime_env"] = {"env_vars": env}
        try:
            if address:
                ray.init(address=address, **kwargs)
            else:
                ray.init(num_cpus=num_cpus, **kwargs)
        except Exception as exc:  # noqa: BLE001 - ConnectionError, RuntimeError, ... : one clear message
            raise FleetError(f"cannot {'connect to Ray at ' + address if address else 'start a local Ray'}: "
                             f"{type(exc).__name__}: {exc}") from None
        started = True
    rows: Dict[int, Dict[str, Any]] = {}
    try:
        task = ray.remote(num_cpus=threads, max_retries=1, retry_exceptions=False)(_ray_process_log)
        counter = (ray.remote(num_cpus=0)(_ScanCounter).remote() if progress.enabled or log_timeout > 0
                   else None)
        refs = {task.remote(spec, counter): spec for spec in specs}
        seen_scans = 0
        clock: Dict[int, tuple] = {}  # log index -> (attempts started, when this process first saw the last one)
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
            if counter is not None and progress.enabled:
                total = ray.get(counter.get.remote())
                progress.scans(total - seen_scans)
                seen_scans = total
            expired = []
            if log_timeout > 0:
                now = time.monotonic()  # this process's clock: the nodes' clocks need not agree with it
                for index, count in ray.get(counter.starts.remote()).items():
                    if clock.get(index, (None,))[0] != count:
                        clock[index] = (count, now)
                expired = [ref for ref, spec in refs.items() if ref not in done and spec["index"] in clock
                           and now - clock[spec["index"]][1] > log_timeout]
            for ref in expired:
                spec = refs.pop(ref)
                ray.cancel(ref, force=True)  # kills its worker; a cancelled task is not retried
                elapsed = time.monotonic() - clock[spec["index"]][1]
                progress.write(f"{spec['name']}: no result after {elapsed:.0f} s: cancelled (--log-timeout)")
                row = _timeout_row(spec, log_timeout, elapsed)
                rows[spec["index"]] = row
                progress.log_done(row)
                if on_row is not None:
                    on_row(row)
            for ref in done:
                spec = refs.pop(ref)
                try:
                    row = ray.get(ref)
                    row["attempts"] = None  # Ray retries on its own; the count is not reported back
                    row = check_results_present(row, Path(spec["out_root"]))
                except ray.exceptions.RayError as exc:
                    row = _crash_row(spec, f"Ray task failed after one retry: {type(exc).__name__}: "
                                           f"{str(exc).splitlines()[0] if str(exc) else ''}")
                rows[spec["index"]] = row
                progress.log_done(row)
                if on_row is not None:
                    on_row(row)
    finally:
        if started:
            ray.shutdown()
    return rows


# ------------------------------------------------------------------------------------------------------- table


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown_table(table: Dict[str, Any]) -> str:
    lines = ["| log | status | scans | registered | degraded | skipped | ATE m | drift % | end error % | wall s | "
             "CPU s | error / skip reasons |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table["logs"]:
        skips = ", ".join(f"{k}: {v}" for k, v in (r.get("skipped_by_reason") or {}).items())
        notes = "; ".join(x for x in (skips, r.get("error")) if x)
        notes = notes.replace("|", "\\|").replace("\n", " ")
        if len(notes) > 160:
            notes = notes[:157] + "..."
        status = r["status"].replace("_", " ") + (" (done before)" if r.get("resumed") else "")
        lines.append(f"| {r['name']} | {status} | {_fmt(r.get('scans_in'))} | {_fmt(r.get('registered'))} | "
                     f"{_fmt(r.get('degraded'))} | {_fmt(r.get('skipped_total'))} | {_fmt(r.get('ate_m'))} | "
                     f"{_fmt(r.get('drift_percent'), 2)} | {_fmt(r.get('end_error_percent'), 2)} | "
                     f"{_fmt(r.get('wall_s'), 1)} | {_fmt(r.get('cpu_s'), 1)} | {notes} |")
    t = table["totals"]
    timeouts = f" ({t['timeout']} timed out)" if t.get("timeout") else ""
    lines += ["", f"{t['logs']} logs: {t['ok']} ok, {t['data_lost']} with data lost, {t['failed']} failed{timeouts} "
                  f"({t['resumed']} done before this run). {t['scans_in']} scans, {t['registered']} registered, "
                  f"{t['degraded']} degraded, {t['skipped']} skipped.",
              f"This run: {t['processed_logs']} logs, {t['processed_scans']} scans in {t['wall_s']:.1f} s wall "
              f"({_fmt(t['logs_per_minute'], 2)} logs/min, {_fmt(t['scans_per_second'], 2)} scans/s), "
              f"{t['cpu_s']:.1f} s CPU in the workers; {t['executor']}."]
    return "\n".join(lines) + "\n"


def build_table(rows: List[Dict[str, Any]], wall_s: float, executor: str, config: Dict[str, Any]) -> Dict[str, Any]:
    fresh = [r for r in rows if not r.get("resumed") and not r.get("interrupted")]  # processed in this run
    processed_scans = sum(int(r.get("scans_in") or 0) for r in fresh)
    totals = {
        "logs": len(rows),
        "ok": sum(r["status"] == "ok" for r in rows),
        "data_lost": sum(r["status"] == "data_lost" for r in rows),
        "failed": sum(r["status"] == "failed" for r in rows),
        "timeout": sum(r.get("reason") == TIMEOUT for r in rows),  # of the failed: stopped by --log-timeout
        "resumed": sum(bool(r.get("resumed")) for r in rows),
        "scans_in": sum(int(r.get("scans_in") or 0) for r in rows),
        "registered": sum(int(r.get("registered") or 0) for r in rows),
        "degraded": sum(int(r.get("degraded") or 0) for r in rows),
        "skipped": sum(int(r.get("skipped_total") or 0) for r in rows),
        "processed_logs": len(fresh),
        "processed_scans": processed_scans,
        "wall_s": wall_s,
        "cpu_s": sum(float(r.get("cpu_s") or 0.0) for r in fresh),
        "logs_per_minute": 60.0 * len(fresh) / wall_s if fresh and wall_s > 0 else None,
        "scans_per_second": processed_scans / wall_s if fresh and wall_s > 0 else None,
        "executor": executor,
    }
    return {"logs": rows, "totals": totals, "config": config}


def write_table(out_root: Path, table: Dict[str, Any]) -> None:
    from .replay_run import json_safe

    (out_root / SUMMARY_JSON).write_text(json.dumps(json_safe(table), indent=1, default=str, allow_nan=False))
    (out_root / SUMMARY_MD).write_text(markdown_table(table))


def previous_rows(out_root: Path) -> Dict[str, Dict[str, Any]]:
    """Rows of the last batch table in ``out_root`` by log name (for the timings of logs skipped on a rerun)."""
    try:
        data = json.loads((out_root / SUMMARY_JSON).read_text())
        return {r["name"]: r for r in data.get("logs", []) if isinstance(r, dict) and "name" in r}
    except (OSError, ValueError, AttributeError):
        return {}


__all__ = ["discover_logs", "result_names", "is_complete", "process_log", "run_local", "run_ray", "build_table",
           "write_table", "markdown_table", "log_status", "row_from_results", "previous_rows", "FleetError",
           "import_ray", "check_output_apart", "check_results_present", "is_replay_results", "RESERVED_NAMES",
           "TIMEOUT"]

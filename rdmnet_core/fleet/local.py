"""The local pool of ``rdmnet batch``: spawned worker processes, one log at a time each; a worker that dies is
replaced and its log retried once, a log past ``--log-timeout`` is stopped."""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional

from .progress import _Progress
from .worker import _crash_row, _timeout_row, process_log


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

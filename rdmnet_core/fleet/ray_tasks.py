"""``rdmnet batch --ray`` / ``--ray-address``: one Ray task per log (named ``ray_tasks`` so that ``import ray``
inside it is the Ray package)."""
from __future__ import annotations

import os
import socket
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

from .logs import FleetError, is_complete
from .progress import _Progress
from .worker import FAULT_ENV, _crash_row, _timeout_row, process_log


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

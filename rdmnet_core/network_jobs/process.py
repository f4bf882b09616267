"""The network's jobs in a process of its own (``OdometryConfig.edge_mode: process``), supervised.

Why a process of its own: on a CPU the network takes about a second per keyframe edge. On a thread of the engine's
process it competes with tracking for the interpreter lock (small_gicp's bindings and parts of numpy hold it), so
tracking, which must keep the sensor rate, waits for the network. In a child process the OS runs the two on
different cores. The child receives the network itself once (pickled model and calibration, with the GICP and fit
settings), then only point arrays per job.

When that child dies (killed for memory, a segfault in a native library), :class:`ProcessNetworkJobs` says so
instead of failing every later job: its jobs in flight end with ``BrokenProcessPool`` (counted as lost), new ones
are refused with :class:`NetworkDown` (the engine keeps tracking and counts the edge or recovery as skipped,
``network_down``), and a new child is started after a backoff (1 s, doubled after each death of a child that
finished no job, up to 30 s: a child that dies at every load or every job does not hog the CPU tracking needs).

The child's functions (``_child_init``, ``_child_edge``, ...) are module-level so that the spawned child finds them
by their qualified name in this module.
"""
from __future__ import annotations

import functools
import logging
import os
import threading
import time
from concurrent.futures import BrokenExecutor, Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple

from ..fit import FitConfig
from .jobs import NetworkJobs, RecoverySettings

# The package's logger name, as when this was one module (log filters and the node's log lines name it).
LOG = logging.getLogger(__package__)

# Skip reason of a keyframe edge or recovery the network's process could not take (stable: stats, diagnostics).
NETWORK_DOWN = "network_down"
# States of the network's worker (OdometryEngine.stats["network"]["state"], /diagnostics network.state).
STATE_STARTING, STATE_UP, STATE_DOWN, STATE_STOPPED = "starting", "up", "down", "stopped"


# ------------------------------------------------------------------------------------------------ child process
# The child's jobs object. A module global only in the child: the executor's initializer sets it once, every job
# of that child uses it (the standard way to give pool workers expensive state: here, the loaded network).
_CHILD: Optional[NetworkJobs] = None


def lower_priority(niceness: int) -> None:
    """Raise the calling thread's niceness by ``niceness`` (Linux: per thread; elsewhere the process). Only ever
    lowers the priority, which needs no privilege; a platform without it keeps the priority (logged)."""
    if niceness <= 0:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                       min(19, os.getpriority(os.PRIO_PROCESS, 0) + niceness))
    except (AttributeError, OSError) as exc:
        LOG.info("network priority unchanged: %s", exc)


def _child_init(network: Any, gicp_config: Any, fit_config: FitConfig, recovery: RecoverySettings,
                niceness: int = 0, prepared_keyframes: int = 2, edge_gicp_config: Any = None) -> None:
    global _CHILD

    import torch

    lower_priority(niceness)

    from ..registration import GicpRegistrar

    # One core stays with tracking: torch would otherwise spread the network over every core, and the tracker,
    # which must keep the sensor rate, would wait for it after all (the registrar's own inference.num_threads,
    # when set, still applies per call).
    torch.set_num_threads(max(1, (os.cpu_count() or 2) - 1))
    from ..threads import limit_blas_threads

    limit_blas_threads(1)  # its numpy (GICP refinement, fits) is small too: no spinning OpenBLAS workers

    _CHILD = NetworkJobs(network, GicpRegistrar(gicp_config), fit_config, recovery, prepared_keyframes,
                         None if edge_gicp_config is None else GicpRegistrar(edge_gicp_config))


def _child_candidates(points, ref_points, rotation=None):
    return _CHILD.candidates(points, ref_points, None, rotation)


def _child_edge(points, ref_points, keys, full_resolution_guess=None, edge_gicp_config=None):
    return _CHILD.edge(points, ref_points, keys, None, full_resolution_guess, edge_gicp_config)


_CHILD_GLOBAL: Dict[Tuple[str, ...], Any] = {}  # the child's global registration, per methods, built at first use


def _child_recover(points, refs, hypotheses, global_methods=(), global_refs=()):
    if not global_methods:
        return _CHILD.recover(points, list(refs), list(hypotheses))
    from ..odometry.recovery import GlobalRecovery, recover_then_global

    key = tuple(global_methods)
    if key not in _CHILD_GLOBAL:
        _CHILD_GLOBAL[key] = GlobalRecovery(key, _CHILD.network)
    return recover_then_global(_CHILD, _CHILD_GLOBAL[key], points, list(refs), list(hypotheses), None,
                               list(global_refs))


_CHILD_JOBS = {"candidates": _child_candidates, "edge": _child_edge, "recover": _child_recover}


def _child_ready() -> int:
    """The child's pid, once its initializer has run (so the parent knows which process holds the network)."""
    return os.getpid()


class NetworkDown(RuntimeError):
    """The network's process is dead and its restart not due yet: the job was not queued."""


@dataclass
class RestartBackoff:
    """Wait before starting a new network process after one died: ``initial_s``, doubled after each death of a child
    that had not finished a job since the last restart, at most ``max_s``; back to ``initial_s`` once a child
    finishes a job."""

    initial_s: float = 1.0
    max_s: float = 30.0

    def __post_init__(self) -> None:
        if not 0 < self.initial_s <= self.max_s:
            raise ValueError(f"restart backoff needs 0 < initial_s <= max_s, got {self.initial_s}, {self.max_s}")


class ProcessNetworkJobs:
    """The same jobs in one child process (spawned: no fork of a process holding torch / DDS threads). The network
    is sent once per child; ``submit`` returns futures. Jobs run one at a time, in submission order.

    Supervised: a dead child (see the module docstring) is replaced after the backoff; meanwhile ``submit`` raises
    :class:`NetworkDown`. One thread (the engine's) calls ``submit`` / ``poll`` / ``shutdown``; the pool's own
    thread only reports through the futures' callbacks, which set flags under ``_lock`` (never held while calling
    the pool, whose internals the callbacks may run inside)."""

    def __init__(self, network: Any, gicp_config: Any, fit_config: FitConfig, recovery: RecoverySettings,
                 niceness: int = 0, backoff: Optional[RestartBackoff] = None, prepared_keyframes: int = 2,
                 edge_gicp_config: Any = None) -> None:
        # (a restarted child starts with an empty prepared-keyframe cache: its first edge prepares both clouds)
        self._initargs = (network, gicp_config, fit_config, recovery, niceness, prepared_keyframes, edge_gicp_config)
        self.backoff = backoff if backoff is not None else RestartBackoff()
        self._lock = threading.Lock()
        self.restarts = 0  # children started after one died
        self.deaths = 0  # children found dead
        self.jobs_lost = 0  # jobs that ended with the child's death (BrokenProcessPool)
        self._delay = self.backoff.initial_s  # the wait after the next death
        self._down_since: Optional[float] = None  # monotonic time the current child was found dead
        self._restart_at = 0.0
        self._closed = False
        # The thread starting a new child: spawning blocks until the child has started its interpreter and
        # received the pickled network (measured 4.6 s on the 2-core CPU), which tracking must not wait for.
        self._restarter: Optional[threading.Thread] = None
        self._timer: Optional[threading.Timer] = None  # poll() at the end of a backoff
        # Start the child now (model transfer, imports: seconds), not at the first keyframe edge.
        self._pool, self._ready = self._start()
        self._ready.add_done_callback(functools.partial(self._watch, self._pool, False))

    def _start(self) -> Tuple[ProcessPoolExecutor, Future]:
        import multiprocessing

        pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_child_init, initargs=self._initargs)
        try:
            ready = pool.submit(_child_ready)
        except Exception as exc:  # noqa: BLE001 - no child could be started (out of memory, pid limit): a death
            ready = Future()
            ready.set_exception(exc)
        return pool, ready

    def _watch(self, pool: ProcessPoolExecutor, job: bool, fut: Future) -> None:
        """Done-callback of every future of ``pool`` (``job``: not the start-up probe); on the pool's thread."""
        if fut.cancelled():
            return
        exc = fut.exception()
        with self._lock:
            # A job's own exception is that job's failure (the engine logs it); the probe's, or a broken pool,
            # means no usable child.
            if isinstance(exc, BrokenExecutor) or (exc is not None and not job):
                self.jobs_lost += int(job)
                if pool is self._pool:
                    self._mark_down(exc)
            elif job and pool is self._pool:
                self._delay = self.backoff.initial_s  # this child did real work: the next death waits the least

    def _mark_down(self, exc: BaseException) -> None:
        if self._down_since is not None or self._closed:
            return
        now = time.monotonic()
        self.deaths += 1
        self._down_since, self._restart_at = now, now + self._delay
        LOG.error("network process died (%s): network edges and recoveries skipped until it is restarted in "
                  "%.1f s", exc, self._delay)
        # The restart is due when the backoff is over, whether or not a scan comes to poll() then (a stream that
        # pauses must not leave the network down for good).
        self._timer = threading.Timer(self._delay + 0.01, self.poll)
        self._timer.daemon = True
        self._timer.start()
        self._delay = min(2.0 * self._delay, self.backoff.max_s)

    def poll(self) -> str:
        """Start a new child (on a thread of its own) if the current one is dead and its backoff is over; returns
        :attr:`state`."""
        with self._lock:
            due = (self._down_since is not None and not self._closed and self._restarter is None
                   and time.monotonic() >= self._restart_at)
            old = self._pool
            if due:
                self._restarter = threading.Thread(target=self._restart, name="rdmnet-network-restart", daemon=True)
        if due:
            old.shutdown(wait=False, cancel_futures=True)  # its process is gone; its futures have all failed
            self._restarter.start()
        return self.state

    def _restart(self) -> None:
        pool, ready = self._start()
        with self._lock:
            closed = self._closed
            if not closed:
                self._pool, self._ready, self._down_since = pool, ready, None
                self.restarts += 1
            self._restarter = None
        if closed:  # shutdown() came meanwhile
            pool.shutdown(wait=False, cancel_futures=True)
            return
        LOG.warning("network process restarted (restart %d)", self.restarts)
        # After the swap, so that a child dying while it loads counts as the current one's death.
        ready.add_done_callback(functools.partial(self._watch, pool, False))

    @property
    def state(self) -> str:
        """``starting`` (a child is being started or loads the network), ``up``, ``down`` (dead, restart pending) or
        ``stopped``."""
        with self._lock:
            if self._closed:
                return STATE_STOPPED
            if self._restarter is not None:
                return STATE_STARTING
            if self._down_since is not None:
                return STATE_DOWN
            ready = self._ready
        if not ready.done():
            return STATE_STARTING
        return STATE_UP if ready.exception() is None else STATE_DOWN  # (its callback marks it down next)

    def stats(self) -> Dict[str, Any]:
        """state, restarts, deaths, jobs_lost, pid (0 until the child is up), restart_in_s (while down)."""
        state = self.state
        with self._lock:
            ready, restart_in = self._ready, max(0.0, self._restart_at - time.monotonic())
            out = {"state": state, "restarts": self.restarts, "deaths": self.deaths, "jobs_lost": self.jobs_lost}
        out["pid"] = ready.result() if state == STATE_UP else 0
        out["restart_in_s"] = round(restart_in, 3) if state == STATE_DOWN else 0.0
        return out

    def submit(self, job: str, *args) -> Future:
        """Queue job ``candidates`` (points, ref_points[, rotation]), ``edge`` (points, ref_points, keys[,
        full_resolution_guess]) or
        ``recover`` (points, refs, hypotheses): the :class:`NetworkJobs` method of that name, without the reference
        fits (the child builds them).
        Raises :class:`NetworkDown` while the child is dead and its replacement not spawned yet."""
        self.poll()
        with self._lock:
            pool, down, restart_in = self._pool, self._down_since is not None, self._restart_at - time.monotonic()
            restarting = self._restarter is not None
        if not down:
            try:
                fut = pool.submit(_CHILD_JOBS[job], *args)
            except BrokenExecutor as exc:  # it died while idle: no future of it was pending to say so
                with self._lock:
                    if pool is self._pool:
                        self._mark_down(exc)
                    restart_in = self._restart_at - time.monotonic()
            else:
                fut.add_done_callback(functools.partial(self._watch, pool, True))
                return fut
        if restarting:
            raise NetworkDown("network process down, its replacement is being started")
        raise NetworkDown(f"network process down, restart in {max(0.0, restart_in):.1f} s")

    def shutdown(self) -> None:
        """Stop the child after its current job (queued ones are cancelled); a restart under way is waited for."""
        with self._lock:
            self._closed = True
            restarter = self._restarter
            if self._timer is not None:
                self._timer.cancel()
        if restarter is not None:
            restarter.join(timeout=60.0)  # it shuts its new pool down itself, seeing _closed
        with self._lock:
            pool = self._pool
        pool.shutdown(wait=True, cancel_futures=True)

"""Where the network's jobs (keyframe edges, recoveries: :mod:`rdmnet_core.network_jobs`) run, per ``edge_mode``:

* ``sync``: inside ``process()`` (replay: deterministic, nothing dropped);
* ``async``: on one worker thread of lowered priority, folded in when they finish;
* ``process``: in a supervised child process holding its own copy of the network (the live node), restarted after
  a backoff when it dies (:class:`~rdmnet_core.network_jobs.ProcessNetworkJobs`); meanwhile jobs are skipped and
  counted as ``network_down``.

The queue is bounded (``max_pending_jobs``) and ordered: results are folded in in submission order.
"""
from __future__ import annotations

import logging
from concurrent.futures import BrokenExecutor, ThreadPoolExecutor, wait
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np

from ..fit import FitConfig
from ..network_jobs import NETWORK_DOWN, EdgeCandidates, NetworkDown, NetworkJobs, ProcessNetworkJobs, \
    RecoverySettings, lower_priority
from ..types import Scan
from . import arbitration, recovery
from .config import OdometryConfig
from .keyframes import Keyframe
from .stats import EngineStats

LOG = logging.getLogger(__package__)  # the engine's one logger, named as before the split

EDGE, RECOVERY = "edge", "recovery"  # the kinds of job


def network_and_tracker(registrar: Any, tracker: Any = None) -> Tuple[Any, Any, Any]:
    """(network or None, tracker, the GicpConfig refining the network's answers) of the engine's ``registrar``: a
    classical registrar (no ``is_learned``) is itself the tracker and there is no network; a learned one (or a
    RefinedRegistrar around it, which brings its refiner's GICP) is the network, tracked by ``tracker``
    (default: ``make_tracker()``)."""
    from ..registration import RefineConfig, RefinedRegistrar, make_tracker

    if not getattr(registrar, "is_learned", False):
        return None, registrar, None
    base = registrar.base if isinstance(registrar, RefinedRegistrar) else registrar
    # The engine orders every network pair itself (older keyframe onto the newer scan): one pass each.
    network = base.ordered() if hasattr(base, "ordered") else base
    gicp = registrar.refiner.config.gicp if isinstance(registrar, RefinedRegistrar) else RefineConfig().gicp
    return network, tracker if tracker is not None else make_tracker(), gicp


class JobRunner:
    """The engine's network jobs: ``run_or_submit`` one, ``finished()`` the results due, ``drain``, ``close``.
    ``network``: the RDMNet registrar; ``refine_gicp_config``: the GICP refining its answers. Counts into the
    ``stats`` given to :meth:`reset` (a new set after every engine reset)."""

    def __init__(self, c: OdometryConfig, network: Any, refine_gicp_config: Any, fit_config: FitConfig,
                 prepared_keyframes: int = 2, edge_gicp_config: Any = None) -> None:
        from ..registration import GicpRegistrar

        self.config = c
        self._network, self._refine_gicp_config, self._fit_config = network, refine_gicp_config, fit_config
        self._recovery = RecoverySettings(c.recovery_max_correction_m, c.recovery_max_correction_deg, c.min_fit)
        # The jobs in this process, with a GICP of their own: they may run on the worker thread. Edge jobs keep
        # ``prepared_keyframes`` prepared keyframe clouds (0: off) where the network runs (process: in the child).
        # ``edge_gicp_config``: the engine's keyframe GICP, for the full-resolution edges left to the edge jobs
        # (edge_job(..., full_resolution=True); None: none can be).
        self._prepared_keyframes = prepared_keyframes
        self._edge_gicp_config = edge_gicp_config
        self.local = NetworkJobs(network, GicpRegistrar(refine_gicp_config), fit_config, self._recovery,
                                 prepared_keyframes,
                                 None if edge_gicp_config is None else GicpRegistrar(edge_gicp_config))
        self.queued = False  # whether the last run_or_submit queued its job (False: run now, or skipped)
        # Recovery's last resort, in this process (sync / async; the child process builds its own).
        self.global_recovery = recovery.GlobalRecovery(c.recovery_global_methods, network)
        self._executor: Optional[ThreadPoolExecutor] = None  # async: started at the first job
        self.remote: Optional[ProcessNetworkJobs] = None  # process: started at the first job, or by start()
        self._generation = 0
        self._stats = EngineStats()
        self.reset(self._stats)

    def reset(self, stats: EngineStats) -> None:
        """Abandon the queued jobs (their results are dropped); count into ``stats`` from now on. The worker
        thread / process itself stays."""
        self._generation += 1
        self._stats = stats
        self._pending: List[Tuple[int, str, Any, Callable]] = []  # (generation, kind, future, finish)
        self.recovery_pending = False
        self._draining = False  # the backlog was full: edges wait until it is empty (run_or_submit)

    def set_edge_gicp_config(self, config: Any) -> None:
        """The keyframe GICP settings of the full-resolution edges from now on (the engine scales them to a new
        stream's scene); they go with each edge job, so the network's process follows too."""
        if self._edge_gicp_config is not None:
            self._edge_gicp_config = config

    @property
    def full_resolution_edges(self) -> bool:
        """Whether edge jobs can register an edge again at full resolution (edge_job(..., full_resolution=True))."""
        return self._edge_gicp_config is not None

    @property
    def pending(self) -> int:
        return len(self._pending)

    def run_or_submit(self, kind: str, local: tuple, remote: tuple, finish: Callable[[Any], Any]) -> Any:
        """One network job: ``local`` = (callable, *args) in this process, ``remote`` = (job name, *args) for the
        child process; ``finish`` turns the job's output into the engine's result. sync: run now and return the
        result; async / process: queue it (None), applied when :meth:`finished` yields it."""
        c = self.config
        mode = c.edge_mode
        self.queued = False
        if mode == "sync":
            return finish(local[0](*local[1:]))
        e = self._stats.edges
        if not self._pending:
            self._draining = False
        # Once the backlog is full, further edges are skipped until it has drained, not just until one slot frees:
        # the edges the network then does are consecutive, so each one's older keyframe is the newer one of the edge
        # before, prepared (and encoded) already (network_jobs.PreparedKeyframes). Refilling one slot at a time
        # accepts every third or fourth edge of a highway drive, none of them consecutive: every edge then prepares
        # both keyframes (measured: 2 of 20 edges reused a prepared keyframe).
        if len(self._pending) >= c.max_pending_jobs or (kind == EDGE and self._draining):
            if kind == EDGE:
                e.skipped_backlog += 1
                self._draining = True
                LOG.warning("keyframe worker backlog full (%d jobs): edge kept from tracking", len(self._pending))
            return None
        if mode == "process":
            self.start()
            try:
                fut = self.remote.submit(*remote)
            except NetworkDown as exc:  # tracking goes on without the network until its process is back
                self.skipped(kind, str(exc))
                return None
        else:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rdmnet-keyframes",
                                                    initializer=lower_priority, initargs=(c.network_niceness,))
            fut = self._executor.submit(*local)
        self._pending.append((self._generation, kind, fut, finish))
        self.queued = True
        e.max_backlog = max(e.max_backlog, len(self._pending))
        if kind == RECOVERY:
            self.recovery_pending = True
        return None

    def edge_job(self, previous: Keyframe, keyframe: Keyframe, tracking: Any,
                 full_resolution: bool = False) -> Optional[arbitration.EdgeResult]:
        """The network's candidates for the edge previous -> keyframe, arbitrated against ``tracking``'s: run now
        (sync: the result) or queued (None). The keyframes go with their ids (and this reset's generation, which
        restarts them), so that the network's side reuses ``previous``'s prepared cloud from the last edge.
        ``full_resolution``: the job also registers the edge again at full resolution from ``tracking`` (live modes:
        not on the tracking thread), and that answer, unless it fits worse, is what the network's is arbitrated
        against and moves the keyframe when the result is applied (:func:`.arbitration.apply_edge`)."""
        keys = ((self._generation, keyframe.kf_id), (self._generation, previous.kf_id))
        stats = self._stats  # finish() runs only for jobs of this generation, so these are still the counters
        guess = np.asarray(tracking.transform, dtype=np.float64) if full_resolution else None

        def finish(out: EdgeCandidates) -> arbitration.EdgeResult:
            stats.edges.prepared_reused += int(out.prepared_reused)
            base = tracking
            if full_resolution:
                base = arbitration.judge_full_resolution(tracking, out.full_resolution, stats.edges)
            edge = arbitration.arbitrate(self.config, previous, keyframe, base, out.candidates)
            edge.full_resolution = base is not tracking
            return edge

        gicp = self._edge_gicp_config if full_resolution else None
        return self.run_or_submit(
            EDGE, (self.local.edge, keyframe.points, previous.points, keys, previous.fit, guess, gicp),
            ("edge", keyframe.points, previous.points, keys, guess, gicp), finish)

    def recovery_job(self, scan: Scan, points: np.ndarray, keyframes: Tuple[Keyframe, ...], reason: str,
                     T_pred: Optional[np.ndarray] = None,
                     use_global: bool = False) -> Optional[recovery.RecoveryResult]:
        """Re-localise the scan without the prior (recovery.hypotheses: the network against the newest reference,
        then the older ones); an answer counts when GICP from it agrees and the fit is plausible. When none is and
        ``use_global``, global registration against the newest references (recovery.global_references). Run now
        (sync: the result) or queued (None)."""
        tried = recovery.hypotheses(keyframes, T_pred, self.config.recovery_yaw_hypotheses_deg)
        refs = [kf.points for kf in keyframes]
        glob = recovery.global_references(keyframes) if use_global else ()
        methods = self.config.recovery_global_methods if use_global else ()
        return self.run_or_submit(
            RECOVERY, (recovery.recover_then_global, self.local, self.global_recovery if use_global else None,
                       points, refs, tried, [kf.fit for kf in keyframes], glob),
            ("recover", points, refs, tried, methods, glob),
            lambda found: recovery.outcome(found, tried, keyframes, scan, points, reason))

    def skipped(self, kind: str, why: str) -> None:
        """A keyframe edge (kept from tracking) or a recovery the network's process could not do: counted as
        ``edges`` / ``recoveries`` ``skipped_network_down``."""
        group = self._stats.edges if kind == EDGE else self._stats.recoveries
        group.skipped_network_down += 1
        LOG.warning("%s skipped (%s): %s", "keyframe edge" if kind == EDGE else "network recovery", NETWORK_DOWN, why)

    def finished(self) -> Iterator[Tuple[str, Any]]:
        """async / process: (kind, finished result) of the jobs done since the last call, in submission order (and
        a restart of the network's process once its backoff is over, if it died)."""
        if self.remote is not None:
            self.remote.poll()
        while self._pending and self._pending[0][2].done():
            generation, kind, fut, finish = self._pending.pop(0)
            if kind == RECOVERY:
                self.recovery_pending = False
            if generation != self._generation:
                continue  # from before a reset
            if fut.cancelled() or isinstance(fut.exception(), BrokenExecutor):
                # Its process died under it (or the engine is closing): dropped and counted, never raised here.
                self.skipped(kind, "the job was lost with the network's process")
                continue
            try:
                result = finish(fut.result())
            except Exception:  # noqa: BLE001
                LOG.exception("keyframe worker job failed")
                continue
            yield kind, result

    def wait(self, timeout: Optional[float] = None) -> None:
        """Wait for every queued job to finish (at most ``timeout`` s)."""
        wait([p[2] for p in self._pending], timeout=timeout)

    def start(self) -> None:
        """Start the network's child process now (edge_mode process; loading it takes seconds)."""
        if self.config.edge_mode == "process" and self.remote is None:
            self.remote = ProcessNetworkJobs(self._network, self._refine_gicp_config, self._fit_config,
                                             self._recovery, niceness=self.config.network_niceness,
                                             prepared_keyframes=self._prepared_keyframes,
                                             edge_gicp_config=self._edge_gicp_config)

    def close(self) -> None:
        """Stop the worker (pending jobs finish, their results are dropped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        if self.remote is not None:
            self.remote.shutdown()
            self.remote = None

    def network_stats(self) -> Dict[str, Any]:
        """Where the network runs; in edge_mode process its child's state (starting / up / down / stopped),
        restarts, deaths, jobs lost, pid (rdmnet_core.network_jobs). In sync / async it runs in this process and is
        up whenever there is one."""
        if self.config.edge_mode != "process":
            return {"mode": self.config.edge_mode, "state": "up"}
        if self.remote is None:
            return {"mode": "process", "state": "stopped", "restarts": 0, "deaths": 0, "jobs_lost": 0}
        return {"mode": "process", **self.remote.stats()}

"""The live modes' backlog of network edges (issue #32): once it is full, edges are skipped until it has drained, so
that the edges the network does are consecutive and each reuses the keyframe its predecessor prepared.

The scheduler is exercised on its own, on the real worker thread of ``edge_mode: async``, with jobs whose end the
test decides (an Event each): what is under test is which edges are accepted, not what a job computes. The effect on
the live node (highway bag, this 2-core CPU, two runs each, side by side): 17 and 19 edges done against 14 and 13,
a prepared keyframe reused by 12 and 14 of them against 2 and 2, the median lag of an applied edge 4.2 and 3.9 s
against 7.9 and 7.3 s (docs/benchmarks.md, "Live node at sensor rate")."""
import threading
import time

from rdmnet_core.fit import FitConfig
from rdmnet_core.odometry import OdometryConfig
from rdmnet_core.odometry.jobs import EDGE, RECOVERY, JobRunner
from rdmnet_core.odometry.stats import EngineStats


def _runner(max_pending):
    runner = JobRunner(OdometryConfig(edge_mode="async", max_pending_jobs=max_pending), None, None, FitConfig())
    stats = EngineStats()
    runner.reset(stats)
    return runner, stats


def test_a_full_backlog_takes_no_edge_until_it_has_drained():
    runner, stats = _runner(2)
    gates = {name: threading.Event() for name in "ABCDEF"}
    folded = []

    def submit(name, kind=EDGE):
        return runner.run_or_submit(kind, (lambda: gates[name].wait(10.0) and name,), ("edge",), folded.append)

    def release(name):
        gates[name].set()
        deadline = time.monotonic() + 10.0
        while name not in folded and time.monotonic() < deadline:  # folded in submission order, when done
            list(runner.finished())
            time.sleep(0.01)

    try:
        submit("A")
        submit("B")  # the backlog is full (2)
        submit("C")  # skipped
        assert runner.pending == 2 and stats.edges.skipped_backlog == 1
        gates["A"].set()
        while runner.pending == 2:  # A finishes; B waits on its gate
            list(runner.finished())
            time.sleep(0.01)
        submit("D")  # a slot is free, but the backlog has not drained: skipped (the old rule took it)
        assert runner.pending == 1 and stats.edges.skipped_backlog == 2
        release("B")
        assert runner.pending == 0
        submit("E")  # drained: edges are taken again, consecutively
        submit("F")
        assert runner.pending == 2 and stats.edges.skipped_backlog == 2
        release("E")
        release("F")
        assert folded == ["A", "B", "E", "F"]
        assert stats.edges.max_backlog == 2
    finally:
        for g in gates.values():
            g.set()
        runner.close()


def test_a_recovery_is_taken_while_the_edges_drain():
    # a lost scan's recovery is not an edge: it waits only for a free slot, never for the drain
    runner, stats = _runner(2)
    gates = {name: threading.Event() for name in "ABR"}
    try:
        for name in "AB":
            runner.run_or_submit(EDGE, (gates[name].wait, 10.0), ("edge",), lambda out: out)
        runner.run_or_submit(EDGE, (gates["A"].wait, 10.0), ("edge",), lambda out: out)  # skipped: draining
        gates["A"].set()
        while runner.pending == 2:
            list(runner.finished())
            time.sleep(0.01)
        runner.run_or_submit(RECOVERY, (gates["R"].wait, 10.0), ("recover",), lambda out: out)
        assert runner.pending == 2 and runner.recovery_pending and stats.edges.skipped_backlog == 1
    finally:
        for g in gates.values():
            g.set()
        runner.close()

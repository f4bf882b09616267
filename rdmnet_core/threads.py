"""Threads of numpy's and scipy's BLAS (OpenBLAS) in a process that runs the odometry engine.

The engine's per-scan math is small: (N, 12) x (12, 3) products in deskewing, 3x3 and 4x4 algebra, fits over a
few thousand points. OpenBLAS splits such products over every core and its idle worker threads then spin for a
while, waiting for the next one. Measured on the 2-core CPU (``tools/bench_cpu_budget.py``, node configuration,
nothing else running): tracking cost 144 ms of CPU per scan with OpenBLAS's default 2 threads and 71 ms with 1,
at the same wall time. In the live node that spinning core is the one the network process and the player need.

Only OpenBLAS is limited: torch (the network) keeps its own thread settings (``torch.set_num_threads``), and
small_gicp its ``num_threads`` options. The limit holds for the whole process from the call on.

:func:`on_one_cpu` is for libraries that offer no thread setting at all (KISS-Matcher's bundled TBB and OpenMP).
"""
from __future__ import annotations

import contextlib
import logging
import os
from typing import Iterator

LOG = logging.getLogger(__name__)


def limit_blas_threads(threads: int) -> int:
    """Run numpy's / scipy's OpenBLAS on at most ``threads`` threads (0: leave the library default). Returns the
    number of BLAS libraries limited (0 when none is loaded or threadpoolctl cannot find one)."""
    if threads < 0:
        raise ValueError(f"BLAS threads must be >= 0, got {threads}")
    if threads == 0:
        return 0
    import numpy  # noqa: F401 - load the libraries to be limited first
    import scipy.linalg  # noqa: F401
    from threadpoolctl import ThreadpoolController

    pools = ThreadpoolController().select(internal_api="openblas")
    pools.limit(limits=threads)
    LOG.debug("OpenBLAS limited to %d thread(s) (%d libraries)", threads, len(pools.lib_controllers))
    return len(pools.lib_controllers)


@contextlib.contextmanager
def on_one_cpu() -> Iterator[bool]:
    """Run the body with the calling thread's CPU affinity narrowed to one CPU of its mask, then restore the mask;
    yields whether it could (Linux: yes; elsewhere the body runs as it is).

    Why: TBB and OpenMP size a thread's pool from that thread's affinity mask when they are first used (TBB once
    per process), and a library whose parallel reductions run on several workers gives answers that depend on how
    the scheduler split the work. KISS-Matcher is one (no thread option): on one real KITTI turn pair under load, 2
    of 50 answers differed (other inliers, 28 cm), and 0 of 50 within this context. Use it around the library's
    import and every call, so that its pools are made while the mask holds one CPU."""
    if not hasattr(os, "sched_setaffinity"):
        yield False
        return
    saved = os.sched_getaffinity(0)  # pid 0: the calling thread (Linux)
    if len(saved) <= 1:
        yield True
        return
    try:
        os.sched_setaffinity(0, {min(saved)})
    except OSError as exc:  # a sandbox that forbids it: the body runs as it is
        LOG.debug("on_one_cpu: cannot narrow the CPU affinity (%s)", exc)
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setaffinity(0, saved)


__all__ = ["limit_blas_threads", "on_one_cpu"]

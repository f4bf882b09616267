"""Threads of numpy's and scipy's BLAS (OpenBLAS) in a process that runs the odometry engine.

The engine's per-scan math is small: (N, 12) x (12, 3) products in deskewing, 3x3 and 4x4 algebra, fits over a
few thousand points. OpenBLAS splits such products over every core and its idle worker threads then spin for a
while, waiting for the next one. Measured on the 2-core CPU (``tools/bench_cpu_budget.py``, node configuration,
nothing else running): tracking cost 144 ms of CPU per scan with OpenBLAS's default 2 threads and 71 ms with 1,
at the same wall time. In the live node that spinning core is the one the network process and the player need.

Only OpenBLAS is limited: torch (the network) keeps its own thread settings (``torch.set_num_threads``), and
small_gicp its ``num_threads`` options. The limit holds for the whole process from the call on.
"""
from __future__ import annotations

import logging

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


__all__ = ["limit_blas_threads"]

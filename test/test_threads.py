"""numpy's OpenBLAS limited in the engine's processes (rdmnet_core.threads), torch left alone."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rdmnet_core.threads import limit_blas_threads


def test_limit_blas_threads_limits_openblas_and_not_torch():
    # A fresh interpreter: the limit holds for the whole process, so it must not leak into the test session.
    code = ("import json, torch, threadpoolctl; torch.set_num_threads(2); "
            "from rdmnet_core.threads import limit_blas_threads; n = limit_blas_threads(1); "
            "print(json.dumps([n, [d['num_threads'] for d in threadpoolctl.threadpool_info() "
            "if d['internal_api'] == 'openblas'], torch.get_num_threads()]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    limited, openblas, torch_threads = json.loads(out.stdout.strip().splitlines()[-1])
    assert limited >= 1 and openblas and set(openblas) == {1}  # numpy's (and scipy's) OpenBLAS, every one
    assert torch_threads == 2  # the network's threads are torch's own setting


def test_zero_keeps_the_library_default_and_negative_is_refused():
    assert limit_blas_threads(0) == 0
    with pytest.raises(ValueError, match="BLAS threads"):
        limit_blas_threads(-1)

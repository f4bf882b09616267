"""`rdmnet benchmark`: its JSON carries provenance, and its peak memory is the worker's own (VmHWM), not the
parent's (ru_maxrss survives fork + exec, which made the old figure at least the parent's size)."""
import json

import numpy as np

from rdmnet_core.cli import main as cli_main
from rdmnet_core.resources import peak_rss_mb


def test_benchmark_memory_is_the_workers_own_and_json_has_provenance(kitti09, golden_dir, tmp_path):
    ballast = np.ones(1200 * 2**20 // 8)  # 1.2 GB resident in this (parent) process
    ballast[::512] += 1.0
    out = tmp_path / "bench.json"
    ckpt = str(golden_dir / "rdmnet_reduced_seed0.pth.tar")
    assert cli_main(["benchmark", "--checkpoint", ckpt, "--runs", "1", "--threads", "1", "--device", "cpu",
                     "--json", str(out)]) == 0
    assert peak_rss_mb() > 1200
    data = json.loads(out.read_text())
    prov = data["provenance"]
    assert prov["command"].startswith("rdmnet benchmark --checkpoint")
    assert prov["machine"]["cores"] >= 1 and prov["machine"]["torch_threads"] == 1
    (info,) = data["latency"].values()
    assert info["device"] == "cpu" and info["timings_median_s"]["total"] > 0
    assert info["baseline_rss_mb"] <= info["peak_rss_mb"] < 1100  # torch + model + one real pair, not the parent
    del ballast

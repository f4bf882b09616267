"""Benchmark of one registration configuration: per-stage latency, CPU time, peak and per-stage memory.

Library side of ``rdmnet benchmark`` and of ``rdmnet compare --scaling``: :func:`registration_worker` measures in
the process it runs in, so callers start it in a fresh subprocess (``python -m rdmnet_core.benchmarking SPEC``
through :func:`rdmnet_core.resources.run_worker`): the peak memory (``VmHWM``) is then that configuration's own.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

from .resources import peak_rss_mb


def _load_scan(path: str):
    import numpy as np

    p = Path(path)
    if p.suffix == ".bin":
        return np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]
    if p.suffix == ".npy":
        return np.load(p)[:, :3].astype(np.float32)
    raise ValueError(f"unsupported scan format {p.suffix!r} ({p}); use .bin or .npy")


def _scale_for_nodes(ref, src, target: int, cfg) -> float:
    """Scene scale s whose 5-stage grid pyramid has ~target stage-5 nodes per scan (mean of both), by bisection."""
    import numpy as np
    import torch

    from .ops import grid_subsample

    bb = cfg.model.backbone

    def nodes(s: float) -> float:
        pts = torch.from_numpy(np.concatenate([ref, src]) * np.float32(s))
        lens = torch.tensor([len(ref), len(src)])
        for i in range(1, bb.num_stages):
            pts, lens = grid_subsample(pts, lens, bb.voxel_size(i))
        return float(lens.double().mean())

    lo, hi = 1e-3, 1.0
    while nodes(hi) < target and hi < 1e3:
        lo, hi = hi, hi * 2.0
    for _ in range(30):
        mid = (lo * hi) ** 0.5
        if nodes(mid) < target:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.002:
            break
    return hi


def _libc():
    try:
        import ctypes

        lib = ctypes.CDLL("libc.so.6")
        lib.malloc_trim  # noqa: B018 - glibc only
        return lib
    except (OSError, AttributeError):
        return None


_LIBC = _libc() if sys.platform.startswith("linux") else None


def _rss_sampling_timer(device):
    """A StageTimer that also records, per stage, the peak resident memory above the level at the stage's start
    (a background thread reads /proc/self/statm every ~2 ms; torch ops release the GIL, so it sees them)."""
    import contextlib
    import threading
    import time

    from .model.rdmnet import StageTimer

    page = os.sysconf("SC_PAGE_SIZE")

    class RssTimer(StageTimer):
        def __init__(self) -> None:
            super().__init__(device)
            self.peak_mb: Dict[str, float] = {}
            self._stage: Optional[str] = None
            self._start = 0
            self._peak = 0
            self._stop = threading.Event()
            self._fh = open("/proc/self/statm", "rb")
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()

        def rss(self) -> int:
            # pread: the sampler thread and the stage hooks read concurrently; a shared seek + read could
            # interleave and return an empty buffer.
            return int(os.pread(self._fh.fileno(), 256, 0).split()[1]) * page

        def _sample(self) -> None:
            while not self._stop.is_set():
                if self._stage is not None:
                    self._peak = max(self._peak, self.rss())
                time.sleep(0.002)

        @contextlib.contextmanager
        def __call__(self, name: str):
            # Hand freed heap pages back first, otherwise a stage re-using memory an earlier stage freed shows +0.
            if _LIBC is not None:
                _LIBC.malloc_trim(0)
            self._start = self._peak = self.rss()
            self._stage = name
            try:
                with super().__call__(name):
                    yield
            finally:
                self._peak = max(self._peak, self.rss())
                self._stage = None
                self.peak_mb[name] = max(self.peak_mb.get(name, 0.0), (self._peak - self._start) / 2**20)

        def close(self) -> None:
            self._stop.set()
            self._thread.join()
            self._fh.close()

    return RssTimer()


def registration_worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    """One benchmark configuration (``spec``: checkpoint or config, scans, runs, device, threads, estimator,
    target_nodes, profile), measured in this process: per-stage latency (wall, and the CPU time of each timed
    registration), peak memory, per-stage memory. Run it in a fresh subprocess (:func:`run_worker`)."""
    import dataclasses
    import time

    import numpy as np
    import torch

    from .registration import Registrar

    if spec["threads"] > 0:
        torch.set_num_threads(spec["threads"])  # this process only exists for the measurement
    if spec.get("checkpoint"):
        reg = Registrar.from_checkpoint(spec["checkpoint"], device=spec["device"])
    else:
        reg = Registrar.from_config(spec["config"], device=spec["device"], seed=0)
    if spec.get("estimator"):
        reg = reg.with_estimator(spec["estimator"])
    # One network pass, as the engine runs it: a symmetric registrar (inference.symmetric) costs twice this.
    reg = reg.ordered()
    src_raw, ref_raw = _load_scan(spec["scans"][0]), _load_scan(spec["scans"][1])
    voxelize = True
    src, ref = src_raw, ref_raw
    info: Dict[str, Any] = {"raw_points": [len(ref_raw), len(src_raw)]}
    if spec.get("target_nodes"):
        from .ops import grid_subsample

        cfg = reg.config
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            cfg.model, vote=dataclasses.replace(cfg.model.vote, nms_radius=1e-3)))
        reg.model.cfg = cfg.model  # NMS radius is read at forward time
        reg.config = cfg
        pts, lens = grid_subsample(torch.from_numpy(np.concatenate([ref_raw, src_raw])),
                                   torch.tensor([len(ref_raw), len(src_raw)]), cfg.input_voxel_size)
        n_ref = int(lens[0])
        ref, src = pts[:n_ref].numpy(), pts[n_ref:].numpy()
        scale = _scale_for_nodes(ref, src, spec["target_nodes"], cfg)
        ref, src = ref * np.float32(scale), src * np.float32(scale)
        voxelize = False
        info["scale"] = scale
    device = reg.device
    baseline = peak_rss_mb()
    result, outputs = reg.register_with_outputs(src, ref, voxelize=voxelize)  # warm-up
    info["stage_points"] = [[int(x) for x in outputs[f"lengths_s{i}"].tolist()] for i in range(1, 6)]
    info["superpoints"] = [int(outputs["superpoints_ref"].shape[0]), int(outputs["superpoints_src"].shape[0])]
    info["nodes"] = [int(outputs["n2p_ref_logits"].shape[0]), int(outputs["n2p_src_logits"].shape[0])]
    info["fine_correspondences"] = int(result.num_correspondences)
    info["success"], info["message"] = bool(result.success), result.message
    del outputs
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    runs: List[Dict[str, float]] = []
    cpu: List[float] = []  # CPU time of the process per registration (all threads): robust to a shared machine
    for _ in range(spec["runs"]):
        c0 = time.process_time()
        runs.append(reg.register(src, ref, voxelize=voxelize).timings)
        cpu.append(time.process_time() - c0)
    info["timings_median_s"] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    info["timings_runs_s"] = runs
    info["cpu_s_runs"] = cpu
    info["cpu_s"] = statistics.median(cpu) if cpu else float("nan")
    info["peak_rss_mb"] = peak_rss_mb()
    info["baseline_rss_mb"] = baseline
    # One more registration with a memory sampler: the transient memory of every stage (after the peak figure, so
    # the sampler thread cannot disturb the timings).
    sampler = _rss_sampling_timer(device)
    try:
        reg.register_with_outputs(src, ref, voxelize=voxelize, timer=sampler)
    finally:
        sampler.close()
    info["stage_memory_mb"] = dict(sampler.peak_mb)
    if device.type == "cuda":
        info["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    info["device"] = str(device)
    info["threads"] = torch.get_num_threads()
    info["parameters"] = sum(p.numel() for p in reg.model.parameters())
    if spec.get("profile"):
        import cProfile
        import io
        import pstats

        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.runcall(reg.register, src, ref, voxelize=voxelize)
        info["profile_wall_s"] = time.perf_counter() - t0
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(25)
        info["profile"] = buf.getvalue()
    return info


if __name__ == "__main__":  # worker entry: python -m rdmnet_core.benchmarking '<spec json>'
    print(json.dumps(registration_worker(json.loads(sys.argv[1]))))

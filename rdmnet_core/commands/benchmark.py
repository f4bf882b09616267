"""``rdmnet benchmark``: latency per stage and peak memory of one real scan pair, and the superpoint scaling sweep.

Every measurement runs in a fresh Python subprocess, so that the peak memory of one configuration is not hidden by
an earlier one (``ru_maxrss`` never decreases; ``tracemalloc`` does not see torch's allocations). Memory figures:
  * CPU: peak resident set size of the worker itself (``VmHWM``, as ``rdmnet compare`` measures it; not
    ``ru_maxrss``, which a child inherits from the parent across fork + exec) and its increase over the
    resident size after loading the model and the scans (= what the registration itself needs);
  * CUDA: ``torch.cuda.max_memory_allocated`` during the timed runs.

Per-stage memory: one extra registration with a sampler thread reading /proc/self/statm every ~2 ms gives each
stage's peak resident memory above its starting level ("+MB"; transient working memory of that stage; glibc's
freed-but-cached heap is released with malloc_trim before each stage so that re-used memory is counted).

Latency: one warm-up registration, then the median of ``--runs`` registrations, per stage (the Registrar's timings:
voxelize, pyramid, encoder, roformer1, decoder, vote_nms, roformer2, point_to_node, coarse_matching, sinkhorn, lgr)
and in total (raw scans in, transform out).

Superpoint sweep (``--sweep``): the number of superpoints is set through the scene scale. The 0.3 m-voxelized scans
are multiplied by a factor s and fed with ``voxelize=False``, so stage 1 keeps its ~20k points per scan while the
fixed 4.8 m stage-5 grid sees an s-times larger scene; s is found by bisection so that the stage-5 node count per
scan hits the target. The NMS radius is set to 1 mm for the sweep so that every node becomes a superpoint
(superpoints = nodes). Reported per target: actual superpoints (ref, src), median latency, peak memory.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

STAGES = ["voxelize", "pyramid", "encoder", "roformer1", "decoder", "vote_nms", "roformer2", "point_to_node",
          "coarse_matching", "sinkhorn", "lgr", "ransac", "total"]
DEFAULT_PAIR = ("000010", "000014")  # KITTI seq 09, 1.6 m apart
# The project's shared real-data folder (next to the source checkout, or $RDMNET_SHARED as for the tests).
_DEFAULT_DATA = (Path(os.environ.get("RDMNET_SHARED", Path(__file__).resolve().parents[2].parent / "shared"))
                 / "data" / "kitti_09_frames_0010-0014")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", action="append", default=None, metavar="YAML",
                        help="architecture to benchmark with random weights (repeatable; default: rdmnet_kitti.yaml, "
                             "the official KITTI config)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="PATH",
                        help="also benchmark this checkpoint (architecture read from it; repeatable)")
    parser.add_argument("--scans", nargs=2, metavar=("SRC", "REF"), default=None,
                        help="two raw scans (.bin KITTI float32 x,y,z,i or .npy (N,3+)); default: KITTI seq 09 "
                             f"frames {DEFAULT_PAIR[0]} -> {DEFAULT_PAIR[1]} from {_DEFAULT_DATA}")
    parser.add_argument("--runs", type=int, default=5, help="timed runs per configuration (median; default 5)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda[:N] (default auto)")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch default)")
    parser.add_argument("--estimator", choices=["lgr", "ransac"], default=None, help="override the pose estimator")
    parser.add_argument("--sweep", action="store_true", help="run the superpoint scaling sweep instead")
    parser.add_argument("--superpoints", type=int, nargs="+", default=[250, 500, 1000, 2000],
                        help="sweep targets: superpoints per scan (default 250 500 1000 2000)")
    parser.add_argument("--profile", action="store_true",
                        help="also print the 25 most expensive calls of one registration (cProfile, cumulative)")
    parser.add_argument("--json", type=Path, default=None, help="write all results to this JSON file")


# ---------------------------------------------------------------------------------------------------------- worker
def _load_scan(path: str):
    import numpy as np

    p = Path(path)
    if p.suffix == ".bin":
        return np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]
    if p.suffix == ".npy":
        return np.load(p)[:, :3].astype(np.float32)
    raise ValueError(f"unsupported scan format {p.suffix!r} ({p}); use .bin or .npy")


def _maxrss_mb() -> float:
    from .compare import peak_rss_mb  # the one sampler of the benchmarks: this process's own VmHWM

    return peak_rss_mb()


def _scale_for_nodes(ref, src, target: int, cfg) -> float:
    """Scene scale s whose 5-stage grid pyramid has ~target stage-5 nodes per scan (mean of both), by bisection."""
    import numpy as np
    import torch

    from ..ops import grid_subsample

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

    from ..model.rdmnet import StageTimer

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


def _worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    import dataclasses
    import time

    import numpy as np
    import torch

    from ..registration import Registrar

    if spec["threads"] > 0:
        torch.set_num_threads(spec["threads"])  # this process only exists for the measurement
    if spec.get("checkpoint"):
        reg = Registrar.from_checkpoint(spec["checkpoint"], device=spec["device"])
    else:
        reg = Registrar.from_config(spec["config"], device=spec["device"], seed=0)
    if spec.get("estimator"):
        reg = reg.with_estimator(spec["estimator"])
    src_raw, ref_raw = _load_scan(spec["scans"][0]), _load_scan(spec["scans"][1])
    voxelize = True
    src, ref = src_raw, ref_raw
    info: Dict[str, Any] = {"raw_points": [len(ref_raw), len(src_raw)]}
    if spec.get("target_nodes"):
        from ..ops import grid_subsample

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
    baseline = _maxrss_mb()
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
    for _ in range(spec["runs"]):
        runs.append(reg.register(src, ref, voxelize=voxelize).timings)
    info["timings_median_s"] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    info["timings_runs_s"] = runs
    info["peak_rss_mb"] = _maxrss_mb()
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
        prof.runcall(reg.register, src, ref, voxelize)
        info["profile_wall_s"] = time.perf_counter() - t0
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(25)
        info["profile"] = buf.getvalue()
    return info


def _run_worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", "rdmnet_core.commands.benchmark", json.dumps(spec)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark worker failed ({spec.get('label')}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------------------- report
def _print_latency(label: str, info: Dict[str, Any]) -> None:
    med = info["timings_median_s"]
    print(f"\n== {label}: {info['parameters'] / 1e6:.2f} M parameters, device {info['device']}, "
          f"{info['threads']} threads")
    print(f"   scans (ref, src): raw {info['raw_points']} points, network input {info['stage_points'][0]}; "
          f"coarse nodes {info['nodes']}, superpoints {info['superpoints']}, "
          f"{info['fine_correspondences']} fine correspondences")
    mem_by_stage = info.get("stage_memory_mb", {})
    print(f"   {'stage':<16}{'median ms':>12}{'+MB':>8}")
    for k in STAGES:
        if k in med:
            extra = f"{mem_by_stage[k]:>8.0f}" if k in mem_by_stage and k != "total" else ""
            print(f"   {k:<16}{med[k] * 1e3:>12.1f}{extra}")
    mem = (f"   peak RSS {info['peak_rss_mb']:.0f} MB (after loading {info['baseline_rss_mb']:.0f} MB; "
           f"registration +{info['peak_rss_mb'] - info['baseline_rss_mb']:.0f} MB)")
    if "cuda_max_allocated_mb" in info:
        mem += f"; CUDA max allocated {info['cuda_max_allocated_mb']:.0f} MB"
    print(mem)
    if info.get("profile"):
        print(f"   cProfile of one registration ({info['profile_wall_s']:.2f} s with profiling):")
        print(info["profile"])


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    scans = args.scans
    if scans is None:
        scans = [str(_DEFAULT_DATA / "velodyne" / f"{f}.bin") for f in DEFAULT_PAIR]
    for s in scans:
        if not Path(s).is_file():
            print(f"scan not found: {s} (pass two scans with --scans SRC REF)", file=sys.stderr)
            return 2
    configs = args.config if args.config else ([] if args.checkpoint else ["rdmnet_kitti.yaml"])
    jobs = [(f"config {c} (random weights)", {"config": c}) for c in configs]
    jobs += [(f"checkpoint {c}", {"checkpoint": c}) for c in args.checkpoint]
    base = {"scans": scans, "runs": max(1, args.runs), "device": args.device, "threads": args.threads,
            "estimator": args.estimator, "profile": args.profile}
    from ..provenance import provenance

    results: Dict[str, Any] = {"provenance": provenance(device=args.device, threads=args.threads or None),
                               "scans": scans, "latency": {}, "sweep": {}}
    if not args.sweep:
        for label, extra in tqdm(jobs, desc="benchmark", unit="config"):
            info = _run_worker({**base, **extra, "label": label})
            results["latency"][label] = info
            _print_latency(label, info)
    else:
        for label, extra in jobs:
            rows = []
            for target in tqdm(args.superpoints, desc=f"sweep {label}", unit="target"):
                info = _run_worker({**base, **extra, "label": label, "target_nodes": target, "profile": False})
                info["target"] = target
                rows.append(info)
            results["sweep"][label] = rows
            print(f"\n== superpoint sweep, {label} (scene scale sets the node count, NMS radius 1 mm)")
            sp_stages = ("roformer2", "point_to_node", "coarse_matching", "sinkhorn", "lgr")
            print(f"   {'target':>7} {'superpoints':>13} {'stage-2 pts':>13} {'scale':>6} {'total ms':>9} "
                  f"{'peak MB':>8} {'+MB':>6} {'sp-stages ms':>12}  per-stage +MB ({', '.join(sp_stages)})")
            for r in rows:
                med = r["timings_median_s"]
                sp_ms = sum(med.get(k, 0.0) for k in sp_stages) * 1e3
                sp_mem = "/".join(f"{r['stage_memory_mb'].get(k, 0.0):.0f}" for k in sp_stages)
                extra_mem = f" cuda {r['cuda_max_allocated_mb']:.0f} MB" if "cuda_max_allocated_mb" in r else ""
                print(f"   {r['target']:>7} {str(r['superpoints']):>13} {str(r['stage_points'][1]):>13} "
                      f"{r['scale']:>6.2f} {med['total'] * 1e3:>9.0f} {r['peak_rss_mb']:>8.0f} "
                      f"{r['peak_rss_mb'] - r['baseline_rss_mb']:>6.0f} {sp_ms:>12.0f}  {sp_mem}{extra_mem}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)
        print(f"\nresults written to {args.json}")
    return 0


if __name__ == "__main__":  # worker entry: python -m rdmnet_core.commands.benchmark '<spec json>'
    print(json.dumps(_worker(json.loads(sys.argv[1]))))

"""``rdmnet benchmark``: latency per stage and peak memory of one real scan pair, and the superpoint scaling sweep.

The measurement itself is library code (:mod:`rdmnet_core.benchmarking`); every one runs in a fresh Python
subprocess, so that the peak memory of one configuration is not hidden by an earlier one (``tracemalloc`` does not
see torch's allocations). Memory figures:
  * CPU: peak resident set size of the worker itself (``VmHWM``, :func:`rdmnet_core.resources.peak_rss_mb`) and its
    increase over the resident size after loading the model and the scans (= what the registration itself needs);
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
import sys
from pathlib import Path
from typing import Any, Dict

from ..resources import SharedDataError, add_shared_argument, run_worker, shared_data

STAGES = ["voxelize", "pyramid", "encoder", "roformer1", "decoder", "vote_nms", "roformer2", "point_to_node",
          "coarse_matching", "sinkhorn", "lgr", "ransac", "total"]
DEFAULT_PAIR = ("000010", "000014")  # KITTI seq 09, 1.6 m apart
DEFAULT_PAIR_SET = "kitti_09_frames_0010-0014"  # in the shared data folder (--shared / RDMNET_SHARED)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", action="append", default=None, metavar="YAML",
                        help="architecture to benchmark with random weights (repeatable; default: rdmnet_kitti.yaml, "
                             "the official KITTI config)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="PATH",
                        help="also benchmark this checkpoint (architecture read from it; repeatable)")
    parser.add_argument("--scans", nargs=2, metavar=("SRC", "REF"), default=None,
                        help="two raw scans (.bin KITTI float32 x,y,z,i or .npy (N,3+)); default: KITTI seq 09 "
                             f"frames {DEFAULT_PAIR[0]} -> {DEFAULT_PAIR[1]} from data/{DEFAULT_PAIR_SET} of --shared")
    add_shared_argument(parser)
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


def _run_worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    return run_worker("rdmnet_core.benchmarking", spec, f"benchmark worker ({spec.get('label')})")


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
        try:
            folder = shared_data(DEFAULT_PAIR_SET, args.shared)
        except SharedDataError as exc:
            print(f"rdmnet benchmark: default scans: {exc} (or pass two scans with --scans SRC REF)", file=sys.stderr)
            return 2
        scans = [str(folder / "velodyne" / f"{f}.bin") for f in DEFAULT_PAIR]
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



#!/usr/bin/env python3
"""CPU time of one network keyframe edge (issue #32): a baseline checkout of this package against this one, in ONE
process (no per-run subprocess), same pair, same shipped model, torch threads = 1, runs interleaved
(base, new, new with a prepared ref, base, ...) so that the load of a shared machine hits every variant alike;
medians and ratios.

    git worktree add /tmp/edge_base HEAD            # the baseline (any commit)
    python tools/bench_edge_speed.py --base /tmp/edge_base [--repeats 5] [--json out.json]

An edge is what the odometry engine runs: ``Registrar.ordered().register(src, ref)`` on raw scans (one network
pass, voxelization included). ``new+prepared`` registers against ``Registrar.prepare(ref)`` made once (a
keyframe's pyramid reused by every edge to it; the preparation itself is reported separately). ``new edge`` is
the engine's edge with its keyframe cache (rdmnet_core.network_jobs.PreparedKeyframes): the older keyframe was
prepared by the last edge, so an edge prepares the newer one and registers the two prepared clouds; with a
per-cloud encoder (``--checkpoint`` of a model with ``backbone.norm_scope: cloud``) a prepared cloud holds its
encoding too, so each keyframe is encoded once. The baseline is
loaded under another package name (``rdmnet_base``) from its own folder, so both versions live side by side.
CPU seconds are the process's (``time.process_time``: one thread, so the contention of other processes on a
shared machine inflates them less than wall time, which is also given).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def load_package(folder: Path, alias: str):
    """The ``rdmnet_core`` package of a checkout at `folder`, imported as `alias` (its imports are relative)."""
    init = folder / "rdmnet_core" / "__init__.py"
    if not init.is_file():
        raise SystemExit(f"{folder} holds no rdmnet_core package")
    spec = importlib.util.spec_from_file_location(alias, init, submodule_search_locations=[str(init.parent)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[alias] = module
    spec.loader.exec_module(module)
    return module


def scan(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]


def timed(fn: Callable[[], object]) -> Dict[str, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    fn()
    return {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, required=True, help="checkout of the baseline (git worktree)")
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "kitti_09_frames_0010-0014")
    ap.add_argument("--src", type=int, default=10, help="source frame (the older keyframe, as the engine orders)")
    ap.add_argument("--ref", type=int, default=14)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--checkpoint", type=Path, help="model of the new variants (default: this checkout's shipped one)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    torch.set_num_threads(1)
    src = scan(args.data / "velodyne" / f"{args.src:06d}.bin")
    ref = scan(args.data / "velodyne" / f"{args.ref:06d}.bin")

    import rdmnet_core
    from rdmnet_core.checkpoints import default_checkpoint_path

    base = load_package(args.base.resolve(), "rdmnet_base")
    base_ckpt = importlib.import_module("rdmnet_base.checkpoints").default_checkpoint_path()
    reg_base = base.Registrar.from_checkpoint(base_ckpt, device="cpu").ordered()
    new_ckpt = args.checkpoint or default_checkpoint_path()
    reg_new = rdmnet_core.Registrar.from_checkpoint(new_ckpt, device="cpu").ordered()
    answers = {"base": reg_base.register(src, ref), "new": reg_new.register(src, ref)}  # warm-up + answers
    prepared = reg_new.prepare(ref)
    prepared_src = reg_new.prepare(src)  # the older keyframe, prepared by the last edge
    answers["new+prepared"] = reg_new.register(src, prepared)
    answers["new edge"] = reg_new.register(prepared_src, reg_new.prepare(ref))

    variants = {"base": lambda: reg_base.register(src, ref), "new": lambda: reg_new.register(src, ref),
                "new+prepared": lambda: reg_new.register(src, prepared),
                "new edge": lambda: reg_new.register(prepared_src, reg_new.prepare(ref)),
                "prepare(ref)": lambda: reg_new.prepare(ref)}
    runs: Dict[str, List[Dict[str, float]]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, fn in variants.items():
            runs[name].append(timed(fn))
    med = {k: {m: statistics.median(r[m] for r in v) for m in ("cpu_s", "wall_s")} for k, v in runs.items()}
    same = {k: bool(np.array_equal(answers["base"].transform, a.transform)) for k, a in answers.items()}
    diff = {k: float(np.abs(np.asarray(a.transform) - answers["base"].transform).max()) for k, a in answers.items()}
    out = {
        "pair": [str(args.data / "velodyne" / f"{i:06d}.bin") for i in (args.src, args.ref)],
        "base": str(args.base), "checkpoint": str(new_ckpt), "threads": torch.get_num_threads(), "repeats": args.repeats,
        "median": med, "runs": runs,
        "ratio_cpu": {k: med[k]["cpu_s"] / med["base"]["cpu_s"] for k in ("new", "new+prepared", "new edge")},
        "ratio_wall": {k: med[k]["wall_s"] / med["base"]["wall_s"] for k in ("new", "new+prepared", "new edge")},
        "transform_equal_to_base": same, "transform_max_abs_diff_to_base": diff,
        "inliers": {k: int(a.num_inliers) for k, a in answers.items()},
    }
    for k, v in med.items():
        print(f"{k:14s} cpu {v['cpu_s']:.3f} s   wall {v['wall_s']:.3f} s"
              + (f"   x{out['ratio_cpu'][k]:.2f} cpu of base" if k in out["ratio_cpu"] else ""))
    print("transforms equal to base:", same, "max |diff|:", diff)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

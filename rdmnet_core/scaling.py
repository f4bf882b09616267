"""Scaling of one registration: latency and peak memory versus raw points per scan and versus superpoints.

``rdmnet compare --scaling`` runs both sweeps and writes two PNG plots:

- points per scan (``scaling_points.png``): a real KITTI seq 09 pair (frames 10 -> 14, 1.6 m, ~127k raw points each)
  randomly subsampled to 10k, 30k, 60k, 120k points (seed 0), registered raw, as a driver delivers them. For RDMNet
  the whole product path is timed (0.3 m voxelization, pyramid, network, pose); for ``icp`` the engine's GICP
  registrar, built fresh per registration so that the reference preprocessing is included, as it is once per
  keyframe in odometry.
- superpoints (``scaling_superpoints.png``): RDMNet only, the sweep of ``rdmnet benchmark --sweep`` (the scene scale
  sets the stage-5 node count, NMS radius 1 mm so that every node is a superpoint).

Every point is one fresh subprocess (peak memory of that configuration alone, ``VmHWM``). The RDMNet points run the
benchmark's worker (:mod:`rdmnet_core.benchmarking`, which records the CPU time of each timed registration) inside
that subprocess.

Latency is reported twice: wall time (what a user waits on an otherwise idle machine) and CPU time of the process
(all threads). On a shared machine wall time measures the neighbours as much as the method; with ``--threads 1``
(the default of the sweeps) CPU time is the single-core latency and is robust to sharing, so the plots show it. Without ``--checkpoint`` RDMNet runs with random weights of ``--model-config`` (the official
KITTI architecture): latency and memory depend on the architecture and the point counts, barely on the weights
(except through the number of correspondences the pose estimator sees).
"""
from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

from .resources import peak_rss_mb, run_worker

PAIR_SET = "kitti_09_frames_0010-0014"  # in the shared data folder (--shared / RDMNET_SHARED)
DEFAULT_PAIR = ("000010.bin", "000014.bin")  # (src, ref) as rdmnet benchmark


def subsample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` distinct points drawn uniformly (fixed seed); a cloud with fewer points than ``n`` is an error."""
    if n > len(points):
        raise ValueError(f"cannot draw {n} points from a {len(points)}-point scan")
    idx = np.random.default_rng(seed).choice(len(points), size=n, replace=False)
    return points[np.sort(idx)]


def write_subsampled_pair(src: np.ndarray, ref: np.ndarray, n: int, folder: Path) -> List[str]:
    paths = []
    for name, pts, seed in (("src", src, 0), ("ref", ref, 1)):
        p = folder / f"{name}_{n}.npy"
        np.save(p, subsample(pts, n, seed).astype(np.float32))
        paths.append(str(p))
    return paths


# ------------------------------------------------------------------------------------------------- ICP worker
def rdmnet_worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    """The benchmark's registration worker (it also records the CPU time of each timed registration) and
    ``VmHWM``."""
    from .benchmarking import registration_worker

    info = registration_worker(spec)
    info["vmhwm_mb"] = peak_rss_mb()
    return info


def icp_worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    from .registration import GicpConfig, GicpRegistrar

    src = np.load(spec["scans"][0])
    ref = np.load(spec["scans"][1])
    cfg = GicpConfig(num_threads=int(spec.get("threads") or 1))
    baseline = peak_rss_mb()
    GicpRegistrar(cfg).register(src, ref)  # warm-up
    times, cpu = [], []
    reg = None
    for _ in range(int(spec["runs"])):
        t0, c0 = time.perf_counter(), time.process_time()
        reg = GicpRegistrar(cfg).register(src, ref)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"raw_points": [len(ref), len(src)], "total_s": statistics.median(times), "runs_s": times,
            "cpu_s": statistics.median(cpu),
            "peak_rss_mb": peak_rss_mb(), "baseline_rss_mb": baseline, "device": "cpu",
            "threads": cfg.num_threads, "transform": np.asarray(reg.transform).tolist()}


def _run_worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    return run_worker("rdmnet_core.scaling", spec, f"scaling worker ({spec.get('label', spec.get('kind'))})")


# ------------------------------------------------------------------------------------------------- sweeps
def points_sweep(counts: Sequence[int], methods: Sequence[str], *, runs: int = 3, device: str = "auto",
                 threads: int = 0, checkpoint: str = "", model_config: str = "rdmnet_kitti.yaml",
                 pair_dir: Path, progress: bool = True) -> List[Dict[str, Any]]:
    """One row per (method, count): latency of one registration (median of ``runs``) and peak memory."""
    from .sources.kitti import read_velodyne_bin

    src = read_velodyne_bin(pair_dir / DEFAULT_PAIR[0])[:, :3]
    ref = read_velodyne_bin(pair_dir / DEFAULT_PAIR[1])[:, :3]
    rows: List[Dict[str, Any]] = []
    jobs = [(m, n) for m in methods for n in counts]
    if progress:
        from tqdm import tqdm

        jobs = tqdm(jobs, desc="points sweep", unit="point")
    with tempfile.TemporaryDirectory(prefix="rdmnet_scaling_") as tmp:
        for method, n in jobs:
            scans = write_subsampled_pair(src, ref, n, Path(tmp))
            if method == "icp":
                info = _run_worker({"kind": "icp", "scans": scans, "runs": runs, "threads": threads})
                row = {"latency_ms": info["total_s"] * 1e3, "cpu_ms": info["cpu_s"] * 1e3}
            else:
                spec = {"kind": "rdmnet", "scans": scans, "runs": runs, "device": device, "threads": threads,
                        "estimator": None, "profile": False, "label": f"points {n}"}
                spec.update({"checkpoint": checkpoint} if checkpoint else {"config": model_config})
                info = _run_worker(spec)
                row = {"latency_ms": info["timings_median_s"]["total"] * 1e3, "cpu_ms": info["cpu_s"] * 1e3,
                       "network_input_points": info["stage_points"][0], "superpoints": info["superpoints"],
                       "stages_ms": {k: v * 1e3 for k, v in info["timings_median_s"].items()}}
                if "cuda_max_allocated_mb" in info:
                    row["cuda_max_allocated_mb"] = info["cuda_max_allocated_mb"]
            row.update({"method": method, "raw_points": n, "peak_rss_mb": info.get("vmhwm_mb", info["peak_rss_mb"]),
                        "baseline_rss_mb": info["baseline_rss_mb"], "device": info["device"],
                        "threads": info["threads"]})
            rows.append(row)
    return rows


def superpoint_sweep(targets: Sequence[int], *, runs: int = 3, device: str = "auto", threads: int = 0,
                     checkpoint: str = "", model_config: str = "rdmnet_kitti.yaml", pair_dir: Path,
                     progress: bool = True) -> List[Dict[str, Any]]:
    rows = []
    it = targets
    if progress:
        from tqdm import tqdm

        it = tqdm(targets, desc="superpoint sweep", unit="point")
    for target in it:
        spec = {"kind": "rdmnet", "scans": [str(pair_dir / f) for f in DEFAULT_PAIR], "runs": runs, "device": device,
                "threads": threads, "estimator": None, "profile": False, "label": f"superpoints {target}",
                "target_nodes": int(target)}
        spec.update({"checkpoint": checkpoint} if checkpoint else {"config": model_config})
        info = _run_worker(spec)
        row = {"method": "rdmnet", "target": int(target), "superpoints": info["superpoints"],
               "superpoints_mean": float(np.mean(info["superpoints"])),
               "latency_ms": info["timings_median_s"]["total"] * 1e3, "cpu_ms": info["cpu_s"] * 1e3,
               "peak_rss_mb": info["vmhwm_mb"],
               "baseline_rss_mb": info["baseline_rss_mb"], "device": info["device"], "threads": info["threads"],
               "stages_ms": {k: v * 1e3 for k, v in info["timings_median_s"].items()}}
        if "cuda_max_allocated_mb" in info:
            row["cuda_max_allocated_mb"] = info["cuda_max_allocated_mb"]
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------------------- plots
def plot_sweep(rows: List[Dict[str, Any]], x_key: str, xlabel: str, path: Path, title: str) -> Path:
    """Two panels, latency (ms) and peak memory (MB) against ``x_key``, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for method in sorted({r["method"] for r in rows}):
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r[x_key])
        x = [r[x_key] for r in mine]
        label = f"{method} ({mine[0]['device']})"
        axes[0].plot(x, [r["cpu_ms"] for r in mine], "o-", label=label + f", {mine[0]['threads']} thread(s)")
        axes[1].plot(x, [r["peak_rss_mb"] for r in mine], "o-", label=label + " peak RSS")
        if any("cuda_max_allocated_mb" in r for r in mine):
            axes[1].plot(x, [r.get("cuda_max_allocated_mb", np.nan) for r in mine], "s--", label=label + " CUDA")
    axes[0].set_ylabel("CPU time of one registration [ms]")
    axes[1].set_ylabel("peak memory [MB]")
    for ax in axes:
        values = np.concatenate([np.asarray(line.get_ydata(), float) for line in ax.get_lines()])
        values = values[np.isfinite(values) & (values > 0)]
        if len(values) and values.max() / values.min() > 20:  # orders of magnitude apart: log keeps both readable
            ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_rows(rows: List[Dict[str, Any]], x_key: str, x_name: str) -> str:
    from .tables import md_table

    body = []
    for r in rows:
        x = r[x_key]
        x = f"{x:.0f}" if isinstance(x, float) else str(x)
        if "superpoints" in r and x_key != "superpoints_mean" and r["method"] == "rdmnet":
            x += f" (net input {r['network_input_points']}, superpoints {r['superpoints']})"
        if x_key == "superpoints_mean":
            x += f" (ref, src {r['superpoints']})"
        body.append([r["method"], x, f"{r['cpu_ms']:.0f}", f"{r['latency_ms']:.0f}", f"{r['peak_rss_mb']:.0f}",
                     f"{r['device']}, {r['threads']}"])
    return "\n".join(md_table(["method", x_name, "CPU ms", "wall ms", "peak RSS MB", "device, threads"], body)) + "\n"


def run_scaling(args) -> int:
    """Entry of ``rdmnet compare --scaling``."""
    plot_dir: Path = args.plot_dir
    ck = args.checkpoint or ""
    model = f"checkpoint {Path(ck).name}" if ck else f"{args.model_config}, random weights"
    threads = args.threads or 1  # single-core CPU time: comparable across machines and robust to sharing
    from .provenance import provenance, with_provenance
    from .resources import shared_data

    prov = provenance(device=args.device, threads=threads, model=model, runs=max(1, args.runs))  # the code that ran

    pair_dir = shared_data(PAIR_SET, args.shared) / "velodyne"
    pts = points_sweep(args.points, args.scaling_methods, runs=max(1, args.runs), device=args.device,
                       threads=threads, checkpoint=ck, model_config=args.model_config, pair_dir=pair_dir)
    p1 = plot_sweep(pts, "raw_points", "raw points per scan", plot_dir / "scaling_points.png",
                    f"one registration, KITTI 09 frames 10->14 subsampled; RDMNet: {model}")
    print(format_rows(pts, "raw_points", "raw points per scan"))
    result: Dict[str, Any] = {"points": pts}
    if "rdmnet" in args.scaling_methods and args.superpoints:
        sps = superpoint_sweep(args.superpoints, runs=max(1, args.runs), device=args.device, threads=threads,
                               checkpoint=ck, model_config=args.model_config, pair_dir=pair_dir)
        p2 = plot_sweep(sps, "superpoints_mean", "superpoints per scan (mean of ref, src)",
                        plot_dir / "scaling_superpoints.png", f"RDMNet ({model}) vs superpoints")
        print(format_rows(sps, "superpoints_mean", "superpoints"))
        result["superpoints"] = sps
        print(f"plots: {p1}, {p2}")
    else:
        print(f"plot: {p1}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(with_provenance(result, prov), indent=1))
    if args.markdown:
        text = "### points per scan\n\n" + format_rows(pts, "raw_points", "raw points per scan")
        if "superpoints" in result:
            text += "\n### superpoints\n\n" + format_rows(result["superpoints"], "superpoints_mean", "superpoints")
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text)
    return 0


if __name__ == "__main__":  # worker entry: python -m rdmnet_core.scaling '<spec json>'
    _spec = json.loads(sys.argv[1])
    print(json.dumps(rdmnet_worker(_spec) if _spec.get("kind") == "rdmnet" else icp_worker(_spec)))

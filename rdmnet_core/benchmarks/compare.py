"""The odometry comparison table: every method over every sequence, each (sequence, method) in its own subprocess
(:mod:`rdmnet_core.comparison`), its trajectory metrics against the sequence's ground truth (the library side of
``rdmnet compare``; the hard suite of :mod:`.suites` runs on it too).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from ..comparison import evaluate_run
from ..resources import SharedDataError, WorkerError, run_worker, shared_data
from ..tables import fmt, md_table, text_table

LOG = logging.getLogger("rdmnet.compare")

METHODS = ("rdmnet", "icp", "kiss-icp", "genz-icp")
# Peers no install of this package provides (MAD-ICP builds by hand, docs/benchmarks.md): run only when named, so
# that the default comparison does not fail where they are absent.
OPT_IN_METHODS = ("mad-icp",)
DEFAULT_SIMS = ("hdl64:kitti-00:500:1", "vlp16:kitti-05:500:2")
REAL_SET = "kitti_09_frames_0010-0014"  # in the shared data folder (--shared / RDMNET_SHARED)


@dataclass
class SimSpec:
    """A simulated sequence: ``SENSOR:TRAJECTORY:SCANS[:SEED]`` (e.g. ``hdl64:kitti-00:500:1``)."""

    sensor: str
    trajectory: str
    scans: int
    seed: int = 0

    @classmethod
    def parse(cls, text: str) -> "SimSpec":
        parts = text.split(":")
        if len(parts) not in (3, 4):
            raise ValueError(f"--sim {text!r}: expected SENSOR:TRAJECTORY:SCANS[:SEED], e.g. hdl64:kitti-00:500:1")
        try:
            return cls(parts[0], parts[1], int(parts[2]), int(parts[3]) if len(parts) == 4 else 0)
        except ValueError as exc:
            raise ValueError(f"--sim {text!r}: SCANS and SEED must be integers") from exc

    @property
    def name(self) -> str:
        return f"sim-{self.sensor}-{self.trajectory}-{self.scans}-s{self.seed}"


def parse_sequence(text: str) -> Tuple[str, str]:
    """``NAME=PATH`` of ``--sequence`` as (name, path)."""
    name, sep, path = text.partition("=")
    if not sep or not path:
        raise ValueError(f"--sequence {text!r}: expected NAME=PATH")
    return name, path


@dataclass
class CompareRequest:
    """One comparison: the options of ``rdmnet compare`` (same meaning, same defaults)."""

    methods: List[str] = field(default_factory=lambda: list(METHODS))
    sims: List[SimSpec] = field(default_factory=lambda: [SimSpec.parse(t) for t in DEFAULT_SIMS])
    sequences: List[Tuple[str, str]] = field(default_factory=list)  # (name, path) of recorded sequences
    real: bool = True  # also the real KITTI frames (REAL_SET of the shared folder)
    shared: Optional[str] = None  # the shared data folder (default $RDMNET_SHARED)
    work_dir: Path = Path("compare_work")  # simulated sequences and per-run poses
    gt_topic: Optional[str] = None  # nav_msgs/Odometry ground-truth topic of bag sequences
    max_scans: Optional[int] = None
    checkpoint: Optional[str] = None  # RDMNet weights of the rdmnet method (None: the shipped model)
    config: Optional[str] = None  # engine YAML of rdmnet / icp (None: config/odometry.yaml)
    device: str = "auto"  # torch device of the rdmnet method
    threads: int = 0  # threads per method; 0: each method's own default
    progress: bool = True  # the progress bar over the runs (--no-progress)


def _run_subprocess(spec: Dict[str, Any]) -> Dict[str, Any]:
    """One (sequence, method) in its own process (rdmnet_core.comparison.run_method); a failure is a row."""
    try:
        return run_worker("rdmnet_core.comparison", spec, f"{spec['method']} on {spec['source']}")
    except WorkerError as exc:
        return {"method": spec["method"], "error": exc.detail, "stderr_tail": exc.stderr_tail}


def ensure_simulated(spec: SimSpec, work_dir: Path, progress: bool = True, shared: Optional[str] = None) -> Path:
    """The KITTI-layout folder of ``spec`` under ``work_dir``, simulated unless an identical one exists
    (``shared``: the shared data folder, for KITTI trajectories)."""
    import yaml

    from ..sim.sequence import SimulationRequest, write_sequence

    out = work_dir / spec.name
    meta_path = out / "simulation.yaml"
    request = SimulationRequest(sensor=spec.sensor, trajectory=spec.trajectory, scans=spec.scans, seed=spec.seed,
                                shared=shared)
    if meta_path.is_file():
        meta = yaml.safe_load(meta_path.read_text()) or {}
        if (meta.get("sensor"), meta.get("trajectory"), meta.get("num_scans"), meta.get("seed"),
                meta.get("max_grade")) == (spec.sensor, spec.trajectory, spec.scans, spec.seed, request.max_grade):
            return out
    try:
        write_sequence(request, out, bag=False, overwrite=True, progress=progress)
    except (ValueError, FileNotFoundError) as exc:  # TrajectoryError is a ValueError
        raise RuntimeError(f"simulating {spec.name} failed: {exc}") from exc
    return out


def table_rows(rows: List[Dict[str, Any]]) -> List[List[str]]:
    out = []
    for r in rows:
        if "error" in r:
            err = r["error"]
            head, sep, rest = err.partition(": ")
            if sep and " " not in head:  # "package.module.SomeError: message" -> "SomeError: message"
                err = f"{head.rsplit('.', 1)[-1]}: {rest}"
            err = err.split(". ")[0]
            err = err if len(err) <= 90 else err[:87] + "..."
            out.append([r["sequence"], r["label"], "-", "-", "-", "-", "-", "-", "-", "-", "-", "failed: " + err])
            continue
        m = r.get("metrics", {})
        drift = m.get("kitti_drift") or {}
        end = m.get("end_pose_error") or {}
        out.append([
            r["sequence"], r["label"], str(r["scans_in"]), fmt(m.get("path_length_m"), ".0f"),
            fmt(drift.get("trans_percent"), ".2f"), fmt(drift.get("rot_deg_per_100m"), ".3f"),
            fmt((m.get("ate") or {}).get("rmse_m"), ".3f"),
            f"{fmt(end.get('trans_m'), '.3f')} / {fmt(end.get('rot_deg'), '.3f')}",
            fmt(r["scans_per_s"], ".1f"), fmt(r.get("cpu_ms_per_scan"), ".0f"), fmt(r["peak_rss_mb"], ".0f"),
            f"{r.get('device', '')}, {r.get('threads') or 'default'} threads"])
    return out


HEADER = ["sequence", "method", "scans", "path m", "drift %", "drift deg/100m", "ATE m", "end err m / deg",
          "scans/s", "CPU ms/scan", "peak MB", "device"]


def format_table(rows: List[Dict[str, Any]], markdown: bool = False) -> str:
    body = table_rows(rows)
    if markdown:
        return "\n".join(md_table(HEADER, body)) + "\n"
    return text_table(HEADER, body)


def method_label(method: str, checkpoint: Optional[str], refine: bool = False) -> str:
    if method == "rdmnet":
        label = f"rdmnet ({Path(checkpoint).name})" if checkpoint else "rdmnet (shipped model)"
        return label + (" + GICP refine" if refine else "")
    if method == "icp":
        return "icp (this engine + GICP)"
    from ..peers import genz_icp_version, kiss_icp_version, mad_icp_version

    if method == "genz-icp":
        return f"genz-icp {genz_icp_version() or '(not installed)'}"
    if method == "mad-icp":
        return f"mad-icp {mad_icp_version() or '(not installed)'}"
    return f"kiss-icp {kiss_icp_version() or '(not installed)'}"


def run_compare(request: CompareRequest) -> List[Dict[str, Any]]:
    """All (sequence, method) rows of the comparison table, metrics included: the simulated sequences (written
    into ``work_dir`` unless there already), the recorded ones, then the real KITTI frames."""
    from tqdm import tqdm

    work = Path(request.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    sequences: List[Tuple[str, str]] = []
    for spec in request.sims:
        sequences.append((spec.name, str(ensure_simulated(spec, work, shared=request.shared))))
    sequences += list(request.sequences)
    if request.real:
        try:
            real = shared_data(REAL_SET, request.shared)
        except SharedDataError as exc:
            raise SharedDataError(f"the real KITTI frames: {exc} (or pass --no-real)") from exc
        sequences.append(("kitti09-frames10-14 (real)", str(real)))
    rows: List[Dict[str, Any]] = []
    jobs = [(s, m) for s in sequences for m in request.methods]
    for (name, path), method in tqdm(jobs, desc="compare", unit="run", disable=not request.progress):
        poses = work / "runs" / f"{name.split()[0]}__{method}.tum"
        poses.parent.mkdir(parents=True, exist_ok=True)
        spec = {"method": method, "source": path, "poses": str(poses), "checkpoint": request.checkpoint,
                "config": request.config, "device": request.device, "threads": request.threads,
                "max_scans": request.max_scans, "gt_topic": request.gt_topic}
        row = _run_subprocess(spec)
        row.update({"sequence": name, "source": path,
                    "label": method_label(method, request.checkpoint, bool(row.get("refine")))})
        if "error" not in row:
            row["metrics"] = evaluate_run(poses, path, request.gt_topic)
            row["poses"] = str(poses)
        else:
            LOG.error("%s on %s failed: %s", method, name, row["error"])
        rows.append(row)
    return rows


__all__ = ["METHODS", "OPT_IN_METHODS", "DEFAULT_SIMS", "REAL_SET", "SimSpec", "CompareRequest", "parse_sequence",
           "ensure_simulated", "table_rows", "HEADER", "format_table", "method_label", "run_compare"]

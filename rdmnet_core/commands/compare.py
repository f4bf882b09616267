"""``rdmnet compare``: this product against KISS-ICP on the same sequences, one table; and the scaling sweeps.

Examples::

    rdmnet compare                                   # default set: simulated HDL-64E and VLP-16 (500 scans each)
                                                     # + the real KITTI seq 09 frames; methods rdmnet, icp, kiss-icp
    rdmnet compare --methods icp kiss-icp --sim hdl64:kitti-00:100 --no-real
    rdmnet compare --sequence mydrive=/data/kitti/08 --methods rdmnet kiss-icp --checkpoint model.pth --device cuda
    rdmnet compare --scaling --plot-dir docs/img     # latency / memory vs points per scan and vs superpoints

*scans/s* is wall time; *CPU ms/scan* is the CPU time of the process per scan (all its threads), the figure that
survives a shared machine. Every (sequence, method) runs in its own Python subprocess: the peak memory (``VmHWM``) of one method is not
hidden by another's, and a crash of one method is a row with its error, not a lost table. Timing covers the
odometry step of every scan (``OdometryEngine.process`` / ``KissICP.register_frame``), not reading the files, so
both methods are timed on the same work. Metrics come from :mod:`rdmnet_core.evaluation` against the sequence's
ground truth (LiDAR frame): KITTI drift over 100..800 m segments, ATE after SE(3) alignment, end-pose error.

Methods: ``rdmnet`` (the product: RDMNet keyframe registration, needs a checkpoint; default the shipped model),
``icp`` (the same odometry engine with the small_gicp GICP registrar, the classical baseline), ``kiss-icp``,
``genz-icp`` (its KITTI preset). ``--suite hard`` runs the hard-case suite of :mod:`rdmnet_core.commands.suites` instead.
Simulated sequences are written once into ``--work-dir`` with ``rdmnet simulate`` and reused when their
parameters match.
"""
from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from ..comparison import evaluate_run, run_method  # noqa: F401 - the library side of this command
from ..resources import SharedDataError, WorkerError, add_shared_argument, run_worker, shared_data

LOG = logging.getLogger("rdmnet.compare")

METHODS = ("rdmnet", "icp", "kiss-icp", "genz-icp")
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--methods", nargs="+", choices=METHODS, default=None,
                   help="methods to run (default: all)")
    p.add_argument("--suite", choices=("hard",), help="run a named suite of sequences instead (hard: low rate, "
                   "gaps at turns, highway, sharp turns, VLP-16, restarted stream; rdmnet_core.commands.suites)")
    p.add_argument("--sim", action="append", default=None, metavar="SENSOR:TRAJECTORY:SCANS[:SEED]",
                   help=f"simulated sequence (repeatable; default {' and '.join(DEFAULT_SIMS)})")
    p.add_argument("--no-sim", action="store_true", help="no simulated sequences")
    p.add_argument("--sequence", action="append", default=[], metavar="NAME=PATH",
                   help="also a recorded sequence with ground truth (KITTI folder, or bag with --gt-topic)")
    p.add_argument("--gt-topic", help="nav_msgs/Odometry ground-truth topic of bag sequences")
    p.add_argument("--no-real", action="store_true",
                   help=f"skip the real KITTI frames (data/{REAL_SET} of the shared folder, which they need)")
    add_shared_argument(p)
    p.add_argument("--work-dir", type=Path, default=Path("compare_work"),
                   help="simulated sequences and per-run poses (default ./compare_work)")
    p.add_argument("--max-scans", type=int, help="stop each run after this many scans")
    p.add_argument("--checkpoint", help="RDMNet weights for the rdmnet method (default: the shipped model)")
    p.add_argument("--config", help="engine YAML for rdmnet / icp (default config/odometry.yaml)")
    p.add_argument("--device", default="auto", help="torch device of the rdmnet method: auto, cpu, cuda[:N]")
    p.add_argument("--threads", type=int, default=0,
                   help="threads per method (torch, GICP, KISS-ICP); 0 = each method's own default")
    p.add_argument("--json", type=Path, help="write every row (with all metrics) to this JSON file")
    p.add_argument("--markdown", type=Path, help="also write the table as Markdown to this file")
    g = p.add_argument_group("scaling (--scaling): latency / memory of one registration")
    g.add_argument("--scaling", action="store_true", help="run the scaling sweeps instead of the odometry table")
    g.add_argument("--points", type=int, nargs="+", default=[10000, 30000, 60000, 120000],
                   help="raw points per scan (default 10000 30000 60000 120000)")
    g.add_argument("--superpoints", type=int, nargs="+", default=[250, 500, 1000, 2000],
                   help="superpoints per scan (default 250 500 1000 2000)")
    g.add_argument("--scaling-methods", nargs="+", choices=("rdmnet", "icp"), default=["rdmnet", "icp"],
                   help="registrars of the points sweep (the superpoint sweep is RDMNet's)")
    g.add_argument("--model-config", default="rdmnet_kitti.yaml",
                   help="architecture timed with random weights when no --checkpoint is given")
    g.add_argument("--runs", type=int, default=3, help="timed registrations per point (median; default 3)")
    g.add_argument("--plot-dir", type=Path, default=Path("."), help="where the two PNG plots go")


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


def _fmt(v: Optional[float], spec: str) -> str:
    return "-" if v is None or not np.isfinite(v) else format(v, spec)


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
            r["sequence"], r["label"], str(r["scans_in"]), _fmt(m.get("path_length_m"), ".0f"),
            _fmt(drift.get("trans_percent"), ".2f"), _fmt(drift.get("rot_deg_per_100m"), ".3f"),
            _fmt((m.get("ate") or {}).get("rmse_m"), ".3f"),
            f"{_fmt(end.get('trans_m'), '.3f')} / {_fmt(end.get('rot_deg'), '.3f')}",
            _fmt(r["scans_per_s"], ".1f"), _fmt(r.get("cpu_ms_per_scan"), ".0f"), _fmt(r["peak_rss_mb"], ".0f"),
            f"{r.get('device', '')}, {r.get('threads') or 'default'} threads"])
    return out


HEADER = ["sequence", "method", "scans", "path m", "drift %", "drift deg/100m", "ATE m", "end err m / deg",
          "scans/s", "CPU ms/scan", "peak MB", "device"]


def format_table(rows: List[Dict[str, Any]], markdown: bool = False) -> str:
    body = table_rows(rows)
    if markdown:
        lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in body]) + "\n"
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(HEADER)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*HEADER)] + [fmt.format(*r) for r in body]) + "\n"


def method_label(method: str, checkpoint: Optional[str], refine: bool = False) -> str:
    if method == "rdmnet":
        label = f"rdmnet ({Path(checkpoint).name})" if checkpoint else "rdmnet (shipped model)"
        return label + (" + GICP refine" if refine else "")
    if method == "icp":
        return "icp (this engine + GICP)"
    from ..peers import genz_icp_version, kiss_icp_version

    if method == "genz-icp":
        return f"genz-icp {genz_icp_version() or '(not installed)'}"
    return f"kiss-icp {kiss_icp_version() or '(not installed)'}"


def run_compare(args) -> List[Dict[str, Any]]:
    """All (sequence, method) rows of the comparison table, metrics included."""
    from tqdm import tqdm

    work: Path = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    sequences: List[tuple] = []
    if not args.no_sim:
        for text in (args.sim or DEFAULT_SIMS):
            spec = SimSpec.parse(text)
            sequences.append((spec.name, str(ensure_simulated(spec, work, shared=args.shared))))
    for text in args.sequence:
        name, sep, path = text.partition("=")
        if not sep or not path:
            raise ValueError(f"--sequence {text!r}: expected NAME=PATH")
        sequences.append((name, path))
    if not args.no_real:
        try:
            real = shared_data(REAL_SET, args.shared)
        except SharedDataError as exc:
            raise SharedDataError(f"the real KITTI frames: {exc} (or pass --no-real)") from exc
        sequences.append(("kitti09-frames10-14 (real)", str(real)))
    rows: List[Dict[str, Any]] = []
    jobs = [(s, m) for s in sequences for m in args.methods]
    for (name, path), method in tqdm(jobs, desc="compare", unit="run"):
        poses = work / "runs" / f"{name.split()[0]}__{method}.tum"
        poses.parent.mkdir(parents=True, exist_ok=True)
        spec = {"method": method, "source": path, "poses": str(poses), "checkpoint": args.checkpoint,
                "config": args.config, "device": args.device, "threads": args.threads,
                "max_scans": args.max_scans, "gt_topic": args.gt_topic}
        row = _run_subprocess(spec)
        row.update({"sequence": name, "source": path,
                    "label": method_label(method, args.checkpoint, bool(row.get("refine")))})
        if "error" not in row:
            row["metrics"] = evaluate_run(poses, path, args.gt_topic)
            row["poses"] = str(poses)
        else:
            LOG.error("%s on %s failed: %s", method, name, row["error"])
        rows.append(row)
    return rows


def main(args) -> int:
    if args.suite:
        from .suites import run_suite_command

        return run_suite_command(args, run_compare, format_table)
    if args.methods is None:
        args.methods = list(METHODS)
    if args.scaling:
        from ..scaling import run_scaling

        try:
            return run_scaling(args)
        except SharedDataError as exc:
            LOG.error("%s", exc)
            return 2
    from ..provenance import provenance

    prov = provenance(device=args.device, threads=args.threads or None)  # the code and time of this run
    try:
        rows = run_compare(args)
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        LOG.error("%s", exc)
        return 2
    print()
    print(format_table(rows))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(format_table(rows, markdown=True))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        from ..provenance import with_provenance

        args.json.write_text(json.dumps(with_provenance(rows, prov), indent=1, default=str))
        print(f"rows written to {args.json}")
    # Any failed row fails the command (the table above still shows every row): a comparison with a method
    # missing is not the comparison asked for, and scripts / CI must see it.
    return 1 if not rows or any("error" in r for r in rows) else 0



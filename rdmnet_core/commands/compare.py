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
``genz-icp`` (its KITTI preset). ``--suite hard`` runs the hard-case suite of :mod:`rdmnet_core.benchmarks.suites`
instead. Simulated sequences are written once into ``--work-dir`` with ``rdmnet simulate`` and reused when their
parameters match. The work is library code (:mod:`rdmnet_core.benchmarks.compare`); this command parses its options
into a :class:`~rdmnet_core.benchmarks.compare.CompareRequest`.
"""
from __future__ import annotations
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any, Dict, List

from ..benchmarks.compare import (DEFAULT_SIMS, METHODS, OPT_IN_METHODS, REAL_SET, CompareRequest, SimSpec,
                                  format_table, parse_sequence, run_compare)
from ..resources import SharedDataError, add_shared_argument

LOG = logging.getLogger("rdmnet.compare")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--methods", nargs="+", choices=METHODS + OPT_IN_METHODS, default=None,
                   help=f"methods to run (default: all but {', '.join(OPT_IN_METHODS)}, which runs only when named)")
    p.add_argument("--suite", choices=("hard",), help="run a named suite of sequences instead (hard: low rate, "
                   "gaps at turns, highway, sharp turns, VLP-16, restarted stream; rdmnet_core.benchmarks.suites)")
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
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


def compare_request(args) -> CompareRequest:
    """The comparison the options ask for (ValueError for a malformed --sim or --sequence)."""
    return CompareRequest(methods=list(args.methods or METHODS),
                          sims=[] if args.no_sim else [SimSpec.parse(t) for t in (args.sim or DEFAULT_SIMS)],
                          sequences=[parse_sequence(t) for t in args.sequence], real=not args.no_real,
                          shared=args.shared, work_dir=args.work_dir, gt_topic=args.gt_topic,
                          max_scans=args.max_scans, checkpoint=args.checkpoint, config=args.config,
                          device=args.device, threads=args.threads, progress=not args.no_progress)


def _write(args, result: Any, rows: List[Dict[str, Any]], prov: Dict[str, Any], what: str) -> None:
    """--json (``result`` with the provenance ``prov`` of this run) and --markdown (the table of ``rows``)."""
    if args.json:
        from ..provenance import with_provenance

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(with_provenance(result, prov), indent=1, default=str))
        print(f"{what} written to {args.json}")
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(format_table(rows, markdown=True))


def main(args) -> int:
    if args.scaling and not args.suite:
        from ..scaling import run_scaling

        if args.methods is None:
            args.methods = list(METHODS)
        try:
            return run_scaling(args)
        except SharedDataError as exc:
            LOG.error("%s", exc)
            return 2
    from ..provenance import provenance

    prov = provenance(device=args.device, threads=args.threads or None)  # the code and time of this run
    try:
        request = compare_request(args)
        if args.suite:
            from ..benchmarks.suites import run_suite

            result = run_suite(args.suite, request)
            rows = result["rows"]
        else:
            result = rows = run_compare(request)
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        LOG.error("%s", exc)
        return 2
    print()
    print(format_table(rows))
    if args.suite:
        print(json.dumps(result["gap_summary"], indent=1))
    _write(args, result, rows, prov, "suite" if args.suite else "rows")
    # Any failed row fails the command (the table above still shows every row): a comparison with a method
    # missing is not the comparison asked for, and scripts / CI must see it; a suite likewise (both of its tables
    # are printed first).
    return 1 if not rows or any("error" in r for r in rows) else 0

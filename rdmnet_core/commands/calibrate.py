"""``rdmnet calibrate``: fit the network's confidence on held-out pairs and store it in the model file.

    rdmnet calibrate MODEL.pth --sequence real00_val --sequence sim_val07 --output MODEL_calibrated.pth \\
        --json calibration.json

Every pair of each sequence (KITTI rule at ``--distance``, started every ``--stride`` frames) is registered in both
directions with no initial guess. A pair is right when RRE < 5 deg and RTE < 2 m. The logistic confidence of
:mod:`rdmnet_core.calibration` is fitted on all pairs; its AUROC is 5-fold cross-validated, and the threshold keeps
``--keep`` of the right answers. The output model is the input plus a ``calibration`` entry (and the report in its
provenance); ``rdmnet info`` prints it. Use sequences that did not train the model, with failures among them.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

LOG = logging.getLogger("rdmnet.calibrate")

EPILOG = """exit status: 0 written; 2 bad input (no sequence with ground truth, too few pairs or no wrong answer)"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", type=Path, help="model file to calibrate (e.g. an `rdmnet export` output)")
    p.add_argument("--sequence", action="append", required=True, metavar="DIR",
                   help="held-out KITTI-layout folder with ground truth (repeatable)")
    p.add_argument("--output", type=Path, required=True, help="calibrated model file to write")
    p.add_argument("--json", type=Path, default=None, help="write the report (every pair) here")
    p.add_argument("--distance", type=float, nargs="+", default=[10.0], help="pair distances, m (default 10)")
    p.add_argument("--stride", type=int, default=1, help="start a pair every N frames (default 1)")
    p.add_argument("--max-pairs", type=int, default=0, help="per sequence, direction and distance (0 = all)")
    p.add_argument("--keep", type=float, default=0.99, help="share of right answers the threshold keeps")
    p.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda, cuda:N")
    p.add_argument("--no-progress", action="store_true")


def _load(path: Path):
    from ..evaluation import interpolate_poses
    from ..sources.kitti import KittiSource

    src = KittiSource(path)
    if src.ground_truth is None:
        raise ValueError(f"{path}: no ground truth (poses.txt + calib.txt)")
    scans = list(src)
    ok, poses = interpolate_poses(src.ground_truth.stamps_ns, src.ground_truth.poses,
                                  np.array([s.stamp_ns for s in scans], np.int64))
    keep = np.flatnonzero(ok)
    return [scans[i] for i in keep], poses[keep]


def main(args) -> int:
    import torch

    from ..calibration import fit_calibration, overlapping_pairs, score_pairs, summarize_rows
    from ..checkpoints import CheckpointError, load_checkpoint_object
    from ..registration import Registrar

    try:
        registrar = Registrar.from_checkpoint(args.checkpoint, device=args.device)
    except (FileNotFoundError, CheckpointError) as exc:
        LOG.error("%s", exc)
        return 2
    registrar.calibration = None  # the raw features are what is calibrated
    # One network pass per pair in the order given: what the engine's gate sees (it orders its pairs itself), and
    # both orders of every pair below, so the failures of the order the network was not trained on are examples
    # of wrong answers. A symmetric registrar picks between two such passes by this same probability.
    registrar = registrar.ordered()
    rows = []
    for seq in args.sequence:
        name = Path(seq).name
        try:
            scans, poses = _load(Path(seq))
        except (FileNotFoundError, ValueError) as exc:
            LOG.error("%s", exc)
            return 2
        for d in args.distance:
            fwd = overlapping_pairs(poses, d, args.stride)[:args.max_pairs or None]
            pairs = fwd + [(b, a) for a, b in fwd]
            LOG.info("%s: %d pairs at %g m (both directions)", name, len(pairs), d)
            rows += score_pairs(scans, poses, pairs, registrar, f"{name}@{d:g}m", progress=not args.no_progress)
    labels = [r["right"] for r in rows if r["scores"]]
    feats = [r["scores"] for r in rows if r["scores"]]
    try:
        cal = fit_calibration(feats, labels, keep=args.keep, sets=[str(Path(s).name) for s in args.sequence])
    except ValueError as exc:
        LOG.error("%s", exc)
        return 2
    for r in rows:
        r["calibrated"] = cal.probability(r["scores"]) if r["scores"] else 0.0
    by = {}
    for r in rows:
        for key in (r["set"], f"{r['set']} {r['direction']}", f"all {r['direction']}"):
            by.setdefault(key, []).append(r)
    summary = {k: summarize_rows(v) for k, v in sorted(by.items())}
    summary["all"] = summarize_rows(rows)
    accepted = [r for r in rows if r["calibrated"] >= cal.threshold]
    gate = {"threshold": cal.threshold, "kept_right": sum(r["right"] for r in accepted) / max(1, sum(labels)),
            "wrong_passed": sum(not r["right"] for r in accepted) / max(1, len(labels) - sum(labels))}
    report = {"checkpoint": str(args.checkpoint), "calibration": cal.to_dict(), "summary": summary, "gate": gate,
              "raw_confidence_auroc": _raw_auroc(rows), "rows": rows}

    obj = dict(load_checkpoint_object(args.checkpoint))
    obj["calibration"] = cal.to_dict()
    prov = dict(obj.get("provenance") or {})
    prov["calibration_report"] = {"summary": summary, "gate": gate, "sets": cal.sets, "pairs": cal.pairs,
                                  "distances_m": list(args.distance), "stride": args.stride}
    obj["provenance"] = prov
    args.output.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.output.with_name(args.output.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(args.output)
    Registrar.from_checkpoint(args.output, device="cpu")  # it must load as users will load it
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    print(format_report(report))
    print(f"wrote {args.output}")
    return 0


def _raw_auroc(rows) -> float:
    from ..calibration import auroc

    return auroc([r["confidence"] for r in rows], [r["right"] for r in rows])


def format_report(report) -> str:
    cal = report["calibration"]
    lines = [f"{'set':40s} {'pairs':>5s} {'RR':>7s} {'RRE deg':>8s} {'RTE cm':>7s}"]
    for k, m in report["summary"].items():
        if m.get("pairs"):
            lines.append(f"{k:40s} {m['pairs']:5d} {100 * m['rr']:6.1f}% {m['rre_deg']:8.3f} {100 * m['rte_m']:7.1f}")
    fa = ", ".join(f"{k} {v:.3f}" for k, v in cal["feature_auroc"].items())
    lines += [f"confidence AUROC {cal['auroc']:.3f} (5-fold cross-validated; in-sample {cal['auroc_in_sample']:.3f}; "
              f"raw inlier confidence {report['raw_confidence_auroc']:.3f}; each feature: {fa})",
              f"threshold {cal['threshold']:.3f} keeps {100 * report['gate']['kept_right']:.1f} % of the right "
              f"answers and passes {100 * report['gate']['wrong_passed']:.1f} % of the wrong ones "
              f"({cal['pairs']} pairs, {cal['right']} right)"]
    return "\n".join(lines)

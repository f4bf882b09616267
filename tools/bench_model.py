#!/usr/bin/env python3
"""The network alone against the model targets: each model on the same raw pair sets, no refinement, no initial
guess, every pair registered in both directions (``rdmnet evaluate --pairs --direction both`` of each set, real
sets against the benchmark's ICP-refined ground truth with ``--gt-icp``).

    python tools/bench_model.py --model "shipped=rdmnet_core/weights/rdmnet_default.pth" [--model NAME=PATH ...] \\
        --set "NAME=DIR[=OPTIONS]" [--set ...] --json docs/results/model_targets.json

OPTIONS (comma-separated, optional): ``gap=K`` pairs every K frames instead of the 10 m KITTI rule,
``all`` every (i, j > i) pair, ``icp`` ICP-refined ground truth (real scans), ``held-out`` / ``trained`` what the
set was for the models (a label for the table).
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from typing import Any, Dict, List

from rdmnet_core.benchmarks.pairs import PairSetRequest, run_pair_set
from rdmnet_core.provenance import provenance, with_provenance


def score(path: str, checkpoint: str, options: List[str], device: str) -> Dict[str, Any]:
    # gt_mode: what the set's options say, whatever evaluate's default for the folder
    request = PairSetRequest(path, registrar="rdmnet", checkpoint=checkpoint, direction="both", device=device,
                             progress=False, gt_mode="icp" if "icp" in options else "recorded")
    for opt in options:
        if opt.startswith("gap="):
            request.pair_gap = int(opt[4:])
        elif opt == "all":
            request.all_pairs = True
    m = run_pair_set(request)
    keep = ("pairs", "rr", "rre_deg", "rte_m", "translation_bias_m", "ir", "fmr", "seconds_per_pair", "gt", "rule",
            "gt_icp_correction", "pair_indices")
    out = {k: m[k] for k in keep if k in m}
    out["directions"] = m["directions"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", default=[], metavar="NAME=PATH")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=DIR[=OPTIONS]")
    ap.add_argument("--merge", action="append", default=[], metavar="JSON",
                    help="instead: join the models of earlier result files of this tool (same sets, by name)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    if a.merge:
        return merge(a.merge, a.json)
    if not a.model or not a.set:
        ap.error("give --model and --set (or --merge)")
    logging.basicConfig(level=logging.WARNING)
    prov = provenance(device=a.device)
    models = [dict(zip(("name", "path"), m.split("=", 1))) for m in a.model]
    sets = []
    for text in a.set:
        name, path, *opts = text.split("=", 2)
        options = opts[0].split(",") if opts else []
        entry = {"name": name, "path": path, "options": options, "models": {}}
        for m in models:
            t0 = time.perf_counter()
            r = score(path, m["path"], options, a.device)
            r["wall_s"] = time.perf_counter() - t0
            entry["models"][m["name"]] = r
            d = r["directions"]
            print(f"{name} | {m['name']}: both {100 * r['rr']:.1f} % / {r['rre_deg']:.3f} deg / "
                  f"{100 * r['rte_m']:.1f} cm (bias {100 * r['translation_bias_m']:+.1f} cm); forward "
                  f"{100 * d['forward']['rr']:.1f} %, reverse "
                  f"{100 * d['reverse']['rr']:.1f} %", flush=True)
        sets.append(entry)
    with open(a.json, "w") as fh:
        json.dump(with_provenance({"models": models, "sets": sets}, prov), fh, indent=1)
    return 0


def merge(files: List[str], out: str) -> int:
    """One result file with every model of ``files`` on the sets of the first (each run keeps its provenance)."""
    runs = [json.load(open(f)) for f in files]
    first = runs[0]
    for run in runs[1:]:
        names = {s["name"]: s for s in run["sets"]}
        missing = [s["name"] for s in first["sets"] if s["name"] not in names]
        if missing:
            raise SystemExit(f"sets {missing} are not in every file")
        for s in first["sets"]:
            s["models"].update(names[s["name"]]["models"])
        first["models"] += run["models"]
    first["merged_runs"] = [{"file": f, "provenance": r.get("provenance")} for f, r in zip(files, runs)]
    with open(out, "w") as fh:
        json.dump(first, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

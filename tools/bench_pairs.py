#!/usr/bin/env python3
"""Same-set pair table: raw ~10 m pairs, no initial guess, the network (model only and GICP-refined) and GICP alone
on the very same pairs (rdmnet_core.suites.same_set_pairs, i.e. ``rdmnet evaluate --pairs`` of each registrar).

    python tools/bench_pairs.py --set NAME=DIR[=DESCRIPTION] [--set ...] [--all-pairs-set NAME=DIR[=DESCRIPTION]]
        --json pairs_same_set.json

--all-pairs-set scores every (i, j > i) pair of a short sequence instead (the five real KITTI 09 frames of
``../shared/data``, 0.4-1.6 m apart).

DIR: a KITTI-layout folder with ground truth, e.g. the held-out simulation of the README
(``rdmnet simulate --output sim/k08 --trajectory kitti-08 --seed 208 --scans 300 --stride 2 --motion-distortion
--no-bag``) or the real KITTI seq 00 scans (``python ../shared/data/kitti00_keyframes_000-099/expand.py DIR``).
"""
from __future__ import annotations

import argparse
import json
import logging

from rdmnet_core.provenance import provenance, with_provenance
from rdmnet_core.benchmarks.suites import same_set_pairs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=DIR[=DESCRIPTION]",
                    help="a sequence scored by the KITTI pair rule at --distance")
    ap.add_argument("--all-pairs-set", action="append", default=[], metavar="NAME=DIR[=DESCRIPTION]",
                    help="a short sequence scored on every (i, j > i) pair")
    ap.add_argument("--distance", type=float, default=10.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    if not a.set and not a.all_pairs_set:
        ap.error("give at least one --set or --all-pairs-set")
    logging.basicConfig(level=logging.WARNING)
    prov = provenance(device=a.device)
    sets = []
    for text, all_pairs in [(t, False) for t in a.set] + [(t, True) for t in a.all_pairs_set]:
        name, path, *desc = text.split("=", 2)
        sets.append(same_set_pairs(path, name, desc[0] if desc else name, a.distance, a.device,
                                   all_pairs=all_pairs))
        for r in sets[-1]["registrars"]:
            print(name, json.dumps({k: r[k] for k in ("label", "pairs", "rr_pct", "rre_deg", "rte_m")}))
    with open(a.json, "w") as fh:
        json.dump(with_provenance({"distance_m": a.distance, "sets": sets}, prov), fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""Gap suite of engine v2: where a motion prior fails and the network must re-localise.

From a KITTI-layout sequence with ground truth (e.g. ``rdmnet simulate`` output at 10 Hz), build streams with:
  * ``gap``: 1-2 s of scans removed at the sharpest turns (the vehicle turns while nothing arrives);
  * ``jump_forward``: at a turn, every later stamp moves 100 s forward (with the scans of a 1 s gap removed);
  * ``restart``: mid-drive the stamps restart from the first stamp (a restarted driver), scans of 1 s removed.
Each stream is run through the default engine (GICP tracking + the shipped network), the engine with GICP only and
KISS-ICP. For every gap the error is that of the relative pose from the last scan before the gap to the scan
``--after`` scans after it (default 5), against ground truth: "recovered" means within 0.5 m / 1 deg.
The streams and the scoring live in :mod:`rdmnet_core.suites` (also used by ``rdmnet compare --suite hard``).

    python tools/bench_gaps.py SEQ [SEQ ...] --json gaps.json [--gaps 4] [--methods rdmnet icp kiss-icp]
"""
from __future__ import annotations

import argparse
import json
import sys

from rdmnet_core.provenance import portable_command, with_provenance
from rdmnet_core.benchmarks.suites import gap_rows, gap_summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--kinds", nargs="+", default=["gap", "jump_forward", "restart"])
    ap.add_argument("--methods", nargs="+", default=["rdmnet", "icp", "kiss-icp"])
    ap.add_argument("--gaps", type=int, default=4, help="gaps per stream (at the sharpest turns)")
    ap.add_argument("--gap-s", type=float, nargs="+", default=[1.0, 2.0], help="gap lengths, one stream each")
    ap.add_argument("--after", type=int, default=5, help="scans after the gap at which the error is measured")
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    rows = []
    for path in a.sequences:
        rows += gap_rows(path, a.kinds, a.methods, a.gaps, a.gap_s, a.after)
    for row in rows:
        print(json.dumps(row))
    summary = gap_summary(rows, a.methods)
    print(json.dumps(summary, indent=1))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(with_provenance({"command": portable_command(sys.argv), "summary": summary, "rows": rows}), fh,
                      indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

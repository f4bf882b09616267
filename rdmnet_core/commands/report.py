"""``rdmnet report``: regenerate the README's and docs/BENCHMARKS.md's result tables from docs/results/*.json.

Only the blocks between ``<!-- report:NAME -->`` and ``<!-- /report -->`` are rewritten. ``--check`` writes
nothing and exits 1 when a committed block differs from what the committed JSON gives (with the diff).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

EPILOG = __doc__


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..report import DOCS, REPO

    p.add_argument("files", nargs="*", default=list(DOCS), help=f"Markdown files under --root (default: {' '.join(DOCS)})")
    p.add_argument("--root", type=Path, default=REPO, help="repository root (default: this checkout)")
    p.add_argument("--results", type=Path, help="result folder (default ROOT/docs/results)")
    p.add_argument("--check", action="store_true", help="only compare; exit 1 when a generated block is stale")


def main(args) -> int:
    from ..report import ReportError, run_report

    try:
        ok, msgs = run_report(args.root, args.files, args.results, check=args.check)
    except (ReportError, FileNotFoundError) as exc:
        print(f"rdmnet report: {exc}", file=sys.stderr)
        return 2
    for m in msgs:
        print(m)
    return 0 if ok or not args.check else 1

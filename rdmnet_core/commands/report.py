"""``rdmnet report``: regenerate the result tables of README.md and docs/*.md from docs/results/*.json.

Only the blocks between ``<!-- report:NAME -->`` and ``<!-- /report -->`` are rewritten. ``--check`` writes
nothing and exits 1 when a committed block differs from what the committed JSON gives (with the diff). The
repository is ``--repo DIR`` or the checkout holding the current directory (not where the package is installed).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

EPILOG = __doc__


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="*", help="Markdown files relative to --repo (default: README.md and docs/*.md)")
    p.add_argument("--repo", "--root", dest="repo", type=Path,
                   help="the checkout (default: the one holding the current directory)")
    p.add_argument("--results", type=Path, help="result folder (default REPO/docs/results)")
    p.add_argument("--check", action="store_true", help="only compare; exit 1 when a generated block is stale")


def main(args) -> int:
    from ..report import ReportError, find_repo, run_report

    try:
        root = find_repo(args.repo) if args.repo is not None else find_repo()
        ok, msgs = run_report(root, args.files or None, args.results, check=args.check)
    except (ReportError, FileNotFoundError) as exc:
        print(f"rdmnet report: {exc}", file=sys.stderr)
        return 2
    for m in msgs:
        print(m)
    return 0 if ok or not args.check else 1

"""The block names and their renderers, and rewriting (or checking) the blocks of the Markdown files."""
from __future__ import annotations

import difflib
import re
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from .core import BLOCK_RE, RESULTS, ReportError, doc_files, find_repo
from .deskew_tables import render_deskew, render_deskew_cost, render_deskew_default, render_deskew_smooth
from .engine_tables import render_engine_v2_compare, render_engine_v2_gaps, render_engine_v3_compare, \
    render_hard_suite, render_headline


from .model_tables import render_calibration, render_model_targets, render_model_targets_per_cloud, \
    render_network_latency, render_pairs_same_set, render_training_validation


from .runtime_tables import render_cpu_budget, render_fleet_on_paper, render_fleet_throughput, \
    render_node_realtime, render_scaling_points, render_scaling_superpoints

RENDERERS: Dict[str, Callable[[Path], List[str]]] = {
    "engine_v2_compare": render_engine_v2_compare,
    "engine_v3_compare": render_engine_v3_compare,
    "headline": render_headline,
    "deskew": render_deskew,
    "deskew_smooth": render_deskew_smooth,
    "deskew_default": render_deskew_default,
    "deskew_cost": render_deskew_cost,
    "calibration": render_calibration,
    "engine_v2_gaps": render_engine_v2_gaps,
    "node_realtime": render_node_realtime,
    "network_latency": render_network_latency,
    "cpu_budget": render_cpu_budget,
    "training_validation": render_training_validation,
    "hard_suite": render_hard_suite,
    "pairs_same_set": render_pairs_same_set,
    "model_targets": render_model_targets,
    "model_targets_per_cloud": render_model_targets_per_cloud,
    "scaling_points": render_scaling_points,
    "scaling_superpoints": render_scaling_superpoints,
    "fleet_throughput": render_fleet_throughput,
    "fleet_on_paper": render_fleet_on_paper,
}


# ------------------------------------------------------------------------------------------------- rewriting
def render(name: str, results: Path) -> List[str]:
    if name not in RENDERERS:
        raise ReportError(f"unknown report block {name!r}; known: {', '.join(sorted(RENDERERS))}")
    return RENDERERS[name](results)


def regenerate(text: str, results: Path) -> Tuple[str, List[str]]:
    """``text`` with every report block rewritten from ``results``; and the block names found."""
    names: List[str] = []

    def sub(m: "re.Match[str]") -> str:
        indent, name = m.group("indent"), m.group("name")
        names.append(name)
        body = "".join(indent + line + "\n" if line else "\n" for line in render(name, results))
        return f"{indent}<!-- report:{name} -->\n{body}{indent}<!-- /report -->"

    new = BLOCK_RE.sub(sub, text)
    opened = text.count("<!-- report:")
    if opened != len(names):
        raise ReportError(f"{opened} report markers opened but {len(names)} closed with <!-- /report -->")
    return new, names


def run_report(root: Optional[Path] = None, files: Optional[Sequence[str]] = None, results: Optional[Path] = None,
               check: bool = False) -> Tuple[bool, List[str]]:
    """Regenerate (or with ``check`` only compare) the blocks of ``files`` (default :func:`doc_files`) under
    ``root`` (default :func:`find_repo` of the current directory); (all up to date, messages: one per file, with
    a unified diff for each file that differs)."""
    root = find_repo() if root is None else Path(root)
    files = list(files) if files else doc_files(root)
    results = results or (root / RESULTS)
    ok, msgs = True, []
    for rel in files:
        path = root / rel
        if not path.is_file():
            raise ReportError(f"{path} is missing (files are relative to the repository {root})")
        old = path.read_text()
        new, names = regenerate(old, results)
        if new == old:
            msgs.append(f"{rel}: {len(names)} generated blocks up to date")
            continue
        ok = False
        if check:
            diff = "".join(difflib.unified_diff(old.splitlines(True), new.splitlines(True), f"{rel} (committed)",
                                                f"{rel} (from {results})"))
            msgs.append(f"{rel}: generated blocks differ from the results (run `rdmnet report`):\n{diff}")
        else:
            path.write_text(new)
            msgs.append(f"{rel}: rewrote {len(names)} generated blocks")
    return ok, msgs

"""Odometry tables: the engine against its peers per sequence (README headline, engine v2 / v3), the gap streams'
recoveries and the hard suite."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ..provenance import result_rows
from ..tables import fmt, md_table
from .core import LOST_PERCENT, METHOD_TITLES, _drift, ate, drift_cell, load, source_line


# ------------------------------------------------------------------------------------------------- odometry tables
def odometry_table(rows: List[Dict[str, Any]], labels: Dict[str, str], methods: Sequence[str],
                   titles: Sequence[str]) -> List[str]:
    """One line per sequence: drift % (deg/100 m) of each method (the lowest in bold), ATE and CPU ms/scan of the
    first two methods, path length."""
    by: Dict[Tuple[str, str], Dict[str, Any]] = {(r["sequence"], r["method"]): r for r in rows}
    order: List[str] = []
    for r in rows:
        if r["sequence"] not in order:
            order.append(r["sequence"])
    header = ["sequence", "path m"] + [f"{t} drift % (deg/100 m)" for t in titles] + \
        [f"{titles[0]} ATE m", f"{titles[1]} ATE m", f"{titles[0]} CPU ms/scan", f"{titles[1]} CPU ms/scan"]
    out = []
    for seq in order:
        cells = [by.get((seq, m)) for m in methods]
        drifts = [_drift(c)[0] for c in cells]
        finite = [d for d in drifts if d is not None]
        best = min(finite) if finite else None
        path = next((((c.get("metrics") or {}).get("path_length_m")) for c in cells if c and "error" not in c), None)
        cpu = [c.get("cpu_ms_per_scan") if c and "error" not in c else None for c in cells[:2]]
        out.append([labels.get(seq, seq), fmt(path, ".0f")] +
                   [drift_cell(c, best is not None and d is not None and d == best and len(finite) > 1)
                    for c, d in zip(cells, drifts)] +
                   [fmt(ate(cells[0]), ".3f"), fmt(ate(cells[1]), ".3f"), fmt(cpu[0], ".0f"), fmt(cpu[1], ".0f")])
    return md_table(header, out)


ENGINE_V2_LABELS = {
    "k06_10hz": "KITTI 06 path, 10 Hz, 250 scans",
    "k06_1.25hz": "same path, 1.25 Hz (~9 m between scans), 35 scans",
    "k06_1.25hz_os1": "same path, 1.25 Hz, OS1-64",
    "k06_10hz_vlp16": "same path, 10 Hz, VLP-16",
    "k01_2.5hz": "KITTI 01 highway, 2.5 Hz (~9-11 m between scans), 60 scans",
    "real00": "real00, ~1.8 m spacing, 100 scans",
    "real00_every5": "real00 every 5th, ~9 m spacing, 20 scans",
    "real00_vc": "real00, elevation +0.22 deg (tools/kitti_elevation_correction.py)",
    "real00_every5_vc": "real00 every 5th, elevation +0.22 deg",
}


def render_engine_v2_compare(results: Path) -> List[str]:
    data = load(results, "engine_v2_compare.json")
    methods = ["rdmnet", "icp", "kiss-icp"]
    return [source_line(["engine_v2_compare.json"], [data]), ""] + \
        odometry_table(result_rows(data), ENGINE_V2_LABELS, methods, [METHOD_TITLES[m] for m in methods])


def render_engine_v3_compare(results: Path) -> List[str]:
    data = load(results, "engine_v3_compare.json")
    methods = ["rdmnet", "icp", "kiss-icp"]
    return [source_line(["engine_v3_compare.json"], [data]), ""] + \
        odometry_table(result_rows(data), ENGINE_V2_LABELS, methods, [METHOD_TITLES[m] for m in methods])


# The README's headline: the default against every peer named by the issue. A peer with no row in the file gets
# "not yet run" in its cell (MAD-ICP is an opt-in build, tools/install_mad_icp.sh, run on its own), so a missing
# benchmark is visible, not omitted.
HEADLINE_METHODS = (("rdmnet", "default"), ("icp", "engine + GICP"), ("kiss-icp", "KISS-ICP"),
                    ("genz-icp", "GenZ-ICP"), ("mad-icp", "MAD-ICP"))


HEADLINE_LABELS = {  # self-contained names: the headline table stands alone on the README's first page
    "k06_10hz": "sim HDL-64E, KITTI 06 path, 10 Hz",
    "k06_1.25hz": "sim HDL-64E, KITTI 06 path, 1.25 Hz (~9 m steps)",
    "k01_2.5hz": "sim HDL-64E, KITTI 01 highway, 2.5 Hz (~10 m steps)",
    "k06_10hz_vlp16": "sim VLP-16, KITTI 06 path, 10 Hz",
    "k06_1.25hz_os1": "sim OS1-64, KITTI 06 path, 1.25 Hz",
    "real00": "real KITTI 00, 100 scans (~1.8 m steps)",
    "real00_every5": "real KITTI 00, every 5th scan (~9 m steps)",
    "real00_vc": "the same 100 scans, KITTI's elevation error corrected (+0.22 deg)",
    "real00_every5_vc": "the same every 5th scan, elevation corrected",
}


def render_headline(results: Path) -> List[str]:
    """engine_v3_compare.json as one compact table: KITTI drift % (deg/100 m) of each method per sequence, the
    lowest in bold, and the default's CPU ms per scan."""
    data = load(results, "engine_v3_compare.json")
    mad = load(results, "mad_icp_compare.json")  # MAD-ICP is an opt-in peer (a hand build), run on its own
    rows = result_rows(data) + [r for r in result_rows(mad) if r["method"] == "mad-icp"]
    by = {(r["sequence"], r["method"]): r for r in rows}
    order: List[str] = []
    for r in rows:
        if r["sequence"] not in order:
            order.append(r["sequence"])
    out = []
    for seq in order:
        cells = [by.get((seq, m)) for m, _ in HEADLINE_METHODS]
        drifts = [_drift(c)[0] for c in cells]
        finite = [d for d in drifts if d is not None]
        best = min(finite) if len(finite) > 1 else None
        line = [HEADLINE_LABELS.get(seq, seq)]
        for (method, _), c, d in zip(HEADLINE_METHODS, cells, drifts):
            line.append("not yet run" if c is None else drift_cell(c, d is not None and d == best))
        default = cells[0]
        line.append(fmt(default.get("cpu_ms_per_scan") if default and "error" not in default else None, ".0f"))
        out.append(line)
    header = ["sequence"] + [f"{t} drift % (deg/100 m)" for _, t in HEADLINE_METHODS] + ["default CPU ms/scan"]
    return [source_line(["engine_v3_compare.json", "mad_icp_compare.json"], [data, mad]), ""] + md_table(header, out)


# ------------------------------------------------------------------------------------------------- gap tables
KIND_TITLES = {"gap": "gap", "jump_forward": "stamp jump forward", "restart": "stream restarted"}


def gap_table(rows: List[Dict[str, Any]], methods: Sequence[str], by_length: bool = False) -> List[str]:
    """Recovered / gaps per stream kind (and gap length) and method; last line: recovered %, median error."""
    import numpy as np

    keys: List[Tuple[str, Optional[float]]] = []
    for r in rows:
        k = (r["kind"], r["gap_s"] if by_length else None)
        if k not in keys:
            keys.append(k)
    out = []
    for kind, g in keys:
        cells = []
        for m in methods:
            mine = [r for r in rows if r["method"] == m and r["kind"] == kind and (g is None or r["gap_s"] == g)]
            cells.append(f"{sum(r['recovered'] for r in mine)} / {len(mine)}" if mine else "not run")
        title = KIND_TITLES.get(kind, kind) + (f", {g:g} s" if g is not None else "")
        out.append([title] + cells)
    last = ["all: recovered, median error"]
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        if not mine:
            last.append("not run")
            continue
        pct = 100.0 * sum(r["recovered"] for r in mine) / len(mine)
        rte = [r["rte_m"] for r in mine if r["rte_m"] is not None and math.isfinite(r["rte_m"])]
        rre = [r["rre_deg"] for r in mine if r["rre_deg"] is not None and math.isfinite(r["rre_deg"])]
        err = (f"{_dist(float(np.median(rte)))} / {float(np.median(rre)):.2f} deg" if rte else "no pose after the gap")
        missing = len(mine) - len(rte)
        last.append(f"{pct:.0f} %, {err}" + (f" ({missing} without a pose)" if missing else ""))
    out.append(last)
    return md_table(["stream"] + [METHOD_TITLES.get(m, m) for m in methods], out)


def _dist(m: float) -> str:
    return f"{100 * m:.1f} cm" if m < 1.0 else f"{m:.1f} m"


def render_engine_v2_gaps(results: Path) -> List[str]:
    data = load(results, "engine_v2_gaps.json")
    rows = data["rows"]
    methods = [m for m in METHOD_TITLES if any(r["method"] == m for r in rows)]
    return [source_line(["engine_v2_gaps.json"], [data]), ""] + gap_table(rows, methods)


# ------------------------------------------------------------------------------------------------- hard suite
def hard_table(data: Dict[str, Any], methods: Sequence[str], titles: Sequence[str]) -> List[str]:
    """Per odometry sequence of a suite: what it holds (rate, spacing, turns), then each method's drift % and ATE
    (the lowest ATE in bold), and the CPU time per scan of the first two methods."""
    by = {(r["sequence"], r["method"]): r for r in data["rows"]}
    out = []
    for s in data["sequences"]:
        if s.get("gaps"):
            continue
        st = s.get("stats") or {}
        cells = [by.get((s["name"], m)) for m in methods]
        ates = [ate(c) for c in cells]
        best = min((a for a in ates if a is not None), default=None)
        row = [s["description"],
               f"{st.get('scans', '?')} at {fmt(st.get('rate_hz'), '.2g')} Hz, {fmt(st.get('path_m'), '.0f')} m",
               f"{fmt(st.get('median_spacing_m'), '.1f')} / {fmt(st.get('max_spacing_m'), '.1f')}",
               f"{fmt(st.get('turn_total_deg'), '.0f')} / {fmt(st.get('max_turn_between_scans_deg'), '.0f')}"]
        for c, a in zip(cells, ates):
            if c is None or "error" in c:
                row.append("not run" if c is None else "failed")
                continue
            t, _ = _drift(c)
            drift = "-" if t is None else (f"{t:.1f} (lost)" if t > LOST_PERCENT else f"{t:.2f}")
            cell = f"{drift} / {fmt(a, '.3f')}"
            row.append(f"**{cell}**" if a is not None and a == best else cell)
        row += [fmt(c.get("cpu_ms_per_scan") if c and "error" not in c else None, ".0f") for c in cells[:2]]
        out.append(row)
    header = ["sequence", "scans", "spacing m (median / max)", "turn deg (total / max per step)"] + \
        [f"{t} drift % / ATE m" for t in titles] + [f"{t} CPU ms/scan" for t in titles[:2]]
    return md_table(header, out)


def render_hard_suite(results: Path) -> List[str]:
    data = load(results, "hard_suite.json")
    methods = list(data["methods"])
    labels = {s["name"]: s["description"] for s in data["sequences"]}
    titles = [METHOD_TITLES.get(m, m) for m in methods]
    prov = data.get("provenance") or {}
    lines = [source_line(["hard_suite.json"], [data]) +
             f" Whole suite: {data['wall_s'] / 60:.1f} min wall (`{prov.get('command', 'rdmnet compare --suite hard')}`).",
             ""]
    lines += hard_table(data, methods, titles)
    gap_seq = [s for s in data["sequences"] if s.get("gaps")]
    if gap_seq:
        s = gap_seq[0]
        turns = sorted({round(r["turn_deg"]) for r in data["gap_rows"]})
        lines += ["", f"Gap streams ({s['description']}; the vehicle turns {', '.join(map(str, turns))} deg during "
                      f"the gaps; error {s['after']} scans after the gap, recovered = within 0.5 m / 1 deg):", ""]
        lines += gap_table(data["gap_rows"], methods, by_length=True)
    return lines

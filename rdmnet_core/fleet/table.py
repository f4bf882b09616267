"""The batch summary: one row per log and the totals, as ``batch_summary.json`` and ``batch_summary.md``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List

from ..tables import fmt, md_table
from .logs import SUMMARY_JSON, SUMMARY_MD
from .worker import TIMEOUT


# The columns of batch_summary.md (a row per log; the totals follow the table).
HEADER = ["log", "status", "scans", "registered", "degraded", "skipped", "ATE m", "drift %", "end error %", "wall s",
          "CPU s", "error / skip reasons"]


def markdown_table(table: Dict[str, Any]) -> str:
    body = []
    for r in table["logs"]:
        skips = ", ".join(f"{k}: {v}" for k, v in (r.get("skipped_by_reason") or {}).items())
        notes = "; ".join(x for x in (skips, r.get("error")) if x)
        notes = notes.replace("|", "\\|").replace("\n", " ")
        if len(notes) > 160:
            notes = notes[:157] + "..."
        status = r["status"].replace("_", " ") + (" (done before)" if r.get("resumed") else "")
        # Counts as they are (spec ""), metres / percent / seconds to 3, 2, 1 decimals.
        body.append([r["name"], status, fmt(r.get("scans_in"), ""), fmt(r.get("registered"), ""),
                     fmt(r.get("degraded"), ""), fmt(r.get("skipped_total"), ""), fmt(r.get("ate_m"), ".3f"),
                     fmt(r.get("drift_percent"), ".2f"), fmt(r.get("end_error_percent"), ".2f"),
                     fmt(r.get("wall_s"), ".1f"), fmt(r.get("cpu_s"), ".1f"), notes])
    lines = md_table(HEADER, body)
    t = table["totals"]
    timeouts = f" ({t['timeout']} timed out)" if t.get("timeout") else ""
    lines += ["", f"{t['logs']} logs: {t['ok']} ok, {t['data_lost']} with data lost, {t['failed']} failed{timeouts} "
                  f"({t['resumed']} done before this run). {t['scans_in']} scans, {t['registered']} registered, "
                  f"{t['degraded']} degraded, {t['skipped']} skipped.",
              f"This run: {t['processed_logs']} logs, {t['processed_scans']} scans in {t['wall_s']:.1f} s wall "
              f"({fmt(t['logs_per_minute'])} logs/min, {fmt(t['scans_per_second'])} scans/s), "
              f"{t['cpu_s']:.1f} s CPU in the workers; {t['executor']}."]
    return "\n".join(lines) + "\n"


def build_table(rows: List[Dict[str, Any]], wall_s: float, executor: str, config: Dict[str, Any]) -> Dict[str, Any]:
    fresh = [r for r in rows if not r.get("resumed") and not r.get("interrupted")]  # processed in this run
    processed_scans = sum(int(r.get("scans_in") or 0) for r in fresh)
    totals = {
        "logs": len(rows),
        "ok": sum(r["status"] == "ok" for r in rows),
        "data_lost": sum(r["status"] == "data_lost" for r in rows),
        "failed": sum(r["status"] == "failed" for r in rows),
        "timeout": sum(r.get("reason") == TIMEOUT for r in rows),  # of the failed: stopped by --log-timeout
        "resumed": sum(bool(r.get("resumed")) for r in rows),
        "scans_in": sum(int(r.get("scans_in") or 0) for r in rows),
        "registered": sum(int(r.get("registered") or 0) for r in rows),
        "degraded": sum(int(r.get("degraded") or 0) for r in rows),
        "skipped": sum(int(r.get("skipped_total") or 0) for r in rows),
        "processed_logs": len(fresh),
        "processed_scans": processed_scans,
        "wall_s": wall_s,
        "cpu_s": sum(float(r.get("cpu_s") or 0.0) for r in fresh),
        "logs_per_minute": 60.0 * len(fresh) / wall_s if fresh and wall_s > 0 else None,
        "scans_per_second": processed_scans / wall_s if fresh and wall_s > 0 else None,
        "executor": executor,
    }
    return {"logs": rows, "totals": totals, "config": config}


def write_table(out_root: Path, table: Dict[str, Any]) -> None:
    from ..replay_run import json_safe

    (out_root / SUMMARY_JSON).write_text(json.dumps(json_safe(table), indent=1, default=str, allow_nan=False))
    (out_root / SUMMARY_MD).write_text(markdown_table(table))


def previous_rows(out_root: Path) -> Dict[str, Dict[str, Any]]:
    """Rows of the last batch table in ``out_root`` by log name (for the timings of logs skipped on a rerun)."""
    try:
        data = json.loads((out_root / SUMMARY_JSON).read_text())
        return {r["name"]: r for r in data.get("logs", []) if isinstance(r, dict) and "name" in r}
    except (OSError, ValueError, AttributeError):
        return {}

"""Tables of what running costs: the node in real time, the CPU budget of its engine, scaling with points and
superpoints (``rdmnet compare --scaling``), and fleet throughput with its on-paper arithmetic
(tools/bench_fleet.py)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from ..tables import fmt, md_table
from .core import ReportError, load, source_line


# ------------------------------------------------------------------------------------------------- node realtime
def render_node_realtime(results: Path) -> List[str]:
    files = [("node_realtime_default.json", "default (network in its own process, niceness 19)"),
             ("node_realtime_async.json", "`odometry.edge_mode:=async` (network on a thread, niceness 19)"),
             ("node_realtime_icp.json", "`registrar.kind:=icp` (tracking only)")]
    data = [load(results, f) for f, _ in files]
    out = []
    for (_, title), d in zip(files, data):
        lat = d.get("latency_ms") or {}
        diag = d.get("diagnostics") or {}
        done = sum(int(diag.get(f"edges.{k}", 0)) for k in ("tracking_won", "network_won", "network_failed"))
        edges = f"{done} / {diag.get('edges.skipped_backlog', '?')}" if "edges.skipped_backlog" in diag else "?"
        out.append([title, f"{d['answered_pct']:.1f} % ({d['answered']} of {d['clouds_seen']})",
                    f"{fmt(lat.get('p50'), '.0f')} / {fmt(lat.get('p95'), '.0f')} ms",
                    f"{diag.get('dropped', '?')} of {diag.get('received', '?')} received",
                    "-" if diag.get("registrar") == "icp" else edges])
    return [source_line([f for f, _ in files], data), ""] + md_table(
        ["node", "clouds answered", "latency cloud -> odometry p50 / p95", "dropped (queue depth 1)",
         "network keyframe edges done / skipped (backlog)"], out)


# ------------------------------------------------------------------------------------------------- CPU budget
def render_cpu_budget(results: Path) -> List[str]:
    """tools/bench_cpu_budget.py: median CPU per part of the node's engine, and the CPU seconds one second of data
    costs at the sequence's scan and keyframe rates (the cores the node needs, player and DDS not counted)."""
    data = load(results, "cpu_budget.json")
    med, per = data["median_cpu"], data["cpu_s_per_data_s"]
    rows = [["tracking (every scan)", f"{1e3 * med['tracking_s']:.0f} ms per scan",
             f"{data['scan_rate_hz']:.1f} scans/s", f"{per['tracking']:.2f}"],
            ["keyframe, without the network (full-resolution edge)", f"+{1e3 * med['keyframe_extra_s']:.0f} ms",
             f"{data['keyframe_rate_hz']:.2f} keyframes/s", f"{per['keyframe']:.2f}"],
            [f"network keyframe edge ({data['torch_threads']} torch thread(s))",
             fmt(med.get("network_edge_s"), ".2f") + " s", f"{data['keyframe_rate_hz']:.2f} keyframes/s",
             f"{per['network']:.2f}"],
            ["**all**", "", "", f"**{data['cores_needed']:.2f}** ({data['cores_needed_without_network']:.2f} "
             "without the network)"]]
    return [source_line(["cpu_budget.json"], [data]), ""] + md_table(
        ["part", "median CPU", "how often", "CPU s per s of data (cores)"], rows)


# ------------------------------------------------------------------------------------------------- scaling
def _scaling_rows(data: Dict[str, Any], sweep: str) -> List[Dict[str, Any]]:
    rows = data.get(sweep)
    if not rows:
        raise ReportError(f"scaling.json has no {sweep!r} sweep (rdmnet compare --scaling)")
    return rows


def _mt(r: Dict[str, Any]) -> str:
    return f"{r['device']}, {r['threads']}"


def render_scaling_points(results: Path) -> List[str]:
    """``rdmnet compare --scaling``, points sweep: one line per (method, raw points), CPU and wall ms of one
    registration and peak RSS; then RDMNet's growth from the fewest to the most raw points, next to GICP's."""
    data = load(results, "scaling.json")
    rows = _scaling_rows(data, "points")
    out = []
    for r in rows:
        x = str(r["raw_points"])
        if r["method"] == "rdmnet":
            x += f" (net input {r['network_input_points']}, superpoints {r['superpoints']})"
        out.append([r["method"], x, fmt(r["cpu_ms"], ".0f"), fmt(r["latency_ms"], ".0f"),
                    fmt(r["peak_rss_mb"], ".0f"), _mt(r)])
    lines = [source_line(["scaling.json"], [data]), ""] + md_table(
        ["method", "raw points per scan", "CPU ms", "wall ms", "peak RSS MB", "device, threads"], out)
    net = sorted((r for r in rows if r["method"] == "rdmnet"), key=lambda r: r["raw_points"])
    icp = sorted((r for r in rows if r["method"] == "icp"), key=lambda r: r["raw_points"])
    if len(net) > 1:
        lo, hi = net[0], net[-1]
        text = (f"RDMNet: {lo['cpu_ms'] / 1e3:.1f} s CPU at {lo['raw_points'] / 1e3:.0f}k raw points "
                f"({_kilo(lo['network_input_points'])} network points) to {hi['cpu_ms'] / 1e3:.1f} s at "
                f"{hi['raw_points'] / 1e3:.0f}k ({_kilo(hi['network_input_points'])}), peak RSS "
                f"{lo['peak_rss_mb']:.0f} to {hi['peak_rss_mb']:.0f} MB")
        if len(icp) > 1:
            text += (f"; GICP: {icp[0]['cpu_ms']:.0f} to {icp[-1]['cpu_ms']:.0f} ms CPU, "
                     f"{icp[0]['peak_rss_mb']:.0f} to {icp[-1]['peak_rss_mb']:.0f} MB")
        lines += ["", text + "."]
    return lines


def _kilo(counts: Sequence[int]) -> str:
    """Mean of the (ref, src) counts in thousands: 22362 -> 22k, 6310 -> 6.3k."""
    k = sum(counts) / len(counts) / 1e3
    return f"{k:.1f}k" if k < 10 else f"{k:.0f}k"


def render_scaling_superpoints(results: Path) -> List[str]:
    """``rdmnet compare --scaling``, superpoint sweep (RDMNet only): the mean of the actual (ref, src) superpoint
    counts per target, CPU / wall ms and peak RSS; then the growth from the fewest to the most superpoints."""
    data = load(results, "scaling.json")
    rows = sorted(_scaling_rows(data, "superpoints"), key=lambda r: r["superpoints_mean"])
    out = [[r["method"], f"{r['superpoints_mean']:.0f} (ref, src {r['superpoints']})", fmt(r["cpu_ms"], ".0f"),
            fmt(r["latency_ms"], ".0f"), fmt(r["peak_rss_mb"], ".0f"), _mt(r)] for r in rows]
    lines = [source_line(["scaling.json"], [data]), ""] + md_table(
        ["method", "superpoints", "CPU ms", "wall ms", "peak RSS MB", "device, threads"], out)
    if len(rows) > 1:
        lo, hi = rows[0], rows[-1]
        lines += ["", f"From {lo['superpoints_mean']:.0f} to {hi['superpoints_mean']:.0f} superpoints per scan, CPU "
                      f"time grows {hi['cpu_ms'] / lo['cpu_ms']:.1f}x ({lo['cpu_ms'] / 1e3:.1f} s to "
                      f"{hi['cpu_ms'] / 1e3:.1f} s) and peak RSS from {lo['peak_rss_mb'] / 1e3:.2f} to "
                      f"{hi['peak_rss_mb'] / 1e3:.2f} GB."]
    return lines


# ------------------------------------------------------------------------------------------------- fleet
FLEET_LOG_S, FLEET_RATE_HZ = 600.0, 10.0  # the on-paper log: 10 minutes at 10 Hz
FLEET_LOGS_PER_DAY, FLEET_TASKS = 300, 128  # a day of logs; 4 nodes x 32 cores, 1 thread per task


def _fleet_rows(data: Dict[str, Any]) -> Dict[str, Dict[str, Any]]:
    return {r["id"]: r for r in data.get("rows", [])}


def _logs(row: Optional[Dict[str, Any]]) -> List[Dict[str, Any]]:
    return list(((row or {}).get("summary") or {}).get("logs") or [])


def _per_log_cpu(row: Optional[Dict[str, Any]]) -> Optional[float]:
    t = ((row or {}).get("summary") or {}).get("totals") or {}
    return t["cpu_s"] / t["processed_logs"] if t.get("processed_logs") else None


def _scans_per_log(row: Optional[Dict[str, Any]]) -> Optional[float]:
    t = ((row or {}).get("summary") or {}).get("totals") or {}
    return t["processed_scans"] / t["processed_logs"] if t.get("processed_logs") else None


def fleet_costs(data: Dict[str, Any]) -> Dict[str, Optional[float]]:
    """CPU seconds per scan of ICP (the slope between the 20-scan and 5-scan logs, what a long log costs per
    scan), the fixed ICP cost per log (the intercept), and the network's CPU per scan (its per-log CPU over its
    scans: at over a second a scan, the fixed cost is lost in it)."""
    rows = _fleet_rows(data)
    full, short, net = rows.get("icp_w1"), rows.get("icp_w1_5scans"), rows.get("network_drive1")
    c_full, c_short, c_net = _per_log_cpu(full), _per_log_cpu(short), _per_log_cpu(net)
    n_full, n_short, n_net = _scans_per_log(full), _scans_per_log(short), _scans_per_log(net)
    icp = fixed = None
    if c_full is not None and c_short is not None and n_full and n_short and n_full != n_short:
        icp = (c_full - c_short) / (n_full - n_short)
        fixed = c_short - icp * n_short
    return {"icp_log_cpu_s": c_full, "icp_log_scans": n_full, "icp_short_cpu_s": c_short,
            "icp_short_scans": n_short, "icp_scan_cpu_s": icp, "icp_fixed_cpu_s": fixed,
            "net_log_cpu_s": c_net, "net_log_scans": n_net,
            "net_keyframes": sum(int(log.get("keyframes") or 0) for log in _logs(net)) if net else None,
            "net_scan_cpu_s": c_net / n_net if c_net is not None and n_net else None}


def render_fleet_throughput(results: Path) -> List[str]:
    """tools/bench_fleet.py: one line per ``rdmnet batch`` run (wall, logs/min, scans/s, worker CPU, the load
    after it), then the measured costs per log that the on-paper scaling builds on."""
    data = load(results, "fleet_throughput.json")
    out = []
    for r in data.get("rows", []):
        args = "`" + " ".join(r["args"]) + "`"
        if "skipped" in r:
            out.append([args, "-", f"not run: {r['skipped']}"] + ["-"] * 6)
            continue
        t = (r.get("summary") or {}).get("totals")
        if not t:
            out.append([args, "-", f"failed (exit {r.get('exit_status')})"] + ["-"] * 6)
            continue
        logs = f"{t['processed_logs']} x {t['processed_scans'] // max(1, t['processed_logs'])} scans"
        if t["processed_logs"] == 1:
            logs += f" ({_logs(r)[0]['name']})"
        out.append([args, logs, t["executor"], f"{t['wall_s']:.1f} s", fmt(t["logs_per_minute"], ".1f"),
                    fmt(t["scans_per_second"], ".1f"), f"{t['cpu_s']:.1f} s", fmt(_per_log_cpu(r), ".1f") + " s",
                    fmt(r.get("load_avg_1m_after"), ".1f")])
    c = fleet_costs(data)
    lines = [source_line(["fleet_throughput.json"], [data]), ""] + md_table(
        ["`rdmnet batch LOGS --output OUT ...`", "logs", "executor", "wall", "logs/min", "scans/s", "worker CPU",
         "CPU per log", "load (1 min) after"], out)
    fixed = c["icp_fixed_cpu_s"]
    lines += ["", "Measured costs per log (worker CPU, from the table):",
              f"- **ICP:** {fmt(c['icp_log_cpu_s'], '.1f')} s of CPU for a {fmt(c['icp_log_scans'], '.0f')}-scan "
              f"log and {fmt(c['icp_short_cpu_s'], '.1f')} s for a {fmt(c['icp_short_scans'], '.0f')}-scan log "
              f"(`--max-scans 5`), so about {fmt(c['icp_scan_cpu_s'], '.2f')} s of CPU per HDL-64E scan and a "
              "fixed cost per log (what a log costs whatever its length: opening it, results files, plot, metrics, "
              "a worker's one-off setup on its first log) " +
              ("below the noise" if fixed is None or fixed < 0.05 else f"of about {fixed:.1f} s") +
              f". A new worker also spends about {fmt(data.get('worker_import_cpu_s'), '.1f')} s of CPU on its "
              "imports (torch and this package, in a fresh interpreter), once.",
              "- **Network (the default registrar: GICP tracking of every scan, the shipped network on the keyframe "
              f"edges, GICP refinement):** {fmt(c['net_log_cpu_s'], '.1f')} s of CPU for a "
              f"{fmt(c['net_log_scans'], '.0f')}-scan log (drive1, {fmt(c['net_keyframes'], '.0f')} keyframes), "
              f"about {fmt(c['net_scan_cpu_s'], '.2f')} s per scan, loading the model included (so a long log "
              "costs somewhat less per scan)."]
    return lines


def render_fleet_on_paper(results: Path) -> List[str]:
    """The README's "scaling to hundreds of logs" arithmetic, from the measured costs per scan of
    :func:`fleet_costs` and the mean raw scan size of the simulated logs: a figure there is a figure of the run."""
    data = load(results, "fleet_throughput.json")
    c = fleet_costs(data)
    net, icp, mb = c["net_scan_cpu_s"], c["icp_scan_cpu_s"], data.get("scan_file_mb")
    if net is None or icp is None or mb is None:
        raise ReportError("fleet_throughput.json lacks the icp_w1, icp_w1_5scans or network_drive1 row, or the "
                          "scan size (python tools/bench_fleet.py)")
    scans = int(FLEET_LOG_S * FLEET_RATE_HZ)
    net_h, icp_min = scans * net / 3600, scans * icp / 60
    day_h = FLEET_LOGS_PER_DAY * net_h
    return [
        f"- Take a {FLEET_LOG_S / 60:.0f}-minute log at {FLEET_RATE_HZ:.0f} Hz: {scans:,} scans.",
        f"  - With the network it costs about {scans:,} x {net:.2f} s = {net_h:.1f} CPU-hours.",
        f"  - With ICP it costs about {icp_min:.0f} CPU-minutes.",
        f"- A day of {FLEET_LOGS_PER_DAY} such logs is then about {day_h:.0f} CPU-hours with the network, which is "
        f"about {day_h / 24:.0f} cores busy around the clock. On {FLEET_TASKS // 32} nodes of 32 cores "
        f"({FLEET_TASKS} tasks at 1 thread) the day takes about {day_h / FLEET_TASKS:.1f} h; with ICP it takes "
        f"about {FLEET_LOGS_PER_DAY * icp_min / FLEET_TASKS:.0f} min.",
        "- Per-task overheads are small beside that. Ray schedules a task in milliseconds, worker processes are "
        f"reused (the {fmt(data.get('worker_import_cpu_s'), '.1f')} s of imports is paid once per worker), and the "
        "driver only gathers table rows.",
        "- Two limits remain:",
        "  - **One log is one task.** The odometry of a log is sequential, so the batch takes at least as long as "
        f"its longest log: {net_h:.1f} h single-threaded for a {FLEET_LOG_S / 60:.0f}-minute log with the network. "
        "`--threads` shortens it somewhat; cutting long drives into shorter logs shortens it more.",
        f"  - **Read bandwidth.** A raw HDL-64E scan is about {mb:.1f} MB. A network task reads about "
        f"{mb / net:.1f} MB/s, so {FLEET_TASKS} tasks need about {FLEET_TASKS * mb / net:.0f} MB/s from storage. "
        f"ICP tasks read about {mb / icp:.0f} MB/s each, about {FLEET_TASKS * mb / icp / 1e3:.1f} GB/s for "
        f"{FLEET_TASKS} of them, where shared storage becomes the bottleneck."]

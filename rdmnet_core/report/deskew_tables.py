"""Deskewing tables: drift of the engine on distorted sweeps, deskewed or not (tools/bench_deskew_drift.py), and
the cost of a deskew (tools/bench_deskew.py)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from ..tables import fmt, md_table
from .core import load, source_line


# ------------------------------------------------------------------------------------------------- deskewing
DESKEW_RUNS = ("undistorted", "distorted", "distorted+deskew", "distorted+deskew+refine")


DESKEW_ORACLES = ("oracle exact deskew", "oracle true twist")


DESKEW_LOST_PERCENT = 2.0  # drift above this: the drive was lost (the engine issue's "never lost" bound)


def _is_lost(r: Optional[Dict[str, Any]]) -> bool:
    return bool(r) and r.get("trans_percent") is not None and r["trans_percent"] > DESKEW_LOST_PERCENT


def _lost_of(r: Optional[Dict[str, Any]]) -> Optional[str]:
    """"lost on a of b" for a mean that :func:`_mean_runs` refused (a drive of the group was lost), else None."""
    return "lost on %d of %d" % r["lost_of"] if r and "lost_of" in r else None


def _mean_runs(runs: List[Optional[Dict[str, Any]]]) -> Optional[Dict[str, Any]]:
    """The mean drift (and CPU) of one configuration over a drive's seeds; None unless every seed has it."""
    if not runs or any(r is None for r in runs):
        return None
    lost = sum(_is_lost(r) for r in runs)
    if lost:
        return {"lost_of": (lost, len(runs))}  # a mean over a lost drive says nothing
    keys = ("trans_percent", "rot_deg_per_100m", "cpu_s_per_scan")
    return {k: sum(r[k] for r in runs) / len(runs) for k in keys if all(r.get(k) is not None for r in runs)}


def deskew_table(results: Path, files: Sequence[str], optional: Sequence[str] = ()) -> List[str]:
    """tools/bench_deskew_drift.py: per drive, the engine with GICP on undistorted / distorted sweeps, deskewed
    (constant velocity) and deskewed + refined, the simulator-motion oracles when run (``--oracle``), KISS-ICP
    beside them; drift % (deg/100 m) and each deskewing's drift over the undistorted drive's. Drives run with
    several scene seeds (keys ``SENSOR@SPEED:sSEED``) get one line per seed and one for the mean over the seeds,
    whose ratios are the mean drift over the mean undistorted drift, with the range of the per-seed ratios in
    brackets. ``optional`` files are read when present."""
    names = list(files) + [f for f in optional if (results / f).is_file()]
    data = [load(results, f) for f in names]
    runs: Dict[str, Dict[str, Any]] = {}
    for d in data:
        runs.update({k: v for k, v in d.items() if k != "provenance"})
    drives: List[str] = []
    for key in runs:
        drive = key.split(" ")[0]
        if "@" in drive and drive not in drives:
            drives.append(drive)
    seeded: Dict[str, List[str]] = {}
    for drive in drives:
        if ":s" in drive:
            seeded.setdefault(drive.split(":s")[0], []).append(drive)
    oracle = any(k.endswith("oracle exact deskew") for k in runs)
    kinds = DESKEW_RUNS + (DESKEW_ORACLES if oracle else ())

    def cell(r: Optional[Dict[str, Any]]) -> str:
        return _lost_of(r) or ("-" if not r else f"{r['trans_percent']:.3f} ({r['rot_deg_per_100m']:.3f})")

    def ratio_cell(r: Optional[Dict[str, Any]], und: Optional[float]) -> str:
        if _is_lost(r):
            return "lost"
        return _lost_of(r) or (fmt(r["trans_percent"] / und, ".2f") + "x" if r and und else "-")

    deskewed = ("distorted+deskew", "distorted+deskew+refine")

    def spread(group: List[str], k: str) -> str:
        """" (a-b)": the range of the per-seed ratios behind a mean row's ratio of means."""
        ratios = []
        for d in group:
            r, u = runs.get(f"{d} {k}"), runs.get(f"{d} undistorted")
            if not r or not u or _is_lost(r) or not u.get("trans_percent"):
                return ""
            ratios.append(r["trans_percent"] / u["trans_percent"])
        return f" ({min(ratios):.2f}-{max(ratios):.2f})"

    def line(title: str, r: Dict[str, Optional[Dict[str, Any]]], kiss: List[Optional[Dict[str, Any]]],
             group: Sequence[str] = ()) -> List[str]:
        und = (r["undistorted"] or {}).get("trans_percent")
        ratio = [ratio_cell(r[k], und) + (spread(list(group), k) if group and not _lost_of(r[k]) else "")
                 for k in deskewed + (DESKEW_ORACLES if oracle else ())]
        cpu = [fmt(1e3 * r[k]["cpu_s_per_scan"], ".0f") if r[k] and "cpu_s_per_scan" in r[k] else "-"
               for k in deskewed]
        return [title] + [cell(r[k]) for k in DESKEW_RUNS] + ratio + \
            [" / ".join(_lost_of(k) or fmt(k["trans_percent"], ".3f") if k else "-" for k in kiss), " / ".join(cpu)]

    def title(drive: str) -> str:
        base, _, seed = drive.partition(":s")
        return base.replace("@", " @ ") + (f", seed {seed}" if seed else "")

    kiss_runs = ("undistorted", "distorted", "distorted+deskew")
    out, done = [], set()
    for drive in drives:
        base = drive.split(":s")[0]
        group = seeded.get(base, [drive]) if ":s" in drive else [drive]
        if group[0] in done:
            continue
        for d in group:
            done.add(d)
            out.append(line(title(d), {k: runs.get(f"{d} {k}") for k in kinds},
                            [runs.get(f"{d} kiss {k}") for k in kiss_runs]))
        if len(group) > 1:
            out.append(line(f"**{base.replace('@', ' @ ')}, mean of {len(group)} seeds**",
                            {k: _mean_runs([runs.get(f"{d} {k}") for d in group]) for k in kinds},
                            [_mean_runs([runs.get(f"{d} kiss {k}") for d in group]) for k in kiss_runs], group))
    real = [(k.split(" ", 1)[1], v) for k, v in runs.items() if k.startswith("kitti00 ")]
    blank = ["-"] * (2 if oracle else 0)
    for label, v in real:
        out.append([f"real KITTI 00 ({label})", cell(v) if label == "none" else "-", "-",
                    cell(v) if label == "azimuth deskew" else "-",
                    cell(v) if label == "azimuth deskew+refine" else "-", "-", "-"] + blank +
                   ["-", fmt(1e3 * v["cpu_s_per_scan"], ".0f")])
    oracle_cols = ["exact deskew (oracle) / undistorted", "true twist (oracle) / undistorted"] if oracle else []
    return [source_line(names, data), ""] + md_table(
        ["drive (sensor @ speed)", "undistorted", "distorted, no deskew", "deskewed", "deskewed + refined",
         "deskewed / undistorted", "refined / undistorted"] + oracle_cols +
        ["KISS-ICP undist. / dist. / its deskew", "CPU ms/scan deskewed / refined"], out)


def render_deskew_cost(results: Path) -> List[str]:
    """tools/bench_deskew.py --json: median CPU / wall ms of the per-point times and the deskew of one scan."""
    data = load(results, "deskew_cost.json")
    rows = [[name, f"{v['cpu']:.1f}", f"{v['wall']:.1f}"] for name, v in data["median_ms"].items()]
    return [source_line(["deskew_cost.json"], [data]), ""] + md_table(
        [f"{data['points']} points, median of {data['runs']} runs ({data['blas_threads']} BLAS thread)", "CPU ms",
         "wall ms"], rows)


DESKEW_SENSORS = ("hdl64", "os1")  # one benchmark process (and result file) per sensor: the two cores in parallel


def render_deskew(results: Path) -> List[str]:
    """The drives on the KITTI 01 path as its ground truth gives it (linear between the 10 Hz samples)."""
    return deskew_table(results, [f"deskew_drift_{v}_{s}.json" for v in (10, 25) for s in DESKEW_SENSORS])


def render_deskew_smooth(results: Path) -> List[str]:
    """The same drives on the path smoothed over 2 m (``--smooth-path 2``: no rotation-rate steps in a sweep)."""
    return deskew_table(results, [f"deskew_smooth_25_{s}.json" for s in DESKEW_SENSORS],
                        [f"deskew_smooth_10_{s}.json" for s in DESKEW_SENSORS])


def render_deskew_default(results: Path) -> List[str]:
    """The default engine (``--registrar rdmnet``: the network on the keyframe edges) on the 10 and 25 m/s drives."""
    return deskew_table(results, [f"deskew_default_25_{s}.json" for s in DESKEW_SENSORS],
                        [f"deskew_default_10_{s}.json" for s in DESKEW_SENSORS])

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

``--hard WORK`` runs the hard gap suite instead (issue #30; see :func:`hard_cases`): gaps of 0.5-3 s placed AT the
turns of the real KITTI seq 00 scans (30-80 deg inside the gap) and of KITTI 09, plus simulated HDL-64E drives along
KITTI paths (30-120 deg inside the gap): plain gaps, stamp jumps both ways, a restarted stream, a burst of dropped
scans. One short drive per gap (one gap per engine run, so the engine's recovery counters are that gap's). Per gap:
the pose of the first scan after the gap relative to the last before it (as published then), the same across the
gap on the keyframe chain at the end of the drive (after healing), the stream time from the gap to a verified pose
and the CPU seconds of recovery (engine stats global_recovery / heals / recoveries):

    python tools/bench_gaps.py --hard WORK --shared $RDMNET_SHARED --json docs/results/gaps_hard.json
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from rdmnet_core.provenance import portable_command, with_provenance
from rdmnet_core.benchmarks.suites import (RECOVERED_M, RECOVERED_DEG, SuiteSequence, build_stream, gap_rows,
                                           gap_summary, run_stream, simulate_sequence)

HEALED_M, HEALED_DEG = 1.0, 2.0  # issue #30's target once healing has run (the chain across the gap)


@dataclass(frozen=True)
class GapCase:
    """One gap of the hard suite: ``gap_scans`` scans after scan ``before`` of ``source`` lost as ``kind`` says
    (:func:`rdmnet_core.benchmarks.suites.build_stream`), in a drive of ``pre`` scans before and ``post`` after.
    ``before`` -1: at the sharpest turn over the gap (simulated drives)."""

    source: str
    kind: str
    gap_scans: int
    before: int = -1
    pre: int = 8
    post: int = 16
    keep_every: int = 4  # burst: one scan in this many arrives


# Simulated 10 Hz HDL-64E drives (``rdmnet simulate --motion-distortion``): 100 scans each, from 3 s before the
# sharpest corners of the KITTI paths (heading change over 30 frames = 3 s: 06 at 689 is a 120 deg bend, 00 at 726
# 88 deg, 05 at 518 86 deg, 08 at 3409 90 deg: measured on data/kitti_odometry_gt_poses of the shared data).
HARD_SIMS = [SuiteSequence(name, desc, ["--trajectory", traj, "--start-index", str(start), "--scans", "100",
                                        "--seed", str(seed)])
             for name, desc, traj, start, seed in (
                 ("k06_10hz_uturn", "KITTI 06 path, its 120 deg bend", "kitti-06", 659, 3006),
                 ("k00_10hz_corner", "KITTI 00 path, an 88 deg corner", "kitti-00", 696, 3000),
                 ("k05_10hz_corner", "KITTI 05 path, an 86 deg corner", "kitti-05", 488, 3005),
                 ("k08_10hz_corner", "KITTI 08 path, a 90 deg corner", "kitti-08", 3379, 3008))]
REAL00, REAL09 = "kitti00", "kitti09"
CONTROL = "control"  # a case whose gap_scans all arrive: the error of the same scan pair with no gap


def hard_cases() -> List[GapCase]:
    """The suite. Real seq 00 (key frames 1.8 m apart: 0.2 s on the straights, 0.3-0.5 s in the turns, where the
    car slows; turn 1 over scans 36-44, ~90 deg, turn 2 over 71-79, ~80 deg): 0.7-3 s gaps holding 18-80 deg.
    KITTI 09 has 5 frames: a gap of one frame (0.2 s) is all there is.
    Simulated (10 Hz): 1-3 s inside the bends of HARD_SIMS."""
    real = [GapCase(REAL00, "gap", 1, 38), GapCase(REAL00, "gap", 3, 38), GapCase(REAL00, "gap", 6, 36),
            GapCase(REAL00, "jump_forward", 2, 37), GapCase(REAL00, "restart", 2, 39),
            GapCase(REAL00, "gap", 1, 73), GapCase(REAL00, "gap", 3, 72), GapCase(REAL00, "gap", 6, 72),
            GapCase(REAL00, "jump_back", 3, 73), GapCase(REAL00, "burst", 8, 71, keep_every=3)]
    k09 = [GapCase(REAL09, "gap", 1, b, pre=b, post=3 - b) for b in (0, 1, 2)]
    s06, s00, s05, s08 = (s.name for s in HARD_SIMS)
    sims = [GapCase(s06, "gap", 30), GapCase(s06, "jump_forward", 15), GapCase(s06, "restart", 20),
            GapCase(s00, "gap", 20), GapCase(s00, "jump_back", 10), GapCase(s00, "burst", 30, keep_every=5),
            GapCase(s05, "gap", 10), GapCase(s05, "gap", 30), GapCase(s05, "restart", 15),
            GapCase(s08, "gap", 25), GapCase(s08, "jump_forward", 30), GapCase(s08, "burst", 20, keep_every=5)]
    sims = [GapCase(c.source, c.kind, c.gap_scans, pre=10, post=35, keep_every=c.keep_every) for c in sims]
    # Controls (no scan lost): the same real drives through the turns, scored over the same scan pairs as the
    # 1.9 s and 2.8 s gaps: the error the raw (not deskewed) real scans give with nothing missing.
    controls = [GapCase(REAL00, CONTROL, 3, 38), GapCase(REAL00, CONTROL, 6, 72)]
    return real + k09 + sims + controls


def _turn_deg(gt: np.ndarray, a: int, b: int) -> float:
    from scipy.spatial.transform import Rotation

    from rdmnet_core.geometry import inverse

    return float(np.degrees(Rotation.from_matrix((inverse(gt[a]) @ gt[b])[:3, :3]).magnitude()))


def _place(case: GapCase, gt: np.ndarray) -> int:
    """The scan before the gap: given, or where the turn from it to the first scan after the gap is largest."""
    if case.before >= 0:
        return case.before
    lo, hi = case.pre, len(gt) - 2 - case.gap_scans - case.post
    if hi < lo:
        raise ValueError(f"{case.source}: {len(gt)} scans hold no {case.gap_scans}-scan gap with {case.pre} scans "
                         f"before and {case.post} after")
    return max(range(lo, hi + 1), key=lambda s: _turn_deg(gt, s, s + 1 + case.gap_scans))


def _rel_error(poses: Dict[int, np.ndarray], gt: np.ndarray, a: int, b: int) -> Tuple[float, float]:
    """(m, deg) of the pose of scan b relative to scan a against ground truth; NaN when either has none."""
    from rdmnet_core.evaluation import pose_error
    from rdmnet_core.geometry import inverse

    if a not in poses or b not in poses:
        return float("nan"), float("nan")
    rre, rte = pose_error(inverse(poses[a]) @ poses[b], inverse(gt[a]) @ gt[b])
    return rte, rre


def _run_engine(method: str, stream, cache: dict) -> Dict[str, Any]:
    """The engine (default config; ``method`` the registrar of its keyframe edges and recovery: rdmnet = the
    shipped network, icp = GICP) over ``stream``: its published poses, its keyframe chain at the end (poses by
    scan index), its stats and CPU seconds."""
    from rdmnet_core.odometry import OdometryConfig, OdometryEngine
    from rdmnet_core.registration import RegistrarConfig, make_registrar, make_tracker

    cfg = RegistrarConfig(kind=method, device="cpu")
    if method not in cache:
        cache[method] = make_registrar(cfg)
    eng = OdometryEngine(OdometryConfig(), cache[method], tracker=make_tracker(cfg))
    published, first, kf_scan = {}, {}, {}
    t0 = time.process_time()
    for i, sc in stream:
        est = eng.process(sc).estimate
        if est is not None:
            published[i] = est.pose
            first[i] = (str(est.status.name if hasattr(est.status, "name") else est.status), str(est.pose_source),
                        est.message[:160])
        for kf in eng.keyframe_buffer:  # keyframe number -> scan (keyframe_poses() is in keyframe-number order)
            kf_scan.setdefault(kf.kf_id, kf.scan_index)
    cpu = time.process_time() - t0
    stack = eng.keyframe_poses()
    stats = eng.stats
    ids = sorted(kf_scan)
    if len(stack) != len(ids) or ids != list(range(len(ids))):
        raise RuntimeError(f"{method}: {len(stack)} keyframe poses but keyframes {ids} seen: the chain cannot be "
                           "matched to its scans")
    eng.close()
    return {"published": published, "first": first, "chain": {kf_scan[k]: stack[k] for k in ids},
            "stats": stats, "cpu_s": cpu}


def icp_truth(scans: list, gt: np.ndarray, a: int, b: int) -> np.ndarray:
    """Scan b -> scan a as the model benchmarks score real pairs (``--gt-icp``): the recorded (GPS/INS) relative
    pose refined by point-to-point ICP of the two raw scans (rdmnet_core.pair_metrics.icp_refined_ground_truth).
    Why: on the real seq 00 turn pairs of the suite the recorded poses are 0.13-1.40 deg off it, as much as the
    1 deg target."""
    from rdmnet_core.geometry import inverse
    from rdmnet_core.pair_metrics import icp_refined_ground_truth

    return icp_refined_ground_truth(scans[a].points, scans[b].points, inverse(gt[a]) @ gt[b])


def _score(case: GapCase, method: str, run: Dict[str, Any], gt: np.ndarray, before: int, after: int,
           stream_end: int, truth_icp: Optional[np.ndarray] = None) -> Dict[str, Any]:
    """One row: recovered at the first scan after the gap, the chain across the gap after healing, time and CPU.
    ``truth_icp``: the ICP-refined truth of (before, after) (real scans, :func:`icp_truth`): the first pose is
    scored against it too (``*_icp``; the recorded-truth figures stay beside it)."""
    from rdmnet_core.evaluation import pose_error
    from rdmnet_core.geometry import inverse

    rte, rre = _rel_error(run["published"], gt, before, after)
    row: Dict[str, Any] = {"first_rte_m": rte, "first_rre_deg": rre,
                           "recovered_first": bool(rte <= RECOVERED_M and rre <= RECOVERED_DEG)}
    pub = run["published"]
    rel = inverse(pub[before]) @ pub[after] if before in pub and after in pub else None
    # the first pose relative to the last before the gap, kept so that a row can be scored again without a rerun
    row["first_rel_pose"] = None if rel is None else [round(float(x), 6) for x in rel.reshape(-1)]
    if truth_icp is not None:
        ci, ct = pose_error(truth_icp, inverse(gt[before]) @ gt[after])
        irre, irte = pose_error(rel, truth_icp) if rel is not None else (float("nan"),) * 2
        row.update(first_truth="icp-refined", gt_icp_correction_m=ct, gt_icp_correction_deg=ci, first_rte_icp_m=irte,
                   first_rre_icp_deg=irre, recovered_first_icp=bool(irte <= RECOVERED_M and irre <= RECOVERED_DEG))
    else:  # a simulated drive: its truth is exact (the simulator's poses), nothing to refine
        row.update(first_truth="simulated", recovered_first_icp=row["recovered_first"])
    if "chain" in run:
        chain = run["chain"]
        kb = max((k for k in chain if k <= before), default=None)
        ka = max((k for k in chain if k >= after), default=None)
        to = "keyframe"
        if kb is not None and ka is None and run["published"]:  # no keyframe after the gap (KITTI 09: 4 scans)
            ka, to = max(run["published"]), "scan"  # the last pose, published after any correction of the chain
            chain = {**chain, ka: run["published"][ka]}
        hm, hd = _rel_error(chain, gt, kb, ka) if kb is not None and ka is not None else (float("nan"),) * 2
        st = run["stats"]
        eps = [e for e in st["heals"]["episodes"] if e["scan"] >= after]
        ep = eps[0] if eps else None
        status, source, message = run["first"].get(after, ("none", "none", ""))
        row.update(healed_from=kb, healed_to=ka, healed_to_kind=to, healed_rte_m=hm, healed_rre_deg=hd,
                   first_status=status, first_source=source, first_message=message,
                   # no episode: the first scan's own pose was verified (tracked, or recovered in one step)
                   verified_by=ep["verified_by"] if ep else (source if status == "OK" else None),
                   verified_after_s=ep["after_s"] if ep else (0.0 if status == "OK" else None),
                   recovery_cpu_s=ep["cpu_s"] if ep else st["global_recovery"]["cpu_s"] + st["heals"]["cpu_s"],
                   global_recovery=st["global_recovery"], heals={k: v for k, v in st["heals"].items()
                                                                 if k != "episodes"},
                   recoveries=st["recoveries"], keyframe_resets=st["keyframe_resets"], stamp_jumps=st["stamp_jumps"])
    else:  # KISS-ICP: no chain, its poses never change afterwards: the last scan of the drive
        hm, hd = _rel_error(run["published"], gt, before, stream_end)
        row.update(healed_from=before, healed_to=stream_end, healed_to_kind="scan", healed_rte_m=hm,
                   healed_rre_deg=hd)
    row["healed_ok"] = bool(hm <= HEALED_M and hd <= HEALED_DEG)
    row["cpu_s"] = run["cpu_s"]
    return row


def _sources(work: Path, shared: Path, names: Sequence[str]) -> Dict[str, Tuple[list, np.ndarray]]:
    """(scans, GT poses) of every source the cases name: real seq 00 expanded under ``work`` with its expand.py,
    KITTI 09 read in place, the simulated drives made (or reused) under ``work``."""
    from rdmnet_core.sources.kitti import KittiSource

    paths: Dict[str, Path] = {}
    if REAL00 in names:
        folder = shared / "data" / "kitti00_keyframes_000-099"
        dest = work / "real" / "kitti00"
        if not (dest / "poses.txt").is_file():
            subprocess.run([sys.executable, str(folder / "expand.py"), str(dest)], check=True, capture_output=True)
        paths[REAL00] = dest
    if REAL09 in names:
        paths[REAL09] = shared / "data" / "kitti_09_frames_0010-0014"
    for seq in HARD_SIMS:
        if seq.name in names:
            paths[seq.name] = simulate_sequence(seq, work)
    out = {}
    for name, path in paths.items():
        src = KittiSource(str(path))
        out[name] = (list(src), src.ground_truth.poses)
    return out


def hard_rows(work: Path, shared: Path, methods: Sequence[str], cases: Sequence[GapCase],
              finished_only: bool = False, not_run: Optional[List[str]] = None) -> List[Dict[str, Any]]:
    """One row per (case, method) of the hard suite; with ``finished_only`` only the rows already under
    WORK/rows (the others are named in ``not_run``)."""
    data = _sources(work, shared, sorted({c.source for c in cases}))
    rows, cache = [], {}
    for case in cases:
        scans, gt = data[case.source]
        before = _place(case, gt)
        lo, hi = max(0, before - case.pre), min(len(scans) - 1, before + case.gap_scans + 1 + case.post)
        if case.kind == CONTROL:
            stream, after = list(enumerate(scans)), before + 1 + case.gap_scans
        else:
            stream, events = build_stream(scans, case.kind, [before], case.gap_scans, keep_every=case.keep_every)
            (_, after), = events
        stream = [(i, sc) for i, sc in stream if lo <= i <= hi]
        stamps = {i: scans[i].stamp_ns for i in range(len(scans))}
        base = dict(source=case.source, kind=case.kind, before=before, after=after, gap_scans=case.gap_scans,
                    arrived_in_gap=sum(1 for i, _ in stream if before < i < after),
                    gap_s=round((stamps[after] - stamps[before]) * 1e-9, 3), turn_deg=_turn_deg(gt, before, after),
                    drive=[lo, hi], drive_scans=len(stream))
        truth = icp_truth(scans, gt, before, after) if case.source in (REAL00, REAL09) else None
        for method in methods:
            # A finished (case, method) row is kept under WORK/rows: a run cut short resumes where it stopped
            # (the result counts the rows it reused).
            key = work / "rows" / (f"{case.source}_{case.kind}_{before}_{case.gap_scans}_{case.pre}_{case.post}_"
                                   f"{case.keep_every}_{method}.json")
            if key.is_file():
                row = json.loads(key.read_text())
                rows.append(dict(row, reused=True))
                continue
            if finished_only:
                if not_run is not None:
                    not_run.append(key.stem)
                continue
            t0 = time.perf_counter()
            if method in ("kiss-icp", "genz-icp", "mad-icp"):
                poses, cpu = run_stream(method, stream, cache)
                run = {"published": poses, "cpu_s": cpu}
            else:
                run = _run_engine(method, stream, cache)
            row = dict(base, method=method, **_score(case, method, run, gt, before, after, hi, truth),
                       wall_s=time.perf_counter() - t0)
            rows.append(row)
            key.parent.mkdir(parents=True, exist_ok=True)
            key.write_text(json.dumps(row))
            print(json.dumps({k: row[k] for k in ("source", "kind", "before", "gap_s", "turn_deg", "method",
                                                  "first_rte_m", "first_rre_deg", "healed_rte_m", "healed_rre_deg",
                                                  "cpu_s")}), flush=True)
    return rows


def hard_summary(rows: List[Dict[str, Any]], methods: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """Per method and over real / simulated / all gaps: % recovered at the first scan, worst error after healing,
    the slowest time to a verified pose and the most CPU one gap's recovery took."""
    out: Dict[str, Dict[str, Any]] = {}
    for method in methods:
        per = {}
        gap = lambda r: r["kind"] != CONTROL  # noqa: E731
        for part, keep in (("real", lambda r: gap(r) and r["source"] in (REAL00, REAL09)),
                           ("sim", lambda r: gap(r) and r["source"] not in (REAL00, REAL09)), ("all", gap),
                           (CONTROL, lambda r: not gap(r))):
            mine = [r for r in rows if r["method"] == method and keep(r)]
            if not mine:
                continue
            hm = np.array([r["healed_rte_m"] for r in mine], float)
            hd = np.array([r["healed_rre_deg"] for r in mine], float)
            times = [r.get("verified_after_s") for r in mine]
            # the target's figure: real rows against the ICP-refined truth of the pair, simulated ones against
            # the simulator's exact poses (a simulated row from before the ICP-refined scoring: the same verdict;
            # None: a real one, rerun it)
            icp = [r.get("recovered_first_icp", None if r["source"] in (REAL00, REAL09) else r["recovered_first"])
                   for r in mine]
            per[part] = {
                "gaps": len(mine), "recovered_first": sum(r["recovered_first"] for r in mine),
                "recovered_first_pct": 100.0 * sum(r["recovered_first"] for r in mine) / len(mine),
                "recovered_first_icp": None if None in icp else sum(icp),
                "recovered_first_icp_pct": None if None in icp else 100.0 * sum(icp) / len(mine),
                "worst_first_icp_deg": max((r["first_rre_icp_deg"] for r in mine
                                            if r.get("first_rre_icp_deg") is not None
                                            and np.isfinite(r["first_rre_icp_deg"])), default=None),
                "healed_ok": sum(r["healed_ok"] for r in mine),
                # a gap without a pose (NaN) is counted, and the worst is then None: it is never hidden by max()
                "without_pose": int(np.isnan(hm).sum()),
                "worst_healed_m": None if np.isnan(hm).any() else float(np.max(hm)),
                "worst_healed_deg": None if np.isnan(hd).any() else float(np.max(hd)),
                "worst_verified_after_s": (None if any(t is None for t in times) else max(times))
                if "verified_after_s" in mine[0] else None,
                "unverified": sum(t is None for t in times) if "verified_after_s" in mine[0] else None,
                "max_recovery_cpu_s": max(r.get("recovery_cpu_s", 0.0) for r in mine)
                if "recovery_cpu_s" in mine[0] else None,
                "cpu_s": sum(r["cpu_s"] for r in mine)}
        out[method] = per
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", nargs="*")
    ap.add_argument("--hard", metavar="WORK", default="",
                    help="run the hard gap suite instead, its simulated drives and expanded scans under WORK")
    ap.add_argument("--shared", default=os.environ.get("RDMNET_SHARED", ""),
                    help="the shared data folder (holding data/); default $RDMNET_SHARED")
    ap.add_argument("--markdown", default="", help="--hard (with --json): the tables of docs/benchmarks.md")
    ap.add_argument("--finished-only", action="store_true",
                    help="--hard: only the (case, method) rows already finished under WORK/rows; the rest listed "
                         "as not_run (a run cut short by a time limit)")
    ap.add_argument("--cases", default="", help="--hard: only these cases (Python slice of hard_cases(), e.g. 0:13)")
    ap.add_argument("--kinds", nargs="+", default=["gap", "jump_forward", "restart"])
    ap.add_argument("--methods", nargs="+", default=["rdmnet", "icp", "kiss-icp"])
    ap.add_argument("--gaps", type=int, default=4, help="gaps per stream (at the sharpest turns)")
    ap.add_argument("--gap-s", type=float, nargs="+", default=[1.0, 2.0], help="gap lengths, one stream each")
    ap.add_argument("--after", type=int, default=5, help="scans after the gap at which the error is measured")
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    if a.hard:
        return hard_main(a)
    if not a.sequences:
        ap.error("give sequences, or --hard WORK")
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


def hard_main(a: argparse.Namespace) -> int:
    if not a.shared or not (Path(a.shared) / "data").is_dir():
        print(f"--hard needs the shared data folder (holding data/): --shared DIR or RDMNET_SHARED, got "
              f"{a.shared!r}", file=sys.stderr)
        return 2
    os.environ["RDMNET_SHARED"] = str(Path(a.shared).resolve())  # rdmnet simulate reads the KITTI paths there
    cases = hard_cases()
    if a.cases:
        cases = cases[slice(*(int(x) if x else None for x in a.cases.split(":")))]
    t0 = time.perf_counter()
    not_run: List[str] = []
    rows = hard_rows(Path(a.hard), Path(a.shared), a.methods, cases, a.finished_only, not_run)
    summary = hard_summary(rows, a.methods)
    print(json.dumps(summary, indent=1))
    if a.json:
        doc = {"command": portable_command(sys.argv), "summary": summary, "targets": {
                   "recovered_first": f"within {RECOVERED_M} m / {RECOVERED_DEG} deg of the recorded GT (real: "
                                      "KITTI's GPS/INS poses), >= 95 % of gaps",
                   "recovered_first_icp": f"within {RECOVERED_M} m / {RECOVERED_DEG} deg, >= 95 % of gaps: real "
                                          "rows against the recorded relative pose refined by ICP of the two raw "
                                          "scans (as the model benchmarks' --gt-icp), simulated rows against the "
                                          "simulator's exact poses",
                   "healed": f"worst <= {HEALED_M} m / {HEALED_DEG} deg (recorded GT, the keyframe chain)"},
               "simulated": [{"name": s.name, "description": s.description,
                              "simulate": ["rdmnet", "simulate", "--motion-distortion"] + s.simulate}
                             for s in HARD_SIMS], "wall_s": time.perf_counter() - t0,
               "not_run": not_run, "rows_reused": sum(bool(r.pop("reused", False)) for r in rows), "rows": rows}
        with open(a.json, "w") as fh:
            json.dump(with_provenance(_strict(doc)), fh, indent=1, allow_nan=False)
    if a.markdown:
        with open(a.json) as fh:  # the tables of what was written (NaN as null)
            Path(a.markdown).write_text(hard_markdown(json.load(fh)))
    return 0


def _pair(m: Optional[float], d: Optional[float], ok: bool) -> str:
    if m is None or d is None:
        return "no pose"
    text = f"{m:.2f} / {d:.2f}"
    return text if ok else f"*{text}*"  # italics: over the target


def hard_markdown(doc: Dict[str, Any]) -> str:
    """The tables of docs/benchmarks.md: one line per gap (first scan after the gap, then the chain after
    healing, m / deg; italics over the target), then the summary per method."""
    methods = list(doc["summary"])
    names = {"rdmnet": "default", "icp": "engine + GICP", "kiss-icp": "KISS-ICP"}
    rows = doc["rows"]
    head = ("| drive | stream | gap s | turn deg | "
            + " | ".join(f"{names.get(m, m)} first ; healed" for m in methods)
            + " | default first, ICP-refined truth (real) | default: verified by, after s, recovery CPU s |")
    out = [head, "|" + "---|" * (6 + len(methods))]
    cases = []
    for r in rows:
        key = (r["source"], r["kind"], r["before"], r["gap_scans"])
        if key not in cases:
            cases.append(key)
    for key in cases:
        mine = {r["method"]: r for r in rows if (r["source"], r["kind"], r["before"], r["gap_scans"]) == key}
        r0 = next(iter(mine.values()))
        cells = []
        for m in methods:
            r = mine.get(m)
            cells.append("-" if r is None else _pair(r["first_rte_m"], r["first_rre_deg"], r["recovered_first"]) +
                         " ; " + _pair(r["healed_rte_m"], r["healed_rre_deg"], r["healed_ok"]))
        d = mine.get("rdmnet", {})
        icp = ("-" if d.get("first_rte_icp_m") is None else
               _pair(d["first_rte_icp_m"], d["first_rre_icp_deg"], d["recovered_first_icp"]))
        ver = (f"{d.get('verified_by')}, {d.get('verified_after_s')}, {d.get('recovery_cpu_s', 0):.1f}"
               if d else "-")
        out.append(f"| {r0['source']} {r0['before']}->{r0['after']} | {r0['kind']} | {r0['gap_s']:.2f} | "
                   f"{r0['turn_deg']:.0f} | " + " | ".join(cells) + f" | {icp} | {ver} |")
    out += ["", "| method | part | gaps | recovered at the first scan (recorded truth) | the same, target truth (real: "
            "ICP-refined) | worst after healing m / deg | worst s to a verified pose | most recovery CPU s (one gap) "
            "| CPU s (all drives) |", "|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        for part, v in doc["summary"][m].items():
            worst = ("no pose" if v["worst_healed_m"] is None else
                     f"{v['worst_healed_m']:.2f} / {v['worst_healed_deg']:.2f}")
            if v["without_pose"]:
                worst += f" ({v['without_pose']} without a pose)"
            cpu = v["max_recovery_cpu_s"]
            icp = ("-" if v.get("recovered_first_icp") is None else
                   f"{v['recovered_first_icp']} ({v['recovered_first_icp_pct']:.0f} %)")
            out.append(f"| {names.get(m, m)} | {part} | {v['gaps']} | {v['recovered_first']} "
                       f"({v['recovered_first_pct']:.0f} %) | {icp} | {worst} | "
                       f"{'-' if v['worst_verified_after_s'] is None else v['worst_verified_after_s']} | "
                       f"{'-' if cpu is None else f'{cpu:.1f}'} | {v['cpu_s']:.0f} |")
    return "\n".join(out) + "\n"


def _strict(obj: Any) -> Any:
    """``obj`` with NaN (no pose) as null: the result file is strict JSON."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


if __name__ == "__main__":
    raise SystemExit(main())

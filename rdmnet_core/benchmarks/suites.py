"""Benchmark suites with exact ground truth: the streams where a motion prior fails (``rdmnet compare --suite``).

Two building blocks, shared by ``rdmnet compare --suite hard`` and ``tools/bench_gaps.py`` (and the same-set
registration pairs of ``tools/bench_pairs.py``):

* **Odometry sequences** simulated with ``rdmnet simulate`` and run through ``rdmnet compare`` (every method in its
  own subprocess, on the same scans): low-rate logs (1-2.5 Hz, 5-10 m between scans) on sharp-turn stretches of
  the KITTI 00 / 05 paths, a highway stretch of the KITTI 01 path, and a sparse VLP-16.
* **Gap streams** built from a 10 Hz sequence (:func:`build_stream`): 1-2 s of scans removed at the sharpest turns
  (``gap``), every later stamp moved 100 s forward (``jump_forward``), or the stamps restarting from the first one
  mid-drive (``restart``, a restarted driver). For every gap the error is that of the relative pose from the last
  scan before the gap to the scan ``after`` scans after it; "recovered" means within 0.5 m / 1 deg.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .compare import METHODS, CompareRequest, run_compare
from .pairs import PairSetRequest, run_pair_set

if TYPE_CHECKING:
    from ..sim.sequence import SimulationRequest

LOG = logging.getLogger("rdmnet.suites")

RECOVERED_M, RECOVERED_DEG = 0.5, 1.0
ALL_METHODS = METHODS  # every method of the comparison


# ------------------------------------------------------------------------------------------------- gap streams
def turn_indices(poses: np.ndarray, count: int, window: int, margin: int) -> List[int]:
    """Indices where the yaw over the next ``window`` scans is largest, at least 2 windows apart."""
    from scipy.spatial.transform import Rotation

    from ..geometry import inverse

    yaw = np.array([Rotation.from_matrix((inverse(poses[i]) @ poses[min(i + window, len(poses) - 1)])[:3, :3])
                    .magnitude() for i in range(len(poses))])
    out: List[int] = []
    for i in np.argsort(-yaw):
        if i < margin or i + window + margin >= len(poses):
            continue
        if all(abs(i - j) > 2 * window + margin for j in out):
            out.append(int(i))
        if len(out) == count:
            break
    return sorted(out)


STREAM_KINDS = ("gap", "jump_forward", "jump_back", "restart", "burst")
JUMP_BACK_S = 5.0  # jump_back: later stamps move this far back (over the engine's stamp_jump_back_s of 1 s)


def build_stream(scans, kind: str, starts: Sequence[int], gap_scans: int, keep_every: int = 4):
    """(stream of (original index, Scan), [(index before gap, index after gap)]) for ``kind`` gap / jump_forward /
    jump_back / restart with ``gap_scans`` scans removed after each of ``starts``; ``burst``: of those
    ``gap_scans`` scans only every ``keep_every``-th arrives (a burst of dropped scans), the event spans the burst."""
    from ..types import Scan

    if kind not in STREAM_KINDS:
        raise ValueError(f"stream kind {kind!r} is not one of {', '.join(STREAM_KINDS)}")
    if kind == "burst" and keep_every < 2:
        raise ValueError(f"burst: keep_every must be >= 2 (1 drops nothing), got {keep_every}")
    removed, events = set(), []
    for s in starts:
        lost = range(s + 1, s + 1 + gap_scans)
        removed.update(i for i in lost if kind != "burst" or (i - s) % keep_every)
        events.append((s, s + 1 + gap_scans))
    out, shift = [], 0
    first = scans[0].stamp_ns
    for i, sc in enumerate(scans):
        if i in removed:
            continue
        for _s, after in events:
            if i == after:
                if kind == "jump_forward":
                    shift += 100 * 10**9
                elif kind == "jump_back":
                    shift -= int(JUMP_BACK_S * 1e9)
                elif kind == "restart":
                    shift = first - sc.stamp_ns  # stamps restart from the first one
        out.append((i, Scan(sc.stamp_ns + shift, sc.points, frame_id=sc.frame_id, index=i)))
    return out, events


def run_stream(method: str, stream, registrar_cache: dict, threads: int = 0) -> Tuple[Dict[int, np.ndarray], float]:
    """Poses by original index of ``method`` over ``stream`` (in this process) and its CPU seconds."""
    poses: Dict[int, np.ndarray] = {}
    if method in ("kiss-icp", "genz-icp", "mad-icp"):
        from ..peers import GenZIcpOdometry, KissIcpConfig, KissIcpOdometry, MadIcpConfig, MadIcpOdometry

        odo = (KissIcpOdometry(KissIcpConfig(max_num_threads=threads)) if method == "kiss-icp" else
               MadIcpOdometry(MadIcpConfig(num_threads=threads)) if method == "mad-icp" else GenZIcpOdometry())
        t0 = time.process_time()
        for i, sc in stream:
            pose = odo.process(sc)
            if pose is not None:  # MAD-ICP skips (and counts) a scan with no point in its range window
                poses[i] = pose
        return poses, time.process_time() - t0
    from ..odometry import OdometryConfig, OdometryEngine
    from ..registration import RegistrarConfig, make_registrar, make_tracker

    cfg = RegistrarConfig(kind=method, device="cpu")
    if threads:
        cfg.limit_threads(threads)
    if method not in registrar_cache:
        registrar_cache[method] = make_registrar(cfg)
    eng = OdometryEngine(OdometryConfig(), registrar_cache[method], tracker=make_tracker(cfg))
    t0 = time.process_time()
    for i, sc in stream:
        res = eng.process(sc)
        if res.estimate is not None:
            poses[i] = res.estimate.pose
    return poses, time.process_time() - t0


def gap_rows(path: str, kinds: Sequence[str], methods: Sequence[str], gaps: int, gap_s: Sequence[float],
             after: int, threads: int = 0, name: Optional[str] = None) -> List[Dict[str, Any]]:
    """One row per (stream kind, gap length, method, gap) of the KITTI-layout sequence at ``path``."""
    from scipy.spatial.transform import Rotation

    from ..evaluation import pose_error
    from ..geometry import inverse
    from ..sources.kitti import KittiSource

    src = KittiSource(path)
    scans = list(src)
    gt = src.ground_truth.poses
    period = np.median(np.diff([s.stamp_ns for s in scans])) * 1e-9
    rows, cache = [], {}
    for kind in kinds:
        for g in gap_s:
            gap_scans = max(1, int(round(g / period)))
            starts = turn_indices(gt, gaps, gap_scans, after + 3)
            stream, events = build_stream(scans, kind, starts, gap_scans)
            for method in methods:
                poses, cpu = run_stream(method, stream, cache, threads)
                for before, aft in events:
                    k = aft + after
                    ok = before in poses and k in poses
                    rre, rte = (pose_error(inverse(poses[before]) @ poses[k], inverse(gt[before]) @ gt[k])
                                if ok else (float("nan"), float("nan")))
                    turn = float(np.degrees(Rotation.from_matrix((inverse(gt[before]) @ gt[aft])[:3, :3])
                                            .magnitude()))
                    row = dict(sequence=name or path, kind=kind, gap_s=g, method=method, before=before, after=aft,
                               turn_deg=turn, rte_m=rte, rre_deg=rre,
                               recovered=bool(ok and rte <= RECOVERED_M and rre <= RECOVERED_DEG), cpu_s=cpu)
                    rows.append(row)
                    LOG.info("%s", json.dumps(row))
    return rows


def gap_summary(rows: List[Dict[str, Any]], methods: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """Per method: gaps, recovered (count and %), median RTE / RRE over all its gaps."""
    out = {}
    for method in methods:
        mine = [r for r in rows if r["method"] == method]
        rec = sum(r["recovered"] for r in mine)
        out[method] = {"gaps": len(mine), "recovered": rec, "recovered_pct": 100.0 * rec / max(1, len(mine)),
                       "median_rte_m": float(np.nanmedian([r["rte_m"] for r in mine])) if mine else None,
                       "median_rre_deg": float(np.nanmedian([r["rre_deg"] for r in mine])) if mine else None}
    return out


# ------------------------------------------------------------------------------------------------- same-set pairs
# (label, registrar, refine, which metrics: the refined run also gives the model-only answers of the same call)
PAIR_REGISTRARS = (("RDMNet (shipped model) + GICP refine", "rdmnet", True, None),
                   ("RDMNet (shipped model) only", "rdmnet", True, "unrefined"),
                   ("GICP from the identity", "icp", False, None))


def same_set_pairs(path: str, name: str, description: str, distance: float = 10.0, device: str = "cpu",
                   progress: bool = False, all_pairs: bool = False) -> Dict[str, Any]:
    """Every registrar of :data:`PAIR_REGISTRARS` on the very same raw pairs of ``path`` (KITTI pair rule at
    ``distance`` on the ground truth, or with ``all_pairs`` every (i, j > i) pair of a short sequence; no initial
    guess), through ``rdmnet evaluate --pairs``'s own code (:func:`~rdmnet_core.benchmarks.pairs.run_pair_set`)."""
    runs: Dict[Tuple[str, bool], Dict[str, Any]] = {}
    for _, kind, refine, _ in PAIR_REGISTRARS:
        if (kind, refine) in runs:
            continue
        # Against the poses as recorded, real sets too (the table says so; the model-targets table uses ICP's).
        runs[(kind, refine)] = run_pair_set(PairSetRequest(path, registrar=kind, pair_distance=distance,
                                                           device=device, gt_mode="recorded", refine=refine,
                                                           progress=progress, all_pairs=all_pairs))
    pair_sets = {json.dumps(m["pair_indices"]) for m in runs.values()}
    if len(pair_sets) != 1:
        raise RuntimeError(f"{name}: the registrars were scored on different pairs")
    regs = []
    for label, kind, refine, part in PAIR_REGISTRARS:
        full = runs[(kind, refine)]
        m = full[part] if part else full
        regs.append({"label": label, "registrar": kind, "pairs": m["pairs"], "rr_pct": 100.0 * m["rr"],
                     "rre_deg": m["rre_deg"], "rte_m": m["rte_m"], "median_rte_all_m": m["rte_median_m"],
                     "median_rre_all_deg": m["rre_median_deg"], "ir": m.get("ir"), "fmr": m.get("fmr"),
                     "median_wall_s": full["seconds_per_pair"] if part is None else None})
    first = next(iter(runs.values()))
    return {"name": name, "description": description, "sequence": path, "rule": first["rule"],
            "pair_indices": first["pair_indices"], "registrars": regs}


# ------------------------------------------------------------------------------------------------- the hard suite
@dataclass
class SuiteSequence:
    """A simulated sequence of a suite: ``rdmnet simulate`` arguments (with --motion-distortion) and what it tests."""

    name: str
    description: str
    simulate: List[str]
    gaps: bool = False  # a gap-stream source (10 Hz) rather than an odometry sequence
    extra: Dict[str, Any] = field(default_factory=dict)

    def request(self) -> "SimulationRequest":
        """The :class:`~rdmnet_core.sim.sequence.SimulationRequest` of :attr:`simulate` (``rdmnet simulate``'s
        options; a suite sequence always has motion distortion)."""
        from ..sim.sequence import SimulationRequest

        args = list(self.simulate)
        values: Dict[str, Any] = {}
        if len(args) % 2:
            raise ValueError(f"suite sequence {self.name}: options {args} are not OPTION VALUE pairs")
        for option, text in zip(args[::2], args[1::2]):
            if option not in SIMULATE_OPTIONS:
                raise ValueError(f"suite sequence {self.name}: {option} is not a simulate option a suite sequence "
                                 f"may give (one of {', '.join(SIMULATE_OPTIONS)})")
            key, kind = SIMULATE_OPTIONS[option]
            try:
                values[key] = kind(text)
            except ValueError:
                raise ValueError(f"suite sequence {self.name}: {option} {text!r} is not a {kind.__name__}") from None
        return SimulationRequest(motion_distortion=True, **values)


# The `rdmnet simulate` options of a suite sequence (its command line is recorded with the suite's results): the
# SimulationRequest field each sets and the field's type.
SIMULATE_OPTIONS: Dict[str, Tuple[str, type]] = {
    "--trajectory": ("trajectory", str), "--start-index": ("start_index", int), "--stride": ("stride", int),
    "--scans": ("scans", int), "--seed": ("seed", int), "--sensor": ("sensor", str), "--speed": ("speed", float),
    "--moving-cars": ("moving_cars_per_km", float)}


# Short stretches chosen from the KITTI ground-truth paths (heading change over 100 frames): KITTI 00 frames 400-600
# and KITTI 05 from 1180 hold the sharpest corners,
# KITTI 01 is the highway (~25 m/s). The spacing and turns each stretch really has are in the result (sequence_stats).
HARD_SUITE: List[SuiteSequence] = [
    SuiteSequence("k00_1hz_turns", "KITTI 00 path through its corners, 1 Hz",
                  ["--trajectory", "kitti-00", "--start-index", "380", "--stride", "10", "--scans", "24",
                   "--seed", "1600"]),
    SuiteSequence("k05_2hz_sharp", "KITTI 05 path, its sharpest bend, 2 Hz",
                  ["--trajectory", "kitti-05", "--start-index", "1180", "--stride", "5", "--scans", "30",
                   "--seed", "1605"]),
    SuiteSequence("k01_2.5hz_highway", "KITTI 01 highway, 2.5 Hz",
                  ["--trajectory", "kitti-01", "--start-index", "100", "--stride", "4", "--scans", "30",
                   "--seed", "1601"]),
    SuiteSequence("k00_1.25hz_vlp16", "KITTI 00 path through its corners, 1.25 Hz, sparse VLP-16",
                  ["--trajectory", "kitti-00", "--start-index", "380", "--stride", "8", "--scans", "30",
                   "--seed", "1616", "--sensor", "vlp16"]),
    SuiteSequence("k00_10hz_turns", "KITTI 00 path at 10 Hz through a corner: gaps of 1 and 2 s at its two "
                  "sharpest turns, plain and with the stream restarted",
                  ["--trajectory", "kitti-00", "--start-index", "390", "--scans", "130", "--seed", "1610"],
                  gaps=True, extra={"kinds": ["gap", "restart"], "gap_s": [1.0, 2.0], "gaps": 2, "after": 5}),
]
SUITES = {"hard": HARD_SUITE}


def sequence_stats(path: str) -> Dict[str, Any]:
    """What a sequence's ground truth holds: scans, path length, spacing, heading change (all and worst step)."""
    from scipy.spatial.transform import Rotation

    from ..geometry import inverse
    from ..sources.kitti import KittiSource

    src = KittiSource(path)
    gt = src.ground_truth.poses
    steps = [inverse(a) @ b for a, b in zip(gt[:-1], gt[1:])]
    dist = np.array([np.linalg.norm(T[:3, 3]) for T in steps])
    yaw = np.array([np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude()) for T in steps])
    stamps = np.asarray(src.ground_truth.stamps_ns, np.float64) * 1e-9
    return {"scans": len(gt), "path_m": float(dist.sum()), "median_spacing_m": float(np.median(dist)),
            "max_spacing_m": float(dist.max()), "rate_hz": float(1.0 / np.median(np.diff(stamps))),
            "turn_total_deg": float(yaw.sum()), "max_turn_between_scans_deg": float(yaw.max())}


def simulate_sequence(seq: SuiteSequence, work_dir: Path, progress: bool = False) -> Path:
    """The KITTI-layout folder of ``seq`` under ``work_dir``; simulated unless it was made with the same arguments."""
    from ..sim.sequence import write_sequence
    from ..sources.base import SourceError

    out = work_dir / "seq" / seq.name
    # The stamp is the `rdmnet simulate` command line that makes the same folder (as older suite runs wrote it).
    argv = ["--output", str(out), "--motion-distortion", "--no-bag", "--overwrite"] + list(seq.simulate)
    stamp = out / "suite_args.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == argv and (out / "poses.txt").is_file():
        return out
    try:
        write_sequence(seq.request(), out, bag=False, overwrite=True, progress=progress)
    except (ValueError, FileNotFoundError, SourceError) as exc:  # TrajectoryError is a ValueError
        raise RuntimeError(f"simulating {seq.name} failed (rdmnet simulate {' '.join(argv)}): {exc}") from exc
    stamp.write_text(json.dumps(argv))
    return out


def run_suite(name: str, request: CompareRequest) -> Dict[str, Any]:
    """Every sequence of suite ``name``, every method of ``request`` on the same scans: the comparison rows of its
    odometry sequences (``request``'s own sequences are not run) and the gap rows of its gap-stream sources."""
    methods = list(request.methods)
    work = Path(request.work_dir)
    t0 = time.perf_counter()
    seqs = SUITES[name]
    paths = {s.name: simulate_sequence(s, work) for s in seqs}
    odometry = [(s.name, str(paths[s.name])) for s in seqs if not s.gaps]
    rows = run_compare(replace(request, methods=methods, sims=[], real=False, sequences=odometry))
    gaps: List[Dict[str, Any]] = []
    for s in seqs:
        if s.gaps:
            e = s.extra
            gaps += gap_rows(str(paths[s.name]), e["kinds"], methods, e["gaps"], e["gap_s"], e["after"],
                             threads=request.threads, name=s.name)
    return {"suite": name, "methods": methods,
            "sequences": [{"name": s.name, "description": s.description, "gaps": s.gaps,
                           "simulate": ["rdmnet", "simulate", "--motion-distortion"] + s.simulate,
                           "stats": sequence_stats(str(paths[s.name])), **s.extra} for s in seqs],
            "rows": rows, "gap_rows": gaps, "gap_summary": gap_summary(gaps, methods),
            "wall_s": time.perf_counter() - t0}


__all__ = ["ALL_METHODS", "HARD_SUITE", "PAIR_REGISTRARS", "SIMULATE_OPTIONS", "SUITES", "SuiteSequence",
           "build_stream", "gap_rows", "gap_summary", "run_stream", "run_suite", "same_set_pairs", "sequence_stats",
           "simulate_sequence", "turn_indices"]

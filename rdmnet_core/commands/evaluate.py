"""``rdmnet evaluate``: metrics against ground truth, for a results folder, a pose file or a registration set.

Examples::

    rdmnet evaluate results/seq09                         # a `rdmnet replay` folder: GT from its recorded source
    rdmnet evaluate poses_tum.txt --gt /data/kitti/09     # a TUM / KITTI pose file against a KITTI folder or bag
    rdmnet evaluate est_kitti.txt --gt 09.txt --gt-calib calib.txt   # against a bare KITTI cam0 pose file
    rdmnet evaluate /data/kitti/08 --pairs --registrar rdmnet --checkpoint model.pth   # RR/RRE/RTE/IR/FMR

Trajectory metrics (:mod:`rdmnet_core.evaluation`): ATE (RMSE after SE(3) Umeyama alignment), RPE per frame and per
10 m, KITTI devkit drift (translation % and deg/100 m over 100..800 m segments), end-pose error. Estimates are
matched to ground truth by stamp (interpolated); a KITTI pose file has no stamps, so its rows are taken to be the
ground truth's first rows, in order.

Registration sets (``--pairs``): scan pairs of the sequence chosen by the FCGF / RDMNet KITTI rule (``--pair-distance``
10 m) or every ``--pair-gap`` frames, each registered by the chosen registrar with no initial guess (the paper's
protocol), scored with :mod:`rdmnet_core.pair_metrics`: RR (RRE < 5 deg and RTE < 2 m), RRE / RTE over the
successful pairs, IR at ``--ir-radius`` (0.6 m) and FMR (IR >= 5 %). ``--all-pairs`` takes every (i, j > i) pair of a
short sequence instead; ``--refine`` GICP-refines each estimate and reports the model-only figures beside the refined
ones (IR / FMR are of the network's correspondences either way). ``--direction`` registers the earlier scan onto the
later one (``forward``, the official pairs), the later onto the earlier (``reverse``: what an odometry engine does when
it registers a new scan onto an older keyframe) or each pair both ways (``both``: the set's figures over all
registrations, and each direction's apart). ``--gt-icp`` scores against the benchmark's pair ground truth: the
recorded poses refined by point-to-point ICP of the raw scans (0.5 m, RDMNet's setting); KITTI's GPS/INS poses alone
are off by a median 15 cm on 8-10 m pairs, more than the accuracy being measured. It is the default for real
recordings; simulated sequences (a ``simulation.yaml`` beside the scans) are scored against their exact poses, and
``--gt-recorded`` scores any sequence against its poses as recorded.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

LOG = logging.getLogger("rdmnet.evaluate")


class EvaluationInputError(ValueError):
    """The inputs cannot be evaluated (the message says why and what to pass)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, help="results folder of `rdmnet replay`, a TUM / KITTI pose file, or (with "
                                            "--pairs) a sequence with ground truth")
    p.add_argument("--gt", type=Path, help="ground truth: KITTI folder, bag (with --gt-topic), TUM file, or KITTI "
                                           "pose file (default for a results folder: its recorded source)")
    p.add_argument("--gt-topic", help="nav_msgs/Odometry ground-truth topic of a bag")
    p.add_argument("--gt-calib", type=Path, help="KITTI calib.txt: moves a bare KITTI cam0 pose file to the LiDAR "
                                                 "frame (Tr velodyne -> cam0)")
    p.add_argument("--gt-times", type=Path, help="KITTI times.txt (seconds per row) giving a KITTI pose file stamps")
    p.add_argument("--format", choices=("auto", "tum", "kitti"), default="auto", help="estimate file format")
    p.add_argument("--rpe-delta", type=float, default=10.0, help="RPE distance (m, default 10)")
    p.add_argument("--json", type=Path, help="write all metrics to this JSON file")
    g = p.add_argument_group("registration sets (--pairs)")
    g.add_argument("--pairs", action="store_true", help="register pairs of INPUT's scans and score them")
    g.add_argument("--pair-distance", type=float, default=10.0, help="KITTI pair rule distance (m, default 10)")
    g.add_argument("--pair-gap", type=int, help="instead: pair every frame i with i + GAP")
    g.add_argument("--all-pairs", action="store_true",
                   help="instead: every (i, j > i) pair of a short sequence (e.g. the 5 real KITTI frames)")
    g.add_argument("--refine", action="store_true",
                   help="also GICP-refine each estimate; reports model-only and refined metrics side by side")
    g.add_argument("--direction", choices=("forward", "reverse", "both"), default="forward",
                   help="forward: earlier scan onto the later (official); reverse: later onto earlier; both")
    gt = g.add_mutually_exclusive_group()
    gt.add_argument("--gt-icp", dest="gt_mode", action="store_const", const="icp", default="auto",
                    help="ground truth of each pair refined by ICP of the raw scans (the KITTI benchmark's protocol; "
                         "default for real recordings)")
    gt.add_argument("--gt-recorded", dest="gt_mode", action="store_const", const="recorded",
                    help="the poses as recorded (default for simulations, whose ground truth is exact)")
    g.add_argument("--per-pair", action="store_true", help="print RRE / RTE of every pair")
    g.add_argument("--max-pairs", type=int, help="at most this many pairs")
    g.add_argument("--registrar", choices=("rdmnet", "icp"), default="rdmnet", help="registrar (default rdmnet)")
    g.add_argument("--checkpoint", help="RDMNet weights (default: the shipped model)")
    g.add_argument("--device", default="auto", help="torch device for RDMNet")
    g.add_argument("--ir-radius", type=float, default=0.6, help="inlier radius of IR (m, default 0.6 as RDMNet)")
    g.add_argument("--topic", help="PointCloud2 topic of a bag INPUT")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


# --------------------------------------------------------------------------------------------- reading inputs
def detect_pose_format(path: Path) -> str:
    """'tum' (8 values per line) or 'kitti' (12, or 13 with a time column), from the first data line."""
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            n = len(line.replace(",", " ").split())
            if n == 8:
                return "tum"
            if n in (12, 13):
                return "kitti"
            raise EvaluationInputError(f"{path}: first data line has {n} values; expected 8 (TUM) or 12 (KITTI)")
    raise EvaluationInputError(f"{path}: no poses")


def read_estimate(path: Path, fmt: str = "auto") -> Tuple[Optional[np.ndarray], np.ndarray]:
    """(stamps_ns or None for a stamp-less KITTI file, (N,4,4) poses)."""
    from ..sinks.pose_files import parse_kitti_pose_table, read_tum_poses

    fmt = detect_pose_format(path) if fmt == "auto" else fmt
    if fmt == "tum":
        return read_tum_poses(path)
    times, poses = parse_kitti_pose_table(path)
    return (None if times is None else np.round(times * 1e9).astype(np.int64)), poses


def load_ground_truth(gt: Path, gt_topic: Optional[str] = None, calib: Optional[Path] = None,
                      times: Optional[Path] = None):
    """(stamps_ns or None, (N,4,4) poses relative to the first, frame name) of any supported ground truth."""
    from ..geometry import inverse

    if not gt.exists():
        raise EvaluationInputError(f"ground truth {gt} does not exist")
    if gt.is_file() and gt.suffix in (".txt", ".csv", ".tum", ""):
        stamps, poses = read_estimate(gt)
        if times is not None:
            seconds = np.loadtxt(times, dtype=np.float64, ndmin=1)
            if len(seconds) != len(poses):
                raise EvaluationInputError(f"{times}: {len(seconds)} stamps for {len(poses)} poses of {gt}")
            stamps = np.round(seconds * 1e9).astype(np.int64)
        if calib is not None:
            from ..sources.kitti import read_kitti_calib

            Tr = read_kitti_calib(calib).get("Tr")
            if Tr is None:
                raise EvaluationInputError(f"{calib}: no 'Tr:' entry")
            poses = inverse(Tr)[None] @ poses @ Tr[None]
        if len(poses):
            poses = inverse(poses[0])[None] @ poses
        return stamps, poses, "lidar" if calib is not None else "as given"
    from ..sources import open_source

    source = open_source(gt, gt_topic=gt_topic)
    if source.ground_truth is None or len(source.ground_truth) == 0:
        raise EvaluationInputError(f"{gt} has no ground truth" + ("" if gt_topic else
                                   " (a bag needs --gt-topic, a KITTI folder poses.txt + calib.txt)"))
    g = source.ground_truth
    return g.stamps_ns, g.poses, g.frame


def _match_by_index(est_stamps, est_poses, gt_stamps, gt_poses):
    """Give stamp-less sides stamps by row index (KITTI files are one pose per scan, in order)."""
    if est_stamps is None or gt_stamps is None:
        if len(est_poses) > len(gt_poses):
            raise EvaluationInputError(f"estimate has {len(est_poses)} poses but the ground truth {len(gt_poses)}; "
                                       "without stamps the rows must correspond one to one")
        if est_stamps is None and gt_stamps is not None:
            est_stamps = gt_stamps[:len(est_poses)]
        elif gt_stamps is None and est_stamps is not None:
            raise EvaluationInputError("the ground truth has no stamps but the estimate has: pass --gt-times "
                                       "times.txt, a TUM ground truth or a KITTI folder")
        else:
            est_stamps = np.arange(len(est_poses), dtype=np.int64) * 100_000_000
            gt_stamps = np.arange(len(gt_poses), dtype=np.int64) * 100_000_000
    return est_stamps, est_poses, gt_stamps, gt_poses


def evaluate_pose_file(path: Path, gt: Path, gt_topic=None, calib=None, fmt="auto",
                       rpe_delta: float = 10.0, times: Optional[Path] = None) -> Dict[str, Any]:
    from ..evaluation import trajectory_metrics

    est_stamps, est_poses = read_estimate(path, fmt)
    if len(est_poses) == 0:
        raise EvaluationInputError(f"{path}: no poses")
    gt_stamps, gt_poses, frame = load_ground_truth(gt, gt_topic, calib, times)
    est_stamps, est_poses, gt_stamps, gt_poses = _match_by_index(est_stamps, est_poses, gt_stamps, gt_poses)
    out = {"estimate": str(path), "ground_truth": str(gt), "ground_truth_frame": frame}
    out["trajectory"] = trajectory_metrics(est_stamps, est_poses, gt_stamps, gt_poses, rpe_delta=rpe_delta)
    return out


def evaluate_results_folder(folder: Path, gt: Optional[Path] = None, gt_topic=None,
                            rpe_delta: float = 10.0) -> Dict[str, Any]:
    """Metrics of a `rdmnet replay` folder: trajectory + its scan-to-keyframe registrations (RR, RRE, RTE)."""
    import yaml

    from ..odometry import parse_extrinsic
    from ..sources import open_source
    from ..replay_run import replay_metrics

    cfg_path = folder / "config.yaml"
    if not (folder / "poses_tum.txt").is_file():
        raise EvaluationInputError(f"{folder} is not a results folder of `rdmnet replay` (no poses_tum.txt)")
    cfg = yaml.safe_load(cfg_path.read_text()) if cfg_path.is_file() else {}
    replay = cfg.get("replay") or {}
    if gt is None:
        if not replay.get("source"):
            raise EvaluationInputError(f"{folder}: no recorded source in config.yaml; pass --gt")
        gt = Path(replay["source"])
        gt_topic = gt_topic or replay.get("gt_topic")
    if gt.is_file() and gt.suffix in (".txt", ".tum", ".csv"):
        return evaluate_pose_file(folder / "poses_tum.txt", gt, gt_topic, None, "tum", rpe_delta)
    source = open_source(gt, gt_topic=gt_topic)
    if source.ground_truth is None:
        raise EvaluationInputError(f"{gt} has no ground truth (a bag needs --gt-topic)")
    extrinsic = parse_extrinsic(((cfg.get("odometry") or {}).get("extrinsic_base_lidar")) or None)
    summary_path = folder / "summary.json"
    frame_id = json.loads(summary_path.read_text()).get("frame_id", "") if summary_path.is_file() else ""
    metrics = replay_metrics(folder, source, extrinsic, frame_id)
    if metrics is None:
        raise EvaluationInputError(f"{folder}: nothing to evaluate (no poses or empty ground truth)")
    metrics.update({"estimate": str(folder), "ground_truth": str(gt)})
    return metrics


# --------------------------------------------------------------------------------------------- registration sets
def choose_pairs(gt_poses: np.ndarray, distance: float = 10.0, gap: Optional[int] = None,
                 max_pairs: Optional[int] = None, all_pairs: bool = False) -> List[Tuple[int, int]]:
    from ..pair_metrics import kitti_pair_indices

    if all_pairs:
        n = len(gt_poses)
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    elif gap is not None:
        if gap < 1:
            raise EvaluationInputError("--pair-gap must be >= 1")
        pairs = [(i, i + gap) for i in range(0, len(gt_poses) - gap)]
    else:
        pairs = kitti_pair_indices(gt_poses, distance)
    return pairs[:max_pairs] if max_pairs else pairs


def evaluate_registration_set(source, registrar, pairs: List[Tuple[int, int]], ir_radius: float = 0.6,
                              progress: bool = False, gt_icp: bool = False) -> Dict[str, Any]:
    """Register every (src, ref) pair of scan positions of ``source`` (no initial guess) and score the set.
    ``gt_icp``: each pair's ground truth refined by ICP of the raw scans
    (:func:`~rdmnet_core.pair_metrics.icp_refined_ground_truth`); ``gt_icp_correction`` says by how much.

    Scans are streamed: only those of pending pairs are held (the KITTI chain holds at most two at a time).
    """
    from ..evaluation import interpolate_poses
    from ..pair_metrics import icp_refined_ground_truth, pair_errors, registration_set_metrics

    gt = source.ground_truth
    need: Dict[int, List[int]] = {}
    for k, (a, b) in enumerate(pairs):
        need.setdefault(a, []).append(k)
        need.setdefault(b, []).append(k)
    held: Dict[int, Any] = {}
    est = [None] * len(pairs)
    gts = [None] * len(pairs)
    corr: List[Any] = [None] * len(pairs)
    seeds: List[Any] = [None] * len(pairs)  # model-only transforms when the registrar refines
    seconds: List[float] = []
    corrections: List[Tuple[float, float]] = []  # (RRE deg, RTE m) of the recorded GT against the ICP-refined one
    messages: Dict[str, int] = {}
    remaining = {k: 2 for k in range(len(pairs))}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pairs), unit="pair", desc="registration set")
    position = -1
    for scan in source:
        position += 1
        if position not in need:
            continue
        held[position] = scan
        for k in need[position]:
            remaining[k] -= 1
            if remaining[k]:
                continue
            a, b = pairs[k]
            src, ref = held[a], held[b]
            ok, T = interpolate_poses(gt.stamps_ns, gt.poses, np.array([src.stamp_ns, ref.stamp_ns]))
            if not ok.all():
                messages["no ground truth at a scan stamp"] = messages.get("no ground truth at a scan stamp", 0) + 1
            else:
                t0 = time.perf_counter()
                reg = registrar.register(src.points, ref.points)
                seconds.append(time.perf_counter() - t0)
                est[k] = np.asarray(reg.transform, np.float64)
                gts[k] = np.linalg.inv(T[1]) @ T[0]  # src -> ref
                if gt_icp:
                    refined = icp_refined_ground_truth(ref.points, src.points, gts[k])
                    corrections.append(tuple(float(e[0]) for e in pair_errors(gts[k], refined)))
                    gts[k] = refined
                corr[k] = (reg.ref_corr_points, reg.src_corr_points)
                # A refining registrar keeps the model's answer as seed_transform; a registration that failed
                # before refinement has only the model's answer.
                seeds[k] = np.asarray(reg.seed_transform if reg.seed_transform is not None else reg.transform,
                                      np.float64)
                if not reg.success:
                    key = f"registration failed: {reg.message}"
                    messages[key] = messages.get(key, 0) + 1
            if bar is not None:
                bar.update(1)
        for i in [i for i in held if all(remaining[k] == 0 for k in need[i])]:
            del held[i]  # every pair of this scan is done
    if bar is not None:
        bar.close()
    done = [k for k in range(len(pairs)) if est[k] is not None]
    unseen = sum(1 for k in range(len(pairs)) if remaining[k] > 0)
    if unseen:
        messages["pairs not evaluated: a scan is missing from the source"] = unseen
    # Registrars without correspondences (ICP) leave IR / FMR undefined; for the others an empty set is IR 0.
    has_corr = any(len(corr[k][0]) for k in done)
    E = np.array([est[k] for k in done]).reshape(-1, 4, 4)
    G = np.array([gts[k] for k in done]).reshape(-1, 4, 4)
    S = np.array([seeds[k] for k in done]).reshape(-1, 4, 4)
    metrics = registration_set_metrics(E, G, [corr[k] for k in done] if has_corr else None, ir_radius=ir_radius)
    if done and getattr(registrar, "refiner", None) is not None:
        # Refinement changes only the transform: IR / FMR (of the network's correspondences) stay those above.
        metrics["unrefined"] = registration_set_metrics(S, G, None, ir_radius=ir_radius)

    rre, rte = pair_errors(E, G)
    metrics["per_pair"] = [{"src": int(pairs[k][0]), "ref": int(pairs[k][1]), "rre_deg": float(a), "rte_m": float(b),
                            "gt_distance_m": float(np.linalg.norm(g[:3, 3]))}
                           for k, a, b, g in zip(done, rre, rte, G)]
    if "unrefined" in metrics:
        rre0, rte0 = pair_errors(S, G)
        for row, a, b in zip(metrics["per_pair"], rre0, rte0):
            row.update(unrefined_rre_deg=float(a), unrefined_rte_m=float(b))
    # A set with pairs both ways (--direction both) is also scored per direction: forward = earlier onto later.
    forward = np.array([pairs[k][0] < pairs[k][1] for k in done], bool)
    if forward.any() and not forward.all():
        metrics["directions"] = {}
        for name, sel in (("forward", forward), ("reverse", ~forward)):
            idx = np.flatnonzero(sel)
            d = registration_set_metrics(E[idx], G[idx], [corr[done[i]] for i in idx] if has_corr else None,
                                         ir_radius=ir_radius)
            if "unrefined" in metrics:
                d["unrefined"] = registration_set_metrics(S[idx], G[idx], None, ir_radius=ir_radius)
            metrics["directions"][name] = d
    if corrections:
        c = np.array(corrections)
        metrics["gt_icp_correction"] = {"median_rre_deg": float(np.median(c[:, 0])),
                                        "max_rre_deg": float(c[:, 0].max()),
                                        "median_rte_m": float(np.median(c[:, 1])), "max_rte_m": float(c[:, 1].max())}
    metrics["pairs_requested"] = len(pairs)
    metrics["notes"] = {m: v for m, v in messages.items() if v}
    metrics["seconds_per_pair"] = float(np.median(seconds)) if seconds else float("nan")
    metrics["pair_indices"] = [list(pairs[k]) for k in done]
    return metrics


def pairs_from_argv(argv: List[str]) -> Dict[str, Any]:
    """The metrics ``rdmnet evaluate ARGV --pairs ...`` computes (for benchmarks that score many sets)."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return _run_pairs(parser.parse_args(argv))


def is_simulation(path: Path) -> bool:
    """Whether ``path`` (a KITTI folder or a bag) was written by ``rdmnet simulate``: its ground truth is exact."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    return any((d / "simulation.yaml").is_file() for d in (folder, folder.parent))


def _run_pairs(args) -> Dict[str, Any]:
    from ..registration import RegistrarConfig, make_registrar
    from ..sources import open_source

    source = open_source(args.input, topic=args.topic, gt_topic=args.gt_topic)
    if source.ground_truth is None:
        raise EvaluationInputError(f"{args.input} has no ground truth (KITTI poses.txt + calib.txt, or --gt-topic)")
    # The pair rule runs on the ground truth at the scan stamps (a bag's ground truth may be 100 Hz): one pass
    # over the source collects the stamps of the scans it actually yields, in the order the second pass sees them.
    from ..evaluation import interpolate_poses

    stamps = np.array([scan.stamp_ns for scan in source], np.int64)
    valid, at_scans = interpolate_poses(source.ground_truth.stamps_ns, source.ground_truth.poses, stamps)
    if not valid.any():
        raise EvaluationInputError(f"{args.input}: no scan stamp is covered by the ground truth")
    # Scans without ground truth keep their position but can never be picked (their pose is put out of reach).
    at_scans[~valid, :3, 3] = np.nan
    pairs = choose_pairs(at_scans, args.pair_distance, args.pair_gap, None, all_pairs=args.all_pairs)
    pairs = [(a, b) for a, b in pairs if valid[a] and valid[b]][:args.max_pairs or None]
    if not pairs:
        raise EvaluationInputError(f"{args.input}: no pair satisfies the rule (the KITTI rule needs > "
                                   f"{args.pair_distance:g} m within 100 frames; use --pair-gap on short sequences)")
    cfg = RegistrarConfig(kind=args.registrar, checkpoint=args.checkpoint or "", device=args.device)
    cfg.refine.enabled = bool(args.refine)
    cfg.icp.source_resolution = 0.0  # single pairs: plain GICP (the tracker's coarse source is for the sensor rate)
    registrar = make_registrar(cfg)
    reverse = [(b, a) for a, b in pairs]
    ordered = {"forward": pairs, "reverse": reverse, "both": pairs + reverse}[args.direction]
    simulated = is_simulation(args.input)
    gt_icp = args.gt_mode == "icp" or (args.gt_mode == "auto" and not simulated)
    metrics = evaluate_registration_set(source, registrar, ordered, args.ir_radius, progress=not args.no_progress,
                                        gt_icp=gt_icp)
    metrics.update({"direction": args.direction, "gt": "ICP-refined" if gt_icp else "recorded",
                    "gt_choice": "default (auto)" if args.gt_mode == "auto" else "given", "simulated": simulated,
                    "sequence": str(args.input), "registrar": args.registrar, "refine": cfg.refines,
                    "checkpoint": args.checkpoint or ("(shipped default)" if args.registrar == "rdmnet" else None),
                    "rule": "every pair" if args.all_pairs else f"every {args.pair_gap} frames" if args.pair_gap
                    else f"KITTI pair rule, {args.pair_distance:g} m"})
    return metrics


# --------------------------------------------------------------------------------------------- report
def _f(v, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def format_trajectory(m: Dict[str, Any]) -> str:
    lines = [f"matched poses: {m['matched_poses']} of {m['estimated_poses']}"]
    if "note" in m:
        return "\n".join(lines + [m["note"]])
    lines.append(f"path length: {m['path_length_m']:.1f} m")
    a = m["ate"]
    lines.append(f"ATE (SE(3)-aligned): RMSE {a['rmse_m']:.4f} m, mean {a['mean_m']:.4f}, max {a['max_m']:.4f}")
    if m.get("rpe_per_frame"):
        r = m["rpe_per_frame"]
        lines.append(f"RPE per frame: {r['trans_rmse_m']:.4f} m, {r['rot_rmse_deg']:.4f} deg RMSE ({r['pairs']} pairs)")
    if m.get("rpe_per_distance"):
        r = m["rpe_per_distance"]
        lines.append(f"RPE per {r['delta_m']:g} m: {r['trans_rmse_m']:.4f} m, {r['rot_rmse_deg']:.4f} deg RMSE, "
                     f"{r['trans_percent']:.2f} % ({r['pairs']} pairs)")
    d = m.get("kitti_drift")
    if d:
        lines.append(f"KITTI drift: {d['trans_percent']:.3f} % translation, {d['rot_deg_per_100m']:.4f} deg/100 m "
                     f"({d['segments']} segments of 100..800 m)")
    else:
        lines.append(f"KITTI drift: n/a ({m.get('kitti_drift_note', '')})")
    e = m["end_pose_error"]
    lines.append(f"end-pose error: {e['trans_m']:.4f} m, {e['rot_deg']:.4f} deg")
    return "\n".join(lines)


def format_pairs(m: Dict[str, Any], per_pair: bool = False) -> str:
    if not m.get("pairs"):
        return f"registration set: no pairs evaluated ({m.get('notes') or m.get('note', '')})"
    if "unrefined" in m:
        s = _set_line("model only", m["unrefined"]) + "\n" + _set_line("refined (GICP)", m) + "\n"
    else:
        s = _set_line("registration set", m) + "\n"
    for name, d in m.get("directions", {}).items():
        for label, part in (("model only", d.get("unrefined")), ("", d)):
            if part:
                s += (f"  {name}{' ' + label if label else ''}: {part['pairs']} pairs, RR {100 * part['rr']:.2f} %, "
                      f"RRE {_f(part['rre_deg'], '.3f')} deg, RTE {_f(100 * part['rte_m'], '.1f')} cm\n")
    if m.get("gt_icp_correction"):
        c = m["gt_icp_correction"]
        s += (f"ground truth refined by ICP: recorded poses off by a median {100 * c['median_rte_m']:.1f} cm / "
              f"{c['median_rre_deg']:.3f} deg (max {100 * c['max_rte_m']:.1f} cm / {c['max_rre_deg']:.3f} deg)\n")
    elif m.get("gt") == "recorded":
        s += ("ground truth: the poses as recorded (" + ("a simulation: exact" if m.get("simulated") else
              "a recording: --gt-icp for the benchmark's ICP-refined pair ground truth") + ")\n")
    if m.get("ir") is None:
        s += f"IR / FMR: n/a ({m.get('ir_note')})"
    else:
        s += (f"IR@{m['ir_radius_m']:g} m {100 * m['ir']:.2f} %, FMR {100 * m['fmr']:.2f} % "
              f"(IR >= {100 * m['fmr_min_ir']:g} %)")
    if per_pair:
        for row in m.get("per_pair", []):
            s += (f"\npair {row['src']} -> {row['ref']} ({row['gt_distance_m']:.2f} m): RRE {row['rre_deg']:.3f} deg, "
                  f"RTE {100 * row['rte_m']:.1f} cm")
            if "unrefined_rre_deg" in row:
                s += f" (model only {row['unrefined_rre_deg']:.3f} deg, {100 * row['unrefined_rte_m']:.1f} cm)"
    return s


def _set_line(label: str, m: Dict[str, Any]) -> str:
    return (f"{label}: {m['pairs']} pairs, RR {100 * m['rr']:.2f} % ({m['criterion']}), "
            f"RRE {_f(m['rre_deg'], '.3f')} deg, RTE {_f(m['rte_m'] * 100 if np.isfinite(m['rte_m']) else None, '.1f')} "
            f"cm, translation bias {_f(100 * m['translation_bias_m'], '+.1f')} cm (successful pairs); all pairs: "
            f"median RRE {m['rre_median_deg']:.3f} deg, median RTE {m['rte_median_m']:.3f} m")


def main(args) -> int:
    try:
        if args.pairs:
            result = _run_pairs(args)
            print(format_pairs(result, per_pair=args.per_pair))
        elif args.input.is_dir() and (args.input / "poses_tum.txt").is_file():
            result = evaluate_results_folder(args.input, args.gt, args.gt_topic, args.rpe_delta)
            print(format_trajectory(result["trajectory"]))
            reg = result.get("registration")
            if reg:
                for key in ("final", "unrefined", "refined"):
                    if key in reg:
                        p = reg[key]
                        print(f"scan-to-keyframe registrations ({key}): {p['pairs']} pairs, RR "
                              f"{100 * p.get('rr', float('nan')):.2f} %, RRE {_f(p.get('rre_mean_deg'), '.3f')} deg, "
                              f"RTE {_f(p.get('rte_mean_m'), '.3f')} m")
        else:
            if args.input.is_dir():
                raise EvaluationInputError(f"{args.input} is a folder without poses_tum.txt; pass a results folder, "
                                           "a pose file, or --pairs for a sequence")
            if not args.input.is_file():
                raise EvaluationInputError(f"{args.input} does not exist")
            if args.gt is None:
                raise EvaluationInputError("a pose file needs --gt")
            result = evaluate_pose_file(args.input, args.gt, args.gt_topic, args.gt_calib, args.format,
                                        args.rpe_delta, args.gt_times)
            print(format_trajectory(result["trajectory"]))
    except (EvaluationInputError, ValueError, FileNotFoundError, RuntimeError, ImportError) as exc:
        LOG.error("%s", exc)
        return 2
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, default=str))
        print(f"metrics written to {args.json}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(prog="rdmnet evaluate")
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))

"""Registration sets: scan pairs of a sequence with ground truth, each registered with no initial guess (the paper's
protocol) and scored with :mod:`rdmnet_core.pair_metrics` (the library side of ``rdmnet evaluate --pairs``).

Pairs by the FCGF / RDMNet KITTI rule (``pair_distance`` 10 m), every ``pair_gap`` frames, or every (i, j > i) pair
of a short sequence (``all_pairs``). RR (RRE < 5 deg and RTE < 2 m), RRE / RTE over the successful pairs, IR at
``ir_radius`` (0.6 m) and FMR (IR >= 5 %). ``refine`` GICP-refines each estimate and reports the model-only figures
beside the refined ones (IR / FMR are of the network's correspondences either way). ``direction``: the earlier scan
onto the later one (``forward``, the official pairs), the later onto the earlier (``reverse``: what an odometry
engine does when it registers a new scan onto an older keyframe) or each pair both ways (``both``). Ground truth
``gt_mode`` ``icp``: the recorded poses refined by point-to-point ICP of the raw scans (0.5 m, RDMNet's setting;
KITTI's GPS/INS poses alone are off by a median 15 cm on 8-10 m pairs, more than the accuracy being measured), the
default (``auto``) for real recordings; simulated sequences (a ``simulation.yaml`` beside the scans) are scored
against their exact poses, and ``recorded`` scores any sequence against its poses as recorded.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from ..tables import fmt
from . import EvaluationInputError

NA = "n/a"  # what the report prints for a metric that is not defined


@dataclass
class PairSetRequest:
    """One registration set: the options of ``rdmnet evaluate SEQUENCE --pairs`` (same names, same defaults)."""

    sequence: Union[str, Path]  # KITTI folder or bag with ground truth
    topic: Optional[str] = None  # PointCloud2 topic of a bag
    gt_topic: Optional[str] = None  # nav_msgs/Odometry ground-truth topic of a bag
    pair_distance: float = 10.0  # KITTI pair rule distance (m)
    pair_gap: Optional[int] = None  # instead: pair every frame i with i + pair_gap
    all_pairs: bool = False  # instead: every (i, j > i) pair
    max_pairs: Optional[int] = None
    refine: bool = False  # also GICP-refine each estimate (model-only and refined metrics)
    direction: str = "forward"  # forward, reverse or both
    gt_mode: str = "auto"  # icp, recorded, or auto (icp for real recordings, recorded for simulations)
    registrar: str = "rdmnet"  # rdmnet or icp
    checkpoint: Optional[str] = None  # RDMNet weights (None: the shipped model)
    device: str = "auto"  # torch device of RDMNet
    ir_radius: float = 0.6  # inlier radius of IR (m, RDMNet's)
    progress: bool = True  # a progress bar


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


def is_simulation(path: Path) -> bool:
    """Whether ``path`` (a KITTI folder or a bag) was written by ``rdmnet simulate``: its ground truth is exact."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    return any((d / "simulation.yaml").is_file() for d in (folder, folder.parent))


def run_pair_set(request: PairSetRequest) -> Dict[str, Any]:
    """Register and score the pairs of ``request.sequence`` that its rule chooses (the metrics of
    ``rdmnet evaluate SEQUENCE --pairs``); EvaluationInputError when the sequence cannot be scored."""
    from ..registration import RegistrarConfig, make_registrar
    from ..sources import open_source

    sequence = Path(request.sequence)
    source = open_source(sequence, topic=request.topic, gt_topic=request.gt_topic)
    if source.ground_truth is None:
        raise EvaluationInputError(f"{sequence} has no ground truth (KITTI poses.txt + calib.txt, or --gt-topic)")
    # The pair rule runs on the ground truth at the scan stamps (a bag's ground truth may be 100 Hz): one pass
    # over the source collects the stamps of the scans it actually yields, in the order the second pass sees them.
    from ..evaluation import interpolate_poses

    stamps = np.array([scan.stamp_ns for scan in source], np.int64)
    valid, at_scans = interpolate_poses(source.ground_truth.stamps_ns, source.ground_truth.poses, stamps)
    if not valid.any():
        raise EvaluationInputError(f"{sequence}: no scan stamp is covered by the ground truth")
    # Scans without ground truth keep their position but can never be picked (their pose is put out of reach).
    at_scans[~valid, :3, 3] = np.nan
    pairs = choose_pairs(at_scans, request.pair_distance, request.pair_gap, None, all_pairs=request.all_pairs)
    pairs = [(a, b) for a, b in pairs if valid[a] and valid[b]][:request.max_pairs or None]
    if not pairs:
        raise EvaluationInputError(f"{sequence}: no pair satisfies the rule (the KITTI rule needs > "
                                   f"{request.pair_distance:g} m within 100 frames; use --pair-gap on short "
                                   "sequences)")
    cfg = RegistrarConfig(kind=request.registrar, checkpoint=request.checkpoint or "", device=request.device)
    cfg.refine.enabled = bool(request.refine)
    cfg.icp.source_resolution = 0.0  # single pairs: plain GICP (the tracker's coarse source is for the sensor rate)
    registrar = make_registrar(cfg)
    reverse = [(b, a) for a, b in pairs]
    ordered = {"forward": pairs, "reverse": reverse, "both": pairs + reverse}[request.direction]
    simulated = is_simulation(sequence)
    gt_icp = request.gt_mode == "icp" or (request.gt_mode == "auto" and not simulated)
    metrics = evaluate_registration_set(source, registrar, ordered, request.ir_radius, progress=request.progress,
                                        gt_icp=gt_icp)
    metrics.update({"direction": request.direction, "gt": "ICP-refined" if gt_icp else "recorded",
                    "gt_choice": "default (auto)" if request.gt_mode == "auto" else "given", "simulated": simulated,
                    "sequence": str(sequence), "registrar": request.registrar, "refine": cfg.refines,
                    "checkpoint": request.checkpoint or ("(shipped default)" if request.registrar == "rdmnet"
                                                         else None),
                    "rule": "every pair" if request.all_pairs else f"every {request.pair_gap} frames"
                    if request.pair_gap else f"KITTI pair rule, {request.pair_distance:g} m"})
    return metrics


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
                      f"RRE {fmt(part['rre_deg'], '.3f', NA)} deg, RTE {fmt(100 * part['rte_m'], '.1f', NA)} cm\n")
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
            f"RRE {fmt(m['rre_deg'], '.3f', NA)} deg, RTE {fmt(100 * m['rte_m'], '.1f', NA)} "
            f"cm, translation bias {fmt(100 * m['translation_bias_m'], '+.1f', NA)} cm (successful pairs); all pairs: "
            f"median RRE {m['rre_median_deg']:.3f} deg, median RTE {m['rte_median_m']:.3f} m")


__all__ = ["EvaluationInputError", "PairSetRequest", "choose_pairs", "evaluate_registration_set", "is_simulation",
           "run_pair_set", "format_pairs"]

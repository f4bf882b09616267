"""Tables of the network alone: calibration of its confidence, per-stage latency, training validation, and the
registrars / models on the same pair sets."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List

from ..tables import fmt, md_table
from .core import load, source_line


# ------------------------------------------------------------------------------------------------- calibration
def render_calibration(results: Path) -> List[str]:
    """rdmnet calibrate on the shipped model: RR per set and direction, the confidence's AUROC and threshold."""
    data = load(results, "calibration.json")
    cal, summary = data["calibration"], data["summary"]
    rows = [[k, str(m["pairs"]), fmt(100 * m["rr"], ".1f") + " %", fmt(m["rre_deg"], ".3f"),
             fmt(100 * m["rte_m"], ".1f")] for k, m in summary.items() if m.get("pairs")]
    fa = ", ".join(f"{k} {v:.3f}" for k, v in cal["feature_auroc"].items())
    return [source_line(["calibration.json"], [data]), ""] + md_table(
        ["pairs (10 m, no initial guess)", "pairs", "RR", "RRE deg", "RTE cm"], rows) + [
        "", f"Confidence AUROC **{cal['auroc']:.3f}** (5-fold cross-validated; in-sample {cal['auroc_in_sample']:.3f}; "
        f"the raw inlier score alone {data['raw_confidence_auroc']:.3f}; each feature: {fa}). Threshold "
        f"{cal['threshold']:.3f}: keeps {100 * data['gate']['kept_right']:.1f} % of the right answers and passes "
        f"{100 * data['gate']['wrong_passed']:.1f} % of the wrong ones ({cal['pairs']} pairs, {cal['right']} right)."]


# ------------------------------------------------------------------------------------------------- latency
NETWORK_STAGES = ("voxelize", "pyramid", "encoder", "roformer1", "decoder", "vote_nms", "roformer2",
                  "point_to_node", "coarse_matching", "sinkhorn", "lgr")


def render_network_latency(results: Path) -> List[str]:
    """``rdmnet benchmark --json``: per-stage median latency (ms) of one raw pair per configuration, peak RSS."""
    d = load(results, "network_latency.json")
    configs = list(d["latency"].items())
    rows = []
    for stage in NETWORK_STAGES + ("total",):
        cells = [fmt(1e3 * c["timings_median_s"].get(stage, float("nan")), ".0f") for _, c in configs]
        rows.append([f"**{stage}**" if stage == "total" else stage] + (
            [f"**{x}**" for x in cells] if stage == "total" else cells))
    rows.append(["peak RSS (process)"] + [f"{c['peak_rss_mb']:.0f} MB" for _, c in configs])
    header = ["stage (ms)"] + [f"{name} ({c['parameters'] / 1e6:.2f} M params, {c['threads']} threads)"
                               for name, c in configs]
    return [source_line(["network_latency.json"], [d]), ""] + md_table(header, rows)


# ------------------------------------------------------------------------------------------------- training
def render_training_validation(results: Path) -> List[str]:
    """tools/train_validation.py: a training run's validation figures by stage and step, and the baseline (the
    shipped model) on the last stage's pairs."""
    data = load(results, "training_validation.json")

    def row(name: str, v: Dict[str, Any], gt: str) -> List[str]:
        return [name, str(v["pairs"]), f"{100 * v['rr']:.1f} %", fmt(v.get("rre_deg"), ".2f"),
                fmt(None if v.get("rte_m") is None else 100 * v["rte_m"], ".1f"), gt]

    def gt(refine: Any) -> str:
        return "ICP-refined" if refine in (True, "measured") else "recorded"

    stages = data.get("stages") or [{"history": data["history"], "icp_refine": False}]
    rows = [row(f"stage {k} step {h['iteration']}" if len(stages) > 1 else f"step {h['iteration']}", h,
                gt(st.get("icp_refine")))
            for k, st in enumerate(stages, 1) for h in st["history"]]
    rows.append(row(f"shipped model ({Path(data['baseline']['model']).name})", data["baseline"],
                    gt(data.get("baseline_icp_refine", stages[-1].get("icp_refine")))))
    return [source_line(["training_validation.json"], [data]), ""] + md_table(
        ["model", "pairs", "RR", "RRE deg", "RTE cm", "real ground truth"], rows)


# ------------------------------------------------------------------------------------------------- same-set pairs
def render_pairs_same_set(results: Path) -> List[str]:
    data = load(results, "pairs_same_set.json")
    out = []
    for s in data["sets"]:
        for r in s["registrars"]:
            out.append([s["name"], r["label"], str(r["pairs"]), f"{r['rr_pct']:.1f} %",
                        fmt(r.get("rre_deg"), ".3f"), fmt(None if r.get("rte_m") is None else 100 * r["rte_m"], ".1f"),
                        fmt(r.get("median_rte_all_m"), ".2f"),
                        "-" if r.get("ir") is None else f"{100 * r['ir']:.1f} % / {100 * r['fmr']:.0f} %",
                        fmt(r.get("median_wall_s"), ".2f") if r.get("median_wall_s") is not None else "same call"])
    return [source_line(["pairs_same_set.json"], [data]), ""] + md_table(
        ["set (raw pairs, no initial guess)", "registrar", "pairs", "RR", "RRE deg (successful)",
         "RTE cm (successful)", "median RTE all pairs m", "IR / FMR", "median wall s/pair"], out)


def render_model_targets_per_cloud(results: Path) -> List[str]:
    """The same table for the per-cloud encoder (issue #32): the previous shipped file, its weights with per-cloud
    statistics, and that recalibrated (shipped)."""
    return render_model_targets(results, "model_targets_per_cloud.json")


def render_model_targets(results: Path, file: str = "model_targets.json") -> List[str]:
    """tools/bench_model.py: each model alone (no refinement, no initial guess) on the same pair sets, both
    directions; the targets' figures (RR, and RRE / RTE over the successful pairs) for both, forward and reverse."""
    data = load(results, file)

    def cell(m: Dict[str, Any]) -> str:
        return (f"{100 * m['rr']:.1f} % / {fmt(m.get('rre_deg'), '.2f')} / "
                f"{fmt(None if m.get('rte_m') is None else 100 * m['rte_m'], '.1f')}")

    rows = []
    for s in data["sets"]:
        for name, m in s["models"].items():
            d = m["directions"]
            bias = m.get("translation_bias_m")
            rows.append([s.get("label") or s["name"], name, str(d["forward"]["pairs"]), cell(m), cell(d["forward"]),
                         cell(d["reverse"]), fmt(None if bias is None else 100 * bias, "+.1f"),
                         "ICP-refined" if m.get("gt") == "ICP-refined" else "recorded"])
    return [source_line([file], [data]), ""] + md_table(
        ["pairs (no initial guess)", "model", "pairs per direction", "both directions: RR / RRE deg / RTE cm",
         "forward", "reverse", "translation bias cm", "ground truth"], rows)

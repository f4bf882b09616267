"""``rdmnet info [MODEL]``: what a model file is and where it comes from.

    rdmnet info                       # the shipped default model
    rdmnet info run/model.pth --json  # machine-readable

Prints the file (size, SHA-256), the architecture, the training iteration, the embedded provenance (training
config, code commits, data recipe, real scans used, wall time, validations) and the confidence calibration.
The file is read with ``torch.load(weights_only=True)``, as every loader of this package does.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Dict

LOG = logging.getLogger("rdmnet.info")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", nargs="?", type=Path, default=None, help="model file (default: the shipped model)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def model_info(path: Path) -> Dict[str, Any]:
    from ..checkpoints import read_checkpoint, resolve_config

    ckpt = read_checkpoint(path)
    cfg = resolve_config(ckpt)
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    n_params = sum(int(v.numel()) for v in ckpt.state_dict.values())
    bb = cfg.model.backbone
    return {"path": str(path), "size_mb": round(Path(path).stat().st_size / 1e6, 2), "sha256": digest,
            "parameters": n_params,
            "architecture": {"init_dim": bb.init_dim, "num_stages": bb.num_stages,
                             "input_voxel_size_m": cfg.input_voxel_size, "init_voxel_size_m": bb.init_voxel_size},
            "inference": {"estimator": cfg.inference.estimator, "symmetric": cfg.inference.symmetric,
                          "yaw_hypotheses_deg": list(cfg.inference.yaw_hypotheses_deg),
                          "shift_hypotheses_m": list(cfg.inference.shift_hypotheses_m),
                          "refine_passes": cfg.inference.refine_passes,
                          "lgr_selection_radius_m": cfg.model.fine_matching.selection_radius,
                          "lgr_plane_steps": cfg.model.fine_matching.plane_steps},
            "epoch": ckpt.meta.get("epoch"), "iteration": ckpt.meta.get("iteration"),
            "provenance": ckpt.meta.get("provenance") or {}, "calibration": ckpt.meta.get("calibration")}


def _inference_line(inf: Dict[str, Any]) -> str:
    radius = inf["lgr_selection_radius_m"]
    return ", ".join([inf["estimator"]] + ([f"coarse-to-fine hypothesis at {radius} m"] if radius else [])
                     + ([f"{inf['lgr_plane_steps']} plane-to-plane steps"] if inf.get("lgr_plane_steps") else [])
                     + ["symmetric (both orders, the likelier kept)" if inf["symmetric"] else "given order"]
                     + ([f"yaw hypotheses {inf['yaw_hypotheses_deg']} deg below the threshold"]
                        if inf.get("yaw_hypotheses_deg") else [])
                     + ([f"forward shift hypotheses {inf['shift_hypotheses_m']} m below the threshold"]
                        if inf.get("shift_hypotheses_m") else [])
                     + ([f"{inf['refine_passes']} refinement pass(es) from the answer"]
                        if inf.get("refine_passes") else []))


def _format(info: Dict[str, Any]) -> str:
    a = info["architecture"]
    lines = [f"model        {info['path']}", f"size         {info['size_mb']} MB, {info['parameters']:,} parameters",
             f"sha256       {info['sha256']}",
             f"architecture init_dim {a['init_dim']}, {a['num_stages']} stages, input voxel {a['input_voxel_size_m']} m",
             f"inference    {_inference_line(info['inference'])}",
             f"trained      epoch {info['epoch']}, iteration {info['iteration']}"]
    prov = {k: v for k, v in info["provenance"].items() if k not in ("epoch", "iteration")}  # printed above
    for key in ("note", "trained_from", "code_commits", "elapsed_s", "train_sequences", "real_scans", "recipe"):
        if key in prov:
            lines.append(f"{key:12s} {json.dumps(prov.pop(key))}")
    vals = prov.pop("validations", None)
    if vals:
        lines.append("validations  " + "; ".join(
            f"it {int(v.get('iteration', 0))}: RR {100 * v.get('rr', float('nan')):.1f} % RRE "
            f"{v.get('rre_deg', float('nan')):.3f} deg RTE {100 * v.get('rte_m', float('nan')):.1f} cm"
            for v in vals[-5:]))
    report = prov.pop("calibration_report", None)
    train_cfg = prov.pop("train_config", None)
    for key, value in prov.items():
        lines.append(f"{key:12s} {json.dumps(value)}")
    cal = info["calibration"]
    if cal:
        lines.append(f"confidence   calibrated on {cal['pairs']} pairs ({cal['right']} right) of {cal['sets']}: "
                     f"AUROC {cal['auroc']:.3f} (cross-validated), threshold {cal['threshold']:.3f} keeps "
                     f"{100 * cal['keep']:.0f} % of the right answers")
        if report:
            for k, m in report.get("summary", {}).items():
                if m.get("pairs"):
                    lines.append(f"  {k:38s} {m['pairs']:4d} pairs  RR {100 * m['rr']:5.1f} %  RRE "
                                 f"{m['rre_deg']:.3f} deg  RTE {100 * m['rte_m']:.1f} cm")
    else:
        lines.append("confidence   not calibrated (raw inlier score; the engine gates nothing on it)")
    if train_cfg:
        lines.append("train_config " + json.dumps(train_cfg, sort_keys=True))
    return "\n".join(lines)


def main(args) -> int:
    from ..checkpoints import CheckpointError, default_checkpoint_path

    path = args.model or default_checkpoint_path()
    try:
        info = model_info(path)
    except (FileNotFoundError, CheckpointError, ValueError) as exc:
        LOG.error("%s", exc)
        return 2
    print(json.dumps(info, indent=1, default=str) if args.json else _format(info))
    return 0

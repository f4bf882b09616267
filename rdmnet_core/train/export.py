"""A training snapshot -> a deployable model file (what ships as ``rdmnet_core/weights/rdmnet_default.pth``).

Training snapshots carry the optimizer's Adam moments (twice the weights again) and the scheduler; a deployed model
needs only the official-format ``{'epoch', 'iteration', 'model'}`` plus the architecture (``config``: the small
config's 0.45 m voxel cannot be inferred from tensor shapes) and a ``provenance`` dict saying how it was trained.
Everything is plain tensors, numbers and strings, so it loads with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional

import torch

from ..checkpoints import load_checkpoint_object

__all__ = ["export_model"]


def export_model(checkpoint, output, provenance: Optional[Dict[str, Any]] = None, half: bool = False,
                 matching_config=None) -> Path:
    """Write the deployable file of ``checkpoint`` (a `rdmnet train` snapshot) to ``output``; returns its path.

    ``half`` stores float16 weights (half the size; they are cast back to float32 at load). ``matching_config``
    (a model YAML name / path): its fine-matching (LGR) and inference settings replace the snapshot's, which have no
    weights; every other setting must equal the snapshot's (the architecture the weights were trained for)."""
    ckpt = load_checkpoint_object(checkpoint)
    if "model" not in ckpt or "config" not in ckpt:
        raise ValueError(f"{checkpoint}: not a `rdmnet train` snapshot (needs 'model' and 'config')")
    config = ckpt["config"]
    if matching_config is not None:
        config = _with_matching(config, matching_config)
    state = {k: (v.half() if half and v.is_floating_point() else v).contiguous() for k, v in ckpt["model"].items()}
    train_cfg = ckpt.get("train_config") or {}
    if "provenance" in ckpt and "train_config" not in ckpt:
        # A model file exported again (e.g. with other LGR settings): how it was trained stays what it was; its
        # confidence calibration does not (fitted on the old settings' answers: run rdmnet calibrate again).
        prov = {k: v for k, v in dict(ckpt["provenance"]).items() if k != "calibration_report"}
        prov["re_exported_from"] = str(Path(checkpoint).name)
    else:
        prov = {"source_checkpoint": str(Path(checkpoint).name), "epoch": int(ckpt.get("epoch", 0)),
                "iteration": int(ckpt.get("iteration", 0)),
                "train_sequences": [Path(p).name for p in (train_cfg.get("data") or {}).get("train", [])],
                "val_sequences": [Path(p).name for p in (train_cfg.get("data") or {}).get("val", [])],
                # the whole training configuration and what the trainer recorded across resumed runs
                "train_config": train_cfg, "elapsed_s": float(ckpt.get("elapsed_s", 0.0)),
                "validations": list(ckpt.get("validations", [])), "code_commits": list(ckpt.get("code_commits", []))}
    from ..provenance import git_commit

    prov["export_commit"] = git_commit() or "unknown"
    if matching_config is not None:
        prov["matching_config"] = str(matching_config)
    prov.update(provenance or {})
    out = {"epoch": int(ckpt.get("epoch", 0)), "iteration": int(ckpt.get("iteration", 0)), "model": state,
           "config": config, "provenance": prov}
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(output.name + ".tmp")
    torch.save(out, tmp)
    tmp.replace(output)
    return output


def _with_matching(stored: Dict[str, Any], matching_config) -> Dict[str, Any]:
    from ..config_io import to_dict
    from ..model.config import config_from_dict, load_rdmnet_config

    have = to_dict(config_from_dict(stored, where="snapshot config"))  # defaults filled in, as loading does
    new = to_dict(load_rdmnet_config(matching_config))
    for key in sorted(set(have["model"]) | set(new["model"])):
        if key != "fine_matching" and have["model"].get(key) != new["model"].get(key):
            raise ValueError(f"{matching_config}: model.{key} differs from the snapshot's ({new['model'].get(key)} "
                             f"vs {have['model'].get(key)}); only fine_matching and inference may change")
    have["model"]["fine_matching"] = new["model"]["fine_matching"]
    have["inference"] = new["inference"]
    return have

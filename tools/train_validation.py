#!/usr/bin/env python3
"""Validation history of a training run beside a baseline model on the very same validation pairs.

``rdmnet train`` validates every ``val_every`` steps and appends the figures to RUN/metrics.jsonl; this collects
them and validates a baseline model (default: the shipped one) on the run's own validation set (RUN/config.yaml:
the same sequences, pair rule and directions), so a resumed run can be judged against what it would replace.

    python tools/train_validation.py RUN [RUN ...] [--baseline MODEL.pth] --json docs/results/training_validation.json

Several RUNs are the stages of one model (each started from the one before): their histories in order, the
baseline validated on the last stage's set.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, nargs="+", help="output folder(s) of rdmnet train (config.yaml, metrics.jsonl)")
    ap.add_argument("--baseline", type=Path, default=None, help="model to validate beside it (default: shipped)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, required=True)
    a = ap.parse_args()

    import torch

    from rdmnet_core.checkpoints import default_checkpoint_path, load_model
    from rdmnet_core.provenance import provenance, with_provenance
    from rdmnet_core.train.trainer import build_datasets, load_train_config, validate_model

    torch.set_num_threads(a.threads)
    prov = provenance(threads=a.threads)
    configs = [load_train_config(run / "config.yaml") for run in a.run]
    stages = []
    for run, run_cfg in zip(a.run, configs):
        history = []
        for line in (run / "metrics.jsonl").read_text().splitlines():
            row = json.loads(line)
            if "val_rr" in row:
                history.append({"iteration": row["iteration"], "pairs": row["val_pairs"], "rr": row["val_rr"],
                                "rre_deg": row["val_rre_deg"], "rte_m": row["val_rte_m"], "ir": row["val_ir"],
                                "fmr": row["val_fmr"]})
        stages.append({"run": str(run), "icp_refine": run_cfg.data.icp_refine, "history": history})
    cfg = configs[-1]
    baseline = a.baseline or default_checkpoint_path()
    model, model_cfg, _ = load_model(baseline, device="cpu")
    cfg.data.train = cfg.data.train[:1]  # only the validation set is used; the loader wants a training one
    data = build_datasets(cfg, a.run[-1] / "cache", model_cfg.input_voxel_size)
    base = validate_model(model, data["val"], "cpu", cfg.val_max_pairs)
    result = {"stages": stages, "validation_sequences": [str(p) for p in cfg.data.val],
              "bidirectional": cfg.data.bidirectional, "baseline_icp_refine": cfg.data.icp_refine,
              "baseline": {"model": str(baseline), **base}}
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(with_provenance(result, prov), indent=1))
    for k, stage in enumerate(stages, 1):
        for h in stage["history"]:
            print(f"stage {k} step {h['iteration']}: RR {100 * h['rr']:.1f} %, RRE {h['rre_deg']:.2f} deg, "
                  f"RTE {100 * h['rte_m']:.1f} cm")
    print(f"baseline {baseline.name}: RR {100 * base['rr']:.1f} %, RRE {base['rre_deg']:.2f} deg, "
          f"RTE {100 * base['rte_m']:.1f} cm ({base['pairs']} pairs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``rdmnet export``: a `rdmnet train` snapshot -> a deployable model file (weights + architecture + provenance).

    rdmnet export runs/small/checkpoints/last.pth rdmnet_core/weights/rdmnet_default.pth --note "sim 00/02/03/05"

The output drops the optimizer state (about 2/3 of a snapshot), loads with ``weights_only=True`` and needs no
config argument: ``Registrar.from_checkpoint(path)``.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

LOG = logging.getLogger("rdmnet.export")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="training snapshot (<run>/checkpoints/last.pth)")
    parser.add_argument("output", type=Path, help="model file to write (e.g. rdmnet_core/weights/rdmnet_default.pth)")
    parser.add_argument("--note", default="", help="free text stored in the file's provenance")
    parser.add_argument("--half", action="store_true", help="store float16 weights (half the size)")
    parser.add_argument("--matching-config", default=None,
                        help="model YAML whose fine-matching (LGR) and inference settings replace the snapshot's "
                             "(the architecture must be the same)")
    parser.add_argument("--recipe", type=Path, default=None,
                        help="JSON file merged into the provenance (data recipe, seeds, real scans used)")


def main(args) -> int:
    from ..checkpoints import CheckpointError
    from ..registration import Registrar
    from ..train.export import export_model

    import json

    extra = {"note": args.note} if args.note else {}
    try:
        if args.recipe is not None:
            extra["recipe"] = json.loads(args.recipe.read_text())
        out = export_model(args.checkpoint, args.output, extra or None, half=args.half,
                           matching_config=args.matching_config)
        Registrar.from_checkpoint(out, device="cpu")  # the file must load as users will load it
    except (FileNotFoundError, ValueError, CheckpointError, RuntimeError, OSError) as exc:
        LOG.error("%s", exc)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0

"""``rdmnet train``: train RDMNet on KITTI-layout sequences (real KITTI odometry or ``rdmnet simulate`` output).

Examples::

    rdmnet train --config train_small.yaml --train sim/seq00 sim/seq01 --val sim/seq09 --output runs/small
    rdmnet train --config train_small.yaml --output runs/small --resume --time-budget 7200   # continue
    rdmnet train --config rdmnet_kitti.yaml --kitti-root /data/kitti/dataset --output runs/kitti  # paper protocol
    torchrun --nproc_per_node 2 -m rdmnet_core.cli train ...                                # data parallel

One YAML file holds the architecture (``model`` / ``inference``, as every ``config/rdmnet_*.yaml``) and the training
settings (``train``: data, augmentation, loss weights, optimiser); a file without ``train`` uses the paper's settings.
The checkpoint ``<output>/checkpoints/last.pth`` loads with ``Registrar.from_checkpoint``.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

LOG = logging.getLogger("rdmnet.train")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="train_small.yaml",
                        help="YAML with model (+ optional train) sections (default train_small.yaml)")
    parser.add_argument("--output", type=Path, required=True, help="run folder: checkpoints/, train.log, metrics")
    parser.add_argument("--train", nargs="+", default=None, metavar="DIR", help="training sequence folders")
    parser.add_argument("--val", nargs="+", default=None, metavar="DIR", help="validation sequence folders")
    parser.add_argument("--kitti-root", default=None, help="KITTI odometry root: seq 00-05 train, 06-07 val")
    parser.add_argument("--cache-dir", default=None, help="voxelised-scan cache (default <output>/cache)")
    parser.add_argument("--resume", action="store_true", help="continue from <output>/checkpoints/last.pth")
    parser.add_argument("--init-weights", type=Path, default=None, metavar="CKPT",
                        help="start from these network weights (fine-tuning; optimizer and schedule start fresh)")
    parser.add_argument("--max-steps", type=int, default=None, help="stop at this total iteration count")
    parser.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                        help="stop (and checkpoint) after this much wall time in this run")
    parser.add_argument("--epochs", type=int, default=None, help="override train.max_epochs")
    parser.add_argument("--seed", type=int, default=None, help="override train.seed")
    parser.add_argument("--lr", type=float, default=None, help="override train.optim.lr")
    parser.add_argument("--workers", type=int, default=None, help="DataLoader workers (train.data.num_workers)")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N (torchrun: LOCAL_RANK)")
    parser.add_argument("--validate-only", action="store_true", help="evaluate the checkpoint on --val and exit")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args) -> int:
    import torch

    from .. import config_io
    from ..model.config import load_rdmnet_config
    from ..registration import resolve_device
    from ..train.ddp import init_distributed, shutdown_distributed
    from ..train.trainer import load_train_config

    try:
        cfg = load_train_config(args.config)
        model_cfg = load_rdmnet_config(cfg.model_config or args.config)
    except (FileNotFoundError, ValueError) as exc:
        LOG.error("%s", exc)
        return 2
    d = cfg.data
    if args.train is not None:
        d.train = [str(p) for p in args.train]
    if args.val is not None:
        d.val = [str(p) for p in args.val]
    if args.kitti_root is not None:
        d.kitti_root = args.kitti_root
    if args.cache_dir is not None:
        d.cache_dir = args.cache_dir
    if args.workers is not None:
        d.num_workers = args.workers
    if args.epochs is not None:
        cfg.max_epochs = args.epochs
    if args.seed is not None:
        cfg.seed = args.seed
    if args.lr is not None:
        cfg.optim.lr = args.lr
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    device = resolve_device(args.device)
    ctx = init_distributed(device)
    if ctx.enabled and device.type == "cuda":
        device = torch.device("cuda", ctx.local_rank)
    args.output.mkdir(parents=True, exist_ok=True)
    handler = None
    if ctx.is_main:
        handler = logging.FileHandler(args.output / "train.log")
        handler.setFormatter(logging.Formatter("%(asctime)s [%(levelname)s] %(name)s: %(message)s"))
        for name in ("rdmnet", "rdmnet_core"):
            logger = logging.getLogger(name)
            logger.addHandler(handler)
            if logger.getEffectiveLevel() > logging.INFO:  # the log file always gets the per-step lines
                logger.setLevel(logging.INFO)
        config_io.dump_yaml({"model": config_io.to_dict(model_cfg)["model"],
                             "inference": config_io.to_dict(model_cfg)["inference"],
                             "train": config_io.to_dict(cfg)}, args.output / "config.yaml")
    try:
        return _run(args, model_cfg, cfg, device, ctx)
    finally:
        shutdown_distributed(ctx)
        if handler is not None:  # main() may run several times in one process (tests, notebooks)
            for name in ("rdmnet", "rdmnet_core"):
                logging.getLogger(name).removeHandler(handler)
            handler.close()


def _run(args, model_cfg, cfg, device, ctx) -> int:
    from ..train.datasets import PairDatasetError
    from ..train.trainer import Trainer

    try:
        trainer = Trainer(model_cfg, cfg, args.output, device=device, dist_ctx=ctx, progress=not args.no_progress)
    except (PairDatasetError, ValueError) as exc:
        LOG.error("%s", exc)
        return 2
    last = trainer.ckpt_dir / "last.pth"
    if args.resume or args.validate_only:
        if not last.is_file():
            LOG.error("--resume / --validate-only: no checkpoint at %s", last)
            return 2
        trainer.load_checkpoint(last)
    elif args.init_weights is not None:
        if not args.init_weights.is_file():
            LOG.error("--init-weights: no file %s", args.init_weights)
            return 2
        from ..checkpoints import CheckpointError

        try:
            trainer.load_weights(args.init_weights)
        except CheckpointError as exc:
            LOG.error("--init-weights: %s", exc)
            return 2
    LOG.info("%d training pairs, %d validation pairs, %d steps/epoch, %d parameters, device %s, world size %d",
             len(trainer.datasets["train"]), len(trainer.datasets.get("val", [])), trainer.steps_per_epoch,
             sum(p.numel() for p in trainer.model.parameters()), device, ctx.world_size)
    if args.validate_only:
        res = trainer.validate()
        if ctx.is_main:
            print(json.dumps(res))
        return 0 if res is not None else 2
    summary = trainer.fit(max_steps=args.max_steps, time_budget_s=args.time_budget)
    if ctx.is_main:
        print(json.dumps(summary))
    return 0

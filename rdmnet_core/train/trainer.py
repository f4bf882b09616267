"""The RDMNet training loop: Adam with exponential (step) decay, official-format checkpoints, resume, validation.

Checkpoints are ``{'epoch', 'iteration', 'model', 'optimizer', 'scheduler'}`` as the official snapshots, plus
``config`` (the architecture, so ``rdmnet_core.checkpoints`` rebuilds the model from the file alone), ``train_config``
and ``epoch_step``. ``<output>/checkpoints/last.pth`` is rewritten atomically every ``checkpoint_every`` steps and
at the end (step limit, time budget, Ctrl-C); ``--resume`` continues from it.

Determinism: every random choice derives from the seed and the position in training (epoch order from
(seed, epoch), augmentation from (seed, epoch, item), GT target draws from (seed, iteration)), so a resumed run
takes the same steps as an uninterrupted one (up to floating-point reduction order across thread counts).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np
import torch
from torch.utils.data import DataLoader

from .. import config_io
from ..evaluation import RR_MAX_RRE_DEG, RR_MAX_RTE_M, pose_error
from ..model.config import RDMNetConfig, config_to_dict
from ..model.rdmnet import RDMNet
from .augment import AugmentConfig
from .datasets import PairDataset, SequenceInfo, kitti_split_sequences, open_sequence
from .ddp import (DistContext, all_reduce_gradients, broadcast_parameters)
from .forward import PairBatch, TargetConfig, TrainingModule, make_collate
from .losses import LossConfig

LOG = logging.getLogger("rdmnet.train")

__all__ = ["DataConfig", "OptimConfig", "TrainConfig", "Trainer", "load_train_config", "build_datasets",
           "validate_model"]


@dataclass
class DataConfig:
    train: List[str] = field(default_factory=list)  # KITTI-layout sequence folders (real or `rdmnet simulate`)
    val: List[str] = field(default_factory=list)
    kitti_root: str = ""  # KITTI odometry root: adds sequences 00-05 to train and 06-07 to val
    cache_dir: str = ""  # voxelised scans; "" = <output>/cache
    voxel_size: Optional[float] = None  # scan voxelisation; None = the model's input voxel (0.3 m official)
    pair_distance: float = 10.0
    # Training pairs only (validation keeps the official chain): 0 = official non-overlapping chain; k > 0 = a pair
    # starting at every k-th frame (overlapping pairs, many more of them from a short simulated sequence).
    pair_start_stride: int = 0
    point_limit: Optional[int] = 30000  # per cloud in training (official 30000), random subset
    val_point_limit: Optional[int] = None
    # Ground truth refined by ICP on the raw scans (the paper's KITTI protocol): false | true (every sequence) |
    # "measured" (real sequences; simulated ones, with a simulation.yaml, have exact ground truth)
    icp_refine: Union[bool, str] = "measured"
    # Each pair also with src and ref swapped (training and validation): the engine registers new onto old.
    bidirectional: bool = False
    extra_pair_distances: List[float] = field(default_factory=list)  # training pairs at other spacings too (m)
    num_workers: int = 1  # DataLoader workers building pyramids next to the training step


@dataclass
class OptimConfig:
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95
    lr_decay_steps: int = 0  # iterations between decays; 0 = every 4 epochs (official)
    grad_clip: float = 0.0  # max gradient norm, 0 = off
    scale_lr_by_world_size: bool = True  # official multi-GPU rule


@dataclass
class TrainConfig:
    # Architecture file (``model`` / ``inference`` sections); "" = the sections of the same YAML as this one.
    model_config: str = ""
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    seed: int = 7351
    max_epochs: int = 160
    max_steps: int = 0  # 0 = no step limit
    time_budget_s: float = 0.0  # 0 = no wall-clock limit
    checkpoint_every: int = 50  # steps
    val_every: int = 0  # steps; 0 = after every epoch, < 0 = never during fit
    val_max_pairs: int = 0  # 0 = all validation pairs
    log_every: int = 1
    sinkhorn_iterations: Optional[int] = None  # training-time override of the model's Sinkhorn iterations


def load_train_config(path) -> TrainConfig:
    """The ``train`` section of a YAML file (which may also hold ``model`` / ``inference``)."""
    from ..resources import config_path

    p = config_path(str(path))
    return config_io.from_dict(TrainConfig, config_io.load_yaml(p).get("train", {}) or {}, where=f"{p}:train")


def _sequences(paths: List[str]) -> List[SequenceInfo]:
    seqs, names = [], set()
    for p in paths:
        name = Path(p).name
        while name in names:
            name += "_"
        names.add(name)
        seqs.append(open_sequence(p, name=name))
    return seqs


def build_datasets(cfg: TrainConfig, cache_dir, voxel_size: float = 0.3) -> Dict[str, PairDataset]:
    train = _sequences(cfg.data.train)
    val = _sequences(cfg.data.val)
    if cfg.data.kitti_root:
        train += kitti_split_sequences(cfg.data.kitti_root, "train")
        val += kitti_split_sequences(cfg.data.kitti_root, "val")
    if not train:
        raise ValueError("no training sequences: set train.data.train / --train or train.data.kitti_root")
    voxel = cfg.data.voxel_size if cfg.data.voxel_size is not None else voxel_size
    common = dict(voxel_size=voxel, pair_distance=cfg.data.pair_distance,
                  icp_refine=cfg.data.icp_refine, seed=cfg.seed, bidirectional=cfg.data.bidirectional)
    out = {"train": PairDataset(train, cache_dir, point_limit=cfg.data.point_limit,
                                extra_pair_distances=cfg.data.extra_pair_distances,
                                pair_start_stride=cfg.data.pair_start_stride,
                                augment=cfg.augment if cfg.augment.enabled else None, **common)}
    if val:
        out["val"] = PairDataset(val, cache_dir, point_limit=cfg.data.val_point_limit, augment=None, **common)
    return out


@torch.no_grad()
def validate_model(model: RDMNet, dataset: PairDataset, device, max_pairs: int = 0, inlier_radius: float = 0.6,
                   progress: bool = False) -> Dict[str, float]:
    """Eval-mode registration of the validation pairs: RR (RRE < 5 deg and RTE < 2 m), RRE / RTE (mean over the
    successful pairs, as the reference eval.py), inlier ratio of the fine correspondences (residual < 0.6 m under
    the GT transform) and FMR (fraction of pairs with IR >= 5 %)."""
    collate = make_collate(model.cfg.backbone)
    n = len(dataset) if max_pairs <= 0 else min(max_pairs, len(dataset))
    was_training = model.training
    model.eval()
    rre, rte, ir = [], [], []
    items = range(n)
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="validate", unit="pair", leave=False)
    for i in items:
        batch = collate([dataset[i]]).to(device)
        out = model(batch.pyramid, batch.feats)
        T_gt = batch.transform.double().cpu().numpy()
        T = out["estimated_transform"].double().cpu().numpy()
        e_r, e_t = pose_error(T, T_gt)
        rre.append(e_r)
        rte.append(e_t)
        ref_c = out["fine_ref_corr_points"].double().cpu().numpy()
        src_c = out["fine_src_corr_points"].double().cpu().numpy()
        if len(ref_c):
            res = np.linalg.norm(src_c @ T_gt[:3, :3].T + T_gt[:3, 3] - ref_c, axis=1)
            ir.append(float(np.mean(res < inlier_radius)))
        else:
            ir.append(0.0)
    model.train(was_training)
    rre_a, rte_a, ir_a = np.asarray(rre), np.asarray(rte), np.asarray(ir)
    ok = (rre_a < RR_MAX_RRE_DEG) & (rte_a < RR_MAX_RTE_M)
    return {"pairs": int(n), "rr": float(ok.mean()) if n else float("nan"),
            "rre_deg": float(rre_a[ok].mean()) if ok.any() else float("nan"),
            "rte_m": float(rte_a[ok].mean()) if ok.any() else float("nan"),
            "ir": float(ir_a.mean()) if n else float("nan"),
            "fmr": float((ir_a >= 0.05).mean()) if n else float("nan")}


class Trainer:
    """Single-process or torchrun training of one RDMNet configuration into ``output_dir``."""

    def __init__(self, model_cfg: RDMNetConfig, cfg: TrainConfig, output_dir, device="cpu",
                 dist_ctx: Optional[DistContext] = None, progress: bool = True) -> None:
        self.model_cfg, self.cfg = model_cfg, cfg
        self.out = Path(output_dir)
        self.device = torch.device(device)
        self.ctx = dist_ctx or DistContext()
        self.progress = progress and self.ctx.is_main
        self.ckpt_dir = self.out / "checkpoints"
        if self.ctx.is_main:
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        cache = Path(cfg.data.cache_dir) if cfg.data.cache_dir else self.out / "cache"
        self.datasets = build_datasets(cfg, cache, model_cfg.input_voxel_size)
        torch.manual_seed(cfg.seed)
        model = RDMNet(model_cfg.model)
        if cfg.sinkhorn_iterations:
            model.optimal_transport.num_iterations = int(cfg.sinkhorn_iterations)
        self.module = TrainingModule(model, cfg.loss, cfg.targets).to(self.device)
        broadcast_parameters(self.module, self.ctx)
        lr = cfg.optim.lr * (self.ctx.world_size if cfg.optim.scale_lr_by_world_size else 1)
        self.optimizer = torch.optim.Adam(self.module.parameters(), lr=lr, weight_decay=cfg.optim.weight_decay)
        self.steps_per_epoch = max(1, len(self.datasets["train"]) // self.ctx.world_size)
        decay_steps = cfg.optim.lr_decay_steps or 4 * self.steps_per_epoch
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=decay_steps,
                                                         gamma=cfg.optim.lr_decay)
        self.epoch, self.iteration, self.epoch_step = 0, 0, 0
        self.history: List[Dict[str, float]] = []
        # Provenance carried by every snapshot (and from there into the exported model): training wall time summed
        # over resumed runs, every validation, and the code commit of each run.
        self.elapsed_s = 0.0
        self.validations: List[Dict[str, float]] = []
        from ..provenance import git_commit

        self.code_commits: List[str] = [git_commit() or "unknown"]
        self._run_start: Optional[float] = None
        self._elapsed_before = 0.0

    @property
    def model(self) -> RDMNet:
        return self.module.model

    # ---- checkpoints -------------------------------------------------------------------------------------------
    def state(self) -> Dict:
        return {"epoch": self.epoch, "iteration": self.iteration, "epoch_step": self.epoch_step,
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "config": config_to_dict(self.model_cfg),
                "train_config": config_io.to_dict(self.cfg), "elapsed_s": self._elapsed(),
                "validations": list(self.validations), "code_commits": list(self.code_commits)}

    def _elapsed(self) -> float:
        run = time.perf_counter() - self._run_start if self._run_start is not None else 0.0
        return float(self._elapsed_before + run)

    def save_checkpoint(self, path: Optional[Path] = None) -> Optional[Path]:
        if not self.ctx.is_main:
            return None
        path = Path(path) if path else self.ckpt_dir / "last.pth"
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state(), tmp)
        tmp.replace(path)
        return path

    def load_weights(self, path) -> None:
        """Start from a checkpoint's network weights only (fine-tuning): optimizer, schedule and counters stay new."""
        from ..checkpoints import read_checkpoint

        self.model.load_state_dict(read_checkpoint(path).state_dict, strict=True)
        broadcast_parameters(self.module, self.ctx)
        LOG.info("initial weights from %s", path)

    def load_checkpoint(self, path) -> None:
        ckpt = torch.load(path, map_location=self.device, weights_only=True)
        self.model.load_state_dict(ckpt["model"], strict=True)
        if "optimizer" in ckpt:
            self.optimizer.load_state_dict(ckpt["optimizer"])
        if "scheduler" in ckpt:
            self.scheduler.load_state_dict(ckpt["scheduler"])
        self.epoch, self.iteration = int(ckpt.get("epoch", 0)), int(ckpt.get("iteration", 0))
        self.epoch_step = int(ckpt.get("epoch_step", 0))
        self._elapsed_before = float(ckpt.get("elapsed_s", 0.0))
        self.validations = list(ckpt.get("validations", []))
        earlier = [c for c in ckpt.get("code_commits", []) if c not in self.code_commits]
        self.code_commits = earlier + self.code_commits
        LOG.info("resumed from %s: epoch %d, iteration %d", path, self.epoch, self.iteration)

    # ---- training ----------------------------------------------------------------------------------------------
    def _epoch_indices(self, epoch: int) -> List[int]:
        g = torch.Generator().manual_seed(self.cfg.seed * 1000003 + epoch)
        perm = torch.randperm(len(self.datasets["train"]), generator=g).tolist()
        shard = perm[self.ctx.rank::self.ctx.world_size]
        return shard[:self.steps_per_epoch]  # equal step counts on every rank (the all-reduce needs them)

    def _loader(self, indices: List[int]) -> DataLoader:
        return DataLoader(self.datasets["train"], batch_size=1, sampler=indices,
                          collate_fn=make_collate(self.model_cfg.model.backbone),
                          num_workers=self.cfg.data.num_workers)

    def train_step(self, batch: PairBatch) -> Dict[str, float]:
        self.module.train()
        g = torch.Generator().manual_seed(self.cfg.seed * 7919 + self.iteration)
        loss, stats = self.module(batch.to(self.device), g)
        self.optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            all_reduce_gradients(self.module.parameters(), self.ctx)
            if self.cfg.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.module.parameters(), self.cfg.optim.grad_clip)
            self.optimizer.step()
        else:  # a non-finite loss would poison Adam's moments; skipped steps are counted in the log
            LOG.warning("iteration %d: non-finite loss %s, step skipped", self.iteration, stats)
            all_reduce_gradients(self.module.parameters(), self.ctx)
            stats["skipped"] = 1.0
        self.scheduler.step()
        self.iteration += 1
        return stats

    def validate(self) -> Optional[Dict[str, float]]:
        if "val" not in self.datasets or not self.ctx.is_main:
            return None
        return validate_model(self.model, self.datasets["val"], self.device, self.cfg.val_max_pairs,
                              progress=self.progress)

    def fit(self, max_steps: Optional[int] = None, time_budget_s: Optional[float] = None) -> Dict:
        """Train until max_epochs / max_steps (total iterations) / the time budget of this call; returns a summary."""
        max_steps = self.cfg.max_steps if max_steps is None else max_steps
        budget = self.cfg.time_budget_s if time_budget_s is None else time_budget_s
        t_start = time.perf_counter()
        self._elapsed_before, self._run_start = self._elapsed(), t_start
        metrics = (self.out / "metrics.jsonl").open("a") if self.ctx.is_main else None
        stop_reason = "max_epochs"
        bar = None
        if self.progress:
            from tqdm import tqdm

            total = self.cfg.max_epochs * self.steps_per_epoch
            if max_steps:
                total = min(total, max_steps)
            bar = tqdm(total=total, initial=min(self.iteration, total), desc="train", unit="step")
        step_times: List[float] = []
        try:
            while self.epoch < self.cfg.max_epochs and stop_reason == "max_epochs":
                self.datasets["train"].set_epoch(self.epoch)
                indices = self._epoch_indices(self.epoch)[self.epoch_step:]
                t_prev = time.perf_counter()
                for batch in self._loader(indices):
                    stats = self.train_step(batch)
                    self.epoch_step += 1
                    now = time.perf_counter()
                    stats.update(iteration=self.iteration, epoch=self.epoch, lr=self.scheduler.get_last_lr()[0],
                                 step_s=now - t_prev)
                    step_times.append(now - t_prev)
                    t_prev = now
                    self.history.append(stats)
                    if metrics is not None and self.iteration % max(1, self.cfg.log_every) == 0:
                        metrics.write(json.dumps(stats) + "\n")
                        metrics.flush()
                        LOG.info("it %d ep %d loss %.4f | %s | %.2f s/step", self.iteration, self.epoch,
                                 stats["loss"], " ".join(f"{k} {stats[k]:.3f}" for k in
                                                         ("coarse", "gap", "vote", "node_on_pc", "n2p", "p2p", "n2n")),
                                 stats["step_s"])
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{stats['loss']:.3f}", gap=f"{stats['gap']:.3f}",
                                        coarse=f"{stats['coarse']:.3f}")
                    if self.cfg.checkpoint_every and self.iteration % self.cfg.checkpoint_every == 0:
                        self.save_checkpoint()
                    if self.cfg.val_every > 0 and self.iteration % self.cfg.val_every == 0:
                        self._log_validation(metrics)
                    if max_steps and self.iteration >= max_steps:
                        stop_reason = "max_steps"
                        break
                    if self._agree(bool(budget) and time.perf_counter() - t_start >= budget):
                        stop_reason = "time_budget"
                        break
                if stop_reason == "max_epochs":
                    self.epoch += 1
                    self.epoch_step = 0
                    if self.cfg.val_every == 0:
                        self._log_validation(metrics)
        except KeyboardInterrupt:
            stop_reason = "interrupted"
        finally:
            if bar is not None:
                bar.close()
            self.save_checkpoint()
            if metrics is not None:
                metrics.close()
        summary = {"stop_reason": stop_reason, "epoch": self.epoch, "iteration": self.iteration,
                   "steps_this_run": len(step_times),
                   "median_step_s": float(np.median(step_times)) if step_times else float("nan"),
                   "checkpoint": str(self.ckpt_dir / "last.pth")}
        LOG.info("stopped (%s) at epoch %d, iteration %d; median %.2f s/step", stop_reason, self.epoch,
                 self.iteration, summary["median_step_s"])
        return summary

    def _agree(self, flag: bool) -> bool:
        """True on every rank when it is True on any (all ranks must stop at the same step)."""
        if not self.ctx.enabled:
            return flag
        import torch.distributed as dist

        t = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def _log_validation(self, metrics) -> None:
        res = self.validate()
        if res is None:
            return
        LOG.info("validation at iteration %d: RR %.1f %%, RRE %.3f deg, RTE %.3f m, IR %.3f, FMR %.3f (%d pairs)",
                 self.iteration, 100 * res["rr"], res["rre_deg"], res["rte_m"], res["ir"], res["fmr"],
                 res["pairs"])
        # plain floats: numpy scalars would not load with torch.load(weights_only=True)
        self.validations.append({"iteration": float(self.iteration), **{k: float(v) for k, v in res.items()
                                                                         if isinstance(v, (int, float))}})
        if metrics is not None:
            metrics.write(json.dumps({"iteration": self.iteration, "epoch": self.epoch,
                                      **{f"val_{k}": v for k, v in res.items()}}) + "\n")
            metrics.flush()

"""Data-parallel training under ``torchrun``: process group set-up, parameter broadcast, gradient all-reduce.

Each process (rank) trains on its own shard of every epoch; after ``backward`` the gradients of all ranks are
averaged with one all-reduce per bucket (flattened), so every rank applies the same Adam step and the parameters
stay identical. This is what ``DistributedDataParallel`` does, done explicitly because the training forward runs
the model's sub-modules directly and its graph changes from step to step (no target pairs -> no Sinkhorn), which a
DDP wrapper would treat as unused parameters. Backend: NCCL for CUDA devices, gloo for the CPU.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterable, List

import torch
import torch.distributed as dist

__all__ = ["DistContext", "init_distributed", "broadcast_parameters", "all_reduce_gradients", "all_reduce_mean",
           "shutdown_distributed"]


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> DistContext:
    """Join the process group torchrun describes (``WORLD_SIZE`` > 1 in the environment); single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if not dist.is_initialized():
        backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend)
    return DistContext(rank, world, local_rank)


def broadcast_parameters(module: torch.nn.Module, ctx: DistContext) -> None:
    """Rank 0's parameters and buffers on every rank (identical start)."""
    if not ctx.enabled:
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def all_reduce_gradients(params: Iterable[torch.nn.Parameter], ctx: DistContext,
                         bucket_numel: int = 1 << 22) -> None:
    """Average gradients over ranks; a parameter without a gradient on some rank counts as a zero gradient."""
    if not ctx.enabled:
        return
    params = [p for p in params if p.requires_grad]
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    bucket: List[torch.nn.Parameter] = []
    size = 0
    for p in params + [None]:
        if p is not None:
            bucket.append(p)
            size += p.numel()
        if bucket and (p is None or size >= bucket_numel):
            flat = torch.cat([q.grad.reshape(-1) for q in bucket])
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            flat /= ctx.world_size
            offset = 0
            for q in bucket:
                n = q.numel()
                q.grad.copy_(flat[offset:offset + n].view_as(q.grad))
                offset += n
            bucket, size = [], 0


def all_reduce_mean(values: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    if ctx.enabled:
        values = values.clone()
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        values /= ctx.world_size
    return values


def shutdown_distributed(ctx: DistContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()

"""Multi-scale point pyramid of a (ref, src) pair: the KPConv-FPN inputs that the official collate function
(`registration_collate_fn_stack_mode`) precomputes.

Stage 1 = the input points; stage i+1 = grid subsample of stage i with voxel `voxel_size * 2**i`. With r_i =
`radius * 2**(i-1)` and L_i = `neighbor_limits[i-1]` (stages numbered from 1):
    neighbors[i]   : stage-i queries in stage-i supports,        radius r_i,   limit L_i
    subsampling[i] : stage-(i+1) queries in stage-i supports,    radius r_i,   limit L_i
    upsampling[i]  : stage-i queries in stage-(i+1) supports,    radius 2 r_i, limit L_(i+1)
Lists are 0-based in code (neighbors[0] is stage 1). Every stacked array is [ref; src].
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import torch

from .grid_subsample import grid_subsample
from .radius_search import radius_search

__all__ = ["Pyramid", "PyramidError", "build_pyramid"]


class PyramidError(ValueError):
    """The input clouds cannot form a pyramid (empty cloud, bad shapes or settings)."""


@dataclass
class Pyramid:
    points: List[torch.Tensor] = field(default_factory=list)  # num_stages x (N_i, 3) float32
    lengths: List[torch.Tensor] = field(default_factory=list)  # num_stages x (2,) int64 [N_ref, N_src]
    neighbors: List[torch.Tensor] = field(default_factory=list)  # num_stages x (N_i, W) int64, sentinel N_i
    subsampling: List[torch.Tensor] = field(default_factory=list)  # num_stages-1 x (N_(i+1), W), sentinel N_i
    upsampling: List[torch.Tensor] = field(default_factory=list)  # num_stages-1 x (N_i, W), sentinel N_(i+1)

    @property
    def num_stages(self) -> int:
        return len(self.points)

    def to(self, device) -> "Pyramid":
        move = lambda xs: [x.to(device) for x in xs]  # noqa: E731
        return Pyramid(move(self.points), move(self.lengths), move(self.neighbors), move(self.subsampling),
                       move(self.upsampling))

    def split(self, stage: int, x: torch.Tensor):
        """(ref part, src part) of a stacked per-point array of stage `stage` (0-based)."""
        n_ref = int(self.lengths[stage][0])
        return x[:n_ref], x[n_ref:]


def build_pyramid(
    ref_points: torch.Tensor,
    src_points: torch.Tensor,
    num_stages: int = 5,
    voxel_size: float = 0.3,
    radius: float = 1.275,
    neighbor_limits: Sequence[int] = (65, 62, 68, 70, 80),
    *,
    backend: Optional[str] = None,
) -> Pyramid:
    """Pyramid of a pair (float32 (N, 3) tensors). numpy/scipy back end for CPU tensors, torch for others;
    `backend` forces one. `voxel_size` is the stage-1 voxel (the first grid subsample uses 2 * voxel_size)."""
    for name, p in (("ref_points", ref_points), ("src_points", src_points)):
        if p.ndim != 2 or p.shape[1] != 3:
            raise PyramidError(f"{name} must be (N, 3), got {tuple(p.shape)}")
        if p.shape[0] == 0:
            raise PyramidError(f"{name} is empty")
    if ref_points.device != src_points.device:
        raise PyramidError("ref_points and src_points must be on the same device")
    if len(neighbor_limits) != num_stages or num_stages < 1:
        raise PyramidError(f"need {num_stages} neighbor limits, got {list(neighbor_limits)}")
    points = torch.cat([ref_points, src_points], 0).to(torch.float32).contiguous()
    lengths = torch.tensor([ref_points.shape[0], src_points.shape[0]], dtype=torch.int64, device=points.device)

    pyr = Pyramid()
    voxel = float(voxel_size)
    for i in range(num_stages):
        if i > 0:
            voxel *= 2.0
            points, lengths = grid_subsample(points, lengths, voxel, backend=backend)
        pyr.points.append(points)
        pyr.lengths.append(lengths)
    r = float(radius)
    for i in range(num_stages):
        p, n = pyr.points[i], pyr.lengths[i]
        pyr.neighbors.append(radius_search(p, p, n, n, r, int(neighbor_limits[i]), backend=backend))
        if i < num_stages - 1:
            p2, n2 = pyr.points[i + 1], pyr.lengths[i + 1]
            pyr.subsampling.append(radius_search(p2, p, n2, n, r, int(neighbor_limits[i]), backend=backend))
            pyr.upsampling.append(radius_search(p, p2, n, n2, 2.0 * r, int(neighbor_limits[i + 1]),
                                                backend=backend))
        r *= 2.0
    return pyr

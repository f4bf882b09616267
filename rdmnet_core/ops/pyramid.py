"""Multi-scale point pyramid of a (ref, src) pair: the KPConv-FPN inputs that the official collate function
(`registration_collate_fn_stack_mode`) precomputes.

Stage 1 = the input points; stage i+1 = grid subsample of stage i with voxel `voxel_size * 2**i`. With r_i =
`radius * 2**(i-1)` and L_i = `neighbor_limits[i-1]` (stages numbered from 1):
    neighbors[i]   : stage-i queries in stage-i supports,        radius r_i,   limit L_i
    subsampling[i] : stage-(i+1) queries in stage-i supports,    radius r_i,   limit L_i
    upsampling[i]  : stage-i queries in stage-(i+1) supports,    radius 2 r_i, limit L_(i+1)
Lists are 0-based in code (neighbors[0] is stage 1). Every stacked array is [ref; src]. The upsampling tables are
built on first access (`Pyramid.upsampling`); the decoder needs only their column 0 (`Pyramid.nearest_upsampling`).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch

from .grid_subsample import grid_subsample
from .radius_search import radius_search

__all__ = ["Pyramid", "PyramidError", "build_pyramid", "build_cloud_pyramid", "stack_pyramids"]


class PyramidError(ValueError):
    """The input clouds cannot form a pyramid (empty cloud, bad shapes or settings)."""


class Pyramid:
    """The stacked per-stage arrays. `points` and `lengths` are plain lists; `neighbors` and `subsampling` too,
    except in a `stack_pyramids` pyramid, which restacks them from its two clouds on first access; `upsampling` is
    computed on first access when the pyramid came from `build_pyramid` (and then cached).

    Why lazy: the network reads only column 0 of the upsampling tables (nearest-neighbour upsampling in the
    decoder, stages 2..4) and never the stage-1 table, yet the full tables are the most expensive searches of the
    pyramid (radius 2 r, ~40 % of its CPU time). `nearest_upsampling(i)` gives that column 0 alone from a
    1-neighbour search, the same indices bit for bit (column 0 of a row sorted by (d2, index) is its nearest
    support, sentinel if none lies within 2 r)."""

    def __init__(self, points: Optional[List[torch.Tensor]] = None, lengths: Optional[List[torch.Tensor]] = None,
                 neighbors: Optional[List[torch.Tensor]] = None, subsampling: Optional[List[torch.Tensor]] = None,
                 upsampling: Optional[List[torch.Tensor]] = None, *,
                 upsampling_searches: Optional[List[Tuple[float, int]]] = None, backend: Optional[str] = None):
        self.points: List[torch.Tensor] = points if points is not None else []  # (N_i, 3) float32
        self.lengths: List[torch.Tensor] = lengths if lengths is not None else []  # (2,) int64 [N_ref, N_src]
        self._neighbors: List[torch.Tensor] = neighbors if neighbors is not None else []  # (N_i, W), sentinel N_i
        self._subsampling: List[torch.Tensor] = subsampling if subsampling is not None else []  # sentinel N_i
        self._tables_of: Optional[Tuple["Pyramid", "Pyramid"]] = None  # (ref, src) still to restack (stack_pyramids)
        # (radius, limit) of each upsampling table still to compute; None once `_upsampling` is a full list.
        self._up_searches = upsampling_searches if upsampling is None else None
        self._upsampling: List[torch.Tensor] = upsampling if upsampling is not None else []
        self._nearest: Dict[int, torch.Tensor] = {}
        self._backend = backend

    @property
    def num_stages(self) -> int:
        return len(self.points)

    @property
    def neighbors(self) -> List[torch.Tensor]:
        """num_stages x (N_i, W) int64: stage-i queries in stage-i supports, sentinel N_i (the encoder's tables)."""
        self._restack_tables()
        return self._neighbors

    @property
    def subsampling(self) -> List[torch.Tensor]:
        """num_stages-1 x (N_(i+1), W) int64: stage-(i+1) queries in stage-i supports, sentinel N_i."""
        self._restack_tables()
        return self._subsampling

    def _restack_tables(self) -> None:
        """The pair's neighbour and subsampling tables from its two clouds' (a `stack_pyramids` pyramid), on first
        access: only the encoder reads them, and a pair of clouds encoded on their own (a per-cloud encoder) never
        runs it on the pair (9 of the 90 ms of a KITTI edge's cross-cloud part went into restacking them)."""
        if self._tables_of is None:
            return
        ref, src = self._tables_of
        self._tables_of = None
        n_ref, n_src, n_all = _stage_counts(ref, src)
        self._neighbors = [_restack(ref.neighbors[i], src.neighbors[i], n_ref[i], n_src[i], n_all[i])
                           for i in range(ref.num_stages)]
        self._subsampling = [_restack(ref.subsampling[i], src.subsampling[i], n_ref[i], n_src[i], n_all[i])
                             for i in range(ref.num_stages - 1)]

    @property
    def upsampling(self) -> List[torch.Tensor]:
        """num_stages-1 x (N_i, W) int64: stage-i queries in stage-(i+1) supports, sentinel N_(i+1)."""
        if self._up_searches is not None:
            self._upsampling = [self._upsampling_search(i, r, limit) for i, (r, limit) in enumerate(self._up_searches)]
            self._up_searches = None
        return self._upsampling

    def nearest_upsampling(self, stage: int) -> torch.Tensor:
        """(N_stage,) int64 = upsampling[stage][:, 0]: the nearest stage-(stage+1) point within 2 r (sentinel
        N_(stage+1) if none), from a 1-neighbour search unless the full table is already there."""
        if self._up_searches is None:
            return self._column0(self._upsampling[stage], stage)
        if stage not in self._nearest:
            radius, _ = self._up_searches[stage]
            self._nearest[stage] = self._column0(self._upsampling_search(stage, radius, 1), stage)
        return self._nearest[stage]

    def _column0(self, table: torch.Tensor, stage: int) -> torch.Tensor:
        if table.shape[1] == 0:  # width 0: no query has a support within the radius
            return torch.full((table.shape[0],), self.points[stage + 1].shape[0], dtype=torch.int64,
                              device=table.device)
        return table[:, 0]

    def _upsampling_search(self, stage: int, radius: float, limit: int) -> torch.Tensor:
        p, n = self.points[stage], self.lengths[stage]
        p2, n2 = self.points[stage + 1], self.lengths[stage + 1]
        return radius_search(p, p2, n, n2, radius, limit, backend=self._backend)

    def to(self, device) -> "Pyramid":
        move = lambda xs: [x.to(device) for x in xs]  # noqa: E731
        out = Pyramid(move(self.points), move(self.lengths), move(self.neighbors), move(self.subsampling),
                      None if self._up_searches is not None else move(self._upsampling),
                      upsampling_searches=self._up_searches)  # back end by device (both give the same bits)
        out._nearest = {k: v.to(device) for k, v in self._nearest.items()}
        return out

    def split(self, stage: int, x: torch.Tensor):
        """(ref part, src part) of a stacked per-point array of stage `stage` (0-based)."""
        n_ref = int(self.lengths[stage][0])
        return x[:n_ref], x[n_ref:]


def _check_cloud(name: str, points: torch.Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise PyramidError(f"{name} must be (N, 3), got {tuple(points.shape)}")
    if points.shape[0] == 0:
        raise PyramidError(f"{name} is empty")


def _check_limits(num_stages: int, neighbor_limits: Sequence[int]) -> None:
    if len(neighbor_limits) != num_stages or num_stages < 1:
        raise PyramidError(f"need {num_stages} neighbor limits, got {list(neighbor_limits)}")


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
    _check_cloud("ref_points", ref_points)
    _check_cloud("src_points", src_points)
    if ref_points.device != src_points.device:
        raise PyramidError("ref_points and src_points must be on the same device")
    _check_limits(num_stages, neighbor_limits)
    points = torch.cat([ref_points, src_points], 0).to(torch.float32).contiguous()
    lengths = torch.tensor([ref_points.shape[0], src_points.shape[0]], dtype=torch.int64, device=points.device)
    return _build_stacked(points, lengths, num_stages, voxel_size, radius, neighbor_limits, backend)


def build_cloud_pyramid(
    points: torch.Tensor,
    num_stages: int = 5,
    voxel_size: float = 0.3,
    radius: float = 1.275,
    neighbor_limits: Sequence[int] = (65, 62, 68, 70, 80),
    *,
    backend: Optional[str] = None,
) -> Pyramid:
    """The pyramid of ONE cloud (lengths (1,) per stage), same settings as `build_pyramid`. Every op of the
    pyramid works cloud by cloud, so `stack_pyramids(build_cloud_pyramid(ref), build_cloud_pyramid(src))` is
    `build_pyramid(ref, src)` bit for bit: a cloud used in several pairs (an odometry keyframe) is built once."""
    _check_cloud("points", points)
    _check_limits(num_stages, neighbor_limits)
    points = points.to(torch.float32).contiguous()
    lengths = torch.tensor([points.shape[0]], dtype=torch.int64, device=points.device)
    return _build_stacked(points, lengths, num_stages, voxel_size, radius, neighbor_limits, backend)


def _restack(ref: torch.Tensor, src: torch.Tensor, n_ref: int, n_src: int, sentinel: int) -> torch.Tensor:
    """Two one-cloud neighbour tables (supports 0..n_ref-1 / 0..n_src-1, sentinel = own support count) as the
    rows of one stacked table over [ref; src] supports (sentinel `sentinel` = n_ref + n_src): the src indices
    shift by n_ref (its sentinel n_src lands on n_ref + n_src), the ref sentinel is replaced, and the narrower
    table is padded, as the stacked search does (width = the wider of the two, each min(limit, max count))."""
    width = max(ref.shape[1], src.shape[1])
    out = torch.full((ref.shape[0] + src.shape[0], width), sentinel, dtype=torch.int64, device=ref.device)
    out[:ref.shape[0], :ref.shape[1]] = torch.where(ref == n_ref, sentinel, ref)
    out[ref.shape[0]:, :src.shape[1]] = src + n_ref
    return out


def _stage_counts(ref: Pyramid, src: Pyramid) -> Tuple[List[int], List[int], List[int]]:
    """Points per stage of two one-cloud pyramids and of their stack: (ref's, src's, the sums)."""
    n_ref = [int(n[0]) for n in ref.lengths]
    n_src = [int(n[0]) for n in src.lengths]
    return n_ref, n_src, [a + b for a, b in zip(n_ref, n_src)]


def stack_pyramids(ref: Pyramid, src: Pyramid) -> Pyramid:
    """The pair pyramid [ref; src] of two one-cloud pyramids (`build_cloud_pyramid`, same settings), identical
    to `build_pyramid(ref_points, src_points)`. The inputs are not modified (a cached keyframe pyramid can be
    stacked with many sources, on either side). Upsampling tables stay lazy; the nearest-upsampling columns
    already computed on both clouds are stacked instead of searched again."""
    for name, p in (("ref", ref), ("src", src)):
        if any(int(n.numel()) != 1 for n in p.lengths):
            raise PyramidError(f"{name} is not a one-cloud pyramid (lengths {[n.tolist() for n in p.lengths]})")
    if ref.num_stages != src.num_stages:
        raise PyramidError(f"ref has {ref.num_stages} stages, src {src.num_stages}")
    if ref._up_searches != src._up_searches:
        raise PyramidError("ref and src pyramids were built with different radii or neighbour limits")
    n_ref, n_src, n_all = _stage_counts(ref, src)
    pyr = Pyramid(upsampling_searches=list(ref._up_searches) if ref._up_searches is not None else None,
                  upsampling=None if ref._up_searches is not None else [
                      _restack(a, b, n_ref[i + 1], n_src[i + 1], n_all[i + 1])
                      for i, (a, b) in enumerate(zip(ref.upsampling, src.upsampling))])
    for i in range(ref.num_stages):
        pyr.points.append(torch.cat([ref.points[i], src.points[i]], 0))
        pyr.lengths.append(torch.cat([ref.lengths[i], src.lengths[i]], 0))
    pyr._tables_of = (ref, src)  # neighbours and subsampling: restacked on first access (Pyramid._restack_tables)
    if pyr._up_searches is not None:
        for stage in sorted(set(ref._nearest) & set(src._nearest)):
            a, b = ref._nearest[stage], src._nearest[stage]
            pyr._nearest[stage] = torch.cat([torch.where(a == n_ref[stage + 1], n_all[stage + 1], a),
                                             b + n_ref[stage + 1]], 0)
    return pyr


def _build_stacked(points: torch.Tensor, lengths: torch.Tensor, num_stages: int, voxel_size: float, radius: float,
                   neighbor_limits: Sequence[int], backend: Optional[str]) -> Pyramid:
    pyr = Pyramid(backend=backend)
    voxel = float(voxel_size)
    for i in range(num_stages):
        if i > 0:
            voxel *= 2.0
            points, lengths = grid_subsample(points, lengths, voxel, backend=backend)
        pyr.points.append(points)
        pyr.lengths.append(lengths)
    r = float(radius)
    up_searches: List[Tuple[float, int]] = []
    trees: dict = {}  # each stage's KD-trees serve its 3 searches (CPU back end); the stage tensors live until the end
    for i in range(num_stages):
        p, n = pyr.points[i], pyr.lengths[i]
        pyr.neighbors.append(radius_search(p, p, n, n, r, int(neighbor_limits[i]), backend=backend,
                                           tree_cache=trees))
        if i < num_stages - 1:
            p2, n2 = pyr.points[i + 1], pyr.lengths[i + 1]
            pyr.subsampling.append(radius_search(p2, p, n2, n, r, int(neighbor_limits[i]), backend=backend,
                                                 tree_cache=trees))
            up_searches.append((2.0 * r, int(neighbor_limits[i + 1])))
        r *= 2.0
    pyr._up_searches = up_searches  # upsampling tables: on first access (see Pyramid)
    return pyr

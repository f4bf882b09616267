"""Input preparation for the RDMNet :class:`~rdmnet_core.registration.rdmnet.Registrar`: the input checks, the initial
voxelization and one cloud's neighbourhood pyramid, and :class:`PreparedCloud` (that work done once per cloud).

Input problems split in two kinds: arrays that are not point clouds at all (wrong rank, fewer than 3 columns, not
numeric) raise :class:`RegistrationInputError`; data that is valid but unusable (too few points after removing
non-finite rows and voxelization, collinear clouds, too few coarse nodes) return a result with ``success=False``, an
identity transform, a :class:`~rdmnet_core.types.FailureReason` and a message. Nothing reaches the network that it
cannot handle.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Iterator, List, Optional, Tuple

import numpy as np
import torch

from ..types import FailureReason

__all__ = ["PreparedCloud", "PreparationMixin", "RegistrationInputError", "MAX_COORDINATE"]

# Beyond this the float32 voxel arithmetic loses the 0.3 m resolution (and integer cell indices overflow): no LiDAR
# scan in a sensor frame comes near it.
MAX_COORDINATE = 1.0e5  # m


class RegistrationInputError(ValueError):
    """An input array is not a point cloud (shape / dtype)."""


@dataclass(frozen=True, eq=False)
class PreparedCloud:
    """One cloud made ready for the network by :meth:`Registrar.prepare`: its checked (and voxelized) input points
    and its own neighbourhood pyramid, which depend on that cloud alone (and, with a per-cloud encoder, its
    encoding). Passed to :meth:`Registrar.register` in
    place of an array (either side, any number of pairs), it skips that work; the answers are identical.

    ``failure`` / ``reason``: why the cloud cannot be registered (the message of a registration with it is
    ``"<src|ref> <reason>"``, the same as for the raw array); ``pyramid`` is then None. ``settings``: the
    registrar settings it was made with (voxel sizes, radii, limits, device), checked on use."""

    points: torch.Tensor  # (N, 3) float32 on the registrar's device: the network's stage-1 input
    pyramid: Any  # rdmnet_core.ops.Pyramid of this cloud alone (lengths (1,) per stage), None on failure
    dropped: int  # non-finite rows removed
    voxelized: bool
    settings: Tuple
    failure: Optional[FailureReason] = None
    reason: str = ""
    # The encoder's stage features of this cloud alone (RDMNet.encode), made with a per-cloud encoder
    # (backbone.norm_scope: cloud) only: every pair with this cloud then runs just the cross-cloud part.
    encoding: Optional[List[torch.Tensor]] = None



@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """Set torch intra-op threads for one call and restore them (a global setting: never changed at import)."""
    if n <= 0:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _as_cloud(name: str, points) -> Tuple[np.ndarray, int]:
    """(N, 3) float32 finite xyz and the number of rows dropped as non-finite."""
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    try:
        arr = np.asarray(points)
    except Exception as exc:  # noqa: BLE001 - ragged lists etc.
        raise RegistrationInputError(f"{name}: cannot be read as an array: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise RegistrationInputError(f"{name}: expected an (N, 3+) array of points, got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise RegistrationInputError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    finite = np.isfinite(xyz).all(axis=1)
    dropped = int(xyz.shape[0] - np.count_nonzero(finite))
    if dropped:
        xyz = xyz[finite]
    return xyz, dropped


def _range_problem(xyz: np.ndarray) -> Optional[str]:
    """Why a cloud is not a LiDAR scan in metres (reason without the cloud's name), or None."""
    if xyz.size and float(np.abs(xyz).max()) > MAX_COORDINATE:
        return (f"has coordinates beyond {MAX_COORDINATE:g} m (max |x| {float(np.abs(xyz).max()):.3g}): not a "
                f"LiDAR scan in metres")
    return None


def _degeneracy(points: np.ndarray) -> Optional[str]:
    """Why a cloud cannot constrain a rigid transform, or None. Collinear (or single-point) clouds leave the rotation
    about their axis free; planar clouds are accepted (the network decides)."""
    if len(points) < 3:
        return f"only {len(points)} points"
    centred = points.astype(np.float64) - points.mean(axis=0)
    eig = np.linalg.eigvalsh(centred.T @ centred / len(points))  # ascending
    if eig[1] < 1e-4:  # second principal std < 1 cm
        return f"points are (nearly) collinear (principal std {np.sqrt(np.maximum(eig[::-1], 0)).round(4).tolist()} m)"
    return None


class PreparationMixin:
    """The per-cloud part of :class:`~rdmnet_core.registration.rdmnet.Registrar` (it reads ``self.config`` and
    ``self.device``): checks, voxelization, pyramid, :meth:`prepare`."""

    def _prepared_settings(self, voxelize: bool) -> Tuple:
        bb = self.config.model.backbone
        # a per-cloud encoding belongs to these weights: the model is part of the settings then
        model = id(self.model) if self.model.per_cloud_encoder else None
        return (self.config.input_voxel_size if voxelize else None, bb.num_stages, bb.init_voxel_size,
                bb.init_radius, tuple(bb.neighbor_limits), str(self.device), model)

    def prepare(self, points, voxelize: bool = True) -> PreparedCloud:
        """The per-cloud part of a registration, done once: checks (non-finite rows, range, point count,
        degeneracy), the initial voxelization and the cloud's pyramid (grid subsampling, radius neighbours). Use
        it for a cloud registered more than once (an odometry keyframe against every new scan): ``register(src,
        prepared_ref)`` then only builds the other cloud's pyramid, with the same answer as ``register(src, ref)``
        (every pyramid op works cloud by cloud; the pair pyramid is the two stacked). Raises
        :class:`RegistrationInputError` for arrays that are not point clouds; unusable clouds come back with
        ``failure`` set (a registration with one fails with that reason)."""
        with _torch_threads(self.config.inference.num_threads), torch.inference_mode():
            return self._prepare(points, voxelize)

    def _prepare(self, points, voxelize: bool) -> PreparedCloud:
        from ..ops import grid_subsample

        xyz, dropped = _as_cloud("cloud", points)
        settings = self._prepared_settings(voxelize)

        def failed(failure: FailureReason, reason: str, pts: torch.Tensor) -> PreparedCloud:
            return PreparedCloud(pts, None, dropped, voxelize, settings, failure, reason)

        cloud = torch.from_numpy(xyz).to(self.device)
        why = _range_problem(xyz)
        if why:
            return failed(FailureReason.OUT_OF_RANGE, why, cloud)
        if voxelize:
            if cloud.shape[0] == 0:
                return failed(FailureReason.NO_POINTS, "has no finite points", cloud)
            cloud, _ = grid_subsample(cloud, torch.tensor([cloud.shape[0]], dtype=torch.int64, device=self.device),
                                      self.config.input_voxel_size)
        problem = self._cloud_problem(cloud)
        if problem:
            return failed(*problem, cloud)
        pyramid = self._cloud_pyramid(cloud)
        if int(pyramid.lengths[-1][0]) < self.config.inference.min_nodes:  # the pair will not reach the network
            return PreparedCloud(cloud, pyramid, dropped, voxelize, settings)
        encoding = self.model.encode(pyramid) if self.model.per_cloud_encoder else None
        return PreparedCloud(cloud, pyramid, dropped, voxelize, settings, encoding=encoding)

    def _cloud_pyramid(self, cloud: torch.Tensor):
        """One cloud's pyramid, with the nearest-upsampling columns the decoder reads (stages 2..4) computed now so
        that a cached pyramid holds them too."""
        from ..ops import build_cloud_pyramid

        bb = self.config.model.backbone
        pyr = build_cloud_pyramid(cloud, bb.num_stages, bb.init_voxel_size, bb.init_radius, list(bb.neighbor_limits))
        for stage in range(1, bb.num_stages - 1):
            pyr.nearest_upsampling(stage)
        return pyr

    def _cloud_problem(self, cloud: torch.Tensor) -> Optional[Tuple[FailureReason, str]]:
        """Why a voxelized cloud cannot go to the network (reason without the cloud's name), or None."""
        inf = self.config.inference
        if cloud.shape[0] < inf.min_points:
            return (FailureReason.TOO_FEW_POINTS, f"has {cloud.shape[0]} points after voxelization, fewer than "
                    f"inference.min_points={inf.min_points}")
        why = _degeneracy(cloud.cpu().numpy())
        if why:
            return FailureReason.DEGENERATE, f"is degenerate: {why}"
        return None

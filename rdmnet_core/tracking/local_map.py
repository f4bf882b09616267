"""Local map of recent scans: small_gicp's GaussianVoxelMap (incremental insertion, LRU voxel deletion).

Why small_gicp and not kiss_icp's VoxelHashMap + point-to-point ICP: measured on the 100 real KITTI seq 00 scans
(tools/bench_tracker.py, one thread), small_gicp's voxelized GICP against this map costs about half of KISS-ICP's
CPU per HDL-64E scan (40 vs 72 ms) with less translational drift (0.79 vs 0.87 %; rotation 1.22 vs 1.07 deg/100 m);
kiss_icp's map + registration would only reproduce KISS-ICP. Each voxel keeps the mean and mean
covariance of every point inserted into it, so inserting the same view again (a still sensor) leaves it in place.
"""
from __future__ import annotations

import numpy as np


class LocalMap:
    """Voxel map in the map/odom frame; voxels not hit by the last ``horizon`` insertions are dropped, by a pass over
    the map every ``clear_cycle`` insertions (so they live horizon to horizon + clear_cycle - 1 insertions)."""

    def __init__(self, voxel_size: float, horizon: int, clear_cycle: int = 10) -> None:
        import small_gicp

        if not voxel_size > 0:
            raise ValueError(f"LocalMap: voxel_size must be > 0, got {voxel_size!r}")
        if int(clear_cycle) < 1:
            raise ValueError(f"LocalMap: clear_cycle must be >= 1, got {clear_cycle!r}")
        self.voxel_size, self.horizon, self.clear_cycle = float(voxel_size), int(horizon), int(clear_cycle)
        # The pass walks the whole hash map: every insertion (clear_cycle 1) it cost 4x the insertion itself at
        # highway speed (LocalMapTrackerConfig.map_clear_cycle).
        self._voxels = small_gicp.GaussianVoxelMap(self.voxel_size)
        self._voxels.set_lru(self.horizon, self.clear_cycle)
        self.insertions = 0

    def insert(self, cloud, pose: np.ndarray) -> None:
        """Insert a preprocessed small_gicp cloud (covariances estimated) observed at ``pose`` (map <- sensor)."""
        self._voxels.insert(cloud, np.asarray(pose, np.float64))
        self.insertions += 1

    @property
    def voxels(self):
        """The small_gicp.GaussianVoxelMap (the target of small_gicp.align)."""
        return self._voxels

    def __len__(self) -> int:
        return int(self._voxels.size())

    @property
    def empty(self) -> bool:
        return self.insertions == 0


__all__ = ["LocalMap"]

"""The simulator as a scan source: the odometry pipeline runs on simulated sweeps without writing files."""
from __future__ import annotations

from typing import Iterator, Sequence

import numpy as np

from ..sources.base import GroundTruth, ScanSource
from ..types import Scan
from .simulator import Simulator


class SimSource(ScanSource):
    """Scans of ``simulator`` at trajectory samples ``indices``, with the exact LiDAR ground truth.

    Ground truth is known before anything is cast (it is the trajectory), so ``ground_truth`` is set at once.
    """

    def __init__(self, simulator: Simulator, indices: Sequence[int], name: str = "simulation") -> None:
        super().__init__(name)
        self.sim = simulator
        self.indices = np.asarray(indices, dtype=np.int64)
        self.num_scans = len(self.indices)
        times = simulator.trajectory.times[self.indices]
        stamps = simulator.stamp0_ns + np.round(times * 1e9).astype(np.int64)
        self.ground_truth = GroundTruth.from_absolute(stamps, simulator.trajectory.poses[self.indices], "lidar")

    def _iter_scans(self) -> Iterator[Scan]:
        for s in self.sim.run(self.indices):
            yield s.scan

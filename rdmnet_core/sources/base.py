"""What every scan source is: a re-iterable stream of :class:`~rdmnet_core.types.Scan` with its bookkeeping.

A source never loads a whole recording: iterating opens the recording, yields one scan at a time and closes it
again, so a source can be iterated several times (e.g. a warm-up pass and a timed pass) in bounded memory.
Scans that cannot be turned into a :class:`Scan` are never dropped silently: each one is recorded in ``skipped``
(and logged) and iteration goes on. Problems with the recording itself (truncated file, corrupt record) end the
iteration after the last readable scan and are recorded in ``errors``; they do not raise, so an offline run over a
damaged bag still produces its results, and the caller decides whether ``errors`` makes the run a failure.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Iterator, List, Optional, Tuple

import numpy as np

from ..geometry import inverse
from ..types import Scan


class SourceError(RuntimeError):
    """A recording cannot be opened or used as a scan source (bad path, unknown format, no usable topic)."""


@dataclass(frozen=True)
class SkippedScan:
    """One message/file of the source that produced no scan, and why."""

    index: int
    stamp_ns: int
    reason: str


@dataclass
class GroundTruth:
    """Reference trajectory of a source.

    stamps_ns: (N,) int64. poses: (N, 4, 4) float64 T_first_i (pose i expressed in the frame of pose 0, so
    ``poses[0]`` is the identity). ``frame`` names the body whose motion the poses describe: ``"lidar"`` when
    they are already in the LiDAR frame (KITTI after calibration), otherwise the child frame of the recorded
    messages (use :meth:`conjugated` with the extrinsic to move them to the LiDAR frame).
    """

    stamps_ns: np.ndarray
    poses: np.ndarray
    frame: str = "lidar"

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, dtype=np.int64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.stamps_ns) != len(self.poses):
            raise ValueError(f"GroundTruth: {len(self.stamps_ns)} stamps but {len(self.poses)} poses")

    def __len__(self) -> int:
        return int(len(self.poses))

    @classmethod
    def from_absolute(cls, stamps_ns: np.ndarray, poses: np.ndarray, frame: str = "lidar") -> "GroundTruth":
        """Build from absolute poses T_world_i, re-expressed relative to the first one."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(poses):
            poses = inverse(poses[0])[None] @ poses
        return cls(stamps_ns, poses, frame)

    def relative(self, i: int, j: int) -> np.ndarray:
        """T_i_j: maps points of frame j into frame i (the registration target of src=j onto ref=i)."""
        return inverse(self.poses[i]) @ self.poses[j]

    def conjugated(self, T_body_sensor: np.ndarray, frame: str = "lidar") -> "GroundTruth":
        """Poses of a sensor rigidly mounted at T_body_sensor: inv(X) T_i X, still relative to the first."""
        X = np.asarray(T_body_sensor, dtype=np.float64)
        return GroundTruth(self.stamps_ns.copy(), inverse(X)[None] @ self.poses @ X[None], frame)

    def interpolate(self, stamps_ns, max_gap_ns: int = 200_000_000) -> Tuple[np.ndarray, np.ndarray]:
        """Poses at arbitrary stamps (e.g. 10 Hz scans against 100 Hz INS ground truth).

        Translation is linear and rotation geodesic (slerp) between the two bracketing poses. Returns
        (poses (M, 4, 4), valid (M,) bool); invalid where a stamp lies outside the ground-truth span or its
        bracketing poses are more than ``max_gap_ns`` apart (such poses are identity, never extrapolated).
        """
        from scipy.spatial.transform import Rotation

        q = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        out = np.tile(np.eye(4), (len(q), 1, 1))
        n = len(self.stamps_ns)
        if n == 0 or len(q) == 0:
            return out, np.zeros(len(q), bool)
        hi = np.clip(np.searchsorted(self.stamps_ns, q, side="left"), 0, n - 1)
        lo = np.where(self.stamps_ns[hi] == q, hi, np.clip(hi - 1, 0, n - 1))
        t_lo, t_hi = self.stamps_ns[lo], self.stamps_ns[hi]
        valid = (q >= self.stamps_ns[0]) & (q <= self.stamps_ns[-1]) & ((t_hi - t_lo) <= max_gap_ns)
        span = np.maximum(t_hi - t_lo, 1).astype(np.float64)
        alpha = np.where(hi == lo, 0.0, (q - t_lo) / span)[:, None]
        A, B = self.poses[lo], self.poses[hi]
        delta = Rotation.from_matrix(np.transpose(A[:, :3, :3], (0, 2, 1)) @ B[:, :3, :3]).as_rotvec()
        out[:, :3, :3] = A[:, :3, :3] @ Rotation.from_rotvec(alpha * delta).as_matrix()
        out[:, :3, 3] = (1.0 - alpha) * A[:, :3, 3] + alpha * B[:, :3, 3]
        out[~valid] = np.eye(4)
        return out, valid

    def index_of(self, stamp_ns: int, tolerance_ns: int = 1_000_000) -> Optional[int]:
        """Index of the pose whose stamp is nearest to ``stamp_ns``, or None if none is within the tolerance."""
        if not len(self.stamps_ns):
            return None
        k = int(np.searchsorted(self.stamps_ns, stamp_ns))
        best = min((c for c in (k - 1, k) if 0 <= c < len(self.stamps_ns)),
                   key=lambda c: abs(int(self.stamps_ns[c]) - int(stamp_ns)))
        return best if abs(int(self.stamps_ns[best]) - int(stamp_ns)) <= tolerance_ns else None


class ScanSource(abc.ABC):
    """Re-iterable stream of scans; see the module docstring for the skip / error policy.

    Attributes: ``name`` (for logs and result folders), ``num_scans`` (expected count for progress bars, None
    when unknown), ``skipped`` / ``errors`` / ``warnings`` (filled during the latest iteration),
    ``ground_truth`` (None when the source has none).
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.num_scans: Optional[int] = None
        self.skipped: List[SkippedScan] = []
        self.errors: List[str] = []
        self.warnings: List[str] = []
        self.ground_truth: Optional[GroundTruth] = None

    def __iter__(self) -> Iterator[Scan]:
        self.skipped = []
        self.errors = []
        return self._iter_scans()

    @abc.abstractmethod
    def _iter_scans(self) -> Iterator[Scan]:
        """Generator of scans; records skips in ``self.skipped`` and recording problems in ``self.errors``."""

    def __len__(self) -> int:
        if self.num_scans is None:
            raise TypeError(f"{self.name}: number of scans unknown")
        return self.num_scans

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, num_scans={self.num_scans})"

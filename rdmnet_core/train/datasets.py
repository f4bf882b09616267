"""Pair datasets for training and validation: KITTI odometry layouts (real or simulated) -> ~10 m (src, ref) pairs.

Protocol of the paper (GeoTransformer / RDMNet KITTI metadata, built with the FCGF/D3Feat pair script):
  * splits: sequences 00-05 train, 06-07 validation, 08-10 test;
  * pairs: from the current frame c, the first frame of c..c+99 farther than ``pair_distance`` (10 m) from c,
    *minus one*, is its partner; the next search starts one frame after the partner (a non-overlapping chain);
  * ref = the later frame, src = the earlier one; ``transform`` maps src -> ref in the LiDAR frame;
  * each scan is voxel-downsampled once at 0.3 m (barycentre per cell, as Open3D ``voxel_down_sample``) and cached
    as ``.npy`` (float32 xyz);
  * ICP refinement of the ground truth (point-to-point on the raw scans, 0.5 m, the RDMNet setting), composed as
    ``T_icp @ T_gt`` (the RDMNet fix of the FCGF order), cached next to the scans. KITTI's GPS/INS poses are off by
    a median 15 cm (up to 55 cm) on the real seq 00 pairs of 8-10 m (measured against this ICP): a network trained
    on them learns that imprecision. ``icp_refine="measured"`` refines the sequences whose ground truth is measured
    and leaves simulated ones (a ``simulation.yaml`` beside the scans: exact ground truth) as they are.

A *sequence* is any folder :class:`~rdmnet_core.sources.kitti.KittiSource` reads (``velodyne/*.bin`` +
``poses.txt`` + ``calib.txt``), which includes what ``rdmnet simulate`` writes. A full KITTI odometry dataset root
(``sequences/XX/velodyne``, ``poses/XX.txt``) is expanded by :func:`kitti_split_sequences`.
"""
from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset

from ..geometry import inverse
from ..sources.base import SourceError
from ..sources.kitti import KittiSource, read_velodyne_bin
from .augment import AugmentConfig, augment_pair

LOG = logging.getLogger(__name__)

KITTI_SPLITS: Dict[str, Tuple[int, ...]] = {"train": (0, 1, 2, 3, 4, 5), "val": (6, 7), "test": (8, 9, 10)}

__all__ = ["KITTI_SPLITS", "PairDatasetError", "SequenceInfo", "PairRecord", "select_pairs", "open_sequence",
           "kitti_split_sequences", "voxel_downsample", "ScanCache", "PairDataset"]


class PairDatasetError(ValueError):
    """A sequence cannot provide training pairs (no ground truth, no scans, nothing 10 m apart)."""


def select_pairs(positions: np.ndarray, pair_distance: float = 10.0, lookahead: int = 100,
                 start_stride: int = 0) -> List[Tuple[int, int]]:
    """(earlier, later) frame pairs of the FCGF/D3Feat rule on (N, 3) sensor positions (see module docstring).

    ``start_stride`` 0 is the official non-overlapping chain (the next search starts after the partner); k > 0
    starts a search at every k-th frame instead, so pairs overlap: about ``pair frames / k`` times more pairs of
    the same 10 m spacing, which is what a short simulated training set needs. A frame with no partner within
    ``lookahead`` frames advances the search by one frame."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    pairs: List[Tuple[int, int]] = []
    c = 0
    while c < n:
        window = p[c:min(n, c + lookahead)]
        far = np.nonzero(np.linalg.norm(window - p[c], axis=1) > pair_distance)[0]
        if len(far) == 0:
            c += 1
            continue
        j = c + int(far[0]) - 1
        if j > c:
            pairs.append((c, j))
        c = c + start_stride if start_stride > 0 else j + 1
    return pairs


@dataclass(frozen=True)
class SequenceInfo:
    """One sequence: scan files and LiDAR-frame poses (T_first_i)."""

    name: str
    files: Tuple[Path, ...]
    poses: np.ndarray  # (N, 4, 4) float64
    simulated: bool = False  # ground truth exact (`rdmnet simulate` output), not measured


@dataclass(frozen=True)
class PairRecord:
    sequence: str
    src_index: int  # earlier frame (official "frame1")
    ref_index: int  # later frame (official "frame0")
    transform: np.ndarray  # (4, 4) float64, src -> ref


def open_sequence(path, *, poses_path=None, calib_path=None, name: Optional[str] = None) -> SequenceInfo:
    """A KITTI-layout sequence with ground truth; :class:`PairDatasetError` without one."""
    try:
        src = KittiSource(path, poses_path=poses_path, calib_path=calib_path)
    except SourceError as exc:
        raise PairDatasetError(str(exc)) from exc
    if src.ground_truth is None:
        raise PairDatasetError(f"{path}: no LiDAR ground truth (needs poses.txt and calib.txt)")
    return SequenceInfo(name or Path(path).name, tuple(src.files), src.ground_truth.poses,
                        simulated=(Path(path) / "simulation.yaml").is_file())


def kitti_split_sequences(root, split: str) -> List[SequenceInfo]:
    """Sequences of a KITTI odometry dataset root for ``split`` in {train, val, test} (missing ones are logged)."""
    if split not in KITTI_SPLITS:
        raise ValueError(f"split must be one of {sorted(KITTI_SPLITS)}, got {split!r}")
    root = Path(root)
    out = []
    for seq in KITTI_SPLITS[split]:
        folder = root / "sequences" / f"{seq:02d}"
        poses = root / "poses" / f"{seq:02d}.txt"
        if not (folder / "velodyne").is_dir() or not poses.is_file():
            LOG.warning("KITTI root %s: sequence %02d not available (need %s and %s)", root, seq, folder / "velodyne",
                        poses)
            continue
        out.append(open_sequence(folder, poses_path=poses, calib_path=folder / "calib.txt", name=f"kitti{seq:02d}"))
    return out


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Barycentre of the points in each occupied voxel (float32 (M, 3)); cells in (ix, iy, iz) order."""
    from ..ops import grid_subsample

    pts = torch.from_numpy(np.ascontiguousarray(points[:, :3], dtype=np.float32))
    out, _ = grid_subsample(pts, torch.tensor([len(pts)], dtype=torch.int64), float(voxel_size))
    return out.numpy()


class ScanCache:
    """Voxelised scans stored once as ``<cache_dir>/<sequence>-<hash>/<frame>.npy`` (the hash covers the scan folder
    and voxel size, so two sequences with the same folder name never share a cache)."""

    def __init__(self, cache_dir, voxel_size: float = 0.3) -> None:
        self.root = Path(cache_dir)
        self.voxel_size = float(voxel_size)

    def folder(self, seq: SequenceInfo) -> Path:
        key = f"{Path(seq.files[0]).parent.resolve()}|{self.voxel_size:.6f}"
        return self.root / f"{seq.name}-{hashlib.sha1(key.encode()).hexdigest()[:10]}"

    def load(self, seq: SequenceInfo, index: int) -> np.ndarray:
        path = self.folder(seq) / f"{index:06d}.npy"
        if path.is_file():
            return np.load(path)
        pts = read_velodyne_bin(seq.files[index])
        pts = pts[np.isfinite(pts).all(axis=1)]
        out = voxel_downsample(pts, self.voxel_size).astype(np.float32)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.stem}.{id(out)}.tmp.npy"
        np.save(tmp, out)
        tmp.replace(path)  # atomic: parallel workers never read half a file
        return out


ICP_REFINE_MODES = (False, True, "measured")  # none | every sequence | sequences with measured ground truth


class PairDataset(Dataset):
    """~10 m (src, ref) pairs of several sequences, voxelised, optionally augmented.

    ``__getitem__(i)`` returns a dict of numpy arrays: ``ref_points`` (N, 3) float32, ``src_points`` (M, 3) float32,
    ``transform`` (4, 4) float32 src -> ref, and ``index``. Randomness (augmentation, point-limit subsets) comes
    from ``np.random.default_rng((seed, epoch, i))``: the same item of the same epoch is the same on every run and
    after a resume, whichever worker loads it.
    """

    def __init__(self, sequences: Sequence[SequenceInfo], cache_dir, *, voxel_size: float = 0.3,
                 pair_distance: float = 10.0, pair_start_stride: int = 0, point_limit: Optional[int] = None,
                 augment: Optional[AugmentConfig] = None, icp_refine: Union[bool, str] = False, seed: int = 0,
                 bidirectional: bool = False, extra_pair_distances: Sequence[float] = ()) -> None:
        self.sequences = {s.name: s for s in sequences}
        if len(self.sequences) != len(sequences):
            raise PairDatasetError(f"duplicate sequence names: {[s.name for s in sequences]}")
        self.cache = ScanCache(cache_dir, voxel_size)
        self.point_limit = point_limit
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        self.records: List[PairRecord] = []
        for seq in sequences:
            pairs = select_pairs(seq.poses[:, :3, 3], pair_distance, start_stride=pair_start_stride)
            for d in extra_pair_distances:  # other spacings (recovery registers pairs closer or farther than 10 m)
                pairs += [p for p in select_pairs(seq.poses[:, :3, 3], float(d), start_stride=pair_start_stride)
                          if p not in pairs]
            if not pairs:
                LOG.warning("sequence %s: no frame pair %.1f m apart (%d frames); skipped", seq.name, pair_distance,
                            len(seq.files))
            for i, j in pairs:
                T = inverse(seq.poses[j]) @ seq.poses[i]  # src (earlier, i) -> ref (later, j)
                self.records.append(PairRecord(seq.name, i, j, T))
        if icp_refine not in ICP_REFINE_MODES:
            raise ValueError(f"icp_refine must be one of {ICP_REFINE_MODES}, got {icp_refine!r}")
        if icp_refine:
            self.records = [self._refined(r) if icp_refine is True or not self.sequences[r.sequence].simulated
                            else r for r in self.records]
        if bidirectional:
            # The odometry engine registers the newer scan onto the older keyframe: the reverse of the official
            # pairs. A model trained one way only learns "the source lies behind the reference" (measured: RR
            # 98 % forward, 43 % reversed on real KITTI pairs), so each pair is also used the other way round.
            # Interleaved (forward, reverse, ...) so that a capped validation subset sees both directions.
            self.records = [x for r in self.records
                            for x in (r, PairRecord(r.sequence, r.ref_index, r.src_index, inverse(r.transform)))]

    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _refined(self, rec: PairRecord) -> PairRecord:
        seq = self.sequences[rec.sequence]
        path = self.cache.folder(seq) / f"icp_raw_{rec.src_index:06d}_{rec.ref_index:06d}.json"
        if path.is_file():
            T = np.asarray(json.loads(path.read_text()), dtype=np.float64)
        else:  # on the raw scans: the training voxel (0.45 m for rdmnet_small) would blur the fit
            from ..pair_metrics import icp_refined_ground_truth

            T = icp_refined_ground_truth(read_velodyne_bin(seq.files[rec.ref_index]),
                                         read_velodyne_bin(seq.files[rec.src_index]), rec.transform)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(T.tolist()))
        return PairRecord(rec.sequence, rec.src_index, rec.ref_index, T)

    def __getitem__(self, i: int) -> Dict[str, np.ndarray]:
        rec = self.records[i]
        seq = self.sequences[rec.sequence]
        ref = self.cache.load(seq, rec.ref_index)
        src = self.cache.load(seq, rec.src_index)
        T = rec.transform.copy()
        rng = np.random.default_rng((self.seed, self.epoch, int(i)))
        if self.point_limit is not None:
            ref = _limit(ref, self.point_limit, rng)
            src = _limit(src, self.point_limit, rng)
        if self.augment is not None:
            ref, src, T = augment_pair(ref, src, T, self.augment, rng)
        return {"ref_points": ref.astype(np.float32), "src_points": src.astype(np.float32),
                "transform": T.astype(np.float32), "index": np.int64(i)}


def _limit(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    """Random subset of ``limit`` points (the official ``point_limit``), order kept."""
    if len(points) <= limit:
        return points
    return points[np.sort(rng.choice(len(points), limit, replace=False))]

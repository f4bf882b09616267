"""Standing-still sequences made from real scans (issue #31): a sensor that does not move, for as long as wanted.

No long real recording of a still sensor is in the shared data; what is there are real scans of still or near
scenes: 14 consecutive scans of a robot standing still outdoors (``norlab_standstill_14scans``, its ICP odometry
moves 8 mm in all) and one indoor Velodyne scan (``velodyne_indoor_pair``, median range 3.8 m; the pair's second
scan is 0.49 m away, so only the first is used). A :class:`StillSource` plays them at ``rate_hz`` for ``scans``
scans, each with fresh sensor noise, and its ground truth is the identity at every stamp:

* order: the base scans forth and back (0 1 .. 13 12 .. 1 0 1 ..), so that consecutive scans are always real
  neighbours (a plain cycle would jump from the last scan back to the first: a step the recording never made);
* range noise: Gaussian along each ray, ``range_sigma`` (1.5 cm: between the HDL-32E's <2 cm and the VLP-16's
  <3 cm datasheet accuracy, 1 sigma), so the point moves on its own beam, as a real range error does;
* dropout: each point missing with probability ``dropout`` (3 %: returns lost to dark or specular surfaces).

What it cannot model from fixed scans: the firing azimuths of a real sensor differ slightly between revolutions
(the beam hits a different spot); rotating the points would fake a rotation, so the base scans' own sampling stays.

:func:`write_still_sequence` writes a source as a KITTI folder (``velodyne/``, ``times.txt``, identity ``poses.txt``
and ``calib.txt``, ``still.yaml``) that ``rdmnet compare --sequence NAME=PATH`` runs beside KISS-ICP and GenZ-ICP
(tools/bench_still.py does both).
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from ..config_io import Range, check_ranges
from ..types import Scan
from .base import GroundTruth, ScanSource, SourceError

LOG = logging.getLogger(__name__)

# Named still sets of the shared data folder: (folder, the base scans used: None = all, else file names).
STILL_SETS: Dict[str, Tuple[str, Optional[Tuple[str, ...]]]] = {
    "norlab": ("norlab_standstill_14scans", None),  # outdoor, median range 20.6 m, real consecutive scans
    "indoor": ("velodyne_indoor_pair", ("251370668.pcd",)),  # indoor, median 3.8 m; the other scan moved 0.49 m
}


@dataclass
class StillConfig:
    """How a still sequence is played (module docstring).

    scans:       scans in the sequence (150: 15 s at 10 Hz, the issue's still recording).
    rate_hz:     scan rate; the stamps are exactly 1 / rate_hz apart.
    range_sigma: m, 1-sigma Gaussian range noise along each ray (0: none).
    dropout:     probability that a point is missing from a scan (0: none).
    seed:        of the noise; the same seed gives the same sequence.
    """

    scans: int = 150
    rate_hz: float = 10.0
    range_sigma: float = 0.015
    dropout: float = 0.03
    seed: int = 0

    RANGES: ClassVar[Dict[str, Range]] = {
        "scans": Range(ge=1),
        "rate_hz": Range(gt=0, le=100),  # no spinning LiDAR turns faster than 100 Hz
        "range_sigma": Range(ge=0, le=0.5),  # beyond 0.5 m the noise is no longer a sensor's
        "dropout": Range(ge=0, lt=1),  # 1 would leave no point at all
        "seed": Range(ge=0),
    }

    def __post_init__(self) -> None:
        check_ranges(self, "still")


def load_base_scans(folder, names: Optional[Sequence[str]] = None) -> List[np.ndarray]:
    """The real scans of ``folder`` as (N, 4) float32 x, y, z, intensity: a KITTI folder's ``velodyne/*.bin``
    or the folder's ``*.pcd`` files (binary PCD with x, y, z; intensity 0 where the file has none), sorted by
    name; ``names``: only these files, in this order. SourceError when there is none or a named one is missing."""
    from ..pointcloud2 import read_fields, read_pcd
    from .kitti import read_velodyne_bin

    root = Path(folder)
    files = sorted((root / "velodyne").glob("*.bin")) if (root / "velodyne").is_dir() else sorted(root.glob("*.pcd"))
    if names is not None:
        by_name = {f.name: f for f in files}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise SourceError(f"{root}: no scan {missing} (has {sorted(by_name)})")
        files = [by_name[n] for n in names]
    if not files:
        raise SourceError(f"{root}: no velodyne/*.bin or *.pcd scans")
    out = []
    for f in files:
        if f.suffix == ".bin":
            data = read_velodyne_bin(f)
        else:
            msg = read_pcd(f)
            have = {s.name for s in msg.fields}
            cols = read_fields(msg, ["x", "y", "z"] + (["intensity"] if "intensity" in have else []))
            inten = cols["intensity"] if "intensity" in cols else np.zeros(len(cols["x"]))
            data = np.stack([cols["x"], cols["y"], cols["z"], inten], 1).astype(np.float32)
        out.append(np.ascontiguousarray(data[np.isfinite(data).all(axis=1)], dtype=np.float32))
    return out


def forth_and_back(n: int, count: int) -> np.ndarray:
    """Indices 0 1 .. n-1 n-2 .. 1 0 1 .. (``count`` of them) into ``n`` base scans."""
    if n == 1:
        return np.zeros(count, np.int64)
    period = 2 * (n - 1)
    k = np.arange(count) % period
    return np.where(k < n, k, period - k).astype(np.int64)


def add_sensor_noise(points: np.ndarray, rng: np.random.Generator, range_sigma: float,
                     dropout: float) -> Tuple[np.ndarray, np.ndarray]:
    """(kept rows of ``points`` (N, 3+) with their x, y, z moved along the ray by N(0, range_sigma), the kept
    mask). Zero-range returns (an invalid beam's 0, 0, 0) carry no ray and are kept as they are."""
    keep = rng.random(len(points)) >= dropout if dropout > 0 else np.ones(len(points), bool)
    out = points[keep].copy()
    if range_sigma > 0:
        xyz = out[:, :3].astype(np.float64)
        r = np.linalg.norm(xyz, axis=1)
        scale = np.ones_like(r)
        valid = r > 0
        scale[valid] = 1.0 + rng.normal(0.0, range_sigma, int(valid.sum())) / r[valid]
        # a return closer than its own noise cannot turn round through the sensor: its range stays >= 0
        out[:, :3] = (xyz * np.maximum(scale, 0.0)[:, None]).astype(out.dtype)
    return out, keep


class StillSource(ScanSource):
    """A sensor standing still: the base scans (module docstring) at ``config.rate_hz``, each with fresh noise;
    ground truth the identity. ``base``: (N, 4) x, y, z, intensity arrays (:func:`load_base_scans`)."""

    def __init__(self, base: Sequence[np.ndarray], config: Optional[StillConfig] = None, name: str = "still") -> None:
        super().__init__(name)
        if not base:
            raise SourceError(f"{name}: no base scans")
        for k, b in enumerate(base):
            if np.ndim(b) != 2 or np.shape(b)[1] < 3 or len(b) == 0:
                raise SourceError(f"{name}: base scan {k} must be a non-empty (N, 3+) array, got {np.shape(b)}")
        self.base = [np.asarray(b, dtype=np.float32) for b in base]
        self.config = config or StillConfig()
        self.num_scans = self.config.scans
        self.order = forth_and_back(len(self.base), self.config.scans)
        period_ns = 1e9 / self.config.rate_hz
        self.stamps_ns = np.round(np.arange(self.config.scans) * period_ns).astype(np.int64)
        self.ground_truth = GroundTruth(self.stamps_ns.copy(), np.tile(np.eye(4), (self.config.scans, 1, 1)))

    @classmethod
    def from_shared(cls, which: str, config: Optional[StillConfig] = None,
                    shared: Optional[str] = None) -> "StillSource":
        """The named still set (:data:`STILL_SETS`: ``norlab`` or ``indoor``) of the shared data folder."""
        from ..resources import shared_data

        if which not in STILL_SETS:
            raise SourceError(f"still set {which!r} unknown; choose one of {sorted(STILL_SETS)}")
        folder, names = STILL_SETS[which]
        return cls(load_base_scans(shared_data(folder, shared), names), config, name=f"still-{which}")

    def _iter_scans(self) -> Iterator[Scan]:
        c = self.config
        rng = np.random.default_rng(c.seed)  # re-iterating gives the same scans
        for index, (stamp, k) in enumerate(zip(self.stamps_ns, self.order)):
            data, _ = add_sensor_noise(self.base[k], rng, c.range_sigma, c.dropout)
            inten = np.ascontiguousarray(data[:, 3]) if data.shape[1] > 3 else None
            # still: nothing to compensate, so no deskewing of the sweep either
            yield Scan(stamp_ns=int(stamp), points=data[:, :3], intensity=inten, frame_id="velodyne", index=index,
                       motion_compensated=True)


def write_still_sequence(source: StillSource, out_dir, overwrite: bool = False) -> Path:
    """``source`` as a KITTI folder in ``out_dir`` (module docstring); an identical one already there (same base
    scans' shapes, same config in ``still.yaml``) is kept. FileExistsError for a different one, unless
    ``overwrite``."""
    import yaml

    out = Path(out_dir)
    meta = {"name": source.name, "base_points": [int(len(b)) for b in source.base], **asdict(source.config)}
    meta_path = out / "still.yaml"
    if meta_path.is_file():
        if (yaml.safe_load(meta_path.read_text()) or {}) == meta:
            return out
        if not overwrite:
            raise FileExistsError(f"{out} holds another still sequence ({meta_path}); pass overwrite")
    velodyne = out / "velodyne"
    velodyne.mkdir(parents=True, exist_ok=True)
    for old in velodyne.glob("*.bin"):
        old.unlink()
    for scan in source:
        inten = scan.intensity if scan.intensity is not None else np.zeros(len(scan.points), np.float32)
        rows = np.concatenate([scan.points, inten[:, None].astype(np.float32)], axis=1).astype("<f4")
        rows.tofile(velodyne / f"{scan.index:06d}.bin")
    np.savetxt(out / "times.txt", source.stamps_ns * 1e-9, fmt="%.6f")
    np.savetxt(out / "poses.txt", np.tile(np.eye(4)[:3].ravel(), (len(source.stamps_ns), 1)), fmt="%.9e")
    (out / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    meta_path.write_text(yaml.safe_dump(meta, sort_keys=False))  # last: a folder without it is incomplete
    LOG.info("wrote still sequence %s: %d scans to %s", source.name, len(source.stamps_ns), out)
    return out


__all__ = ["STILL_SETS", "StillConfig", "StillSource", "load_base_scans", "forth_and_back", "add_sensor_noise",
           "write_still_sequence"]

"""sensor_msgs/PointCloud2 <-> :class:`~rdmnet_core.types.Scan`, without ROS.

The message layout (PointField datatypes, errors, :class:`PointCloud2Data`, :func:`read_fields`: duck-typed messages,
a strided structured-dtype view over the buffer, no per-point loop, no copy) lives in
:mod:`rdmnet_core.pointcloud2_layout`; the per-point time heuristic (:func:`time_offsets`: always seconds relative to
the header stamp) in :mod:`rdmnet_core.pointcloud2_time`. Every name is re-exported here.

Field names looked up (first present wins), as real drivers spell them:

- intensity: ``intensity``, ``reflectivity``, ``i``
- ring:      ``ring``, ``channel`` (Autoware nebula), ``line`` (Livox), ``laser_number`` / ``laser_id``
- time:      ``t`` (Ouster), ``time`` (Velodyne), ``timestamp`` (Hesai, Livox), ``time_stamp`` (nebula),
  ``offset_time`` (Livox), ``time_offset``
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .arrays import rows_all
from .pointcloud2_layout import (  # noqa: F401  (re-exported: the module's public names before the split)
    DATATYPE_NAMES, DATATYPE_NUMPY, FLOAT32, FLOAT64, INT8, INT16, INT32, UINT8, UINT16, UINT32, _FLOAT_TYPES,
    FieldSpec, LayoutError, MissingFieldError, PointCloud2Data, PointCloud2Error, UnsupportedDatatypeError,
    _as_bytes_array, _check_layout, _field_dtype, _Header, _Stamp, field_specs, read_fields, stamp_ns_of,
)
from .pointcloud2_time import ABS_NS_THRESHOLD, ABS_S_THRESHOLD, time_offsets  # noqa: F401  (re-exported)
from .types import Scan

LOG = logging.getLogger(__name__)

INTENSITY_FIELDS: Tuple[str, ...] = ("intensity", "reflectivity", "i")
RING_FIELDS: Tuple[str, ...] = ("ring", "channel", "line", "laser_number", "laser_id")
TIME_FIELDS: Tuple[str, ...] = ("t", "time", "timestamp", "time_stamp", "offset_time", "time_offset")


@dataclass
class DecodeStats:
    """What decoding one cloud did: raw point count, points dropped as non-finite, fields and time unit used."""

    num_raw: int
    num_nonfinite: int
    intensity_field: Optional[str] = None
    time_field: Optional[str] = None
    ring_field: Optional[str] = None
    # "relative_ns" (integer field), "relative_s", "absolute_s", "absolute_ns" or None without a time field.
    time_mode: Optional[str] = None

    @property
    def num_valid(self) -> int:
        return self.num_raw - self.num_nonfinite


# --------------------------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------------------------
def _first_present(names: Sequence[str], available: Dict[str, FieldSpec]) -> Optional[str]:
    return next((n for n in names if n in available), None)


def decode_pointcloud2_stats(msg, index: int = -1) -> Tuple[Scan, DecodeStats]:
    """Decode a PointCloud2 into a :class:`Scan` and say what was done.

    Points are flattened row-major (organized clouds included). A point is dropped when any of x, y, z (after the
    cast to float32), or its time, is non-finite; intensity / time / ring are dropped with it. An empty or all-NaN
    cloud gives a Scan with 0 points (the caller counts the skip). Integer xyz fields are read as metres.
    """
    specs = {}
    for s in field_specs(msg):
        specs.setdefault(s.name, s)
    missing = [c for c in ("x", "y", "z") if c not in specs]
    if missing:
        raise MissingFieldError(
            f"PointCloud2 lacks field(s) {missing} (frame {getattr(msg.header, 'frame_id', '')!r});"
            f" fields are {list(specs)}"
        )
    intensity_name = _first_present(INTENSITY_FIELDS, specs)
    ring_name = _first_present(RING_FIELDS, specs)
    time_name = _first_present(TIME_FIELDS, specs)
    names = ["x", "y", "z"] + [n for n in (intensity_name, time_name, ring_name) if n is not None]
    raw = read_fields(msg, names)
    stamp_ns = stamp_ns_of(msg)
    # Garbage or signalling-NaN bit patterns must not warn: they are counted as non-finite below.
    with np.errstate(invalid="ignore", over="ignore"):
        return _decode_values(msg, raw, specs, stamp_ns, intensity_name, time_name, ring_name, index)


def _decode_values(msg, raw, specs, stamp_ns, intensity_name, time_name, ring_name, index):
    """Raw field arrays -> (Scan, DecodeStats): casts, time conversion, one finite-mask for all fields."""

    def first(a: np.ndarray) -> np.ndarray:  # count > 1: the first element
        return a[:, 0] if a.ndim == 2 else a

    points = np.stack([first(raw[c]).astype(np.float32) for c in ("x", "y", "z")], axis=1)
    num_raw = points.shape[0]
    keep = rows_all(np.isfinite(points))

    intensity = first(raw[intensity_name]).astype(np.float32) if intensity_name else None
    time, time_mode = None, None
    if time_name is not None:
        time, time_mode = time_offsets(first(raw[time_name]), specs[time_name].datatype, stamp_ns)
        keep &= np.isfinite(time)
    ring = None
    if ring_name is not None:
        r = first(raw[ring_name])
        ring = r.astype(np.int32) if np.issubdtype(r.dtype, np.integer) else np.nan_to_num(r).astype(np.int32)

    all_kept = bool(keep.all())
    sel = slice(None) if all_kept else keep
    scan = Scan(
        stamp_ns=stamp_ns,
        points=points[sel],
        intensity=None if intensity is None else intensity[sel],
        time=None if time is None else time[sel],
        ring=None if ring is None else ring[sel],
        frame_id=str(getattr(msg.header, "frame_id", "")),
        index=index,
    )
    stats = DecodeStats(
        num_raw=num_raw,
        num_nonfinite=int(num_raw - int(keep.sum())),
        intensity_field=intensity_name,
        time_field=time_name,
        ring_field=ring_name,
        time_mode=time_mode,
    )
    if time is not None and len(scan) and time_mode.startswith("absolute"):
        med = float(np.median(scan.time))
        if abs(med) > 1.0:
            LOG.warning(
                "per-point %r times are %.3f s from the header stamp: sensor and header clocks disagree",
                time_name, med,
            )
    return scan, stats


def decode_pointcloud2(msg, index: int = -1) -> Scan:
    """:func:`decode_pointcloud2_stats` without the stats."""
    return decode_pointcloud2_stats(msg, index)[0]


# --------------------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------------------
def encode_pointcloud2(scan: Scan, *, with_intensity: bool = True, with_time: bool = True) -> PointCloud2Data:
    """Little-endian, packed, unorganized (height 1) cloud: x, y, z float32 [, intensity float32]
    [, time float32 seconds relative to the stamp] [, ring uint16]; is_dense since Scan points are finite.

    ``time`` follows the Velodyne driver convention (float32 seconds), which deskewing tools such as LIO-SAM expect.
    """
    n = len(scan)
    names: List[str] = ["x", "y", "z"]
    formats: List[str] = ["<f4", "<f4", "<f4"]
    columns: List[np.ndarray] = [scan.points[:, 0], scan.points[:, 1], scan.points[:, 2]]
    if with_intensity and scan.intensity is not None:
        names.append("intensity"), formats.append("<f4"), columns.append(scan.intensity)
    if with_time and scan.time is not None:
        names.append("time"), formats.append("<f4"), columns.append(scan.time)
    if scan.ring is not None:
        ring = np.asarray(scan.ring)
        if ring.size and (ring.min() < 0 or ring.max() > np.iinfo(np.uint16).max):
            raise PointCloud2Error(f"ring values {ring.min()}..{ring.max()} do not fit the uint16 ring field")
        names.append("ring"), formats.append("<u2"), columns.append(ring)
    record = np.dtype({"names": names, "formats": formats})  # packed: offsets are cumulative
    arr = np.empty(n, dtype=record)
    for name, col in zip(names, columns):
        arr[name] = col
    kinds = {"<f4": FLOAT32, "<u2": UINT16}
    fields = [FieldSpec(nm, record.fields[nm][1], kinds[fmt], 1) for nm, fmt in zip(names, formats)]
    return PointCloud2Data(
        height=1,
        width=n,
        fields=fields,
        is_bigendian=False,
        point_step=record.itemsize,
        row_step=record.itemsize * n,
        data=arr.tobytes(),
        is_dense=True,
        stamp_ns=scan.stamp_ns,
        frame_id=scan.frame_id,
    )


# --------------------------------------------------------------------------------------------------------------
# PCD files (the reference outputs of real drivers, e.g. Autoware nebula): same packed layout as PointCloud2
# --------------------------------------------------------------------------------------------------------------
_PCD_TYPES = {("I", 1): INT8, ("U", 1): UINT8, ("I", 2): INT16, ("U", 2): UINT16, ("I", 4): INT32,
              ("U", 4): UINT32, ("F", 4): FLOAT32, ("F", 8): FLOAT64}


def read_pcd(path: Union[str, Path], stamp_ns: int = 0, frame_id: str = "") -> PointCloud2Data:
    """A ``DATA binary`` PCD file (v0.7) as a :class:`PointCloud2Data` with the file's own field layout."""
    raw = Path(path).read_bytes()
    header: Dict[str, List[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise LayoutError(f"{path}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    if header["DATA"] != ["binary"]:
        raise UnsupportedDatatypeError(f"{path}: PCD DATA {' '.join(header['DATA'])} not supported (binary only)")
    names = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    types = header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
    fields, offset = [], 0
    for name, size, typ, count in zip(names, sizes, types, counts):
        datatype = _PCD_TYPES.get((typ.upper(), size))
        if datatype is None:
            raise UnsupportedDatatypeError(f"{path}: PCD field {name!r} TYPE {typ} SIZE {size} not supported")
        fields.append(FieldSpec(name, offset, datatype, count))
        offset += size * count
    width, height = int(header["WIDTH"][0]), int(header["HEIGHT"][0])
    data = raw[pos:pos + offset * width * height]
    if len(data) != offset * width * height:
        raise LayoutError(f"{path}: PCD has {len(data)} data bytes, header says {offset * width * height}")
    return PointCloud2Data(height=height, width=width, fields=fields, is_bigendian=False, point_step=offset,
                           row_step=offset * width, data=data, is_dense=False, stamp_ns=stamp_ns,
                           frame_id=frame_id)


__all__ = [
    "INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32", "FLOAT32", "FLOAT64", "DATATYPE_NUMPY",
    "PointCloud2Error", "MissingFieldError", "LayoutError", "UnsupportedDatatypeError",
    "FieldSpec", "PointCloud2Data", "DecodeStats",
    "decode_pointcloud2", "decode_pointcloud2_stats", "encode_pointcloud2", "read_fields", "field_specs",
    "stamp_ns_of", "time_offsets", "read_pcd",
]

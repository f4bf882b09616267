"""sensor_msgs/PointCloud2 <-> :class:`~rdmnet_core.types.Scan`, without ROS.

Messages are duck-typed: anything with the PointCloud2 attributes works (rclpy messages, messages deserialised by
``rosbags``, :class:`PointCloud2Data`). ``data`` may be bytes, bytearray, memoryview, ``array.array('B')`` (rclpy),
a numpy uint8 array (rosbags) or a list of ints.

Decoding views a structured numpy dtype (explicit offsets, ``itemsize = point_step``, the message's byte order) over
the buffer with strides ``(row_step, point_step)``, so any driver layout (field order, padding, organized clouds
with padded rows, big-endian) is read without a per-point loop and without copying the raw buffer.

Field names looked up (first present wins), as real drivers spell them:

- intensity: ``intensity``, ``reflectivity``, ``i``
- ring:      ``ring``, ``channel`` (Autoware nebula), ``line`` (Livox), ``laser_number`` / ``laser_id``
- time:      ``t`` (Ouster), ``time`` (Velodyne), ``timestamp`` (Hesai, Livox), ``time_stamp`` (nebula),
  ``offset_time`` (Livox), ``time_offset``

Per-point time heuristic (see :func:`time_offsets`): the result is always seconds relative to the header stamp.

- Integer fields hold relative nanoseconds (Ouster ``t``, nebula ``time_stamp``, Livox ``offset_time``): a 32-bit
  field cannot hold an absolute epoch time with sub-second resolution.
- Float fields hold seconds, relative or absolute. With ``r`` the median of the values: ``|r| >= 1e12`` means
  absolute epoch *nanoseconds* (livox_ros_driver2 writes its float64 ``timestamp`` in ns; 1e12 ns = 1000 s, far more
  than any sweep offset), ``|r| >= 1e5`` means absolute epoch seconds (Hesai; no sweep offset is a day long), and
  ``|r| > 1 s`` with ``|r - stamp| < 1 s`` means absolute seconds of a small clock (simulation time). Anything else
  is a relative offset in seconds (Velodyne ``time``). Absolute values are converted by subtracting the stamp.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from .arrays import rows_all
from .types import Scan

LOG = logging.getLogger(__name__)

# sensor_msgs/PointField datatypes.
INT8 = 1
UINT8 = 2
INT16 = 3
UINT16 = 4
INT32 = 5
UINT32 = 6
FLOAT32 = 7
FLOAT64 = 8

DATATYPE_NUMPY: Dict[int, str] = {
    INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2", INT32: "i4", UINT32: "u4", FLOAT32: "f4", FLOAT64: "f8",
}
DATATYPE_NAMES: Dict[int, str] = {
    INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16",
    INT32: "INT32", UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64",
}
_FLOAT_TYPES = (FLOAT32, FLOAT64)

INTENSITY_FIELDS: Tuple[str, ...] = ("intensity", "reflectivity", "i")
RING_FIELDS: Tuple[str, ...] = ("ring", "channel", "line", "laser_number", "laser_id")
TIME_FIELDS: Tuple[str, ...] = ("t", "time", "timestamp", "time_stamp", "offset_time", "time_offset")

# Thresholds of the time heuristic (module docstring).
ABS_NS_THRESHOLD = 1e12
ABS_S_THRESHOLD = 1e5


class PointCloud2Error(ValueError):
    """A PointCloud2 that cannot be decoded; the message names the offending values."""


class MissingFieldError(PointCloud2Error):
    """x, y or z is not among the fields."""


class LayoutError(PointCloud2Error):
    """Inconsistent width / height / point_step / row_step / data length or a field outside point_step."""


class UnsupportedDatatypeError(PointCloud2Error):
    """A field datatype outside sensor_msgs/PointField INT8..FLOAT64."""


@dataclass(frozen=True)
class FieldSpec:
    """One sensor_msgs/PointField."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class PointCloud2Data:
    """A PointCloud2 body without ROS types; ``stamp_ns`` / ``frame_id`` are the header."""

    height: int
    width: int
    fields: List[FieldSpec]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes
    is_dense: bool
    stamp_ns: int = 0
    frame_id: str = ""

    @property
    def header(self) -> "_Header":
        """Header-like view so that a PointCloud2Data decodes like a message."""
        return _Header(_Stamp(self.stamp_ns // 1_000_000_000, self.stamp_ns % 1_000_000_000), self.frame_id)


@dataclass(frozen=True)
class _Stamp:
    sec: int
    nanosec: int


@dataclass(frozen=True)
class _Header:
    stamp: _Stamp
    frame_id: str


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
# Reading the message
# --------------------------------------------------------------------------------------------------------------
def stamp_ns_of(msg) -> int:
    """Header stamp of a duck-typed message in integer nanoseconds (ROS 2 ``nanosec`` or ROS 1 ``nsec``)."""
    stamp = msg.header.stamp
    nanosec = getattr(stamp, "nanosec", None)
    if nanosec is None:
        nanosec = getattr(stamp, "nsec", 0)
    sec = getattr(stamp, "sec", None)
    if sec is None:
        sec = getattr(stamp, "secs", 0)
    return int(sec) * 1_000_000_000 + int(nanosec)


def field_specs(msg) -> List[FieldSpec]:
    """The message's fields as :class:`FieldSpec` (count 0, written by some publishers, is read as 1)."""
    return [
        FieldSpec(str(f.name), int(f.offset), int(f.datatype), max(int(f.count), 1)) for f in msg.fields
    ]


def _as_bytes_array(data) -> np.ndarray:
    """Flat uint8 view of the data buffer (no copy for buffer-protocol inputs)."""
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8:
            return data.reshape(-1)
        if data.dtype == np.int8:
            return data.reshape(-1).view(np.uint8)
        raise LayoutError(f"PointCloud2 data must be uint8, got a numpy array of dtype {data.dtype}")
    if isinstance(data, (bytes, bytearray, memoryview)) or hasattr(data, "typecode"):
        mv = memoryview(data)
        if mv.itemsize != 1:
            raise LayoutError(f"PointCloud2 data must be a byte buffer, got item size {mv.itemsize}")
        return np.frombuffer(mv.cast("B") if mv.format not in ("B", "b", "c") else mv, dtype=np.uint8)
    try:
        return np.asarray(list(data), dtype=np.uint8)
    except (OverflowError, ValueError, TypeError) as exc:
        raise LayoutError(f"PointCloud2 data is not a sequence of bytes 0..255: {exc}") from exc


def _check_layout(height: int, width: int, point_step: int, row_step: int, nbytes: int) -> None:
    for name, value in (("height", height), ("width", width), ("point_step", point_step), ("row_step", row_step)):
        if value < 0:
            raise LayoutError(f"PointCloud2 {name}={value} is negative")
    if width * height == 0:
        return
    if point_step <= 0:
        raise LayoutError(f"PointCloud2 point_step={point_step} with width={width}, height={height}")
    if row_step < width * point_step:
        raise LayoutError(
            f"PointCloud2 row_step={row_step} < width*point_step={width}*{point_step}={width * point_step}"
        )
    if nbytes != row_step * height:
        raise LayoutError(
            f"PointCloud2 data has {nbytes} bytes, expected row_step*height={row_step}*{height}={row_step * height}"
            f" (width={width}, point_step={point_step})"
        )


def _field_dtype(spec: FieldSpec, byteorder: str) -> np.dtype:
    code = DATATYPE_NUMPY.get(spec.datatype)
    if code is None:
        raise UnsupportedDatatypeError(
            f"field {spec.name!r} has datatype {spec.datatype}; supported: "
            + ", ".join(f"{v}={k}" for k, v in DATATYPE_NAMES.items())
        )
    return np.dtype(byteorder + code)


def read_fields(msg, names: Optional[Iterable[str]] = None) -> Dict[str, np.ndarray]:
    """Raw values of the named fields (all fields if None), flattened row-major over (height, width).

    Fields with count 1 come back as (height*width,) arrays, fields with count > 1 as (height*width, count), in
    the field's own dtype (native byte order). Nothing is filtered. Unknown names raise MissingFieldError.
    """
    specs = field_specs(msg)
    by_name: Dict[str, FieldSpec] = {}
    for s in specs:
        by_name.setdefault(s.name, s)  # duplicated names: the first definition wins, as in PCL
    wanted = list(by_name) if names is None else list(names)
    missing = [n for n in wanted if n not in by_name]
    if missing:
        raise MissingFieldError(f"PointCloud2 has no field(s) {missing}; fields are {[s.name for s in specs]}")

    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    buf = _as_bytes_array(msg.data)
    _check_layout(height, width, point_step, row_step, buf.size)
    byteorder = ">" if bool(msg.is_bigendian) else "<"

    formats, offsets = [], []
    for n in wanted:
        s = by_name[n]
        dt = _field_dtype(s, byteorder)
        end = s.offset + dt.itemsize * s.count
        if s.offset < 0 or (width * height > 0 and end > point_step):
            raise LayoutError(
                f"field {n!r} (offset {s.offset}, {s.count} x {DATATYPE_NAMES[s.datatype]}) ends at byte {end}"
                f" beyond point_step={point_step}"
            )
        formats.append((dt, (s.count,)) if s.count > 1 else dt)
        offsets.append(s.offset)
    n_points = width * height
    if n_points == 0 or not wanted:
        return {
            n: np.zeros((0,) if by_name[n].count == 1 else (0, by_name[n].count),
                        _field_dtype(by_name[n], "=")) for n in wanted
        }

    record = np.dtype({"names": wanted, "formats": formats, "offsets": offsets, "itemsize": point_step})
    # Strided view: rows may be padded (row_step > width*point_step); no copy of the buffer.
    view = np.ndarray(shape=(height, width), dtype=record, buffer=buf, offset=0, strides=(row_step, point_step))
    out = {}
    for n in wanted:
        values = view[n].reshape((n_points,) + view[n].shape[2:])
        out[n] = values.astype(values.dtype.newbyteorder("="), copy=True)
    return out


def _first_present(names: Sequence[str], available: Dict[str, FieldSpec]) -> Optional[str]:
    return next((n for n in names if n in available), None)


def time_offsets(values: np.ndarray, datatype: int, stamp_ns: int) -> Tuple[np.ndarray, str]:
    """Per-point times converted to float64 seconds relative to ``stamp_ns`` (heuristic in the module docstring).

    Returns (offsets, mode) with mode one of "relative_ns", "relative_s", "absolute_s", "absolute_ns".
    """
    if datatype not in _FLOAT_TYPES:
        return values.astype(np.float64) * 1e-9, "relative_ns"
    v = values.astype(np.float64)
    finite = v[np.isfinite(v)]
    if finite.size == 0:
        return v, "relative_s"
    r = float(np.median(finite))
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if abs(r) >= ABS_NS_THRESHOLD:
        # Subtract the integer seconds first: keeps the float64 rounding to that of the input (~256 ns at 2025).
        return ((v - sec * 1e9) - nsec) * 1e-9, "absolute_ns"
    stamp_s = sec + nsec * 1e-9
    if abs(r) >= ABS_S_THRESHOLD or (abs(r) > 1.0 and abs(r - stamp_s) < 1.0):
        return (v - sec) - nsec * 1e-9, "absolute_s"
    return v, "relative_s"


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

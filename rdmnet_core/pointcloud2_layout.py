"""sensor_msgs/PointCloud2 layout, without ROS: PointField datatypes, the errors, the message body and reading raw
field values (split out of :mod:`rdmnet_core.pointcloud2`, which re-exports every name).

Messages are duck-typed: anything with the PointCloud2 attributes works (rclpy messages, messages deserialised by
``rosbags``, :class:`PointCloud2Data`). ``data`` may be bytes, bytearray, memoryview, ``array.array('B')`` (rclpy),
a numpy uint8 array (rosbags) or a list of ints.

:func:`read_fields` views a structured numpy dtype (explicit offsets, ``itemsize = point_step``, the message's byte
order) over the buffer with strides ``(row_step, point_step)``, so any driver layout (field order, padding,
organized clouds with padded rows, big-endian) is read without a per-point loop and without copying the raw buffer.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional

import numpy as np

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

"""Motion compensation (deskewing) of one LiDAR sweep: every point moved to the sensor frame of one reference time.

A spinning LiDAR sweeps for ``T`` (100 ms at 10 Hz) while the vehicle moves; a driver publishes each point in the
sensor frame of the instant it was measured. With the sweep's constant body velocity ``xi = [v, w]`` (LiDAR frame,
per second, the ``se3_exp`` / ``OdometryEstimate.twist`` ordering: translation first) the sensor pose is

    T(t) = T_ref * exp(t * xi)          (t in seconds relative to the reference time)

so a point ``p`` measured at time ``t`` in the sensor frame of ``t`` is, in the frame of the reference time,

    p_ref = T_ref^-1 T(t) p = exp(t * xi) p = R(t w) p + V(t w) v t.

:func:`deskew` applies exactly that (closed-form SE(3) exponential per point, no binning, no first-order
approximation; about 2 ms for a 120k-point scan, 4 ms with azimuth-derived times: ``tools/bench_deskew.py``).

Per-point times (:func:`sweep_timing`, :func:`point_times`):

* ``field``: ``Scan.time`` (the decoder has already turned ``t`` / ``time`` / ``timestamp`` / ... in seconds or ns,
  relative or absolute, into float64 seconds relative to the header stamp, see :mod:`rdmnet_core.pointcloud2`).
  Where the header stamp sits in the sweep differs between drivers (Ouster: first column, times in [0, T];
  velodyne_driver: last packet, times in [-T, 0]; this package's simulator and KITTI: head facing forward, times in
  [-T/2, T/2)). The sweep's start and end are therefore taken from the data (the smallest and the largest time),
  never assumed from the stamp; the reference instant is then the stamp itself (``stamp``, offset 0), start,
  middle ((min + max) / 2) or end, and :attr:`SweepTiming.reference_offset_s` says where it lies relative to the
  stamp. A field spanning less than ``min_field_span`` (drivers that write zeros) or more than ``max_field_span``
  is treated as absent.

  Absolute or relative: the decoder recognises absolute times by magnitude (epoch seconds / nanoseconds, or seconds
  within 1 s of the stamp on a small clock) and subtracts the stamp; anything else is read as an offset from the
  stamp. Neither can tell an offset from a time on *another* clock (an Ouster-like float ``t`` in seconds since
  sensor boot, 3600.0-3600.1 s; epoch seconds of an unsynchronised sensor), so the result is checked here: every
  driver above puts its stamp within its own sweep, hence a field whose sweep ``[min, max]`` lies more than one
  ``sweep_period`` from the stamp (0 s) is *untrusted*: not used (``auto`` falls back to the azimuth, ``field`` to
  off; it would move the pose by the clock difference), counted (:attr:`DeskewStats.untrusted_field`, summary.json
  / diagnostics) and warned about once (per engine, until its reset).
* ``azimuth``: for spinning sensors without a time field (raw KITTI ``.bin`` scans, many logs): the angle the head
  has turned since ``start_angle_deg`` in the ``rotation`` direction, over 360 deg, times ``sweep_period``. The
  defaults are those of a Velodyne HDL-64E as KITTI records it and of this package's simulator
  (``rdmnet_core/sim/sensors.py``): the head turns clockwise seen from above (azimuth, counter-clockwise from x,
  decreases with time), the sweep starts and ends behind the vehicle (180 deg) and the scan stamp is the instant the
  head faces forward (``stamp_angle_deg`` 0; KITTI triggers its cameras then), i.e. mid-sweep. KISS-ICP and CT-ICP
  derive KITTI times the same way (``t = 0.5 * (1 - atan2(y, x) / pi)``). Ouster sensors also turn clockwise
  (their ``t`` field is preferred anyway); a sensor mounted upside down turns the other way (``rotation: ccw``).
* ``off``: no time source (or ``time_source: off``): the scan is used as it is.

Reference time default ``stamp``: the deskewed scan is the sensor's view at the message stamp, so the published pose
(and TF, path, keyframes) carries the input stamp exactly and consumers matching odometry to clouds by stamp
(message_filters exact sync, TF lookups at the cloud's stamp) find it, whichever driver convention the time field
follows. In the simulator and in KITTI the stamp *is* mid-sweep (head forward), so there ``stamp`` gives the times
and poses of ``middle`` (which halves the largest ``|t|``, so an error in the velocity moves points half as far);
for an Ouster (stamp at the sweep start) the largest ``|t|`` is the whole period instead. ``start`` / ``middle`` /
``end`` move the published stamp to that instant of the sweep (``reference_offset_s``), e.g. for tools that want
mid-sweep poses.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import ClassVar, Dict, Optional, Tuple

import numpy as np

from .config_io import Range, check_ranges
from .types import Scan

LOG = logging.getLogger(__name__)

TIME_SOURCES = ("auto", "field", "azimuth", "off")
REFERENCES = ("stamp", "start", "middle", "end")
ROTATIONS = ("cw", "ccw")
ROTATION_RATES = ("auto", "last_step", "smoothed")
SOURCE_FIELD, SOURCE_AZIMUTH, SOURCE_OFF = "field", "azimuth", "off"
TWO_PI = 2.0 * np.pi


@dataclass
class DeskewConfig:
    """Deskewing options (engine config section ``deskew``; module docstring for the conventions).

    enabled:          False (``deskew: false``) switches deskewing off whatever the source offers.
    time_source:      auto (the message's time field, else azimuth) | field (only a time field) | azimuth (always
                      from the azimuth, ignoring a time field) | off.
    reference:        instant the deskewed scan (and the published pose) refers to: stamp (the message stamp, which
                      the output then keeps) | start | middle | end of the sweep (the output stamp moves there).
    sweep_period:     rotation period [s] for azimuth-derived times (0.1 at 10 Hz); also the trust bound of a time
                      field: its sweep must lie within one period of the stamp (module docstring).
    rotation:         direction the head turns seen from above (z up, REP-103): cw (Velodyne, Ouster) | ccw.
    start_angle_deg:  azimuth (deg, counter-clockwise from x forward) where the sweep begins and ends.
    stamp_angle_deg:  azimuth the head faces at the scan stamp (azimuth-derived times only): 0 = KITTI, simulator.
    min_field_span / max_field_span: a time field whose max - min lies outside [min, max] seconds is not used.
    refine:           after tracking, deskew the sweep again with its own tracked motion and track it once more
                      (one more GICP per scan; the engine's tracking path only).
    rotation_rate:    angular velocity of the constant-velocity deskewing (before the sweep is tracked): last_step
                      (the last tracked step's) | smoothed (the engine's prior velocity, which lags a turn by about
                      one step) | auto (last_step while scans come at most ``last_step_max_interval`` seconds
                      apart, smoothed beyond). The translation is the smoothed prior's either way. Measured (README
                      "Motion compensation", hard suite): the last step's is better at 10 Hz, the smoothed one at
                      1-1.25 Hz through corners, where one step spans a whole bend and says little of the turn rate
                      during the next 0.1 s sweep.
    last_step_max_interval: seconds, the ``auto`` switch (0.2 s: 5 Hz and faster use the last step's rate).
    """

    enabled: bool = True
    time_source: str = "auto"
    reference: str = "stamp"
    sweep_period: float = 0.1
    rotation: str = "cw"
    start_angle_deg: float = 180.0
    stamp_angle_deg: float = 0.0
    min_field_span: float = 1e-4
    max_field_span: float = 1.0
    refine: bool = True
    rotation_rate: str = "auto"
    last_step_max_interval: float = 0.2

    # Allowed values (rdmnet_core.config_io; every one also finite). Angles wrap, but one beyond a full turn is a
    # mistake (a unit, a sign), not a setting.
    RANGES: ClassVar[Dict[str, Range]] = {
        "sweep_period": Range(gt=0, le=1),  # no spinning LiDAR turns slower than 1 Hz
        "start_angle_deg": Range(ge=-360, le=360),
        "stamp_angle_deg": Range(ge=-360, le=360),
        "min_field_span": Range(ge=0),  # 0: any non-constant field
        "max_field_span": Range(gt=0),
        "last_step_max_interval": Range(gt=0),  # "never the last step" is rotation_rate: smoothed
    }

    def __post_init__(self) -> None:
        check_ranges(self, "deskew")
        if self.time_source not in TIME_SOURCES:
            raise ValueError(f"deskew.time_source must be one of {TIME_SOURCES}, got {self.time_source!r}")
        if self.reference not in REFERENCES:
            raise ValueError(f"deskew.reference must be one of {REFERENCES}, got {self.reference!r}")
        if self.rotation_rate not in ROTATION_RATES:
            raise ValueError(f"deskew.rotation_rate must be one of {ROTATION_RATES}, got {self.rotation_rate!r}")
        if self.rotation not in ROTATIONS:
            raise ValueError(f"deskew.rotation must be one of {ROTATIONS}, got {self.rotation!r}")
        if not float(self.min_field_span) < float(self.max_field_span):
            raise ValueError("deskew: need 0 <= min_field_span < max_field_span")
        self.enabled = bool(self.enabled)
        self.refine = bool(self.refine)

    @property
    def active(self) -> bool:
        return self.enabled and self.time_source != "off"


@dataclass
class SweepTiming:
    """Per-point times of one scan and where its reference instant lies.

    times:              (N,) float64 seconds relative to the reference instant; None when ``source`` is off.
    source:             field | azimuth | off.
    reference_offset_s: reference instant minus the scan stamp [s]; the deskewed scan and the pose estimated from
                        it belong to ``stamp_ns + reference_offset_ns``. 0 when off.
    detail:             why this source (for logs), e.g. why a present time field was not used.
    untrusted_field:    a time field was present but its sweep lies more than a sweep period from the stamp (another
                        clock), so it was not used (counted by :class:`DeskewStats`).
    """

    times: Optional[np.ndarray]
    source: str
    reference_offset_s: float = 0.0
    detail: str = ""
    untrusted_field: bool = False

    @property
    def reference_offset_ns(self) -> int:
        return int(round(self.reference_offset_s * 1e9))


def _field_usable(scan: Scan, config: DeskewConfig) -> Tuple[bool, str]:
    if scan.time is None:
        return False, "no per-point time field"
    if len(scan) == 0:
        return False, "empty scan"
    t = np.asarray(scan.time)
    if not np.isfinite(t).all():
        return False, "non-finite per-point times"
    span = float(t.max() - t.min())
    if span < config.min_field_span:
        return False, f"time field spans {span * 1e3:.3f} ms (< {config.min_field_span * 1e3:g} ms): constant field"
    if span > config.max_field_span:
        return False, f"time field spans {span:.3f} s (> {config.max_field_span:g} s)"
    return True, ""


def _field_trusted(scan: Scan, config: DeskewConfig) -> Tuple[bool, str]:
    """Whether the (usable) field's sweep ``[min, max]`` lies within one ``sweep_period`` of the stamp: every driver
    stamps a cloud at an instant of its own sweep, so a sweep further away is on another clock (module docstring)."""
    t = np.asarray(scan.time)
    lo, hi = float(t.min()), float(t.max())
    gap = max(lo, -hi, 0.0)  # seconds from the stamp (0) to the nearest end of the sweep; 0 when it contains it
    if gap > float(config.sweep_period):
        return False, (f"time field sweep [{lo:.3f}, {hi:.3f}] s lies {gap:.3f} s from the stamp (> sweep_period "
                       f"{config.sweep_period:g} s): another clock, not trusted")
    return True, ""


def _field_timing(scan: Scan, config: DeskewConfig) -> SweepTiming:
    t = np.asarray(scan.time, dtype=np.float64)
    lo, hi = float(t.min()), float(t.max())
    ref = {"stamp": 0.0, "start": lo, "middle": 0.5 * (lo + hi), "end": hi}[config.reference]
    return SweepTiming(t - ref, SOURCE_FIELD, ref, f"time field, {hi - lo:.4f} s span")


def _wrap(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + np.pi) % TWO_PI - np.pi


def _turned_scalar(az_deg: float, config: DeskewConfig) -> float:
    """Angle [rad, in [0, 2 pi)] the head turns from the start angle to azimuth ``az_deg``."""
    d = np.radians(config.start_angle_deg - az_deg)
    return float((d if config.rotation == "cw" else -d) % TWO_PI)


def _azimuth_timing(scan: Scan, config: DeskewConfig) -> SweepTiming:
    T = float(config.sweep_period)
    pts = scan.points
    az = np.arctan2(pts[:, 1], pts[:, 0])  # float32, [-pi, pi]
    start = np.float32(_wrap(np.radians(config.start_angle_deg)))
    if config.rotation == "cw":
        d = np.subtract(start, az, out=az)  # (-2 pi, 2 pi)
    else:
        d = np.subtract(az, start, out=az)
    d += np.float32(TWO_PI) * (d < 0)  # [0, 2 pi]: the angle turned since the start
    stamp = _turned_scalar(config.stamp_angle_deg, config) * T / TWO_PI  # seconds from the sweep start
    ref = {"stamp": stamp, "start": 0.0, "middle": 0.5 * T, "end": T}[config.reference]
    d *= np.float32(T / TWO_PI)
    d -= np.float32(ref)
    return SweepTiming(d.astype(np.float64), SOURCE_AZIMUTH, ref - stamp, "from azimuth")


def sweep_timing(scan: Scan, config: DeskewConfig) -> SweepTiming:
    """Per-point times of ``scan`` relative to the configured reference instant, and the source used."""
    if not config.active:
        return SweepTiming(None, SOURCE_OFF, 0.0, "deskewing disabled" if not config.enabled else "time_source off")
    if len(scan) == 0:
        return SweepTiming(None, SOURCE_OFF, 0.0, "empty scan")
    mode = config.time_source
    why = ""
    untrusted = False
    if mode in ("auto", "field"):
        ok, why = _field_usable(scan, config)
        if ok:
            ok, why = _field_trusted(scan, config)
            untrusted = not ok
        if ok:
            return _field_timing(scan, config)
        if mode == "field":
            return SweepTiming(None, SOURCE_OFF, 0.0, why, untrusted)
    if mode == "auto" and getattr(scan, "motion_compensated", False):
        return SweepTiming(None, SOURCE_OFF, 0.0, "source scans are motion-compensated", untrusted)
    timing = _azimuth_timing(scan, config)
    timing.untrusted_field = untrusted
    if why:
        timing.detail = f"{timing.detail} ({why})"
    return timing


def point_times(scan: Scan, config: DeskewConfig) -> Tuple[Optional[np.ndarray], str]:
    """(times (N,) float64 s relative to the reference instant, or None; source name field|azimuth|off)."""
    timing = sweep_timing(scan, config)
    return timing.times, timing.source


_WORKSPACE = threading.local()


def _workspace(n: int) -> np.ndarray:
    """(13, n) float32 scratch rows, kept per thread: fresh 0.5 MB temporaries per operation (page faults, cache
    misses) cost several times the arithmetic."""
    ws = getattr(_WORKSPACE, "buf", None)
    if ws is None or ws.shape[1] < n:
        ws = _WORKSPACE.buf = np.empty((13, max(n, 1)), np.float32)
    return ws[:, :n]


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def deskew(points: np.ndarray, times: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Each point moved into the sensor frame of the reference time: ``p' = exp(t_i * twist) p_i``.

    points (N, 3) float32 in the sensor frame of their own time; times (N,) seconds relative to the reference;
    twist (6,) constant body velocity [vx, vy, vz, wx, wy, wz] over the sweep (LiDAR frame, per second).
    Exact SE(3) exponential per point in closed form: with w = |w| u, K = [u]x, phi_i = |w| t_i,
    s = sin(phi_i), (1 - c) = 1 - cos(phi_i):

        exp(t_i xi) p = p + s K p + (1 - c) (K^2 p + K v / |w|) + t_i v + (phi_i - s) K^2 v / |w|

    evaluated as one (3 x 12) matrix times 12 per-point feature rows [p, s p, (1-c) p, 1-c, t, phi-s] (float32;
    about 2e-5 m from the float64 4x4 exponential at 80 m range). Returns a new (N, 3) float32 array.
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"deskew: points must be (N, 3), got {pts.shape}")
    t = np.asarray(times)
    if t.shape != (len(pts),):
        raise ValueError(f"deskew: times must be ({len(pts)},), got {t.shape}")
    xi = np.asarray(twist, dtype=np.float64).reshape(6)
    if not np.isfinite(xi).all():
        raise ValueError("deskew: twist must be finite")
    v, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    if len(pts) == 0:
        return pts.copy()
    if theta < 1e-9:  # pure translation: exp(t xi) p = p + t v
        return pts + t.astype(np.float32)[:, None] * v.astype(np.float32)[None, :]
    K = _skew(w / theta)
    K2 = K @ K
    C = np.zeros((3, 12))
    C[:, 0:3] = np.eye(3)
    C[:, 3:6] = K
    C[:, 6:9] = K2
    C[:, 9] = K @ v / theta
    C[:, 10] = v
    C[:, 11] = K2 @ v / theta
    F = _workspace(len(pts))
    F[0:3] = pts.T
    F[10] = t  # t
    phi = F[11]
    np.multiply(F[10], np.float32(theta), out=phi)
    s = F[12]
    np.sin(phi, out=s)
    omc = F[9]
    np.multiply(phi, np.float32(0.5), out=omc)
    np.sin(omc, out=omc)
    np.multiply(omc, omc, out=omc)
    omc *= np.float32(2.0)  # 1 - cos(phi) = 2 sin^2(phi / 2), without cancellation
    phi -= s  # phi - sin(phi)
    np.multiply(F[0:3], s, out=F[3:6])
    np.multiply(F[0:3], omc, out=F[6:9])
    return F[:12].T @ C.T.astype(np.float32)


def deskew_scan(scan: Scan, twist: np.ndarray, config: DeskewConfig, timing: Optional[SweepTiming] = None,
                shift_stamp: bool = True) -> Tuple[Scan, SweepTiming]:
    """``scan`` deskewed to its reference instant with the LiDAR-frame body ``twist``: (new scan, timing).

    The returned scan's points are in the sensor frame of the reference instant, its ``time`` is None (every point
    now belongs to one instant) and, with ``shift_stamp``, its stamp is that instant (``stamp_ns +
    reference_offset_ns``). With source off the scan comes back unchanged.
    """
    timing = timing if timing is not None else sweep_timing(scan, config)
    if timing.times is None:
        return scan, timing
    pts = deskew(scan.points, timing.times, twist)
    stamp = scan.stamp_ns + (timing.reference_offset_ns if shift_stamp else 0)
    return Scan(stamp_ns=stamp, points=pts, intensity=scan.intensity, time=None, ring=scan.ring,
                frame_id=scan.frame_id, index=scan.index), timing


@dataclass
class DeskewStats:
    """Counts of scans by time source, for summary.json and /diagnostics."""

    config: DeskewConfig = field(default_factory=DeskewConfig)
    counts: Dict[str, int] = field(default_factory=lambda: {SOURCE_FIELD: 0, SOURCE_AZIMUTH: 0, SOURCE_OFF: 0})
    last_source: str = ""
    last_detail: str = ""
    last_reference_offset_s: float = 0.0
    total_ms: float = 0.0
    refined: int = 0  # scans deskewed a second time with their own tracked motion (``refine``)
    # Scans whose time field was on another clock (SweepTiming.untrusted_field), deskewed from the azimuth or not at
    # all; the first is logged as a warning, the rest only counted (one per scan would flood a 10 Hz log).
    untrusted_field: int = 0
    _warned_untrusted: bool = field(default=False, repr=False)

    def update(self, timing: SweepTiming, elapsed_s: float = 0.0) -> None:
        self.counts[timing.source] = self.counts.get(timing.source, 0) + 1
        self.last_source, self.last_detail = timing.source, timing.detail
        self.last_reference_offset_s = timing.reference_offset_s
        self.total_ms += 1e3 * float(elapsed_s)
        if timing.untrusted_field:
            self.untrusted_field += 1
            if not self._warned_untrusted:
                self._warned_untrusted = True
                LOG.warning("deskew: per-point time field ignored, deskewing %s instead (%s); further such scans are "
                            "only counted (untrusted_time_field)", timing.source, timing.detail)

    def reset(self) -> None:
        self.counts = {k: 0 for k in self.counts}
        self.last_source, self.last_detail, self.last_reference_offset_s, self.total_ms = "", "", 0.0, 0.0
        self.refined = 0
        self.untrusted_field = 0

    def as_dict(self) -> Dict[str, object]:
        """summary.json ``deskew`` section."""
        c = self.config
        n = sum(self.counts.values())
        return {"enabled": c.enabled, "time_source": c.time_source, "reference": c.reference,
                "sweep_period_s": c.sweep_period, "rotation": c.rotation, "start_angle_deg": c.start_angle_deg,
                "stamp_angle_deg": c.stamp_angle_deg, "scans_by_source": dict(self.counts),
                "last_source": self.last_source, "last_detail": self.last_detail,
                "reference_offset_s": self.last_reference_offset_s, "refine": c.refine, "refined": self.refined,
                "rotation_rate": c.rotation_rate, "untrusted_time_field": self.untrusted_field,
                "mean_ms": self.total_ms / n if n else 0.0}

    def diagnostic_values(self) -> Dict[str, str]:
        """Key/value strings for a diagnostic_msgs/DiagnosticStatus."""
        d = {"deskew": "on" if self.config.active else "off", "deskew source": self.last_source or "none yet",
             "deskew reference": self.config.reference,
             "deskew reference offset [ms]": f"{1e3 * self.last_reference_offset_s:.1f}",
             "deskew refine": "on" if self.config.refine else "off", "deskew scans refined": str(self.refined),
             "deskew scans with untrusted time field": str(self.untrusted_field)}
        for k, v in self.counts.items():
            d[f"deskew scans ({k})"] = str(v)
        return d


__all__ = ["DeskewConfig", "DeskewStats", "SweepTiming", "deskew", "deskew_scan", "point_times", "sweep_timing",
           "TIME_SOURCES", "REFERENCES", "ROTATIONS"]

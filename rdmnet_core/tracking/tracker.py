"""Scan-to-local-map tracking, scale-adaptive, still when the sensor is still (issue #31; a standalone prototype
that the engine will call instead of tracking against one keyframe).

``LocalMapTracker(config).register(points, initial_guess)`` aligns a scan (sensor frame) to the local map of recent
scans (map/odom frame) by small_gicp's voxelized GICP and returns a :class:`TrackResult`; ``update(points, pose)``
adds the scan to the map; ``reset()`` forgets map, scale and history.

Scale: with no explicit sizes the map voxel, the source resolution and the still bound come from the median range of
the first scan after a reset (rdmnet_core.tracking.scale), so a 5 m room and a 60 m street need no configuration.
The maximum correspondence distance follows the recent model deviations (rdmnet_core.tracking.adaptive_threshold)
between ``voxel_size`` (VGICP pairs a point with the Gaussian of its voxel, so less than a voxel loses true pairs:
measured 0.85 % vs 0.83 % drift on KITTI at half a voxel) and ``max_correspondence_voxels`` voxels.

Still: :class:`~rdmnet_core.tracking.still.StillDetector` over the tracked poses; while still, ``update`` does not
insert (``update_map_while_still``), so the map stays what it was when the sensor stopped and each still scan is an
independent registration to the same map: its errors do not add up.

Refinement: the coarse voxels that give a moving car its basin bias the pose by centimetres (their Gaussians mix
several surfaces), so every coarse result is refined on a finer map of the same scans (``refine_voxel_ratio``),
within one fine voxel of correspondence distance. ``refine_always`` false refines only while the coarse step is
under one fine voxel (standing, creeping); the fine map is then dropped at the first faster step.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import ClassVar, Dict, Optional

import numpy as np

from ..config_io import Range, check_ranges
from .adaptive_threshold import AdaptiveThreshold, model_deviation
from .local_map import LocalMap
from .scale import DerivedSizes, ScanScale, derive_sizes
from .still import StillDetector

LOG = logging.getLogger(__name__)


@dataclass
class LocalMapTrackerConfig:
    """Options of :class:`LocalMapTracker` (0 for a size: derived from the scan's scale, module docstring; 0 and
    not None, so that every one is a ROS parameter too). The engine's ``odometry.local_map`` group.

    voxel_size:          m, map voxels; 0 = voxel_range_ratio x median range, clamped to [min_voxel_size,
                         max_voxel_size]. Measured on 100 real KITTI seq 00 scans 1.8 m apart (median range 9.7 m):
                         1.5 m voxels lose the first turn (4.9 % drift), 2.5-3 m track it (0.76-0.90 %).
    voxel_range_ratio:   0.32: 3.1 m on KITTI, 1.2 m in the 3.8 m-median indoor pair (KITTI drift: 2.9 m 0.91 %,
                         3.0 m 0.76 %, 3.1 m 0.79 %, 3.5 m 0.86 %: sensitive on this short stretch).
    source_resolution:   m, voxel grid of the registered scan; 0 = voxel_size x source_voxel_ratio (0.1: 0.31 m
                         on KITTI, at least the refinement's resolution, so one cloud per scan serves both steps; 1/6,
                         0.5 m, and a separate fine cloud: the same drift on the simulated KITTI 06 and garage
                         drives at 51 against 41 ms a real KITTI scan on one thread).
    num_neighbors:       points per covariance of the source (20: 0.76 % vs 0.83 % drift with 10 on KITTI).
    max_source_points:   a derived source resolution is raised (once, on the first scan) until that scan keeps at
                         most this many points (0: no bound): the covariances, alignments and insertions cost per
                         point, and a dense 64-beam street scan at 0.3 m keeps 15-22k; a sparse one is not touched.
    min_range/max_range: m, points kept (max_range 0: no limit); drops the zero returns of invalid beams and, set by
                         the caller, a robot's own body.
    max_correspondence_distance: m; 0 = adaptive (module docstring).
    adaptive_window / adaptive_multiplier: model deviations kept, and the sigma multiple of the distance.
    max_correspondence_voxels: ceiling of the adaptive distance in voxels.
    map_horizon:         insertions after which an unobserved voxel is dropped (50 scans; 20 measured the same).
    map_clear_cycle:     insertions between two passes that drop those voxels (each pass walks the whole map):
                         10 keeps a voxel 50-59 insertions; 1 (exact) cost 13 against 3.7 ms per insertion on the
                         simulated highway drive (mean; two maps, so ~19 ms a scan), same drift (0.285 / 0.286 %).
    still_window:        scans of the still detector (5: half a second at 10 Hz).
    still_translation:   m; 0 = still_range_ratio x median range, clamped to [0.01, 0.05].
    still_rotation_deg:  deg over the window.
    update_map_while_still: insert still scans anyway (off: they add nothing and would only fuse noise).
    min_points:          valid points below which a scan is skipped (counted, logged), not registered.
    min_range_ratio:     points nearer than this x the first scan's median range are dropped too (0.1: 2.1 m on
                         the norlab robot, whose body reaches ~2 m; 1 m on KITTI, 0.4 m in a 4 m room).
    refine_voxel_ratio:  fine map voxel / voxel_size (0: off; module docstring): the coarse 4 m voxels' Gaussians
                         hold the still norlab robot 2.6-3.6 cm off; refined with 0.2 (0.8 m) 1.4 cm, 0.25 1.7 cm,
                         0.15 1.6 cm. 0.15 (0.2 before b0a843c): 10 m RPE of the simulated indoor scenes 0.03-0.17 %
                         against 0.03-0.35 % with 0.2 (garage HDL-64E 0.062 against 0.076, corridor VLP-16 0.167
                         against 0.345), real KITTI 09 five frames 3.6 against 4.2 cm end error, streets the same
                         within noise, at 10-19 % more CPU a dense 64-beam scan (a map of ~1.6x the voxels); 0.12
                         worse on the VLP-16 scenes (docs/engine.md, "Which tracker").
    refine_source_ratio: fine source resolution / fine voxel (0.5; 1.0 halves the refinement's cost but raises the
                         simulated VLP-16 garage's 10 m RPE from 0.20 to 0.56 %).
    refine_always:       refine every scan (true), or only while the coarse step is under one fine voxel. Measured
                         in the engine (issue #31, KITTI drift %): simulated HDL-64E KITTI 06 at 10 Hz 0.052 against
                         0.12 slow-only, at 1.25 Hz 0.043 against 0.099, VLP-16 at 10 Hz 0.19 against 0.25; the real
                         seq 00 scans 1.28 against 1.26 (their recorded poses are 0.1-0.4 deg off per 10 m edge).
    """

    voxel_size: float = 0.0  # m, map voxels; 0 = voxel_range_ratio x the first scan's median range
    voxel_range_ratio: float = 0.32  # 3.1 m on KITTI streets, 1.2 m in the 3.8 m-median indoor pair
    min_voxel_size: float = 0.05  # m, clamp of the derived voxel
    max_voxel_size: float = 4.0  # m
    source_resolution: float = 0.0  # m, voxel grid of each registered scan; 0 = voxel x source_voxel_ratio
    source_voxel_ratio: float = 0.1  # >= the refinement's resolution (0.15 x 0.5): one cloud for both steps
    num_neighbors: int = 20  # points per covariance
    max_source_points: int = 12000  # the derived source resolution grows until the first scan keeps this many
    min_range: float = 0.3  # m, nearer points dropped (and min_range_ratio x median range)
    max_range: float = 0.0  # m, farther points dropped; 0 = no limit
    max_correspondence_distance: float = 0.0  # m; 0 = adaptive, from the recent corrections
    adaptive_window: int = 20  # corrections kept for the adaptive distance
    adaptive_multiplier: float = 3.0  # sigmas of the adaptive distance
    max_correspondence_voxels: float = 2.0  # ceiling of the adaptive distance, in voxels
    max_iterations: int = 30
    num_threads: int = 1  # one: deterministic reductions, and the 2-core target machine is shared
    map_horizon: int = 50  # insertions after which an unobserved voxel is dropped
    map_clear_cycle: int = 10  # insertions between two passes dropping such voxels (1: exact, ~4x the cost)
    still_window: int = 5  # scans of the still detector (0.5 s at 10 Hz)
    still_translation: float = 0.0  # m over the window; 0 = still_range_ratio x median range, clamped to [1, 5] cm
    still_range_ratio: float = 0.005
    still_rotation_deg: float = 0.2  # deg over the window
    update_map_while_still: bool = False  # insert still scans anyway
    min_points: int = 100  # valid points below which a scan is skipped (counted, logged)
    min_range_ratio: float = 0.1  # x median range: a robot's own body within ~2 m
    refine_voxel_ratio: float = 0.15  # fine map voxel / voxel; 0 = no refinement
    refine_source_ratio: float = 0.5  # fine source resolution / fine voxel
    refine_always: bool = True  # refine every scan (false: only while the sensor is slow)

    # Allowed values (rdmnet_core.config_io; every one also finite; 0 for a size: "derive it").
    RANGES: ClassVar[Dict[str, Range]] = {
        "voxel_size": Range(ge=0, le=20),  # beyond 20 m a voxel holds a whole street: no geometry left
        "voxel_range_ratio": Range(gt=0, le=2),
        "min_voxel_size": Range(gt=0),
        "max_voxel_size": Range(gt=0),
        "source_resolution": Range(ge=0),
        "source_voxel_ratio": Range(gt=0, le=1),  # a source coarser than the map has too few points to pair
        "num_neighbors": Range(ge=3),  # a covariance (a plane) needs 3 points
        "max_source_points": Range(ge=0),
        "min_range": Range(ge=0),
        "max_range": Range(ge=0),  # 0: no limit
        "max_correspondence_distance": Range(ge=0),
        "adaptive_window": Range(ge=1),
        "adaptive_multiplier": Range(gt=0),
        "max_correspondence_voxels": Range(ge=1),  # below one voxel: module docstring
        "max_iterations": Range(ge=1),
        "num_threads": Range(ge=1),
        "map_horizon": Range(ge=1),
        "map_clear_cycle": Range(ge=1),
        "still_window": Range(ge=2),  # one step says nothing of still vs slow
        "still_translation": Range(ge=0),
        "still_range_ratio": Range(gt=0, le=0.1),
        "still_rotation_deg": Range(gt=0, le=10),
        "min_points": Range(ge=3),
        "min_range_ratio": Range(ge=0, le=0.5),  # over half the median range drops the scene itself
        "refine_voxel_ratio": Range(ge=0, le=1),  # a fine map coarser than the map refines nothing
        "refine_source_ratio": Range(gt=0, le=1),
    }

    def __post_init__(self) -> None:
        check_ranges(self, "local_map")
        if not self.min_voxel_size <= self.max_voxel_size:
            raise ValueError("local_map: need min_voxel_size <= max_voxel_size")
        if self.max_range and not self.max_range > self.min_range:
            raise ValueError("local_map: need max_range 0 (no limit) or > min_range")


@dataclass
class TrackResult:
    """One registration. ``pose``: map <- sensor (4x4); the initial guess when not ``converged``.

    fit_error: small_gicp's final GICP cost; inliers / inlier_ratio: source points paired within the distance;
    still: the detector's state after this scan; reason: why not converged, or what happened (first scan)."""

    pose: np.ndarray
    converged: bool
    inliers: int = 0
    source_points: int = 0
    fit_error: float = float("nan")
    iterations: int = 0
    max_correspondence_distance: float = float("nan")
    still: bool = False
    refined: bool = False  # the fine map refined the pose
    reason: str = ""

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.source_points if self.source_points else 0.0


@dataclass
class TrackerStats:
    registered: int = 0
    skipped_scans: int = 0  # bad input: too few valid points (logged)
    dropped_points: int = 0  # non-finite or outside [min_range, max_range]
    inserted: int = 0
    still_updates_skipped: int = 0
    refined: int = 0  # registrations refined on the fine map
    last_reason: str = ""


class LocalMapTracker:
    """Scan-to-local-map tracker (module docstring)."""

    def __init__(self, config: Optional[LocalMapTrackerConfig] = None) -> None:
        import small_gicp  # noqa: F401 - fail early with a clear ImportError

        self.config = config or LocalMapTrackerConfig()
        self.stats = TrackerStats()
        self.reset()

    def reset(self) -> None:
        """Forget the map, the derived scale, the threshold history and the still state."""
        self.scale: Optional[ScanScale] = None
        self.sizes: Optional[DerivedSizes] = None
        self.map: Optional[LocalMap] = None
        self.threshold: Optional[AdaptiveThreshold] = None
        self.still_detector: Optional[StillDetector] = None
        self._poses: list = []  # the last two tracked poses (constant-velocity guess)
        self._cached = None  # [points array, preprocessed cloud, valid points, fine cloud or None] of the last scan
        self.fine_map: Optional[LocalMap] = None  # the fine map (refine_voxel_ratio; refine_always false: while slow)
        self._refining = False  # the last registered scan is refined (and inserted into the fine map)
        # The last scan moved less than the still bound. Not the first scan: it seeds the maps as a moving one does
        # (the still norlab robot: 1.45 cm worst that way, 1.59 cm with a seed at the fine resolution).
        self._slow = False

    # -- helpers -----------------------------------------------------------------------------------------------
    def _valid(self, points) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"LocalMapTracker: points must be (N, 3), got shape {pts.shape}")
        r = np.linalg.norm(pts, axis=1)
        near = self.sizes.min_range if self.sizes is not None else self.config.min_range
        keep = np.isfinite(r) & (r >= near)  # NaN ranges compare false: dropped
        if self.config.max_range:
            keep &= r <= self.config.max_range
        self.stats.dropped_points += int(len(pts) - keep.sum())
        return pts[keep]

    def _ensure_scale(self, pts: np.ndarray) -> None:
        if self.sizes is not None:
            return
        c = self.config
        self.scale = ScanScale.of(np.linalg.norm(pts, axis=1))
        self.sizes = derive_sizes(self.scale, voxel_size=c.voxel_size or None, voxel_range_ratio=c.voxel_range_ratio,
                                  min_voxel_size=c.min_voxel_size, max_voxel_size=c.max_voxel_size,
                                  source_resolution=c.source_resolution or None,
                                  source_voxel_ratio=c.source_voxel_ratio,
                                  still_translation=c.still_translation or None, still_range_ratio=c.still_range_ratio,
                                  min_range=c.min_range, min_range_ratio=c.min_range_ratio,
                                  refine_voxel_ratio=c.refine_voxel_ratio)
        if c.max_source_points and not c.source_resolution:
            self.sizes = replace(self.sizes, source_resolution=self._budgeted(pts))
        v = self.sizes.voxel_size
        self.map = LocalMap(v, c.map_horizon, c.map_clear_cycle)
        self.threshold = AdaptiveThreshold(c.adaptive_window, c.adaptive_multiplier, v, v * c.max_correspondence_voxels)
        self.still_detector = StillDetector(c.still_window, self.sizes.still_translation, c.still_rotation_deg)
        LOG.info("tracking scale: median range %.2f m -> voxel %.3f m, source %.3f m, still %.3f m, min range "
                 "%.2f m, fine voxel %.3f m", self.scale.median_range, v, self.sizes.source_resolution,
                 self.sizes.still_translation, self.sizes.min_range, self.sizes.refine_voxel_size)

    def _budgeted(self, pts: np.ndarray) -> float:
        """The derived source resolution, raised until the voxel grid of ``pts`` has at most max_source_points
        points (a surface's count falls with the square of the resolution; a few grids of the first scan)."""
        import small_gicp

        resolution, budget = self.sizes.source_resolution, self.config.max_source_points
        for _ in range(8):
            n = small_gicp.voxelgrid_sampling(pts, resolution).size()
            if n <= budget:
                break
            resolution *= 1.02 * float(np.sqrt(n / budget))
        return float(resolution)

    def derive_scale(self, points) -> bool:
        """Derive the sizes from ``points`` (N, 3, sensor frame) now, unless already derived since the last reset;
        returns whether they are derived. For a caller that registers downsampled clouds: a 0.3 m voxel filter
        doubles the median range (real KITTI seq 00: 9.7 -> 19.5 m; norlab 20.6 -> 42 m), which would coarsen the
        voxels and push the body crop out to 4 m, so the scale comes from the raw scan instead."""
        if self.sizes is not None:
            return True
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"LocalMapTracker.derive_scale: points must be (N, 3), got shape {pts.shape}")
        r = np.linalg.norm(pts[:, :3], axis=1)
        keep = np.isfinite(r) & (r >= self.config.min_range)  # not counted: these points are not registered
        if self.config.max_range:
            keep &= r <= self.config.max_range
        if keep.sum() < self.config.min_points:
            return False  # the first registered scan derives them instead
        self._ensure_scale(pts[keep, :3])
        return True

    def _preprocess(self, points):
        import small_gicp

        if self._cached is not None and self._cached[0] is points:
            return self._cached[1]
        pts = self._valid(points)
        if len(pts) < self.config.min_points:
            return None
        if self.sizes is None:
            self._ensure_scale(pts)
            near = np.linalg.norm(pts, axis=1) < self.sizes.min_range  # the derived bound, on the first scan too
            self.stats.dropped_points += int(near.sum())
            pts = pts[~near]
            if len(pts) < self.config.min_points:
                return None
        cloud, _ = small_gicp.preprocess_points(pts, self.sizes.source_resolution,
                                                num_neighbors=self.config.num_neighbors,
                                                num_threads=self.config.num_threads)
        if cloud.size() < 3:
            return None
        self._cached = [points, cloud, pts, None]
        return cloud

    def _fine_cloud(self):
        """The cached scan at the fine source resolution (computed once, only when the fine map needs it). The
        point budget (max_source_points) coarsens it too, except for a scan that moved less than the still bound
        (``_slow``: standing or creeping), where the refinement's resolution is the noise floor of the pose (the
        still norlab robot: 1.98 cm worst with the budget's cloud, 1.45 cm with this one) and few iterations are
        needed."""
        import small_gicp

        if self._cached[3] is None:
            resolution = self.sizes.refine_voxel_size * self.config.refine_source_ratio
            if self.sizes.source_resolution >= resolution * (1.0 - 1e-9) and not self._slow:
                # the coarse step's cloud is at this resolution already (or coarser, for the point budget)
                self._cached[3] = self._cached[1]
            else:
                self._cached[3], _ = small_gicp.preprocess_points(
                    self._cached[2], resolution, num_neighbors=self.config.num_neighbors,
                    num_threads=self.config.num_threads)
        return self._cached[3]

    @staticmethod
    def _check_pose(pose, name: str) -> np.ndarray:
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"LocalMapTracker: {name} must be a finite 4x4 matrix, got shape {T.shape}")
        return T

    def predicted_pose(self) -> np.ndarray:
        """Constant-velocity guess from the last two tracked poses (identity motion before two)."""
        if not self._poses:
            return np.eye(4)
        if len(self._poses) == 1:
            return self._poses[-1].copy()
        prev, last = self._poses[-2], self._poses[-1]
        return last @ np.linalg.inv(prev) @ last

    @property
    def still(self) -> bool:
        return bool(self.still_detector is not None and self.still_detector.still)

    # -- API ---------------------------------------------------------------------------------------------------
    def probe(self, points, initial_guess: np.ndarray) -> Optional[np.ndarray]:
        """The map pose of ``points`` by one coarse alignment from ``initial_guess``, changing nothing (no pose,
        threshold or still history); None for a scan :meth:`register` would skip, or an empty map. For a caller
        that must decide before registering (the engine's still start)."""
        cloud = self._preprocess(points)
        if cloud is None or self.map is None or self.map.empty:
            return None
        res, _ = self._coarse_align(cloud, self._check_pose(initial_guess, "initial_guess"))
        return np.array(res.T_target_source, dtype=np.float64)

    def _coarse_align(self, cloud, guess: np.ndarray):
        """small_gicp's alignment of ``cloud`` to the map from ``guess``: (its result, the correspondence distance:
        the configured one, else the adaptive one)."""
        import small_gicp

        mcd = self.config.max_correspondence_distance or self.threshold.max_correspondence_distance
        res = small_gicp.align(self.map.voxels, cloud, guess, max_correspondence_distance=mcd,
                               num_threads=self.config.num_threads, max_iterations=self.config.max_iterations)
        return res, mcd

    def register(self, points, initial_guess: Optional[np.ndarray] = None) -> TrackResult:
        """Align ``points`` (N, 3, sensor frame) to the local map starting at ``initial_guess`` (map <- sensor;
        None: :meth:`predicted_pose`). A scan with too few valid points is skipped: not converged, pose = guess."""
        import small_gicp

        guess = self.predicted_pose() if initial_guess is None else self._check_pose(initial_guess, "initial_guess")
        cloud = self._preprocess(points)
        if cloud is None:
            self.stats.skipped_scans += 1
            self.stats.last_reason = f"fewer than {self.config.min_points} valid points"
            LOG.warning("tracking: scan skipped: %s", self.stats.last_reason)
            return TrackResult(guess, False, still=self.still, reason=self.stats.last_reason)
        if self.map.empty:
            self._refining = bool(self.sizes.refine_voxel_size)  # seed the fine map
            self._accept(guess)
            return TrackResult(guess, True, source_points=int(cloud.size()), still=self.still,
                               reason="first scan: nothing to register to")
        res, mcd = self._coarse_align(cloud, guess)
        pose = np.array(res.T_target_source, dtype=np.float64)
        self.stats.registered += 1
        result = TrackResult(pose, bool(res.converged), int(res.num_inliers), int(cloud.size()), float(res.error),
                             int(res.iterations), float(mcd))
        # Refined: always, or while slow (the coarse step from the last tracked pose moves the scene by less than
        # one fine voxel; measured, not predicted: the second scan's prediction is "no motion" whatever the vehicle
        # does).
        step = model_deviation(np.linalg.inv(self._poses[-1]) @ pose, self.scale.median_range)
        self._slow = step < self.sizes.still_translation
        self._refining = bool(self.sizes.refine_voxel_size) and (
            self.config.refine_always or step < self.sizes.refine_voxel_size)
        if self._refining and self.fine_map is not None and not self.fine_map.empty:
            # Refinement from the coarse pose; one fine voxel of correspondence distance is its basin (0.6 m on
            # KITTI, well beyond the coarse result's centimetres to decimetres).
            fine = small_gicp.align(self.fine_map.voxels, self._fine_cloud(), pose,
                                    max_correspondence_distance=self.fine_map.voxel_size,
                                    num_threads=self.config.num_threads, max_iterations=self.config.max_iterations)
            # (not converged: small_gicp ran out of iterations, and its pose is still its best estimate, as the
            # coarse step's below; one fine voxel of correspondence distance keeps it in the basin)
            if fine.num_inliers >= self.config.min_points:
                result.pose = pose = np.array(fine.T_target_source, dtype=np.float64)
                result.refined = True
                self.stats.refined += 1
        if not result.converged:
            # small_gicp stops at max_iterations without meeting its epsilons; the pose is still its best
            # estimate, so it is kept, and the caller sees converged False.
            result.reason = f"not converged in {res.iterations} iterations"
        self.threshold.record(model_deviation(np.linalg.inv(guess) @ pose, self.scale.median_range))
        self._accept(pose)
        result.still = self.still
        return result

    def _accept(self, pose: np.ndarray) -> None:
        self._poses = (self._poses + [pose.copy()])[-2:]
        self.still_detector.update(pose)

    def update(self, points, pose) -> bool:
        """Insert the scan (``points``, sensor frame, at ``pose`` map <- sensor) into the map; returns whether it
        was inserted (not while still, unless ``update_map_while_still``; not a skipped scan)."""
        T = self._check_pose(pose, "pose")
        cloud = self._preprocess(points)
        if cloud is None:
            return False
        if not self._refining:
            self.fine_map = None  # (refine_always false) stale once the sensor moves faster; seeded when it slows
        if self.still and not self.config.update_map_while_still and not self.map.empty:
            self.stats.still_updates_skipped += 1
            return False
        self.map.insert(cloud, T)
        self.stats.inserted += 1
        if self._refining:
            if self.fine_map is None:
                self.fine_map = LocalMap(self.sizes.refine_voxel_size, self.config.map_horizon,
                                         self.config.map_clear_cycle)
            self.fine_map.insert(self._fine_cloud(), T)
        return True


__all__ = ["LocalMapTracker", "LocalMapTrackerConfig", "TrackResult", "TrackerStats"]

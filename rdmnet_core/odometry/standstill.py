"""``tracker: keyframe`` (the default), issue #31: its sizes follow the scene, and standing still is a state.

Scale: the keyframe tracker's sizes (the engine's ``voxel_size``, the tracker GICP's downsampling and source
resolution and correspondence distance) were tuned on KITTI streets; in a 5 m room they leave a few dozen inliers
per registration (issue #31: a still HDL-32E indoors crept 35 cm). At the first scan after a reset they are
multiplied by :func:`rdmnet_core.tracking.tracker_scale` of its median range (1 on every real KITTI scan, so streets
are tracked exactly as before). The tracker's config is replaced in place (its reference cache dropped) and put
back at every reset.

Still: :class:`rdmnet_core.tracking.StillState` over the scans' registrations against the newest keyframe. While
still, the scan's pose is the mean of the still window's registrations (each an independent registration against
the same keyframe: no creep, less noise), nothing is promoted, and a failed registration keeps that pose instead of
starting a recovery (the engine's ``_track``), until ``degraded_reanchor_after`` failures in a row say the tracking
is really lost. The second scan of a stream, which the network would register prior-free, is first tried as a
still one: GICP from no motion that stays within the still bounds with a fit of a still scene is accepted.
"""
from __future__ import annotations

import dataclasses
import logging
from typing import Any, Optional

import numpy as np

from ..network_jobs import Candidate
from ..registration.gicp import GicpConfig
from ..tracking import StillDetector, StillState, median_range, scaled_gicp_config, tracker_scale
from .config import OdometryConfig
from .keyframes import Keyframe

LOG = logging.getLogger(__package__)  # the engine's one logger

# Fit a still start needs besides the still bounds: measured 0.98 (norlab) and 1.00 (indoor) on the still sets. The
# second scans of the real KITTI sequences (0.41-1.7 m from the first) fit 0.34-0.91 and fall outside the bounds; the
# fit guards against a GICP that did not move from a wrong guess in a scene that does not constrain it.
STILL_START_MIN_FIT = 0.8


class KeyframeTracking:
    """The scale and the still state of ``tracker: keyframe`` (module docstring). ``tracker``: the engine's GICP;
    sizes are scaled only when it is a GicpRegistrar-like object with a :class:`GicpConfig` ``config``."""

    def __init__(self, c: OdometryConfig, tracker: Any) -> None:
        self.config = c
        self._tracker = tracker
        cfg = getattr(tracker, "config", None)
        self._base_icp: Optional[GicpConfig] = cfg if isinstance(cfg, GicpConfig) else None
        self.reset()

    def reset(self) -> None:
        self.scale = 1.0
        self.median_range: Optional[float] = None
        self.preprocess_config = self.config  # the engine's preprocessing at this scale
        self.state: Optional[StillState] = None
        self._kf_id: Optional[int] = None  # the keyframe the still poses are relative to
        self._still_stamp: Optional[int] = None
        self._set_tracker(self._base_icp)

    def _set_tracker(self, cfg: Optional[GicpConfig]) -> None:
        if cfg is None or self._tracker.config is cfg:
            return
        if hasattr(self._tracker, "reconfigure"):
            self._tracker.reconfigure(cfg)  # its cache, keyed by content only, held the other resolution's clouds
        else:
            self._tracker.config = cfg

    def derive(self, raw_points: np.ndarray) -> None:
        """Scale and still bounds from the first scan of a stream (deskewed, before the voxel filter)."""
        c = self.config
        self.reset()
        median = median_range(raw_points, c.min_range, c.max_range, c.min_points)
        if median is None:
            return  # the engine skips this scan as too small; the next first scan derives them
        self.median_range = median
        self.scale = s = tracker_scale(median, c.scale_reference_range, c.min_scale, c.scale_exponent)
        if s < 1.0:
            self.preprocess_config = dataclasses.replace(c, voxel_size=c.voxel_size * s)
            if self._base_icp is not None:
                self._set_tracker(scaled_gicp_config(self._base_icp, s))
            LOG.info("keyframe tracker scale %.3f (median range %.2f m): voxel %.3f m", s, median,
                     self.preprocess_config.voxel_size)
        if c.still_window:
            # Registration noise grows with range (a fixed angular error moves far points more), so does the bound;
            # [1, 5] cm: below is the sensor's own noise, above over half a second is real motion.
            bound = float(np.clip(c.still_range_ratio * median, 0.01, 0.05))
            self.state = StillState(c.still_window, bound, c.still_rotation_deg)

    @property
    def still(self) -> bool:
        return self.state is not None and self.state.still

    def still_at(self, stamp_ns: int) -> bool:
        """The scan of this stamp was tracked as still."""
        return self._still_stamp is not None and self._still_stamp == stamp_ns

    def track(self, stamp_ns: int, kf: Keyframe, cand: Candidate, points: np.ndarray) -> Candidate:
        """The accepted tracking candidate ``cand`` (scan -> ``kf``) through the still state: while still, the mean
        of the window's registrations, scored again by the fit."""
        self._still_stamp = None
        if self.state is None:
            return cand
        if kf.kf_id != self._kf_id:  # still poses are relative to one keyframe
            self.state.reset()
            self._kf_id = kf.kf_id
        if not self.state.update(cand.transform):
            return cand
        self._still_stamp = stamp_ns
        T = self.state.pose
        return Candidate(cand.name, T, kf.fit.score(points, T), cand.registration)

    def still_start(self, cand: Optional[Candidate]) -> bool:
        """``cand`` (the second scan by GICP from no motion) is that of a sensor standing still
        (:func:`is_still_start`)."""
        return self.state is not None and cand is not None and is_still_start(self.state.detector, cand.transform,
                                                                                cand.fit)


def is_still_start(detector: StillDetector, T: np.ndarray, fit: float) -> bool:
    """The second scan of a stream, at ``T`` relative to the first (registered from no motion, scoring ``fit``), is
    that of a sensor standing still: within ``detector``'s still bounds of the first, with a still scene's fit
    (STILL_START_MIN_FIT). The rule of both trackers."""
    return bool(fit >= STILL_START_MIN_FIT and detector.within(np.eye(4), T))


__all__ = ["KeyframeTracking", "STILL_START_MIN_FIT", "is_still_start"]

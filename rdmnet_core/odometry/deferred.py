"""Deferred keyframe edges (live modes, async / process): the work a new keyframe leaves for after its pose is
published, so that it never delays an odometry message. Two steps: the keyframe's full-resolution preprocessing as
the tracker's next reference (the keyframe tracker), then its full-resolution edge (which moves the keyframe, the
later ones and the motion state by the refinement: centimetres; odom steps once) and the submission of its network
edge. With a network the full-resolution edge goes with the network's job instead (:mod:`.late`); this module's
step two runs when that job cannot be queued, and without a network."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import numpy as np

from ..geometry import inverse, rigid
from ..network_jobs import Candidate
from .keyframes import Keyframe, KeyframeChain
from .matching import Matcher
from .motion import Motion
from .stats import EdgeStats


@dataclass
class DeferredEdge:
    """A new keyframe's edge work, left for after its pose is published (OdometryEngine.run_deferred)."""

    previous: Keyframe
    keyframe: Keyframe
    tracking: Candidate
    points: np.ndarray
    prepared: bool = False  # the keyframe's full-resolution preprocessing is done

    def prepare(self, coarse_tracker: Any) -> None:
        """Step one (a coarse tracker only): the keyframe becomes the reference of the next scans, and the edge's
        source, at full resolution."""
        if coarse_tracker is not None and not self.prepared:
            coarse_tracker.prepare_reference(self.keyframe.points)
            self.prepared = True

    def full_resolution(self, matcher: Matcher, chain: KeyframeChain, motion: Optional[Motion],
                        e: EdgeStats) -> Tuple[Candidate, bool]:
        """Step two: (the edge the network's is to be arbitrated against, whether the keyframe moved): the
        full-resolution edge, when it replaces the tracked one, corrects the keyframe and everything after it."""
        refined = matcher.full_resolution_edge(self.points, self.previous, self.tracking, e)
        if refined is self.tracking:
            return refined, False
        delta = rigid(self.previous.pose @ refined.transform) @ inverse(self.keyframe.pose)
        chain.correct_after(self.keyframe.kf_id, delta, motion)
        return refined, True

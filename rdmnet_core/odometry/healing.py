"""Healing a chain re-anchored on the prior, and the lost stretches ("episodes") it closes.

When the keyframe had to be re-anchored on the prior (the last resort of :mod:`.lost`), the references from before
(the chain's last good poses) are kept; later keyframes are registered globally against them, one bounded attempt
per keyframe (``heal_min_interval_s`` apart, at most ``heal_max_attempts``), and a verified answer moves the chain
from the re-anchored keyframe on, as a late network edge does. An episode runs from the first lost scan to what
verified a pose again (recovery, global registration, healing, tracking alone) or to healing given up; the last 16
are reported in ``stats["heals"]["episodes"]``.
"""
from __future__ import annotations

import logging
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ..geometry import inverse, rigid, rotation_angle
from ..types import Scan
from . import recovery
from .config import OdometryConfig
from .keyframes import Keyframe, KeyframeChain
from .motion import Motion
from .names import PoseSource
from .stats import EngineStats

LOG = logging.getLogger(__package__)  # the engine's one logger, named as before the split


class Healing:
    """The engine's healing store and episode bookkeeping. ``network``: the engine's network, or None. Counts into
    the ``stats`` given to :meth:`reset` (a new set after every engine reset)."""

    def __init__(self, c: OdometryConfig, network: Any = None) -> None:
        self.config = c
        # Healing (and global recovery without a network) runs on the engine's thread; live, the network is the
        # worker's, so KISS-Matcher alone heals there.
        methods = c.recovery_global_methods if c.edge_mode == "sync" else \
            tuple(x for x in c.recovery_global_methods if x != "network") or ("kiss_matcher",)
        self.global_recovery = recovery.GlobalRecovery(methods, network if c.edge_mode == "sync" else None)
        self.reset(EngineStats())

    def reset(self, stats: EngineStats) -> None:
        """Forget the kept references and the episode under way; count into ``stats`` from now on."""
        self._stats = stats
        self.state: Optional[recovery.HealState] = None
        self.episode: Optional[Dict[str, Any]] = None  # the lost stretch under way (stats heals.episodes)

    def count_global(self, rec: recovery.RecoveryResult) -> None:
        """Count a recovery's global registration, if it ran (stats ``global_recovery``)."""
        g = self._stats.global_recovery
        if not rec.global_tried:
            return
        g.attempted += 1
        g.cpu_s += rec.global_cpu_s
        if rec.global_method:
            g.succeeded += 1
            EngineStats.count(g.won, rec.global_method)
        else:
            g.failed += 1

    def keep(self, refs: Tuple[Keyframe, ...], anchored: Keyframe) -> None:
        """The keyframe was re-anchored on the prior: keep the references from before (first re-anchoring of the
        stretch only: later ones already sit on the prior) and heal from ``anchored`` on."""
        n = self.config.heal_references
        if n <= 0:
            self.end_episode("reanchored", anchored.stamp_ns)  # no verified pose will come: the prior's error stays
            return
        if self.state is None:
            self.state = recovery.HealState(recovery.healing_references(refs, n), anchored.kf_id)
            self._stats.heals.pending = 1
        else:
            self.state.after_kf_id = anchored.kf_id

    def step(self, chain: KeyframeChain, motion: Optional[Motion], consecutive_degraded: int,
             last_tracked_stamp: int) -> None:
        """One bounded healing attempt when due (recovery.heal_due): the newest keyframe registered globally
        against the kept references, newest first; a verified answer moves the chain from the re-anchored keyframe
        on (and the motion state) in one step, as a late network edge does."""
        h, c, st = self.state, self.config, self._stats.heals
        if h is None:
            if self.episode is not None and consecutive_degraded == 0 and motion is not None:
                self.end_episode(PoseSource.TRACKING, last_tracked_stamp)  # tracking came back alone
            return
        kf = chain.newest
        if not recovery.heal_due(c, h, kf):
            return
        h.tried_kf_id, h.attempts = kf.kf_id, h.attempts + 1
        h.next_stamp_ns = kf.stamp_ns + int(c.heal_min_interval_s * 1e9)
        st.attempted += 1
        k, res, cost = self.global_recovery.register(kf.points, [r.points for r in h.references])
        st.cpu_s += cost
        self.episode_cpu(cost)
        if k >= 0:
            ref = h.references[k]
            delta = rigid(ref.pose @ res.T) @ inverse(kf.pose)
            chain.correct_after(h.after_kf_id, delta, motion)
            st.succeeded += 1
            LOG.info("healed: keyframe %d (scan %d) registered globally (%s, fit %.3f) against scan %d from before "
                     "the gap; chain moved %.2f m / %.2f deg", kf.kf_id, kf.scan_index, res.method, res.fit,
                     ref.scan_index, float(np.linalg.norm(delta[:3, 3])), float(np.degrees(rotation_angle(delta))))
            self.end_episode("heal", kf.stamp_ns)
        elif h.attempts >= c.heal_max_attempts:
            st.abandoned += 1
            LOG.warning("healing given up after %d keyframes: the chain keeps the prior's error", h.attempts)
            self.end_episode("abandoned", kf.stamp_ns)
        else:
            return
        self.state, st.pending = None, 0

    def begin_episode(self, scan: Scan) -> None:
        if self.episode is None:
            self.episode = {"scan": scan.index, "stamp_ns": scan.stamp_ns, "cpu_s": 0.0}

    def episode_cpu(self, seconds: float) -> None:
        if self.episode is not None:
            self.episode["cpu_s"] += seconds

    def end_episode(self, verified_by: str, stamp_ns: int) -> None:
        """The lost stretch is over (a verified pose, or healing given up): reported in stats heals.episodes."""
        ep, self.episode = self.episode, None
        if ep is None or (self.state is not None and verified_by in (PoseSource.RECOVERY, PoseSource.TRACKING)):
            self.episode = ep if self.state is not None else None  # healing still decides this stretch
            return
        eps = self._stats.heals.episodes
        eps.append({"scan": ep["scan"], "verified_by": str(verified_by),
                    "after_s": round(max(0.0, (stamp_ns - ep["stamp_ns"]) * 1e-9), 3),
                    "cpu_s": round(ep["cpu_s"], 3)})
        del eps[:-16]

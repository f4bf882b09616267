"""The network's prepared keyframe clouds (``Registrar.prepare``: checks, voxels, pyramid), kept between keyframe
edges so that each keyframe is prepared once: the newer keyframe of an edge is the older one of the next. The cache
lives with the network (in edge_mode process, in the child): only ids cross."""
from __future__ import annotations

import collections
from typing import Any, Tuple

import numpy as np

# A keyframe's cache key: (the engine's generation, counted up at every reset, which restarts kf_id; kf_id).
KeyframeKey = Tuple[int, int]


class PreparedKeyframes:
    """The network's prepared keyframe clouds (``Registrar.prepare``), at most ``capacity``, keyed by
    :data:`KeyframeKey`. An entry keeps the array it was made from and is used only for that same cloud: a keyframe
    whose cloud was replaced (redeskewed once a velocity is known, rdmnet_core.odometry.sweep) misses, so a stale
    pyramid can never change an answer. In edge_mode process the arrays are copies made by unpickling, hence the
    comparison of contents (same object: no comparison). Only one thread uses it (the one running edge jobs)."""

    def __init__(self, capacity: int = 2) -> None:
        if capacity < 0:
            raise ValueError(f"prepared keyframe cache capacity must be >= 0, got {capacity}")
        self.capacity = capacity
        self._entries: "collections.OrderedDict[KeyframeKey, Tuple[np.ndarray, Any]]" = collections.OrderedDict()
        self.hits = 0
        self.stale = 0  # entries found for a keyframe whose cloud had been replaced since

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: KeyframeKey, points: np.ndarray) -> Any:
        """The prepared cloud of keyframe ``key`` made from ``points``, or None."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        raw, prepared = entry
        if raw is not points and not (raw.shape == points.shape and raw.dtype == points.dtype
                                      and np.array_equal(raw, points)):
            del self._entries[key]
            self.stale += 1
            return None
        self.hits += 1
        return prepared

    def put(self, key: KeyframeKey, points: np.ndarray, prepared: Any) -> None:
        if self.capacity == 0:
            return
        for old in [k for k in self._entries if k[0] != key[0]]:  # from before a reset: never asked for again
            del self._entries[old]
        self._entries[key] = (points, prepared)
        while len(self._entries) > self.capacity:
            # Edges go forward (keyframe k is the older cloud of edge k + 1 only): the lowest id goes first.
            del self._entries[min(self._entries)]

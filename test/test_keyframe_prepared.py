"""Issue #32: the network's per-cloud work (Registrar.prepare) done once per keyframe, in the engine's edge jobs.

Keyframe k is the newer cloud of edge k and the older one of edge k + 1: its prepared cloud is kept where the
network runs (rdmnet_core.network_jobs.PreparedKeyframes) and reused, with the same answers as raw arrays.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from rdmnet_core.network_jobs import PreparedKeyframes
from rdmnet_core.odometry import OdometryConfig, OdometryEngine
from rdmnet_core.sources.kitti import KittiSource


@pytest.fixture(scope="module")
def stretch(kitti00):
    """25 real seq 00 scans (~1.8 m apart: a keyframe every few scans, several network edges)."""
    return list(KittiSource(kitti00(40, 25)))


@pytest.fixture(scope="module")
def default_registrar(shipped_model, test_device):
    from rdmnet_core.registration import RegistrarConfig, make_registrar

    return make_registrar(dataclasses.replace(RegistrarConfig(), device=test_device))  # as configured out of the box


def _replay(registrar, scans, prepared_keyframes):
    eng = OdometryEngine(OdometryConfig(edge_mode="sync"), registrar, prepared_keyframes=prepared_keyframes)
    try:
        poses = [eng.process(s).estimate.pose for s in scans]
        return np.stack(poses), eng.stats
    finally:
        eng.close()


def test_prepared_keyframes_change_no_pose(stretch, default_registrar):
    """The engine with the cache gives bit-identical poses to the engine without it, and reuses the prepared
    cloud on every edge after the first of a consecutive run of edges."""
    cached, stats = _replay(default_registrar, stretch, 2)
    plain, plain_stats = _replay(default_registrar, stretch, 0)
    e = stats["edges"]
    edges = e["network_won"] + e["tracking_won"] + e["network_failed"]
    assert edges >= 3, e  # the stretch really has several network edges
    assert e["prepared_reused"] >= edges - 1 - stats["keyframe_resets"] and e["prepared_reused"] > 0, e
    assert plain_stats["edges"]["prepared_reused"] == 0
    np.testing.assert_array_equal(cached, plain)
    # Sync: every edge is applied within the keyframe's own process() call (network time, seconds on a CPU).
    assert 0.0 < e["lag_median_s"] <= e["lag_max_s"] < 120.0, e


def test_cache_misses_a_replaced_cloud_and_old_generations(stretch):
    """A keyframe whose cloud was replaced (redeskewed) or that is from before a reset never gets the old entry;
    the capacity is kept by evicting the oldest keyframe."""
    a, b = stretch[0].points[:, :3].copy(), stretch[1].points[:, :3].copy()
    cache = PreparedKeyframes(2)
    cache.put((1, 0), a, "prepared a")
    assert cache.get((1, 0), a.copy()) == "prepared a"  # same contents (process mode: an unpickled copy)
    moved = a.copy()
    moved[0, 0] += 0.01
    assert cache.get((1, 0), moved) is None and cache.stale == 1  # replaced cloud: stale, dropped
    assert cache.get((1, 0), a) is None
    cache.put((1, 1), a, "1")
    cache.put((1, 2), b, "2")
    cache.put((1, 3), a, "3")
    assert len(cache) == 2 and cache.get((1, 1), a) is None and cache.get((1, 3), a) == "3"
    cache.put((2, 0), b, "after reset")  # a new generation: ids restart, the old entries go
    assert len(cache) == 1 and cache.get((1, 3), a) is None and cache.get((2, 0), b) == "after reset"
    assert cache.hits == 3
    off = PreparedKeyframes(0)
    off.put((1, 0), a, "x")
    assert off.get((1, 0), a) is None
    with pytest.raises(ValueError):
        PreparedKeyframes(-1)

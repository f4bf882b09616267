"""The network's worker process (``edge_mode: process``) dying under a running engine: real KITTI seq 00 scans, the
shipped network in its real child process, killed with SIGKILL as the OOM killer would. Tracking must go on (no
exception, an estimate for every scan, on the ground truth), the lost and refused network jobs are counted as
skipped ``network_down``, /diagnostics warns, and after the backoff a new child does the next keyframe edge."""
import os
import signal
import time

import numpy as np
import pytest

from rdmnet_core.evaluation import pose_error
from rdmnet_core.geometry import inverse
from rdmnet_core.network_jobs import NETWORK_DOWN, RestartBackoff
from rdmnet_core.odometry import OdometryConfig, OdometryEngine
from rdmnet_core.sources.kitti import KittiSource
from rdmnet_ros.diagnostics import OK, WARN, LiveHealth, add_network_status, snapshot_values

# The child loads torch and the network: ~5 s alone, several times that on the shared 2-core CI machine.
START_TIMEOUT_S = 120.0


@pytest.fixture(scope="module")
def stretch(kitti00):
    """The first 40 real seq 00 scans (~1.8 m apart, ~70 m) with the LiDAR-frame ground truth."""
    src = KittiSource(kitti00(0, 40))
    return list(src), src.ground_truth.poses


@pytest.fixture(scope="module")
def network(shipped_model):
    from rdmnet_core.registration import Refiner, RefineConfig, RefinedRegistrar, Registrar

    return RefinedRegistrar(Registrar.from_checkpoint(shipped_model, device="cpu"), Refiner(RefineConfig()))


def wait_state(engine, state, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        net = engine.stats["network"]
        if net["state"] == state:
            return net
        time.sleep(0.02)
    raise AssertionError(f"network worker not {state!r} after {timeout} s: {engine.stats['network']}")


def step(engine, scan):
    """One scan as the node runs it: process, then the deferred keyframe work (which submits the edge)."""
    est = engine.process(scan).estimate
    engine.run_deferred()
    return est


def test_killed_network_process_is_restarted_while_tracking_goes_on(stretch, network):
    scans, gt = stretch
    eng = OdometryEngine(OdometryConfig(edge_mode="process"), network)
    try:
        eng.start_workers()
        first = wait_state(eng, "up", START_TIMEOUT_S)
        assert first["restarts"] == first["deaths"] == 0 and first["pid"] > 0
        ests = [step(eng, scans[0]), step(eng, scans[1])]
        # The second scan has no velocity yet: its prior-free recovery is queued to the child (several network
        # calls, seconds), and the child is killed while it works on it.
        assert eng.stats["pending_jobs"] == 1
        os.kill(first["pid"], signal.SIGKILL)
        down = wait_state(eng, "down", 10.0)  # the pool's thread sees the death at once
        assert down["deaths"] == 1 and down["restarts"] == 0 and down["pid"] == 0
        assert 0.0 < down["restart_in_s"] <= RestartBackoff().initial_s

        # /diagnostics, from the same stats the node publishes: WARN, network.state down.
        health = LiveHealth(queue_depth=1)
        health.on_received()
        health.on_processed(0.1, degraded=False, keyframes=1)
        snap = health.snapshot()
        assert snap.level == OK
        add_network_status(snap, eng.stats["network"])
        values = snapshot_values(snap)
        assert snap.level == WARN and "network process down" in snap.message
        assert values["network.state"] == "down" and values["network.deaths"] == "1"

        # The next scan (within the 1 s backoff) finds the lost recovery: dropped and counted, not raised.
        ests.append(step(eng, scans[2]))
        st = eng.stats
        assert st["recoveries"][f"skipped_{NETWORK_DOWN}"] >= 1 and st["network"]["jobs_lost"] == 1
        assert st["pending_jobs"] == 0
        # Tracking goes on while the child is dead and while its replacement loads: every keyframe edge in
        # between is kept from tracking, counted as skipped (or queued to the new child once it is there).
        k = 3
        deadline = time.monotonic() + START_TIMEOUT_S
        while eng.stats["network"]["state"] != "up":
            assert time.monotonic() < deadline, eng.stats["network"]
            if k < len(scans) - 12:
                ests.append(step(eng, scans[k]))
                k += 1
            else:
                time.sleep(0.1)
        back = eng.stats["network"]
        assert back["restarts"] == 1 and back["deaths"] == 1 and back["pid"] not in (0, first["pid"])
        assert eng.stats["edges"]["network_won"] + eng.stats["edges"]["tracking_won"] == 0  # none done so far
        # A later keyframe edge goes to the new child and comes back arbitrated.
        for i in range(k, k + 12):
            ests.append(step(eng, scans[i]))
        k += 12
        eng.drain(timeout=300)
        st = eng.stats
        done = st["edges"]["network_won"] + st["edges"]["tracking_won"]
        assert done >= 1, st["edges"]
        assert st["edges"]["network_failed"] == 0  # the network answered those edges, nothing failed
        assert st["network"]["state"] == "up" and st["network"]["restarts"] == 1
    finally:
        eng.close()
    assert eng.stats["network"]["state"] == "stopped"

    # An estimate for every scan, none degraded, each step on the ground truth: a frozen or lost estimate would be
    # off by a whole 1.5-2.2 m step; tracking alone (registrar icp) measured up to 0.33 m / 0.66 deg on these
    # steps (the KITTI poses' own noise; the last ones are 0.4 s apart), the killed run up to 0.33 m / 0.83 deg.
    assert all(e is not None for e in ests) and len(ests) == k
    assert st["degraded"] == 0, st["degraded_reasons"]
    steps = np.array([pose_error(inverse(a.pose) @ b.pose, inverse(gt[i]) @ gt[i + 1])
                      for i, (a, b) in enumerate(zip(ests, ests[1:]))])  # (deg, m)
    assert steps[:, 1].max() < 0.5 and steps[:, 0].max() < 1.5, steps


def test_restart_backoff_is_validated():
    assert RestartBackoff().initial_s == 1.0 and RestartBackoff().max_s == 30.0
    for bad in ((0.0, 30.0), (5.0, 1.0), (-1.0, 1.0)):
        with pytest.raises(ValueError, match="restart backoff"):
            RestartBackoff(*bad)

"""The engine with ``tracker: local_map`` (issue #31) on real data: a still robot stays still and promotes nothing,
KITTI seq 00 drift is bounded, a re-anchor starts a new map; and the same still robot through the default engine."""
import dataclasses

import numpy as np
import pytest

from rdmnet_core.evaluation import pose_error, trajectory_metrics
from rdmnet_core.odometry import OdometryConfig, OdometryEngine
from rdmnet_core.registration import make_registrar
from rdmnet_core.registration.factory import RegistrarConfig
from rdmnet_core.sources import open_source


def _engine(tracker):
    return OdometryEngine(OdometryConfig(tracker=tracker), make_registrar(RegistrarConfig(kind="icp")))


def _run(engine, scans):
    return [engine.process(s).estimate for s in scans]


def _max_offset(estimates):
    errs = np.array([pose_error(e.pose, estimates[0].pose) for e in estimates])  # (rot deg, trans m)
    return errs[:, 1].max(), errs[:, 0].max()


def test_norlab_standstill_local_map_vs_default(shared_data):
    scans = list(open_source(shared_data / "norlab_standstill_14scans"))
    eng = _engine("local_map")
    est = _run(eng, scans)
    trans, rot = _max_offset(est)
    # measured 1.55 cm, 0.047 deg (the standalone tracker: 1.42 cm; the robot's ICP log moves 8 mm in all)
    assert trans < 0.02 and rot < 0.2, (trans, rot)
    s = eng.stats
    assert s["keyframes"] == 1 and sum(e.is_keyframe for e in est) == 1  # still: nothing beyond the first
    assert s["degraded"] == 0 and s["recoveries"]["attempted"] == 0
    # the detector needs a full window (5 scans) of still poses: measured 10 of the 13 tracked scans
    assert s["still_scans"] >= len(scans) - 1 - eng._local_map.tracker.config.still_window
    assert est[-1].pose_source == "tracking"
    # scale from the raw scan (median 20.6 m): the body crop at ~2 m, not the 4.2 m of the voxel-filtered cloud
    assert 1.8 < eng._local_map.tracker.sizes.min_range < 2.5

    default = _engine("keyframe")
    est_d = _run(default, scans)
    trans_d, rot_d = _max_offset(est_d)
    # the default keyframe tracker on the same scans: measured 1.63 cm, 0.056 deg; since its still state (the mean
    # of the still window's registrations, odometry/standstill.py) 1.20 cm, 0.045 deg; 9 of the 13 tracked scans still
    assert trans_d < 0.025 and rot_d < 0.2, (trans_d, rot_d)
    assert default.stats["keyframes"] == 1 and default.stats["still_scans"] >= len(scans) - 1 - 5


def test_kitti00_local_map_drift(kitti00, elevation_tool):
    source = open_source(kitti00(0, 0))  # all 100 real scans, 174 m, ~1.8 m apart
    scans = list(source)
    eng = _engine("local_map")
    est = _run(eng, scans)
    gt = source.ground_truth
    m = trajectory_metrics(gt.stamps_ns, np.array([e.pose for e in est]), gt.stamps_ns, gt.poses)
    # measured 0.97 % / 0.64 deg per 100 m, end 1.49 m (with fine map voxels of 0.2 x, before b0a843c: 0.85 % /
    # 1.19, end 1.84 m; without the full-resolution keyframe edges 1.11 %; the keyframe tracker: 0.84 % / 1.22;
    # KISS-ICP 0.87 %; the default, with the network, 0.86 %). The raw scans' elevation error (below) costs every
    # method alike and makes this row move by ~15 % with small changes; the bound: 1.15 x KISS-ICP's
    assert m["kitti_drift"]["trans_percent"] < 1.0
    assert m["kitti_drift"]["rot_deg_per_100m"] < 1.6
    assert m["end_pose_error"]["trans_m"] < 2.2
    s = eng.stats
    assert s["registered"] == len(scans) - 1 and s["degraded"] == 0 and s["still_scans"] == 0
    # keyframes stay the network's ~10 m pairs: 22 over 174 m, as the default engine's
    assert 18 <= s["keyframes"] <= 25
    assert 2.5 < eng._local_map.tracker.sizes.voxel_size < 3.5  # from the raw 9.7 m median range
    eng.reset()
    assert eng._local_map.tracker.map is None and eng.stats["still_scans"] == 0
    # The same scans with KITTI's HDL-64E elevation correction (+0.22 deg, tools/kitti_elevation_correction.py):
    # measured 0.53 % / 1.21 deg per 100 m, end 1.38 m; KISS-ICP 0.72 % and GenZ-ICP 0.72 % on the same corrected
    # scans (docs/benchmarks.md). The bound: 0.9 x theirs.
    fixed = [dataclasses.replace(sc, points=elevation_tool.corrected(sc.points, 0.22).astype(np.float32))
             for sc in scans]
    est = _run(eng, fixed)
    m = trajectory_metrics(gt.stamps_ns, np.array([e.pose for e in est]), gt.stamps_ns, gt.poses)
    assert m["kitti_drift"]["trans_percent"] < 0.65 and m["end_pose_error"]["trans_m"] < 1.7, m["kitti_drift"]



def test_reanchor_starts_a_new_map(kitti09, kitti00):
    """Real KITTI 09 scans, then (stamps running on at 10 Hz) real seq 00 scans of another place: the prior rejects
    them, the keyframe is re-anchored, the map is reset and seeded from it, and tracking resumes on seq 00."""
    eng = _engine("local_map")
    first = list(open_source(kitti09))
    _run(eng, first)
    lm = eng._local_map
    assert lm.map_resets == 0 and eng.stats["registered"] == len(first) - 1
    other = open_source(kitti00(0, 12))
    t0 = first[-1].stamp_ns
    moved = [dataclasses.replace(s, stamp_ns=t0 + (i + 1) * 100_000_000) for i, s in enumerate(other)]
    est = _run(eng, moved)
    assert eng.stats["keyframe_resets"] == 1 and lm.map_resets == 1
    ok = [i for i, e in enumerate(est) if e.status.name == "OK"]
    assert len(ok) >= len(moved) - 4 and ok == list(range(ok[0], len(moved)))  # measured: from the 4th on
    gt = other.ground_truth
    i, j = ok[0], len(moved) - 1
    rot, trans = pose_error(np.linalg.inv(est[i].pose) @ est[j].pose, gt.relative(i, j))
    assert trans < 0.3 and rot < 0.5, (trans, rot)  # ~14 m tracked on the new map


def test_keyframe_gicp_keeps_its_street_sizes_on_a_street(kitti09):
    """Real KITTI 09 (median range 9.1 m): the local map's keyframe GICP keeps registrar.icp's sizes (the scale rule
    leaves every street of median >= 6 m as it is; on real seq 00 smaller sizes only raised the drift)."""
    eng = _engine("local_map")
    _run(eng, list(open_source(kitti09))[:2])
    assert eng._tracker.config == RegistrarConfig(kind="icp").icp


def test_tracker_setting_is_checked():
    with pytest.raises(ValueError, match="tracker"):
        OdometryConfig(tracker="kiss")
    assert OdometryConfig().tracker == "local_map"  # the default (issue #31, docs/engine.md "Which tracker")
    OdometryConfig(network_every_scan=True)  # the registrar registers every scan: no tracker, nothing to refuse


def _sim_room(folder, scans):
    """A simulated 4 m room patrol (VLP-16, seed 1) of ``scans`` scans written to ``folder``, read back."""
    from rdmnet_core import cli

    assert cli.main(["simulate", "--scene", "room", "--sensor", "vlp16", "--scans", str(scans), "--seed", "1",
                     "--no-bag", "--no-progress", "--output", str(folder)]) == 0
    return list(open_source(folder))


def _full_resolution_edges(engine):
    """Keyframe edges registered again at full resolution (replacing the tracked one or not)."""
    e = engine.stats["edges"]
    return e["full_resolution"] + e["full_resolution_kept_tracked"]


def test_full_resolution_edges_only_in_street_sized_scenes(tmp_path):
    """A simulated 4 m room (VLP-16, median range ~4 m, tracking scale 0.46): its keyframe edges stay the local
    map's chain, none is registered again at full resolution (full_resolution_min_scale 1: measured in the room's
    150-scan patrol, RPE 0.11 % against 0.36 % with them); with the setting at 0 they are."""
    scans = _sim_room(tmp_path / "room", 40)
    counts = {}
    for min_scale in (1.0, 0.0):
        eng = OdometryEngine(OdometryConfig(full_resolution_min_scale=min_scale),
                             make_registrar(RegistrarConfig(kind="icp")))
        _run(eng, scans)
        assert eng.stats["keyframes"] >= 4  # the patrol's turns (measured: 5 keyframes in 40 scans)
        counts[min_scale] = _full_resolution_edges(eng)
    assert counts[1.0] == 0 and counts[0.0] >= 2, counts


def test_full_resolution_edges_come_back_on_a_street_after_a_room(tmp_path, kitti00):
    """The default engine: a room stream (no full-resolution edges), then reset, then real KITTI 00 scans (scale 1):
    every tracked keyframe edge of the street is registered again at full resolution."""
    eng = _engine("local_map")
    _run(eng, _sim_room(tmp_path / "room", 25))
    assert _full_resolution_edges(eng) == 0
    eng.reset()
    _run(eng, list(open_source(kitti00(0, 12))))
    kf = eng.stats["keyframes"]
    assert kf >= 2 and _full_resolution_edges(eng) == kf - 1, (eng.stats["edges"], kf)

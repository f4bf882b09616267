"""rdmnet_core.odometry as a package: the names it writes out are the strings files and topics always carried, and
engine.stats (what summary.json and /diagnostics are made from) is plain data in its documented shape."""
import json

import numpy as np
import yaml

from rdmnet_core.geometry import log_se3_vector, twist_exp, twist_log
from rdmnet_core.odometry import (DEG_GAP, SKIP_STAMP, SRC_EDGE, DegradedReason, OdometryConfig, OdometryEngine,
                                  PoseSource, SkipReason, se3_exp, se3_log)
from rdmnet_core.registration import GicpRegistrar
from rdmnet_core.sources.kitti import KittiSource

# The strings of summary.json, registrations.csv and /diagnostics (README, docs): a renamed member must not change them.
STABLE = {
    SkipReason: ["empty_cloud", "all_points_non_finite", "too_few_points", "stamp_not_increasing",
                 "too_few_points_within_max_abs_coordinate"],
    DegradedReason: ["registration_failed", "registrar_error", "too_few_inliers", "low_confidence",
                     "implausible_motion_vs_prior", "implausible_speed", "poor_fit", "gap_in_data",
                     "stamp_jump_back", "no_motion_prior"],
    PoseSource: ["init", "tracking", "network_edge", "recovery", "prior", "reanchor", "network"],
}


def test_reason_and_source_values_are_the_stable_strings():
    for enum, values in STABLE.items():
        assert [m.value for m in enum] == values
        assert all(str(m) == f"{m}" == m.value for m in enum)  # what csv, f-strings and json write
    assert (SKIP_STAMP, DEG_GAP, SRC_EDGE) == ("stamp_not_increasing", "gap_in_data", "network_edge")


def test_twist_log_is_the_exact_se3_log_not_the_small_motion_vector():
    xi = np.array([2.0, -0.5, 0.3, 0.1, -0.2, 0.6])  # a turning step: rho differs from the translation
    T = twist_exp(xi)
    assert np.allclose(twist_log(T), xi, atol=1e-12)
    assert se3_log is twist_log and se3_exp is twist_exp  # the old names, kept for tests and tools
    assert not np.allclose(log_se3_vector(T)[:3], xi[:3], atol=1e-2)  # the geometry.py name means something else


def test_engine_stats_is_plain_data_in_the_documented_shape(kitti09):
    """Real KITTI 09 scans, one repeated (a counted stamp skip): the stats dict has the keys, in the order, that
    replay_run's summary.json and the node's /diagnostics index, and only plain strings as keys (YAML-safe)."""
    eng = OdometryEngine(OdometryConfig(), GicpRegistrar())
    scans = list(KittiSource(kitti09))
    for scan in scans[:3] + [scans[2]] + scans[3:]:
        eng.process(scan)
    s = eng.stats
    assert list(s) == ["processed", "registered", "degraded", "keyframes", "keyframe_resets", "skipped",
                       "degraded_reasons", "pose_sources", "edges", "recoveries", "stamp_jumps", "prior_dropped",
                       "still_scans", "points_dropped", "global_recovery", "heals", "skipped_total", "pending_jobs", "network",
                       "deskew"]
    assert list(s["edges"]) == ["network_won", "tracking_won", "disagreements", "network_failed", "skipped_backlog",
                                "corrections_applied", "max_backlog", "full_resolution",
                                "full_resolution_kept_tracked", "skipped_network_down", "prepared_reused",
                                "lag_median_s", "lag_max_s"]
    assert list(s["recoveries"]) == ["attempted", "succeeded", "confirmed_tracking", "failed", "stale",
                                     "skipped_network_down"]
    assert s["skipped"] == {"stamp_not_increasing": 1} and s["skipped_total"] == 1
    assert s["processed"] == len(scans) and s["pose_sources"]["init"] == 1
    assert s["network"] == {"mode": "none", "state": "none"}
    for group in ("skipped", "degraded_reasons", "pose_sources"):
        assert all(type(k) is str for k in s[group]), group  # not the enum members: yaml.safe_dump refuses those
    assert yaml.safe_load(yaml.safe_dump(s)) == json.loads(json.dumps(s))
    s["edges"]["network_won"] = 99  # a copy: the engine's counters are untouched
    assert eng.stats["edges"]["network_won"] == 0

"""The network's calibrated confidence: the statistics, `rdmnet calibrate` / `rdmnet info` on real KITTI seq 00
pairs with the shipped model, and the engine's gate on it."""
import itertools
import json
import subprocess
import sys

import numpy as np
import pytest

from rdmnet_core.calibration import (ConfidenceCalibration, auroc, fit_calibration, overlapping_pairs,
                                     threshold_keeping)


def test_auroc_is_the_pairwise_ordering_probability_with_ties():
    rng = np.random.default_rng(3)
    s = rng.integers(0, 6, 80).astype(float)  # many ties
    y = rng.random(80) < 0.4
    pos, neg = s[y], s[~y]
    brute = np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(pos, neg)])
    assert auroc(s, y) == pytest.approx(brute, abs=1e-12)
    assert auroc([1, 2, 3], [False, True, True]) == 1.0
    assert np.isnan(auroc([1, 2], [True, True]))


def test_threshold_keeps_the_asked_share_of_right_answers():
    rng = np.random.default_rng(4)
    s = rng.random(1000)
    y = rng.random(1000) < 0.7
    t = threshold_keeping(s, y, keep=0.99)
    assert np.mean(s[y] >= t) >= 0.99
    assert np.mean(s[y] >= np.nextafter(t, 1.0)) < 0.99  # and it is the largest such threshold


def test_calibration_roundtrip_and_validation():
    rows = [{"fit": f, "inlier_ratio": f / 2, "log_inliers": 3 + f} for f in np.linspace(0, 0.7, 40)]
    labels = [r["fit"] > 0.3 for r in rows]
    cal = fit_calibration(rows, labels)
    assert cal.auroc > 0.95 and cal.probability(rows[-1]) > cal.probability(rows[0])
    again = ConfidenceCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert again.probability(rows[20]) == pytest.approx(cal.probability(rows[20]))
    bad = cal.to_dict()
    bad["features"] = ["fit", "nonsense", "log_inliers"]
    with pytest.raises(ValueError, match="unknown features"):
        ConfidenceCalibration.from_dict(bad)
    with pytest.raises(ValueError, match="at least 2 right and 2 wrong"):
        fit_calibration(rows[:12], [True] * 12)


def test_overlapping_pairs_follow_the_kitti_rule():
    poses = np.tile(np.eye(4), (30, 1, 1))
    poses[:, 0, 3] = np.arange(30) * 1.8
    pairs = overlapping_pairs(poses, 10.0, stride=2)
    assert pairs[0] == (0, 5)  # 9.0 m: the last frame within 10 m
    assert all(b - a == 5 for a, b in pairs) and len(pairs) == 12


@pytest.fixture(scope="module")
def real00_stretch(kitti00):
    return kitti00(70, 30)


def test_calibrate_and_info_on_real_pairs(real00_stretch, shipped_model, tmp_path):
    """Real seq 00 pairs at 10 m (mostly right) and 30 m (little overlap: mostly wrong), both directions: the
    calibrated confidence separates them (cross-validated AUROC), the file loads with it, `rdmnet info` shows it."""
    out, report = tmp_path / "cal.pth", tmp_path / "cal.json"
    r = subprocess.run([sys.executable, "-m", "rdmnet_core.cli", "calibrate", str(shipped_model), "--sequence",
                        str(real00_stretch), "--distance", "10", "30", "--stride", "5", "--output", str(out),
                        "--json", str(report), "--device", "cpu", "--no-progress"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(report.read_text())
    rows = rep["rows"]
    assert {x["direction"] for x in rows} == {"forward", "backward"}
    right = [x for x in rows if x["right"]]
    wrong = [x for x in rows if not x["right"]]
    assert len(right) >= 4 and len(wrong) >= 2, (len(right), len(wrong))
    cal = rep["calibration"]
    assert cal["auroc"] >= 0.9, cal  # measured 1.0 on these pairs
    # The threshold keeps the asked share of the right answers of the set it was fitted on.
    assert np.mean([x["calibrated"] >= cal["threshold"] for x in right]) >= 0.99

    from rdmnet_core.registration import Registrar

    reg = Registrar.from_checkpoint(out, device="cpu")
    assert reg.confidence_threshold == pytest.approx(cal["threshold"])
    info = subprocess.run([sys.executable, "-m", "rdmnet_core.cli", "info", str(out)], capture_output=True,
                          text=True, timeout=120)
    assert info.returncode == 0 and "AUROC" in info.stdout and "sha256" in info.stdout, info.stdout
    shipped = subprocess.run([sys.executable, "-m", "rdmnet_core.cli", "info", "--json", str(shipped_model)],
                             capture_output=True, text=True, timeout=120)
    assert json.loads(shipped.stdout)["architecture"]["init_dim"] > 0


def test_engine_gates_network_answers_on_the_calibrated_threshold(real00_stretch, shipped_model):
    """A 1 s gap (3 scans dropped, ~11 m from the keyframe) on real scans: the network recovers it when its
    answer passes the threshold; with a threshold no answer can reach, no network answer is used (counted), and the
    gap is left to the classical global registration (KISS-Matcher), never to a gated network answer."""
    from rdmnet_core.odometry import SRC_RECOVERY, OdometryConfig, OdometryEngine
    from rdmnet_core.registration import Registrar
    from rdmnet_core.registration import RefineConfig, RefinedRegistrar, Refiner
    from rdmnet_core.sources.kitti import KittiSource

    scans = list(KittiSource(real00_stretch))
    sel = [scans[i] for i in (20, 21, 22, 26, 27)]
    base = Registrar.from_checkpoint(shipped_model, device="cpu")
    feats = dict(fit=0.5, inlier_ratio=0.3, log_inliers=5.0)

    def engine(threshold, **config):
        base.calibration = ConfidenceCalibration(features=["fit", "inlier_ratio", "log_inliers"],
                                                 weights=[1.0, 0.0, 0.0], bias=0.0, mean=[0.0] * 3, std=[1.0] * 3,
                                                 threshold=threshold)
        assert 0.0 < base.calibration.probability(feats) < 1.0
        return OdometryEngine(OdometryConfig(**config), RefinedRegistrar(base, Refiner(RefineConfig())))

    passing = engine(0.0)
    ests = [passing.process(s).estimate for s in sel]
    assert ests[3].pose_source == SRC_RECOVERY, ests[4].message
    gated = engine(1.01, recovery_global=False)
    ests = [gated.process(s).estimate for s in sel]
    assert ests[3].pose_source != SRC_RECOVERY
    assert gated.stats["recoveries"]["succeeded"] == 0 and gated.stats["recoveries"]["failed"] >= 1
    # With the global fallback (the default) the gated network still gives no answer: KISS-Matcher recovers the gap.
    gated = engine(1.01)
    ests = [gated.process(s).estimate for s in sel]
    won = gated.stats["global_recovery"]["won"]
    assert ests[3].pose_source == SRC_RECOVERY and won.get("kiss_matcher", 0) >= 1 and not won.get("network"), won

"""A calibrated confidence for the network's registrations: P(the answer is right | what the registration shows).

The network's raw confidence (inlier ratio of its own correspondences) cannot flag its typical failure: a repeated
structure one keyframe spacing away, or a pair registered in the direction it was not trained on, still yields tens
of self-consistent correspondences. What does flag it is the geometry of the whole clouds after the answer is
applied. So the score is a logistic model over three features, each computed by :class:`Registrar` on its own
voxelized input clouds:

* ``fit``:           fraction of source points within the fit radius of the reference after the answer
                     (:mod:`rdmnet_core.fit`, the engine's shared measure of fit),
* ``inlier_ratio``:  fine correspondences within ``inference.inlier_radius`` after the answer, over all of them,
* ``log_inliers``:   log(1 + number of those inliers).

``rdmnet calibrate`` fits the model on held-out pairs with ground truth (a pair is right when RRE < 5 deg and RTE
< 2 m, the registration-recall rule), reports its AUROC (cross-validated, so the figure is not the fit's own), and
stores the weights and the threshold that keeps 99 % of the right answers in the model file. With a calibration in
the file, ``Registration.confidence`` is that probability and the engine rejects network answers below the
threshold; without one it is the raw inlier-based score and nothing is gated.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

__all__ = ["FEATURES", "ConfidenceCalibration", "auroc", "calibration_from_meta", "feature_vector", "fit_calibration",
           "overlapping_pairs", "score_pairs", "summarize_rows", "threshold_keeping"]

FEATURES: Tuple[str, ...] = ("fit", "inlier_ratio", "log_inliers")


def feature_vector(scores: Mapping[str, float], names: Sequence[str] = FEATURES) -> np.ndarray:
    return np.array([float(scores.get(n, 0.0)) for n in names], dtype=np.float64)


@dataclass
class ConfidenceCalibration:
    """Logistic P(right) over standardized features; plain numbers only (stored in the model file as a dict)."""

    features: List[str]
    weights: List[float]
    bias: float
    mean: List[float]
    std: List[float]
    threshold: float                      # keeps ``keep`` of the right answers of the calibration set
    keep: float = 0.99
    auroc: float = float("nan")           # cross-validated on the calibration set
    auroc_in_sample: float = float("nan")
    feature_auroc: Dict[str, float] = field(default_factory=dict)  # each feature alone
    pairs: int = 0
    right: int = 0
    sets: List[str] = field(default_factory=list)

    def probability(self, scores: Mapping[str, float]) -> float:
        x = (feature_vector(scores, self.features) - np.asarray(self.mean)) / np.asarray(self.std)
        return float(_sigmoid(float(x @ np.asarray(self.weights)) + self.bias))

    def to_dict(self) -> Dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> "ConfidenceCalibration":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        cal = cls(**known)
        if len(cal.weights) != len(cal.features) or len(cal.mean) != len(cal.features) \
                or len(cal.std) != len(cal.features):
            raise ValueError("calibration: features, weights, mean and std must have the same length")
        if not all(np.isfinite(cal.weights)) or not np.isfinite(cal.bias) or not all(s > 0 for s in cal.std):
            raise ValueError("calibration: weights must be finite and std > 0")
        unknown = set(cal.features) - set(FEATURES)
        if unknown:
            raise ValueError(f"calibration: unknown features {sorted(unknown)} (known: {FEATURES})")
        return cal


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -60.0, 60.0)))


def auroc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """Area under the ROC curve: P(score of a right answer > score of a wrong one), ties counting one half
    (the Mann-Whitney statistic from mid-ranks). NaN when one class is empty."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, dtype=bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    i = 0
    while i < len(s):  # mid-ranks of tied runs
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def threshold_keeping(scores: Sequence[float], labels: Sequence[bool], keep: float = 0.99) -> float:
    """The largest threshold t with score >= t for at least ``keep`` of the right answers."""
    right = np.sort(np.asarray(scores, dtype=np.float64)[np.asarray(labels, bool)])
    if len(right) == 0:
        return 0.0
    k = int(np.floor((1.0 - keep) * len(right)))  # this many right answers may fall below
    return float(right[min(k, len(right) - 1)])


def _logistic(X: np.ndarray, y: np.ndarray, l2: float, iterations: int = 50) -> Tuple[np.ndarray, float]:
    """Newton's method on the L2-regularized log-likelihood (bias unregularized); X standardized."""
    n, d = X.shape
    A = np.hstack([X, np.ones((n, 1))])
    w = np.zeros(d + 1)
    reg = np.full(d + 1, l2)
    reg[-1] = 0.0
    for _ in range(iterations):
        p = _sigmoid(A @ w)
        g = A.T @ (p - y) + reg * w
        H = (A * (p * (1 - p))[:, None]).T @ A + np.diag(reg) + 1e-9 * np.eye(d + 1)
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w[:-1], float(w[-1])


def _standardize(X: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    mean = X.mean(axis=0)
    std = X.std(axis=0)
    return mean, np.where(std > 1e-9, std, 1.0)


def fit_calibration(rows: Sequence[Mapping[str, float]], labels: Sequence[bool], keep: float = 0.99,
                    l2: float = 1.0, folds: int = 5, seed: int = 0, sets: Sequence[str] = ()) -> ConfidenceCalibration:
    """Fit the logistic confidence on ``rows`` (feature dicts) with ``labels`` (right / wrong); the AUROC is from
    ``folds``-fold cross-validation (each pair scored by a model that did not see it)."""
    X = np.stack([feature_vector(r) for r in rows])
    y = np.asarray(labels, dtype=np.float64)
    if len(y) < 10 or y.sum() < 2 or (1 - y).sum() < 2:
        raise ValueError(f"calibration needs >= 10 pairs with at least 2 right and 2 wrong answers; got {len(y)} "
                         f"pairs, {int(y.sum())} right")
    mean, std = _standardize(X)
    w, b = _logistic((X - mean) / std, y, l2)
    p_in = _sigmoid(((X - mean) / std) @ w + b)
    # Cross-validated scores: stratified folds, the standardization refitted on each training part.
    rng = np.random.default_rng(seed)
    fold = np.empty(len(y), int)
    for cls in (0.0, 1.0):
        idx = np.flatnonzero(y == cls)
        fold[rng.permutation(idx)] = np.arange(len(idx)) % folds
    p_cv = np.empty(len(y))
    for f in range(folds):
        test = fold == f
        if not test.any():
            continue
        tr = ~test
        m_f, s_f = _standardize(X[tr])
        w_f, b_f = _logistic((X[tr] - m_f) / s_f, y[tr], l2)
        p_cv[test] = _sigmoid(((X[test] - m_f) / s_f) @ w_f + b_f)
    labels_b = y.astype(bool)
    return ConfidenceCalibration(
        features=list(FEATURES), weights=[float(v) for v in w], bias=b, mean=[float(v) for v in mean],
        std=[float(v) for v in std], threshold=threshold_keeping(p_in, labels_b, keep), keep=keep,
        auroc=auroc(p_cv, labels_b), auroc_in_sample=auroc(p_in, labels_b),
        feature_auroc={n: auroc(X[:, i], labels_b) for i, n in enumerate(FEATURES)},
        pairs=int(len(y)), right=int(y.sum()), sets=list(sets))


def calibration_from_meta(meta: Mapping) -> Optional[ConfidenceCalibration]:
    """The calibration stored in a model file's metadata (``read_checkpoint(...).meta``), or None."""
    d = meta.get("calibration") if meta else None
    return ConfidenceCalibration.from_dict(d) if d else None


# ---------------------------------------------------------------------------------------------------- pair sets
def overlapping_pairs(poses: np.ndarray, distance: float, stride: int = 1, window: int = 100
                      ) -> List[Tuple[int, int]]:
    """(earlier, later) pairs by the KITTI rule (the last frame within ``distance`` of the start, within
    ``window`` frames), started at every ``stride``-th frame instead of chained: more pairs from a short log."""
    pos = np.asarray(poses, np.float64)[:, :3, 3]
    out: List[Tuple[int, int]] = []
    for c in range(0, len(pos), max(1, int(stride))):
        d = np.linalg.norm(pos[c:c + window] - pos[c], axis=1)
        far = np.flatnonzero(d > distance)
        if len(far) and far[0] - 1 > 0:
            out.append((c, c + int(far[0]) - 1))
    return out


RIGHT_RRE_DEG = 5.0  # the registration-recall rule of the paper's KITTI protocol
RIGHT_RTE_M = 2.0


def score_pairs(scans: Sequence, gt_poses: np.ndarray, pairs: Sequence[Tuple[int, int]], registrar,
                set_name: str = "", progress: bool = False) -> List[Dict]:
    """Register each pair with ``registrar`` (no initial guess) and return one row per pair: the quality
    features, the errors against the ground truth and whether the answer is right (RRE < 5 deg, RTE < 2 m).
    ``pairs`` are (src, ref) positions in ``scans`` / ``gt_poses`` (the sensor poses in one world frame)."""
    from .evaluation import pose_error

    rows: List[Dict] = []
    it = pairs
    if progress:
        from tqdm import tqdm

        it = tqdm(pairs, desc=f"pairs {set_name}".strip(), unit="pair")
    for a, b in it:
        reg = registrar.register(scans[a].points, scans[b].points)
        T_gt = np.linalg.inv(gt_poses[b]) @ gt_poses[a]  # src -> ref
        T = np.asarray(reg.transform, np.float64)
        ok = bool(reg.success and np.isfinite(T).all())
        rre, rte = pose_error(T, T_gt) if ok else (float("inf"), float("inf"))
        rows.append({"set": set_name, "src": int(a), "ref": int(b), "direction": "forward" if a < b else "backward",
                     "distance_m": float(np.linalg.norm(T_gt[:3, 3])), "success": ok, "rre_deg": float(rre),
                     "rte_m": float(rte), "right": bool(ok and rre < RIGHT_RRE_DEG and rte < RIGHT_RTE_M),
                     "confidence": float(reg.confidence), "scores": {k: float(v) for k, v in reg.scores.items()},
                     "seconds": float(reg.timings.get("total", 0.0))})
    return rows


def summarize_rows(rows: Sequence[Mapping]) -> Dict[str, float]:
    """RR and mean RRE / RTE over the right answers (the paper's convention), per set and direction."""
    out: Dict[str, float] = {"pairs": len(rows)}
    if not rows:
        return out
    right = [r for r in rows if r["right"]]
    out["rr"] = len(right) / len(rows)
    out["rre_deg"] = float(np.mean([r["rre_deg"] for r in right])) if right else float("nan")
    out["rte_m"] = float(np.mean([r["rte_m"] for r in right])) if right else float("nan")
    return out

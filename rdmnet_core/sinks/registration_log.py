"""The per-estimate registration log of a replay (``registrations.csv``) and its reader."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

from ..types import OdometryEstimate


class RegistrationLogSink:
    """Streams one CSV row per estimate: status, keyframe it was registered against, quality, timings and the
    LiDAR-frame scan-to-keyframe transform (refined and, when refinement ran, the registrar's own seed).

    The keyframe column is the estimate's own ``keyframe_stamp_ns`` (the engine says which keyframe it registered
    against: recovery may use an older buffered one), so pair metrics against ground truth can be computed afterwards.
    """

    COLUMNS = ["stamp_ns", "scan_index", "status", "is_keyframe", "keyframe_stamp_ns", "num_inliers", "confidence",
               "registration_ms"] + [f"t{i}" for i in range(12)] + [f"seed{i}" for i in range(12)] + \
              ["pose_source", "fit", "degraded_reason", "message"]

    def __init__(self, path) -> None:
        self.path = Path(path)
        self._fh = open(self.path, "w", encoding="utf-8", newline="")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(self.COLUMNS)

    def write(self, est: OdometryEstimate) -> None:
        reg = est.registration
        row: List[Any] = [est.stamp_ns, est.scan_index, est.status.value, int(est.is_keyframe), est.keyframe_stamp_ns]
        if reg is not None:
            row += [reg.num_inliers, f"{reg.confidence:.6f}", f"{1e3 * sum(reg.timings.values()):.3f}"]
            row += [f"{v:.9e}" for v in np.asarray(reg.transform)[:3, :4].ravel()]
            seed = reg.seed_transform
            row += [f"{v:.9e}" for v in np.asarray(seed)[:3, :4].ravel()] if seed is not None else [""] * 12
        else:
            row += ["", "", ""] + [""] * 24
        row += [est.pose_source, "" if not np.isfinite(est.fit) else f"{est.fit:.4f}", est.degraded_reason,
                est.message]
        self._csv.writerow(row)

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def read_registration_log(path) -> Dict[str, np.ndarray]:
    """Columns of a :class:`RegistrationLogSink` file, one entry per estimate: stamps, keyframe stamps (-1 for the
    first scan), status, (N,4,4) transforms and seeds (NaN where absent), ``has_registration`` mask."""
    with open(path, "r", encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))

    def mats(prefix: str) -> np.ndarray:
        out = np.full((len(rows), 4, 4), np.nan)
        for k, r in enumerate(rows):
            if r[f"{prefix}0"] != "":
                out[k, :3, :4] = np.array([float(r[f"{prefix}{i}"]) for i in range(12)]).reshape(3, 4)
                out[k, 3] = [0, 0, 0, 1]
        return out

    return {
        "stamp_ns": np.array([int(r["stamp_ns"]) for r in rows], np.int64),
        "keyframe_stamp_ns": np.array([int(r["keyframe_stamp_ns"]) for r in rows], np.int64),
        "status": np.array([r["status"] for r in rows], dtype=str),
        "is_keyframe": np.array([r["is_keyframe"] == "1" for r in rows], bool),
        "has_registration": np.array([r["t0"] != "" for r in rows], bool),
        "transform": mats("t"),
        "seed": mats("seed"),
    }

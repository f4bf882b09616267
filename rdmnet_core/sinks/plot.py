"""trajectory.png: the estimated trajectory against ground truth (matplotlib, headless Agg backend)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import numpy as np


def plot_trajectory(path, est_poses: np.ndarray, gt_poses: Optional[np.ndarray] = None, *,
                    est_stamps_ns: Optional[np.ndarray] = None, degraded: Optional[np.ndarray] = None,
                    keyframes: Optional[np.ndarray] = None, title: str = "",
                    figsize: Tuple[float, float] = (11.0, 5.0)) -> Path:
    """Top view (x forward, y left, REP-103) of ``est_poses`` (N,4,4) and optional ``gt_poses`` (M,4,4), both
    relative to their first pose; a second panel shows height (or, with ground truth of the same length, the
    translation error) along the path. ``degraded`` / ``keyframes``: boolean masks over the estimates."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # object API: no global pyplot state, safe in threads

    est = np.asarray(est_poses, np.float64).reshape(-1, 4, 4)
    fig = Figure(figsize=figsize, dpi=110)
    ax, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.6, 1]})
    if gt_poses is not None and len(gt_poses):
        gt = np.asarray(gt_poses, np.float64).reshape(-1, 4, 4)
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], "-", color="0.3", lw=2.0, label="ground truth")
    else:
        gt = None
    if len(est):
        ax.plot(est[:, 0, 3], est[:, 1, 3], "-", color="tab:blue", lw=1.2, label="estimate")
        if keyframes is not None and np.any(keyframes):
            k = np.asarray(keyframes, bool)
            ax.plot(est[k, 0, 3], est[k, 1, 3], "o", ms=3.5, mfc="none", color="tab:blue", label="keyframes")
        if degraded is not None and np.any(degraded):
            d = np.asarray(degraded, bool)
            ax.plot(est[d, 0, 3], est[d, 1, 3], "x", ms=5, color="tab:red", label="degraded")
        ax.plot(est[:1, 0, 3], est[:1, 1, 3], "k^", ms=6, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "trajectory (top view)", fontsize=10)

    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1))]) \
        if len(est) else np.zeros(0)
    if gt is not None and len(gt) == len(est) and len(est):
        err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
        ax2.plot(dist, err, color="tab:red")
        ax2.set_ylabel("translation error [m] (unaligned)")
    else:
        ax2.plot(dist, est[:, 2, 3] if len(est) else [], color="tab:blue", label="estimate")
        ax2.set_ylabel("z [m]")
    ax2.set_xlabel("distance travelled [m]")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path

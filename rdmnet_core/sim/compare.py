"""Side-by-side statistics of real and simulated scans: points per ring, range histogram, normal orientation.

KITTI ``.bin`` files have no ring field, so both real and simulated scans get their ring estimated the same way:
the nominal beam whose elevation is nearest to the point's elevation angle.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .sensors import SensorModel

RANGE_BINS = np.concatenate([np.arange(0.0, 20.0, 1.0), np.arange(20.0, 60.0, 4.0), np.arange(60.0, 130.0, 10.0)])
NZ_BINS = np.linspace(0.0, 1.0, 21)


def estimate_rings(points: np.ndarray, sensor: SensorModel) -> np.ndarray:
    el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    beams = np.asarray(sensor.elevations_deg)[::-1]  # ascending
    k = np.clip(np.searchsorted(beams, el), 1, len(beams) - 1)
    nearer_low = (el - beams[k - 1]) < (beams[k] - el)
    asc = np.where(nearer_low, k - 1, k)
    return (len(beams) - 1 - asc).astype(np.int64)  # ring 0 = top beam


def normal_verticality(points: np.ndarray, k: int = 12, max_points: int = 30000, seed: int = 0) -> np.ndarray:
    """|n_z| of PCA normals (k nearest neighbours) at up to ``max_points`` random points: 1 = ground, 0 = wall."""
    rng = np.random.default_rng(seed)
    q = points if len(points) <= max_points else points[rng.choice(len(points), max_points, replace=False)]
    _, nn = cKDTree(points).query(q, k=k)
    nb = points[nn] - points[nn].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    return np.abs(vecs[:, 2, 0])  # eigenvector of the smallest eigenvalue, z component


@dataclass
class ScanStats:
    num_points: float
    ring_counts: np.ndarray  # (B,) mean points per estimated ring
    range_hist: np.ndarray  # density over RANGE_BINS
    nz_hist: np.ndarray  # density over NZ_BINS
    median_range: float


def scan_stats(scans: Sequence[np.ndarray], sensor: SensorModel) -> ScanStats:
    rings, ranges, nz = [], [], []
    for p in scans:
        p = np.asarray(p, dtype=np.float64)[:, :3]
        rings.append(np.bincount(estimate_rings(p, sensor), minlength=sensor.num_beams))
        ranges.append(np.linalg.norm(p, axis=1))
        nz.append(normal_verticality(p))
    r = np.concatenate(ranges)
    return ScanStats(float(np.mean([len(p) for p in scans])), np.mean(rings, axis=0),
                     np.histogram(r, RANGE_BINS, density=True)[0],
                     np.histogram(np.concatenate(nz), NZ_BINS, density=True)[0], float(np.median(r)))


def plot_comparison(real: List[np.ndarray], sim: List[np.ndarray], sensor: SensorModel, path,
                    real_label: str = "real", sim_label: str = "simulated") -> Dict[str, ScanStats]:
    """Figure at ``path``; scans are (N, 3) points or (N, 4) with intensity (then an intensity histogram too)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = scan_stats(real, sensor), scan_stats(sim, sensor)
    with_intensity = real[0].shape[1] > 3 and sim[0].shape[1] > 3
    fig = plt.figure(figsize=(20 if with_intensity else 15, 8.4))
    grid = fig.add_gridspec(2, 4 if with_intensity else 3)
    rng = np.random.default_rng(0)
    for col, (scan, name) in enumerate(((real[0], real_label), (sim[0], sim_label))):
        ax = fig.add_subplot(grid[0, col])
        p = scan if len(scan) < 40000 else scan[rng.choice(len(scan), 40000, replace=False)]
        ax.scatter(p[:, 0], p[:, 1], s=0.15, c=np.clip(p[:, 2], -2.5, 3.0), cmap="viridis", rasterized=True,
                   linewidths=0)
        ax.set(xlim=(-45, 45), ylim=(-45, 45), aspect="equal", title=f"{name}: {len(scan)} points (top view, z colour)",
               xlabel="x [m]", ylabel="y [m]")
    ax = fig.add_subplot(grid[0, 2])
    ax.plot(a.ring_counts, label=real_label)
    ax.plot(b.ring_counts, label=sim_label)
    ax.set(title="points per ring (ring from elevation)", xlabel="ring (0 = top beam)", ylabel="points")
    ax.legend()
    ax = fig.add_subplot(grid[1, 0])
    centres = 0.5 * (RANGE_BINS[1:] + RANGE_BINS[:-1])
    ax.semilogy(centres, a.range_hist, "o-", ms=3, label=f"{real_label} (median {a.median_range:.1f} m)")
    ax.semilogy(centres, b.range_hist, "o-", ms=3, label=f"{sim_label} (median {b.median_range:.1f} m)")
    ax.set(title="range histogram", xlabel="range [m]", ylabel="density")
    ax.legend()
    ax = fig.add_subplot(grid[1, 1])
    c = 0.5 * (NZ_BINS[1:] + NZ_BINS[:-1])
    ax.bar(c - 0.012, a.nz_hist, width=0.024, label=real_label)
    ax.bar(c + 0.012, b.nz_hist, width=0.024, label=sim_label)
    ax.set(title="|normal z| (0 = vertical wall, 1 = ground)", xlabel="|n_z|", ylabel="density")
    ax.legend()
    ax = fig.add_subplot(grid[1, 2])
    for scan, name in ((real[0], real_label), (sim[0], sim_label)):
        el = np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1])))
        ax.hist(el, bins=np.arange(-26, 4, 0.25), histtype="step", label=name)
    ax.set(title="elevation angle histogram", xlabel="elevation [deg]", ylabel="points")
    ax.legend()
    if with_intensity:
        ax = fig.add_subplot(grid[:, 3])
        for scans, name in ((real, real_label), (sim, sim_label)):
            ax.hist(np.concatenate([s[:, 3] for s in scans]), bins=np.linspace(0, 1, 51), histtype="step",
                    density=True, label=name)
        ax.set(title="intensity histogram", xlabel="intensity", ylabel="density")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=62)
    plt.close(fig)
    return {"real": a, "sim": b}

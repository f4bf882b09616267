"""Road and terrain surface: a heightfield built along the driven path, intersected by Newton iterations.

The road follows the path's own elevation (the vehicle drives on it, the LiDAR ``sensor_height`` above), with a
2 % crown towards the kerbs; beyond the sidewalks the terrain undulates gently. Fine roughness (~1.5 cm) is added
at the hit point along the ray so that ground points carry real surface noise, not only range noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .primitives import GROUND


def value_noise(xy: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth pseudo-random field in [-1, 1] with feature size ``scale`` [m]; deterministic per seed."""
    g = xy / scale
    i = np.floor(g).astype(np.int64)
    f = g - i
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: continuous gradient across lattice cells

    def lattice(ix, iy):
        h = (ix * 73856093) ^ (iy * 19349663) ^ (seed * 83492791 + 0x5BD1E995)
        h = (h ^ (h >> 13)) * 0x5BD1E995
        return ((h ^ (h >> 15)) & 0xFFFFFF).astype(np.float64) / float(0x7FFFFF) - 1.0

    x0, y0 = i[..., 0], i[..., 1]
    v00, v10, v01, v11 = lattice(x0, y0), lattice(x0 + 1, y0), lattice(x0, y0 + 1), lattice(x0 + 1, y0 + 1)
    fx, fy = f[..., 0], f[..., 1]
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


@dataclass
class RoadPath:
    """The driven path resampled every ``step`` metres of arc length (plus run-in / run-out)."""

    xy: np.ndarray  # (S, 2)
    z_road: np.ndarray  # (S,) road surface height under the path
    heading: np.ndarray  # (S,) yaw of the tangent
    s: np.ndarray  # (S,) arc length
    hw_left: np.ndarray  # (S,) road half-width to the left / right of the path
    hw_right: np.ndarray
    sidewalk_left: np.ndarray  # (S,) sidewalk widths
    sidewalk_right: np.ndarray
    curb_height: np.ndarray  # (S,)
    parking_left: np.ndarray  # (S,) bool: a parking lane (inside hw) on that side
    parking_right: np.ndarray
    revisit: np.ndarray = None  # (S,) bool: driven before on this run (the first pass built the roadside)

    def tree(self) -> cKDTree:
        return cKDTree(self.xy)

    def lateral(self, points_xy: np.ndarray, tree: cKDTree = None):
        """(nearest sample index, signed lateral offset (left > 0), along-track offset) of 2D points."""
        tree = tree or self.tree()
        _, j = tree.query(points_xy)
        d = points_xy - self.xy[j]
        c, s = np.cos(self.heading[j]), np.sin(self.heading[j])
        return j, c * d[:, 1] - s * d[:, 0], c * d[:, 0] + s * d[:, 1]


class Ground:
    """Bilinear heightfield (world frame) with per-cell road attributes for intensity (markings, asphalt)."""

    def __init__(self, path: RoadPath, seed: int, margin: float = 140.0, resolution: float = 1.0,
                 terrain_amplitude: float = 1.5, roughness: float = 0.015, crown: float = 0.02,
                 offroad_roughness: float = 0.05) -> None:
        self.seed = int(seed)
        self.res = float(resolution)
        self.roughness = float(roughness)
        self.offroad_roughness = float(offroad_roughness)
        # Grid nodes on multiples of the resolution: overlapping spans of a path get identical heights.
        lo = np.floor((path.xy.min(axis=0) - margin) / self.res) * self.res
        hi = path.xy.max(axis=0) + margin
        self.origin = lo
        nx, ny = (np.ceil((hi - lo) / self.res).astype(int) + 1)
        gx, gy = np.meshgrid(lo[0] + self.res * np.arange(nx), lo[1] + self.res * np.arange(ny), indexing="ij")
        cells = np.column_stack([gx.ravel(), gy.ravel()])
        j, lat, along = path.lateral(cells)
        grade = np.gradient(path.z_road, path.s) if len(path.s) > 1 else np.zeros(1)
        left = lat > 0
        hw = np.where(left, path.hw_left[j], path.hw_right[j])
        sw = np.where(left, path.sidewalk_left[j], path.sidewalk_right[j])
        h = path.z_road[j] + along * grade[j] - crown * np.minimum(np.abs(lat), hw)  # crowned road
        # Beyond the sidewalks: gentle undulation growing with distance from the road (embankments, hills).
        ramp = np.clip((np.abs(lat) - hw - sw - 4.0) / 40.0, 0.0, 1.0)
        hills = 0.6 * value_noise(cells, 45.0, self.seed + 1) + 0.4 * value_noise(cells, 17.0, self.seed + 2)
        h = h + ramp * terrain_amplitude * hills
        self.height = h.reshape(nx, ny)
        self.lat = lat.reshape(nx, ny).astype(np.float32)
        self.along_s = (path.s[j] + along).reshape(nx, ny).astype(np.float32)
        self.hw = np.where(left, path.hw_left[j], -path.hw_right[j]).reshape(nx, ny).astype(np.float32)

    # -- heightfield evaluation ------------------------------------------------------------------------------
    def _cell(self, xy: np.ndarray):
        gx = (xy[:, 0] - self.origin[0]) * (1.0 / self.res)
        gy = (xy[:, 1] - self.origin[1]) * (1.0 / self.res)
        nx, ny = self.height.shape
        ix = np.minimum(np.maximum(gx.astype(np.int64), 0), nx - 2)  # rays stay inside: grid has a margin
        iy = np.minimum(np.maximum(gy.astype(np.int64), 0), ny - 2)
        fx = np.minimum(np.maximum(gx - ix, 0.0), 1.0)
        fy = np.minimum(np.maximum(gy - iy, 0.0), 1.0)
        return ix, iy, fx, fy

    def height_and_gradient(self, xy: np.ndarray):
        ix, iy, fx, fy = self._cell(xy)
        H = self.height
        h00, h10, h01, h11 = H[ix, iy], H[ix + 1, iy], H[ix, iy + 1], H[ix + 1, iy + 1]
        h = (h00 * (1 - fx) + h10 * fx) * (1 - fy) + (h01 * (1 - fx) + h11 * fx) * fy
        gx = ((h10 - h00) * (1 - fy) + (h11 - h01) * fy) / self.res
        gy = ((h01 - h00) * (1 - fx) + (h11 - h10) * fx) / self.res
        return h, gx, gy

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        return self.height_and_gradient(np.atleast_2d(xy))[0]

    def _nearest(self, grid: np.ndarray, xy: np.ndarray) -> np.ndarray:
        ix, iy, fx, fy = self._cell(xy)
        return grid[ix + (fx > 0.5), iy + (fy > 0.5)]

    # -- ray casting -----------------------------------------------------------------------------------------
    def intersect(self, origins: np.ndarray, dirs: np.ndarray, max_range: float, iterations: int = 2):
        """Ray parameter t of the first ground hit (inf: none) and the surface normal, for (N, 3) rays."""
        n = len(dirs)
        o_xy = origins[:, :2]
        h, gx, gy = self.height_and_gradient(o_xy)
        slope = dirs[:, 2] - gx * dirs[:, 0] - gy * dirs[:, 1]
        t = np.full(n, np.inf)
        down = slope < -1e-6
        t[down] = (h[down] - origins[down, 2]) / slope[down]
        live = np.flatnonzero(down & (t > 0) & (t < max_range * 1.2))
        tl = t[live]
        for _ in range(iterations):
            p = origins[live] + tl[:, None] * dirs[live]
            hh, gx, gy = self.height_and_gradient(p[:, :2])
            fprime = dirs[live, 2] - gx * dirs[live, 0] - gy * dirs[live, 1]
            f = p[:, 2] - hh
            ok = fprime < -1e-6
            tl = np.where(ok, tl - f / np.where(ok, fprime, -1.0), tl)
        p = origins[live] + tl[:, None] * dirs[live]
        hh, gx, gy = self.height_and_gradient(p[:, :2])
        fprime = dirs[live, 2] - gx * dirs[live, 0] - gy * dirs[live, 1]
        converged = (np.abs(p[:, 2] - hh) < 0.02) & (fprime < -1e-6)
        # Surface roughness: move the hit along the ray to where the rough surface is (bounded at grazing angles).
        # Asphalt is smooth; verges, grass and gravel are not.
        on_road = np.abs(self._nearest(self.lat, p[:, :2])) < np.abs(self._nearest(self.hw, p[:, :2]))
        dh = np.where(on_road, self.roughness * value_noise(p[:, :2], 0.35, self.seed + 7),
                      self.offroad_roughness * value_noise(p[:, :2], 0.2, self.seed + 8))
        tl = tl + np.clip(dh / np.where(fprime < -1e-6, fprime, -1.0), -0.2, 0.2)
        good = converged & (tl > 0) & (tl <= max_range)
        t[:] = np.inf
        t[live[good]] = tl[good]
        normals = np.zeros((n, 3))
        nrm = np.column_stack([-gx, -gy, np.ones_like(gx)])
        normals[live] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        return t, normals

    def reflectivity(self, xy: np.ndarray) -> np.ndarray:
        """Asphalt (patchy, dark), lane markings (bright), off-road gravel/grass."""
        lat = self._nearest(self.lat, xy).astype(np.float64)
        hw = self._nearest(self.hw, xy).astype(np.float64)
        s = self._nearest(self.along_s, xy).astype(np.float64)
        on_road = np.abs(lat) < np.abs(hw)
        refl = np.where(on_road, 0.26, 0.34) + 0.05 * value_noise(xy, 2.5, self.seed + 3)
        edge_line = on_road & (np.abs(np.abs(lat) - (np.abs(hw) - 0.35)) < 0.07)
        lane_line = on_road & (np.abs(lat - 1.8) < 0.07) & (np.mod(s, 9.0) < 3.0) & (hw > 4.5)
        return np.where(edge_line | lane_line, 0.75, refl)

    label = GROUND

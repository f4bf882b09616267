"""Batched ray casting of a spinning LiDAR sweep against the analytic scene (numpy, no per-ray Python loops).

Testing all ~130k rays against every primitive is wasteful: a primitive covers a small window of the sensor's
(ring, column) grid. For each primitive near the sensor we bound its azimuth and elevation as seen from the
sweep's reference origin (widened by the sweep's own motion and the sensor's tilt), expand exactly those
(primitive, ray) pairs, intersect them in float32 and keep the nearest hit per ray with a scatter-min. The
result is exact: ``brute_force=True`` tests every pair and the tests check that both agree.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np

from .primitives import GROUND
from .scene import Scene
from .sensors import SensorModel

_BOX, _CYL, _ELL = 0, 1, 2


@dataclass
class Hits:
    """Per ray (ring-major, R = B * C): range along the ray (inf: no return), surface normal, material."""

    t: np.ndarray  # (R,) float64
    normal: np.ndarray  # (R, 3) float64, world frame, unit
    reflectivity: np.ndarray  # (R,)
    label: np.ndarray  # (R,) int16, -1 for no return
    dirs: np.ndarray = None  # (R, 3) world-frame ray directions
    num_pairs: int = 0  # (primitive, ray) pairs tested, for benchmarks


def hash_uniform(a: np.ndarray, b: np.ndarray, salt: int) -> np.ndarray:
    """Two uniforms in [0, 1) per (a, b) pair from an integer hash: the same pair always gets the same draw,
    whatever other pairs are tested, so culled and brute-force casting agree exactly on vegetation."""
    with np.errstate(over="ignore"):
        h = (a.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (b.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F))
        h ^= np.uint64(salt & 0xFFFFFFFFFFFF)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
    u1 = (h >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24)
    u2 = ((h >> np.uint64(16)) & np.uint64(0xFFFFFF)).astype(np.float32) / np.float32(1 << 24)
    return u1, u2


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


class RayCaster:
    def __init__(self, scene: Scene, sensor: SensorModel, max_pairs_per_chunk: int = 1_500_000) -> None:
        self.scene, self.sensor = scene, sensor
        self.local_dirs = sensor.directions(actual=True)  # (B, C, 3) as really fired
        self.el = sensor.elevations()
        self.z_off = sensor.z_offsets()
        self.chunk = int(max_pairs_per_chunk)
        b, c, e = scene.boxes, scene.cylinders, scene.ellipsoids
        self._centers = [b.center, c.bound_center(), e.center]
        self._radii = [b.bound_radius(), c.bound_radius(), e.bound_radius()]

    # -- angular windows ---------------------------------------------------------------------------------------
    def _windows(self, kind: int, idx: np.ndarray, o: np.ndarray, yaw_s: float):
        """(az_centre, az_half, full, rho_min, rho_max, z_lo, z_hi) of primitives ``idx`` in the levelled frame."""
        s = self.scene
        if kind == _BOX:
            c, h, yaw = s.boxes.center[idx], s.boxes.half[idx], s.boxes.yaw[idx]
            cy, sy = np.cos(yaw), np.sin(yaw)
            sx = np.array([1, 1, -1, -1])[None, :]
            sg = np.array([1, -1, 1, -1])[None, :]
            cx = c[:, None, 0] + sx * h[:, None, 0] * cy[:, None] - sg * h[:, None, 1] * sy[:, None] - o[0]
            cyy = c[:, None, 1] + sx * h[:, None, 0] * sy[:, None] + sg * h[:, None, 1] * cy[:, None] - o[1]
            rel = c[:, :2] - o[:2]
            az_c = np.arctan2(rel[:, 1], rel[:, 0])
            d = _wrap(np.arctan2(cyy, cx) - az_c[:, None])
            lo, hi = d.min(axis=1), d.max(axis=1)
            az_mid, az_half = az_c + 0.5 * (lo + hi), 0.5 * (hi - lo)
            # Distance from the sensor axis to the footprint rectangle (0 inside it).
            qx = np.abs(cy * -rel[:, 0] + sy * -rel[:, 1])
            qy = np.abs(-sy * -rel[:, 0] + cy * -rel[:, 1])
            rho_min = np.hypot(np.maximum(qx - h[:, 0], 0), np.maximum(qy - h[:, 1], 0))
            rho_max = np.sqrt(cx ** 2 + cyy ** 2).max(axis=1)
            z_lo, z_hi = c[:, 2] - h[:, 2] - o[2], c[:, 2] + h[:, 2] - o[2]
        else:
            if kind == _CYL:
                cxy, r = s.cylinders.center[idx], s.cylinders.radius[idx]
                z_lo, z_hi = s.cylinders.z0[idx] - o[2], s.cylinders.z1[idx] - o[2]
            else:
                cxy, r = s.ellipsoids.center[idx, :2], s.ellipsoids.radii[idx, :2].max(axis=1)
                z_lo = s.ellipsoids.center[idx, 2] - s.ellipsoids.radii[idx, 2] - o[2]
                z_hi = s.ellipsoids.center[idx, 2] + s.ellipsoids.radii[idx, 2] - o[2]
            rel = cxy - o[:2]
            dist = np.hypot(rel[:, 0], rel[:, 1])
            az_mid = np.arctan2(rel[:, 1], rel[:, 0])
            az_half = np.arcsin(np.clip(r / np.maximum(dist, 1e-9), 0.0, 1.0))
            rho_min, rho_max = np.maximum(dist - r, 0.0), dist + r
        return az_mid - yaw_s, az_half, rho_min, rho_max, z_lo, z_hi

    def _pairs(self, kind: int, idx: np.ndarray, o: np.ndarray, yaw_s: float, slack: float, delta: float,
               brute_force: bool):
        """Index window per primitive: (column start, column count, beam start, beam count, distance bound)."""
        B, C = self.sensor.num_beams, self.sensor.num_columns
        n = len(idx)
        if brute_force:
            return np.zeros(n, np.int64), np.full(n, C), np.zeros(n, np.int64), np.full(n, B), np.zeros(n)
        az, half, rho_min, rho_max, z_lo, z_hi = self._windows(kind, idx, o, yaw_s)
        rho_min = rho_min - delta
        dmin = np.maximum(rho_min, 0.0)  # no ray origin is closer to the primitive than this (horizontal bound)
        full = rho_min <= 0.05
        rho_min = np.maximum(rho_min, 0.05)
        half = half + np.arcsin(np.clip(delta / rho_min, 0.0, 1.0)) + slack * 1.6 + 1.5 * self.sensor.azimuth_step
        full |= half >= np.pi
        z_hi, z_lo = z_hi + delta, z_lo - delta
        el_hi = np.arctan2(z_hi, np.where(z_hi > 0, rho_min, rho_max)) + slack + 1e-3
        el_lo = np.arctan2(z_lo, np.where(z_lo < 0, rho_min, rho_max)) - slack - 1e-3
        el_hi = np.where(full, np.pi / 2, el_hi)
        el_lo = np.where(full, -np.pi / 2, el_lo)
        step = self.sensor.azimuth_step
        c0 = np.ceil((np.pi - (az + half)) / step - 0.5).astype(np.int64)
        c1 = np.floor((np.pi - (az - half)) / step - 0.5).astype(np.int64)
        ncol = np.where(full, C, np.clip(c1 - c0 + 1, 0, C))
        c0 = np.where(full, 0, np.mod(c0, C))
        neg = -self.el  # ascending
        b0 = np.searchsorted(neg, -el_hi, side="left")
        b1 = np.searchsorted(neg, -el_lo, side="right")
        return c0, ncol, b0, np.maximum(b1 - b0, 0), dmin

    # -- intersections (float32, local coordinates) --------------------------------------------------------------
    def _intersect(self, kind, prim, ray, o, d, local_shift, salt):
        s = self.scene
        if kind == _BOX:
            c = (s.boxes.center[prim] - local_shift).astype(np.float32)
            h = s.boxes.half[prim].astype(np.float32)
            yaw = s.boxes.yaw[prim]
            cy, sy = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
            p = o - c
            px, py = cy * p[:, 0] + sy * p[:, 1], -sy * p[:, 0] + cy * p[:, 1]
            dx, dy = cy * d[:, 0] + sy * d[:, 1], -sy * d[:, 0] + cy * d[:, 1]
            tmin = np.full(len(prim), -np.inf, np.float32)
            tmax = np.full(len(prim), np.inf, np.float32)
            for pa, da, ha in ((px, dx, h[:, 0]), (py, dy, h[:, 1]), (p[:, 2], d[:, 2], h[:, 2])):
                inv = 1.0 / np.where(np.abs(da) < 1e-9, np.float32(1e-9), da)
                t1, t2 = (-ha - pa) * inv, (ha - pa) * inv
                tmin = np.maximum(tmin, np.minimum(t1, t2))
                tmax = np.minimum(tmax, np.maximum(t1, t2))
            hit = (tmax >= tmin) & (tmin > 0)
            t_in, t_out = tmin, tmax
            porosity = s.boxes.porosity[prim]
        elif kind == _CYL:
            c = (s.cylinders.center[prim] - local_shift[:2]).astype(np.float32)
            r = s.cylinders.radius[prim].astype(np.float32)
            px, py = o[:, 0] - c[:, 0], o[:, 1] - c[:, 1]
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = px * d[:, 0] + py * d[:, 1]
            disc = b * b - a * (px * px + py * py - r * r)
            t_in = (-b - np.sqrt(np.maximum(disc, 0))) / np.maximum(a, 1e-12)
            z = o[:, 2] + t_in * d[:, 2]
            z0 = (s.cylinders.z0[prim] - local_shift[2]).astype(np.float32)
            z1 = (s.cylinders.z1[prim] - local_shift[2]).astype(np.float32)
            hit = (disc > 0) & (t_in > 0) & (z >= z0) & (z <= z1)
            t_out, porosity = t_in, None
        else:
            c = (s.ellipsoids.center[prim] - local_shift).astype(np.float32)
            r = s.ellipsoids.radii[prim].astype(np.float32)
            p, q = (o - c) / r, d / r
            a = (q * q).sum(1)
            b = (p * q).sum(1)
            disc = b * b - a * ((p * p).sum(1) - 1.0)
            sq = np.sqrt(np.maximum(disc, 0))
            t_in, t_out = (-b - sq) / a, (-b + sq) / a
            hit = (disc > 0) & (t_in > 0)
            porosity = s.ellipsoids.porosity[prim]
        t = np.where(hit, t_in, np.inf).astype(np.float32)
        if porosity is not None and np.any(porosity > 0):
            # Vegetation: pass through with probability `porosity`, else return from inside the volume.
            u, v = hash_uniform(ray, prim, salt)
            depth = v * np.minimum(t_out - t_in, 1.5)
            porous = porosity > 0
            t = np.where(porous & (u < porosity), np.inf, np.where(porous & hit, t_in + depth, t)).astype(np.float32)
        return t

    def _normals(self, kind, prim, points_local, local_shift):
        s = self.scene
        if kind == _BOX:
            c, h, yaw = s.boxes.center[prim] - local_shift, s.boxes.half[prim], s.boxes.yaw[prim]
            q = points_local - c
            cy, sy = np.cos(yaw), np.sin(yaw)
            qb = np.column_stack([cy * q[:, 0] + sy * q[:, 1], -sy * q[:, 0] + cy * q[:, 1], q[:, 2]])
            axis = np.argmax(np.abs(qb) / h, axis=1)
            nb = np.zeros_like(qb)
            nb[np.arange(len(prim)), axis] = np.sign(qb[np.arange(len(prim)), axis])
            return np.column_stack([cy * nb[:, 0] - sy * nb[:, 1], sy * nb[:, 0] + cy * nb[:, 1], nb[:, 2]])
        if kind == _CYL:
            q = points_local[:, :2] - (s.cylinders.center[prim] - local_shift[:2])
            return np.column_stack([q, np.zeros(len(prim))]) / np.maximum(np.linalg.norm(q, axis=1), 1e-9)[:, None]
        q = (points_local - (s.ellipsoids.center[prim] - local_shift)) / s.ellipsoids.radii[prim] ** 2
        return q / np.maximum(np.linalg.norm(q, axis=1), 1e-12)[:, None]

    def _table(self, kind):
        s = self.scene
        return [s.boxes, s.cylinders, s.ellipsoids][kind]

    # -- the sweep -----------------------------------------------------------------------------------------------
    def cast(self, origins: np.ndarray, rotations: np.ndarray, rng: np.random.Generator,
             brute_force: bool = False) -> Hits:
        """Cast the sweep fired from per-column poses (origins (C, 3), rotations (C, 3, 3), world frame)."""
        B, C = self.sensor.num_beams, self.sensor.num_columns
        ref = C // 2
        o_ref, R_ref = origins[ref], rotations[ref]
        # World ray directions R_c d_bc, spelled out: BLAS matmul on (130k, 3) x (3, 3) costs ~15x more CPU
        # (thread start-up and spinning) than three fused multiply-adds.
        L = self.local_dirs
        D = (L[..., 0:1] * rotations[None, :, :, 0] + L[..., 1:2] * rotations[None, :, :, 1]
             + L[..., 2:3] * rotations[None, :, :, 2]).reshape(-1, 3)
        # Beam origins: column origin + the beam's offset along the sensor's z axis.
        ray_origins = (origins[None] + self.z_off[:, None, None] * rotations[None, :, :, 2]).reshape(-1, 3)
        O = (ray_origins - o_ref).astype(np.float32)  # local frame: world axes, origin at the reference position
        D32 = D.astype(np.float32)
        delta = float(np.sqrt(((ray_origins - o_ref) ** 2).sum(1).max()))
        cos_sweep = (np.einsum("cij,ij->c", rotations, R_ref) - 1.0) / 2.0
        sweep_rot = float(np.arccos(np.clip(cos_sweep.min(), -1, 1)))
        tilt = float(np.arccos(np.clip(R_ref[2, 2], -1, 1)))
        yaw_s = float(np.arctan2(R_ref[1, 0], R_ref[0, 0]))
        slack = tilt + sweep_rot + 0.5 * np.radians(np.abs(np.diff(self.sensor.elevations_deg)).max(initial=0.0))
        max_r = self.sensor.max_range
        salt = int(rng.integers(0, 2**48))
        # Ground first: it occludes most of what lies beyond the near rings.
        t_ground, n_ground = self.scene.ground.intersect(ray_origins, D, max_r)
        t_best = np.full(B * C, np.inf, np.float32)  # nearest object hit per ray
        t_occ = np.minimum(t_best, t_ground.astype(np.float32))  # nearest hit of anything found so far
        records: List[tuple] = []  # (kind, prim, ray, t) of finite hits
        num_pairs = 0
        work = []
        for kind in (_BOX, _CYL, _ELL):
            dist = np.linalg.norm(self._centers[kind] - o_ref, axis=1)
            idx = np.flatnonzero(dist - self._radii[kind] < max_r + delta)
            if len(idx):
                c0, ncol, b0, nb, dmin = self._pairs(kind, idx, o_ref, yaw_s, slack, delta, brute_force)
                keep = ncol * nb > 0
                work.append((kind, idx[keep], c0[keep], ncol[keep], b0[keep], nb[keep], dmin[keep]))
        # Near to far in distance bands: a pair is skipped when its ray already hit something nearer than any
        # point of the primitive can be (exact occlusion culling; facades hide whole blocks behind them).
        for lo, hi in ((0.0, 6.0), (6.0, 12.0), (12.0, 24.0), (24.0, 48.0), (48.0, np.inf)):
            for kind, idx, c0, ncol, b0, nb, dmin in work:
                band = np.flatnonzero((dmin >= lo) & (dmin < hi))
                if len(band) == 0:
                    continue
                counts = ncol[band] * nb[band]
                # Chunks of whole primitives keep the temporary arrays bounded.
                cuts = np.searchsorted(np.cumsum(counts), np.arange(1, 1 + int(counts.sum() // self.chunk)) * self.chunk)
                for part in np.split(band, np.unique(cuts)):
                    if len(part) == 0:
                        continue
                    cnt = ncol[part] * nb[part]
                    owner = np.repeat(part, cnt)
                    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
                    nc = ncol[owner]
                    ray = (b0[owner] + k // nc) * C + (c0[owner] + k % nc) % C
                    visible = np.flatnonzero(dmin[owner] < t_occ[ray])
                    owner, ray = owner[visible], ray[visible]
                    prim = idx[owner]
                    t = self._intersect(kind, prim, ray, O[ray], D32[ray], o_ref, salt)
                    num_pairs += len(t)
                    ok = np.flatnonzero(t < max_r)
                    if len(ok):
                        np.minimum.at(t_best, ray[ok], t[ok])
                        records.append((kind, prim[ok], ray[ok], t[ok]))
            np.minimum(t_occ, t_best, out=t_occ)
        # The winner per ray.
        t = np.minimum(t_best.astype(np.float64), t_ground)
        normal = np.zeros((B * C, 3))
        refl = np.zeros(B * C)
        label = np.full(B * C, -1, np.int16)
        is_ground = np.isfinite(t_ground) & (t_ground <= t_best)
        normal[is_ground] = n_ground[is_ground]
        label[is_ground] = GROUND
        gi = np.flatnonzero(is_ground)
        hit_xy = ray_origins[gi, :2] + t[gi, None] * D[gi, :2]
        refl[gi] = self.scene.ground.reflectivity(hit_xy)
        for kind, prim, ray, tt in records:
            win = (tt == t_best[ray]) & ~is_ground[ray]
            prim, ray, tt = prim[win], ray[win], tt[win]
            if len(ray) == 0:
                continue
            pts = O[ray].astype(np.float64) + tt[:, None].astype(np.float64) * D[ray]
            normal[ray] = self._normals(kind, prim, pts, o_ref)
            table = self._table(kind)
            refl[ray] = table.reflectivity[prim]
            label[ray] = table.label[prim]
        return Hits(t, normal, refl, label, D, num_pairs)

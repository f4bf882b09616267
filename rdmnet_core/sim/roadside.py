"""Roadside objects of a procedural street scene (split out of :mod:`rdmnet_core.sim.scene`): blocks of buildings
(long facades with regular pilasters and floor bands: self-similar on purpose, it is what makes urban registration
hard), parks with trees, fences, hedges, trees, bushes and parked cars, placed in the path frame on the ground.
"""
from __future__ import annotations

import numpy as np

from .ground import Ground, RoadPath
from .primitives import BUILDING, CAR, CROWN, FENCE, HEDGE, TRUNK, PrimitiveBuilder


class _Placer:
    """Places objects in the path frame (arc length s, signed lateral offset) on the ground."""

    def __init__(self, path: RoadPath, ground: Ground, builder: PrimitiveBuilder):
        self.path, self.ground, self.b = path, ground, builder

    def frame(self, s: float):
        i = int(np.clip(np.searchsorted(self.path.s, s), 0, len(self.path.s) - 1))
        return self.path.xy[i], self.path.heading[i], i

    def xy(self, s: float, lat: float):
        p, h, _ = self.frame(s)
        return p + lat * np.array([-np.sin(h), np.cos(h)]), h

    def z(self, xy) -> float:
        return float(self.ground.height_at(np.asarray(xy, dtype=np.float64))[0])

    def box(self, s, lat, along_len, across_len, z0, height, refl, label, porosity=0.0, dyaw=0.0, ground_z=None):
        """Box centred at (s, lat), ``along_len`` along the road, standing from z0 (above ground) to z0 + height."""
        c, h = self.xy(s, lat)
        gz = self.z(c) if ground_z is None else ground_z
        self.b.box((c[0], c[1], gz + z0 + 0.5 * height), (0.5 * along_len, 0.5 * across_len, 0.5 * height),
                   h + dyaw, refl, label, porosity)

    def cylinder(self, s, lat, z0, z1, radius, refl, label):
        c, _ = self.xy(s, lat)
        gz = self.z(c)
        self.b.cylinder(c[0], c[1], gz + z0, gz + z1, radius, refl, label)
        return c, gz


def _buildings(pl: _Placer, rng, side, s_start, s_end, edge) -> None:
    base_setback = rng.uniform(0.0, 4.0) + (rng.random() < 0.4) * rng.uniform(3.0, 10.0)  # front yards
    s = s_start
    while s < s_end - 6.0:
        length = min(rng.uniform(8.0, 32.0), s_end - s)
        mid = s + 0.5 * length
        setback = base_setback + (rng.random() < 0.3) * rng.uniform(0.5, 4.0)
        depth, height = rng.uniform(8.0, 16.0), rng.uniform(5.0, 22.0)
        near = edge(mid) + setback
        refl = rng.uniform(0.25, 0.55)
        recess = rng.uniform(0.15, 0.35)  # window plane behind pilasters and floor bands
        gz = pl.z(pl.xy(mid, side * near)[0])
        pl.box(mid, side * (near + recess + 0.5 * depth), length, depth, -1.0, height + 1.0, refl, BUILDING,
               ground_z=gz)
        pitch = rng.uniform(2.8, 5.0)  # pilaster spacing: identical along the facade
        for q in np.arange(s + 0.3, s + length - 0.2, pitch):
            pl.box(q, side * (near + 0.5 * recess + 0.02), 0.5, recess + 0.04, -1.0, height + 1.0, refl, BUILDING,
                   ground_z=gz)
        floor_h = rng.uniform(2.8, 3.6)
        for zf in np.arange(floor_h, height - 0.5, floor_h):
            pl.box(mid, side * (near + 0.5 * recess + 0.02), length, recess + 0.04, zf - 0.2, 0.4, refl, BUILDING,
                   ground_z=gz)
        if setback > 2.0:  # front yard: shrubs
            for _ in range(int(rng.integers(0, 4))):
                q = s + rng.uniform(0, length)
                _bush(pl, rng, q, side * (edge(q) + rng.uniform(0.6, setback - 0.5)))
        s += length + (rng.random() < 0.25) * rng.uniform(2.0, 10.0)  # alleys between buildings


def _park(pl: _Placer, rng, side, s_start, s_end, edge) -> None:
    for _ in range(int((s_end - s_start) / 6.0)):
        q = rng.uniform(s_start, s_end)
        _tree(pl, rng, q, side * (edge(q) + rng.uniform(1.5, 18.0)), road_edge=edge(q) - 1.5)  # sidewalks >= 1.5 m
    for _ in range(int((s_end - s_start) / 4.0)):
        q = rng.uniform(s_start, s_end)
        _bush(pl, rng, q, side * (edge(q) + rng.uniform(0.8, 20.0)))
    if rng.random() < 0.5:
        _fence_or_hedge(pl, rng, side, s_start, s_end, edge, hedge=True)


def _fence_or_hedge(pl: _Placer, rng, side, s_start, s_end, edge, hedge: bool) -> None:
    offset = rng.uniform(0.2, 1.5)
    height = rng.uniform(0.8, 2.0)
    thick = rng.uniform(0.8, 1.5) if hedge else rng.uniform(0.04, 0.1)
    porosity = 0.3 if hedge else 0.4  # hedges scatter in depth; railings and mesh fences are see-through
    for q in np.arange(s_start, s_end, 5.0):  # 5 m panels follow curves
        pl.box(q + 2.5, side * (edge(q) + offset + 0.5 * thick), 5.05, thick, -0.2, height + 0.2,
               0.22 if hedge else 0.4, HEDGE if hedge else FENCE, porosity=porosity)


def _tree(pl: _Placer, rng, s, lat, road_edge: float = None) -> None:
    """Trunk + crown. Next to the road (``road_edge``: |lateral| of the kerb) a crown never reaches within 1.5 m of
    the driven path, and where it overhangs the carriageway its underside is at least 4.2 m up (clearance)."""
    trunk_h = rng.uniform(1.8, 3.5)
    rxy, rz = rng.uniform(1.2, 3.5), rng.uniform(1.5, 4.0)
    aspect = rng.uniform(0.8, 1.2)
    if road_edge is not None:
        rxy = min(rxy, max(0.8, (abs(lat) - 1.5) / max(aspect, 1.0)))
        if abs(lat) - rxy * max(aspect, 1.0) < road_edge:
            trunk_h = max(trunk_h, 4.2 + 0.2 * rz)
    c, gz = pl.cylinder(s, lat, -0.3, trunk_h + 0.5, rng.uniform(0.12, 0.3), 0.3, TRUNK)
    pl.b.ellipsoid((c[0], c[1], gz + trunk_h + 0.8 * rz), (rxy, rxy * aspect, rz), rng.uniform(0.15, 0.3), CROWN,
                   porosity=0.35)


def _bush(pl: _Placer, rng, s, lat) -> None:
    c, _ = pl.xy(s, lat)
    r = rng.uniform(0.4, 1.3)
    pl.b.ellipsoid((c[0], c[1], pl.z(c) + 0.6 * r), (r, r * rng.uniform(0.7, 1.3), 0.8 * r), rng.uniform(0.15, 0.3),
                   CROWN, porosity=0.3)


def _car(pl: _Placer, rng, s, lat, length) -> None:
    width, refl = rng.uniform(1.7, 1.95), rng.uniform(0.12, 0.7)
    dyaw = rng.normal(0, 0.03)
    pl.box(s, lat, length, width, 0.25, rng.uniform(0.65, 0.9), refl, CAR, dyaw=dyaw)
    pl.box(s - 0.05 * length, lat, 0.55 * length, 0.9 * width, 0.95, rng.uniform(0.45, 0.6), refl * 0.7, CAR,
           dyaw=dyaw)


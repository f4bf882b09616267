"""Procedural street scenes along a driven path, fully determined by a seed.

The path (LiDAR positions of the trajectory) becomes the road centre of the vehicle's lane. Along it, per side,
the generator lays kerbs and sidewalks, then blocks of buildings (long facades with regular pilasters and floor
bands: self-similar on purpose, it is what makes urban registration hard), parks with trees, fences, hedges or
open land; street lights and trees repeat at regular spacing; cars park on the parking lane. Objects whose
footprint would stand on the road of any part of the path (tight turns, self-crossing KITTI loops) are dropped.

The road itself (:func:`build_path`, the seeded per-stretch streams) lives in :mod:`rdmnet_core.sim.road`, the
roadside objects (buildings, parks, fences, trees, cars) in :mod:`rdmnet_core.sim.roadside`; both are re-exported.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .ground import Ground, RoadPath
from .primitives import (BUILDING, CAR, CROWN, CURB, FENCE, HEDGE, MOVING_CAR, POLE, SIGN, TRUNK, Boxes,  # noqa: F401
                         Cylinders, Ellipsoids, PrimitiveBuilder, concat, select)
from .road import _chunk_rng, _chunks, _first_pass, _unit, _wrap, build_path  # noqa: F401  (re-exported)
from .roadside import (_Placer, _buildings, _bush, _car, _fence_or_hedge, _park,  # noqa: F401  (re-exported)
                       _tree)


@dataclass
class SceneConfig:
    sensor_height: float = 1.73  # LiDAR above the road (KITTI's Velodyne mount)
    run_in: float = 150.0  # road generated before the first / after the last pose [m]
    building_prob: float = 0.4  # block types per side: buildings, park, fence, hedge, open (rest)
    park_prob: float = 0.25
    fence_prob: float = 0.1
    hedge_prob: float = 0.1
    parking_prob: float = 0.5  # road segments with a parking lane (per side)
    pole_spacing: tuple = (22.0, 35.0)  # street lights, regular per side
    moving_cars_per_km: float = 0.0  # oncoming traffic (outliers for registration); 0 = static world
    ground_resolution: float = 1.0


@dataclass
class Scene:
    path: RoadPath
    ground: Ground
    boxes: Boxes
    cylinders: Cylinders
    ellipsoids: Ellipsoids
    seed: int
    movers: Optional["Movers"] = None

    def at_time(self, time_s: float) -> "Scene":
        """The scene with the moving cars placed where they are at ``time_s`` (static within one sweep)."""
        if self.movers is None or len(self.movers.s0) == 0:
            return self
        return Scene(self.path, self.ground, concat(self.boxes, self.movers.boxes_at(self.path, self.ground, time_s)),
                     self.cylinders, self.ellipsoids, self.seed, None)

    @property
    def num_primitives(self) -> int:  # static ones
        return len(self.boxes.yaw) + len(self.cylinders.z0) + len(self.ellipsoids.center)


@dataclass
class Movers:
    """Cars driving along the path at constant speed on the oncoming lane (lateral offset ``lat``)."""

    s0: np.ndarray  # arc length at time 0
    speed: np.ndarray  # along the path [m/s], negative = oncoming
    lat: np.ndarray
    size: np.ndarray  # (M, 3) length, width, body height
    reflectivity: np.ndarray

    def boxes_at(self, path: RoadPath, ground: Ground, time_s: float) -> Boxes:
        s = self.s0 + self.speed * time_s
        on = (s > path.s[0]) & (s < path.s[-1])
        s, lat, size, refl = s[on], self.lat[on], self.size[on], self.reflectivity[on]
        i = np.clip(np.searchsorted(path.s, s) - 1, 0, len(path.s) - 2)
        u = ((s - path.s[i]) / (path.s[i + 1] - path.s[i]))[:, None]  # smooth motion, not 1 m jumps
        h = path.heading[i] + u[:, 0] * _wrap(path.heading[i + 1] - path.heading[i])
        xy = (1 - u) * path.xy[i] + u * path.xy[i + 1] + lat[:, None] * np.column_stack([-np.sin(h), np.cos(h)])
        gz = ground.height_at(xy)
        n = len(s)
        body = np.column_stack([xy, gz + 0.25 + 0.5 * size[:, 2]])
        cabin = np.column_stack([xy, gz + 0.25 + size[:, 2] + 0.25])
        half_body = 0.5 * size
        half_cabin = np.column_stack([0.275 * size[:, 0], 0.45 * size[:, 1], np.full(n, 0.25)])
        return Boxes(np.vstack([body, cabin]), np.vstack([half_body, half_cabin]), np.concatenate([h, h]),
                     np.concatenate([refl, 0.7 * refl]), np.zeros(2 * n), np.full(2 * n, MOVING_CAR, np.int16))


def _movers(path: RoadPath, seed: int, per_km: float, chunk: float = 200.0) -> Movers:
    """Oncoming cars where the road is wide enough for a lane left of ours (lane centre ~3.5 m left)."""
    rows = []
    for k in _chunks(path.s[0], path.s[-1], chunk) if per_km > 0 else ():
        rng = _chunk_rng(seed, 8, k)
        n = int(rng.poisson(per_km * chunk / 1000.0))
        rows.append(np.column_stack([rng.uniform(k * chunk, (k + 1) * chunk, n), -rng.uniform(7.0, 14.0, n),
                                     rng.uniform(3.9, 4.9, n), rng.uniform(1.7, 1.95, n), rng.uniform(0.65, 0.9, n),
                                     rng.uniform(0.12, 0.7, n)]))
    m = np.vstack(rows) if rows else np.zeros((0, 6))
    m = m[(m[:, 0] >= path.s[0]) & (m[:, 0] <= path.s[-1])]
    i = np.clip(np.searchsorted(path.s, m[:, 0]), 0, len(path.s) - 1)
    room = path.hw_left[i] - 2.3 * path.parking_left[i]
    keep = room >= 5.0
    lat = np.minimum(3.5, room - 1.3)
    return Movers(m[keep, 0], m[keep, 1], lat[keep], m[keep, 2:5], m[keep, 5])


def generate_scene(positions: np.ndarray, seed: int, config: SceneConfig = SceneConfig(),
                   s_offset: float = 0.0) -> Scene:
    """Scene along LiDAR ``positions`` (N, 3) (world frame) whose first sample lies at arc length ``s_offset``
    of the trajectory. Objects are drawn per fixed stretch of arc length: the same seed gives the same world on
    any overlapping span."""
    seed = int(seed)
    path = build_path(positions, config.sensor_height, config.run_in, seed, s_offset=s_offset)
    ground = Ground(path, seed, resolution=config.ground_resolution)
    builder = PrimitiveBuilder()
    pl = _Placer(path, ground, builder)
    s0, s1 = path.s[0], path.s[-1]
    probs = np.array([config.building_prob, config.park_prob, config.fence_prob, config.hedge_prob])
    probs = np.append(probs, max(0.0, 1.0 - probs.sum()))
    block = 50.0
    for side_i, side in enumerate((1.0, -1.0)):
        hw = path.hw_left if side > 0 else path.hw_right
        sw = path.sidewalk_left if side > 0 else path.sidewalk_right
        parking = path.parking_left if side > 0 else path.parking_right

        def at(arr, s):
            return float(arr[int(np.clip(np.searchsorted(path.s, s), 0, len(path.s) - 1))])

        def edge(q):  # back of the sidewalk at arc length q
            return at(hw, q) + at(sw, q)

        def again(q):  # a stretch whose roadside the first pass has built already
            return bool(path.revisit[int(np.clip(np.searchsorted(path.s, q), 0, len(path.s) - 1))])

        # Kerb + sidewalk slabs, 4 m long (overlapping a little so curves leave no gaps).
        for s in 4.0 * np.arange(np.ceil(s0 / 4.0), np.floor(s1 / 4.0) + 1):
            if again(s):
                continue
            w = at(sw, s)
            gz = pl.z(pl.xy(s, side * at(hw, s))[0])
            pl.box(s, side * (at(hw, s) + 0.5 * w), 4.3, w, -0.6, 0.6 + at(path.curb_height, s), 0.33, CURB,
                   ground_z=gz)
        # 50 m blocks of buildings / park / fence / hedge / open land; neighbouring building blocks make streets.
        for k in _chunks(s0, s1, block):
            rng = _chunk_rng(seed, 2, side_i, k)
            kind = rng.choice(5, p=probs / probs.sum())
            a, b = k * block, (k + 1) * block
            if again(a + 0.5 * block):
                continue
            if kind == 0:
                _buildings(pl, rng, side, a, b, edge)
            elif kind == 1:
                _park(pl, rng, side, a, b, edge)
            elif kind in (2, 3):
                _fence_or_hedge(pl, rng, side, a, b, edge, hedge=kind == 3)
            # Parked cars on the parking lane.
            q = a + rng.uniform(0.0, 3.0)
            while q < b:
                car_len = rng.uniform(3.9, 4.9)
                if at(parking, q) and rng.random() < 0.7:
                    _car(pl, rng, q + 0.5 * car_len, side * (at(hw, q) - 1.15), car_len)
                q += car_len + rng.uniform(0.6, 3.0) + (rng.random() < 0.15) * rng.uniform(5, 20)
        # Background: second-row buildings and tree groups seen through gaps (long ranges, occlusion).
        for k in _chunks(s0, s1, 30.0):
            rng = _chunk_rng(seed, 3, side_i, k)
            q = k * 30.0
            if again(q + 15.0):
                continue
            if rng.random() < 0.5:
                lat = side * (edge(q) + rng.uniform(22.0, 60.0))
                pl.box(q + rng.uniform(0, 30), lat, rng.uniform(10, 40), rng.uniform(8, 20), -1.0,
                       rng.uniform(6, 25), rng.uniform(0.25, 0.5), BUILDING, dyaw=rng.normal(0, 0.3))
            if rng.random() < 0.4:
                for _ in range(int(rng.integers(2, 7))):
                    _tree(pl, rng, q + rng.uniform(0, 30), side * (edge(q) + rng.uniform(15, 50)))
        # Street lights at one regular spacing per side on the kerb side of the sidewalk (repeated structure).
        rng = _chunk_rng(seed, 4, side_i)
        spacing, pole_h, phase = rng.uniform(*config.pole_spacing), rng.uniform(6.0, 9.0), rng.uniform(0, 30)
        for n in range(int(np.ceil((s0 - phase) / spacing)), int(np.floor((s1 - phase) / spacing)) + 1):
            rng = _chunk_rng(seed, 5, side_i, n)
            if rng.random() < 0.1:
                continue
            s_j = phase + n * spacing + rng.normal(0, 0.3)
            if again(s_j):
                continue
            lat = side * (at(hw, s_j) + 0.5)
            c, gz = pl.cylinder(s_j, lat, -0.5, pole_h, rng.uniform(0.08, 0.13), 0.45, POLE)
            pl.box(s_j, lat - side * 0.9, 0.25, 1.8, pole_h - 0.25, 0.2, 0.5, POLE, ground_z=gz)  # lamp arm
        # Avenue trees between the lights on some stretches, signs now and then.
        for k in _chunks(s0, s1, 120.0):
            rng = _chunk_rng(seed, 6, side_i, k)
            s = k * 120.0
            if again(s + 60.0):
                continue
            if rng.random() < 0.4:
                step = rng.uniform(7.0, 12.0)
                for q in np.arange(s, s + 120.0, step):
                    _tree(pl, rng, q + rng.normal(0, 0.3), side * (at(hw, q) + 0.6 * at(sw, q)), road_edge=at(hw, q))
            if rng.random() < 0.6:
                q = s + rng.uniform(0, 120.0)
                lat = side * (at(hw, q) + 0.3)
                c, gz = pl.cylinder(q, lat, -0.3, 2.6, 0.035, 0.45, POLE)
                pl.box(q, lat, 0.05, 0.7, 2.0, 0.7, 0.95, SIGN, dyaw=np.pi / 2 + rng.normal(0, 0.2), ground_z=gz)
    boxes, cyl, ell = builder.build()
    boxes, cyl, ell = _clear_roads(path, boxes, cyl, ell)
    return Scene(path, ground, boxes, cyl, ell, seed, _movers(path, seed, config.moving_cars_per_km))


def _footprint_samples(center_xy: np.ndarray, half_xy: np.ndarray, yaw: np.ndarray, spacing: float = 1.5):
    """Points covering each box footprint (owner index, (P, 2) points) on a grid of at most ``spacing``."""
    nu = np.maximum(2, np.ceil(2 * half_xy[:, 0] / spacing).astype(int) + 1)
    nv = np.maximum(2, np.ceil(2 * half_xy[:, 1] / spacing).astype(int) + 1)
    counts = nu * nv
    owner = np.repeat(np.arange(len(yaw)), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    u = (k % nu[owner]) / (nu[owner] - 1) * 2 - 1
    v = (k // nu[owner]) / (nv[owner] - 1) * 2 - 1
    a, b = u * half_xy[owner, 0], v * half_xy[owner, 1]
    c, s = np.cos(yaw[owner]), np.sin(yaw[owner])
    return owner, center_xy[owner] + np.column_stack([c * a - s * b, s * a + c * b])


def _clear_roads(path: RoadPath, boxes: Boxes, cyl: Cylinders, ell: Ellipsoids, tol: float = 0.25):
    """Drop primitives standing on the carriageway of any part of the path (cars: on the driving lane)."""
    tree = path.tree()

    def on_road(owner, pts, n, is_car):
        j, lat, _ = path.lateral(pts, tree)
        hw = np.where(lat > 0, path.hw_left[j], path.hw_right[j])
        limit = np.where(is_car[owner], 1.3, hw - tol)
        bad = np.zeros(n, bool)
        np.logical_or.at(bad, owner, np.abs(lat) < limit)
        return bad

    owner, pts = _footprint_samples(boxes.center[:, :2], boxes.half[:, :2], boxes.yaw)
    bad_b = on_road(owner, pts, len(boxes.yaw), boxes.label == CAR)
    # Round things: test the circle's centre and 4 rim points.
    def rim(c, r):
        offs = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # centre + 4 rim points
        pts = (c[None] + offs[:, None, :] * r[None, :, None]).reshape(-1, 2)
        return np.tile(np.arange(len(c)), 5), pts

    o, p = rim(cyl.center, cyl.radius)
    bad_c = on_road(o, p, len(cyl.z0), np.zeros(len(cyl.z0), bool))
    o, p = rim(ell.center[:, :2], ell.radii[:, :2].max(axis=1) * 0.5)  # crowns may overhang the kerb
    bad_e = on_road(o, p, len(ell.center), np.zeros(len(ell.center), bool))
    return select(boxes, ~bad_b), select(cyl, ~bad_c), select(ell, ~bad_e)

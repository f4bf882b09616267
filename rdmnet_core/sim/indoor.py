"""Closed indoor scenes for the simulator: a room, a corridor ring and a parking garage.

Street scenes leave most of a sweep's rays to the sky and put the structure at 5-60 m; indoors every ray hits a
wall, the floor or the ceiling within a few metres to a few tens of metres, and a corridor constrains little
along its axis. Those are the scales a tracker tuned to KITTI streets gets wrong (issue #31), so each scene is
closed (walls, floor, ceiling) and built from the same primitives as the street: boxes for walls, furniture,
shelves, ducts, beams and parked cars, cylinders for round pillars. The floor is a flat plane at z = 0.

Each scene comes with its ``patrol`` path (:mod:`rdmnet_core.sim.patrol`) through its free space: a robot or a
walking person at 1-1.5 m/s in the room and the corridor (LiDAR 1.2 m above the floor), a car at 2 m/s in the
garage aisles (LiDAR 1.73 m, KITTI's mount). Sizes, furniture and parking vary with the seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .ground import value_noise
from .patrol import patrol_trajectory
from .primitives import BUILDING, CAR, GROUND, POLE, PrimitiveBuilder
from .scene import Scene
from .trajectory import Trajectory

STREET = "street"
INDOOR_SCENES = ("room", "corridor", "garage")
SCENES = (STREET,) + INDOOR_SCENES
PATROL = "patrol"  # the trajectory of the indoor scenes (their own path through their free space)


class FlatFloor:
    """The floor: the plane z = 0 with ~3 mm of trowelled-concrete roughness; the ray caster's ``ground``."""

    label = GROUND

    def __init__(self, seed: int, roughness: float = 0.003, reflectivity: float = 0.3) -> None:
        self.seed, self.roughness, self.base = int(seed), float(roughness), float(reflectivity)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        return np.zeros(len(np.atleast_2d(xy)))

    def intersect(self, origins: np.ndarray, dirs: np.ndarray, max_range: float):
        t = np.full(len(dirs), np.inf)
        down = np.flatnonzero(dirs[:, 2] < -1e-6)
        td = -origins[down, 2] / dirs[down, 2]
        xy = origins[down, :2] + td[:, None] * dirs[down, :2]
        # Move the hit along the ray to the rough surface (bounded at grazing angles, as Ground does).
        td = td + np.clip(self.roughness * value_noise(xy, 0.3, self.seed + 7) / dirs[down, 2], -0.05, 0.05)
        good = (td > 0) & (td <= max_range)
        t[down[good]] = td[good]
        normals = np.zeros((len(dirs), 3))
        normals[:, 2] = 1.0
        return t, normals

    def reflectivity(self, xy: np.ndarray) -> np.ndarray:
        return self.base + 0.05 * value_noise(xy, 1.5, self.seed + 3)


@dataclass
class IndoorLayout:
    """A built indoor scene and how to move through it."""

    name: str
    builder: PrimitiveBuilder
    size: tuple  # interior (x, y) extent [m], from the origin
    ceiling: float  # [m] above the floor
    corners: np.ndarray  # (K, 2) patrol polygon, counter-clockwise
    turn_radius: float
    sensor_height: float
    speed: float  # default patrol speed [m/s]


def _shell(b: PrimitiveBuilder, lx: float, ly: float, h: float, refl: float = 0.45, t: float = 0.2) -> None:
    """Four walls around [0, lx] x [0, ly] and the ceiling slab over them (all outside the free space)."""
    for cx, cy, hx, hy in ((lx / 2, -t / 2, lx / 2 + t, t / 2), (lx / 2, ly + t / 2, lx / 2 + t, t / 2),
                           (-t / 2, ly / 2, t / 2, ly / 2 + t), (lx + t / 2, ly / 2, t / 2, ly / 2 + t)):
        b.box((cx, cy, h / 2), (hx, hy, h / 2), 0.0, refl, BUILDING)
    b.box((lx / 2, ly / 2, h + t / 2), (lx / 2 + t, ly / 2 + t, t / 2), 0.0, 0.5 * refl + 0.15, BUILDING)


def _along_wall(b: PrimitiveBuilder, rng, p0, p1, inward, depth_max: float, kinds) -> None:
    """Furniture against the wall from ``p0`` to ``p1`` (facing ``inward``): pieces with gaps, none deeper than
    ``depth_max`` (the patrol's clearance). ``kinds``: (length range, height range, reflectivity) choices."""
    p0, p1, inward = np.asarray(p0, float), np.asarray(p1, float), np.asarray(inward, float)
    span = np.linalg.norm(p1 - p0)
    d = (p1 - p0) / span
    q = rng.uniform(0.2, 1.0)
    yaw = np.arctan2(d[1], d[0])
    while True:
        (l0, l1), (h0, h1), refl = kinds[int(rng.integers(len(kinds)))]
        length, height = rng.uniform(l0, l1), rng.uniform(h0, h1)
        if q + length > span - 0.2:
            break
        depth = rng.uniform(0.6, 1.0) * depth_max
        c = p0 + (q + length / 2) * d + (depth / 2 + 0.02) * inward
        b.box((c[0], c[1], height / 2), (length / 2, depth / 2, height / 2), yaw, refl, BUILDING)
        q += length + rng.uniform(0.3, 2.5)


def _room(rng) -> IndoorLayout:
    lx, ly, h = rng.uniform(9.0, 12.0), rng.uniform(7.5, 9.0), rng.uniform(2.7, 3.1)
    b = PrimitiveBuilder()
    _shell(b, lx, ly, h)
    m = 1.9  # patrol inset from the walls; furniture along them stays 0.6 m deep: >= 1.3 m clearance
    kinds = (((0.8, 2.0), (1.8, 2.2), 0.4),  # cabinets, shelves
             ((1.2, 1.8), (0.72, 0.78), 0.3),  # desks
             ((1.5, 2.2), (0.8, 0.95), 0.2))  # sofas, sideboards (dark)
    for p0, p1, inward in (((0, 0), (lx, 0), (0, 1)), ((lx, 0), (lx, ly), (-1, 0)), ((lx, ly), (0, ly), (0, -1)),
                           ((0, ly), (0, 0), (1, 0))):
        _along_wall(b, rng, p0, p1, inward, 0.6, kinds)
    # A meeting table with chairs inside the loop (>= 1.3 m from the patrol's straights).
    tx, ty = lx / 2 + rng.uniform(-0.3, 0.3), ly / 2 + rng.uniform(-0.2, 0.2)
    hx, hy = min(1.2, lx / 2 - m - 1.3), min(0.5, ly / 2 - m - 1.3 - 0.2)
    b.box((tx, ty, 0.74), (hx, hy, 0.02), 0.0, 0.35, BUILDING)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box((tx + sx * (hx - 0.1), ty + sy * (hy - 0.1), 0.36), (0.04, 0.04, 0.36), 0.0, 0.3, BUILDING)
    for k in range(int(rng.integers(2, 5))):  # ceiling lights
        b.box((rng.uniform(1.5, lx - 1.5), rng.uniform(1.5, ly - 1.5), h - 0.04), (0.3, 0.3, 0.04), 0.0, 0.7,
              BUILDING)
    corners = np.array([[m, m], [lx - m, m], [lx - m, ly - m], [m, ly - m]])
    return IndoorLayout("room", b, (lx, ly), h, corners, 1.0, 1.2, 1.0)


def _corridor(rng) -> IndoorLayout:
    """A ring of corridors around a solid core (offices, stairwells): straight runs of 16-22 m with four turns."""
    lx, ly, w, h = rng.uniform(18.0, 24.0), rng.uniform(10.0, 13.0), rng.uniform(2.0, 2.6), rng.uniform(2.5, 2.9)
    b = PrimitiveBuilder()
    _shell(b, lx, ly, h)
    b.box((lx / 2, ly / 2, h / 2), (lx / 2 - w, ly / 2 - w, h / 2), 0.0, 0.45, BUILDING)  # the core
    # Door frames (pilasters 0.1 m proud) on both walls every few metres, cabinets / radiators now and then:
    # the only structure along the corridor's axis, as in a real one.
    for p0, p1, inward in (((0, 0), (lx, 0), (0, 1)), ((lx, 0), (lx, ly), (-1, 0)), ((lx, ly), (0, ly), (0, -1)),
                           ((0, ly), (0, 0), (1, 0)),  # outer walls, then the core's faces
                           ((lx - w, w), (w, w), (0, -1)), ((lx - w, ly - w), (lx - w, w), (1, 0)),
                           ((w, ly - w), (lx - w, ly - w), (0, 1)), ((w, w), (w, ly - w), (-1, 0))):
        p0, p1, inward = np.asarray(p0, float), np.asarray(p1, float), np.asarray(inward, float)
        span = np.linalg.norm(p1 - p0)
        d = (p1 - p0) / span
        q = w + rng.uniform(0.5, 3.0)
        while q < span - w - 1.0:
            width = rng.uniform(0.9, 1.0)
            for e in (0.0, width):  # the two jambs of a door
                c = p0 + (q + e) * d + 0.05 * inward
                b.box((c[0], c[1], 1.05), (0.06, 0.05, 1.05), np.arctan2(d[1], d[0]), 0.5, BUILDING)
            if rng.random() < 0.3:  # a cabinet / vending machine / radiator beside the door
                c = p0 + (q + width + 0.9) * d + 0.15 * inward
                tall = rng.random() < 0.5
                hz = 0.9 if tall else 0.3
                b.box((c[0], c[1], hz + (0.0 if tall else 0.2)), (0.4, 0.14, hz), np.arctan2(d[1], d[0]), 0.35,
                      BUILDING)
            q += width + rng.uniform(2.0, 5.0)
    for k in range(int(lx // 3)):  # ceiling lights along the long runs
        for y in (w / 2, ly - w / 2):
            b.box((1.5 + 3 * k, y, h - 0.03), (0.6, 0.15, 0.03), 0.0, 0.7, BUILDING)
    corners = np.array([[w / 2, w / 2], [lx - w / 2, w / 2], [lx - w / 2, ly - w / 2], [w / 2, ly - w / 2]])
    return IndoorLayout("corridor", b, (lx, ly), h, corners, 0.6, 1.2, 1.4)


def _garage(rng) -> IndoorLayout:
    """One level of a parking garage: rows of perpendicular bays along both long walls and a double row in the
    middle, 6 m aisles around it, a grid of pillars, downstand beams under the ceiling, a stair core."""
    lx, h = 8.0 * int(rng.integers(4, 6)) + 10.0, rng.uniform(2.8, 3.2)  # 42 or 50 m long, 34 m wide
    ly = 34.0  # 5.5 m rows, 6 m aisles, an 11 m double row: 5.5 + 6 + 11 + 6 + 5.5
    b = PrimitiveBuilder()
    _shell(b, lx, ly, h, refl=0.4)
    b.box((2.0, ly - 2.5, h / 2), (2.0, 2.5, h / 2), 0.0, 0.45, BUILDING)  # stair core in a corner
    round_pillars = rng.random() < 0.5
    x_rows = np.arange(8.0, lx - 8.0 + 1e-6, 2.5)  # bay boundaries along x (2.5 m bays)
    for y_edge, facing in ((5.5, -1), (11.5, 1), (22.5, -1), (28.5, 1)):  # aisle-side edges of the rows
        for i, x in enumerate(x_rows[:-1]):
            if i % 3 == 0:  # a pillar every third bay boundary, 0.4 m inside the row
                py = y_edge + facing * 0.4
                if round_pillars:
                    b.cylinder(x, py, 0.0, h, 0.3, 0.4, POLE)
                else:
                    b.box((x, py, h / 2), (0.25, 0.25, h / 2), 0.0, 0.4, BUILDING)
            if rng.random() < 0.7:  # a parked car, nose to the aisle
                length, width, refl = rng.uniform(4.2, 4.9), rng.uniform(1.7, 1.95), rng.uniform(0.12, 0.7)
                cx, cy = x + 1.25 + rng.normal(0, 0.1), y_edge + facing * (0.3 + length / 2)
                yaw = np.pi / 2 + rng.normal(0, 0.03)
                body = rng.uniform(0.65, 0.9)
                b.box((cx, cy, 0.25 + body / 2), (length / 2, width / 2, body / 2), yaw, refl, CAR)
                b.box((cx, cy, 0.25 + body + 0.25), (0.275 * length, 0.45 * width, 0.25), yaw, 0.7 * refl, CAR)
    b.box(((x_rows[0] + x_rows[-1]) / 2, 17.0, 0.5), ((x_rows[-1] - x_rows[0]) / 2, 0.1, 0.5), 0.0, 0.4,
          BUILDING)  # low wall between the two middle rows
    for x in np.arange(8.0, lx - 4.0, 8.0):  # downstand beams across the garage
        b.box((x, ly / 2, h - 0.2), (0.2, ly / 2, 0.2), 0.0, 0.4, BUILDING)
    corners = np.array([[5.0, 8.5], [lx - 5.0, 8.5], [lx - 5.0, 25.5], [5.0, 25.5]])
    return IndoorLayout("garage", b, (lx, ly), h, corners, 3.0, 1.73, 2.0)


_BUILDERS = {"room": _room, "corridor": _corridor, "garage": _garage}


def indoor_layout(kind: str, seed: int) -> IndoorLayout:
    if kind not in _BUILDERS:
        raise ValueError(f"unknown indoor scene {kind!r}; use one of {', '.join(INDOOR_SCENES)}")
    return _BUILDERS[kind](np.random.default_rng([int(seed) & 0xFFFFFFFF, 31, INDOOR_SCENES.index(kind)]))


def build_indoor(kind: str, num: int, seed: int, speed: Optional[float] = None) -> tuple:
    """(Scene, Trajectory of ``num`` samples at 10 Hz, IndoorLayout) of indoor scene ``kind``; the patrol starts
    in the middle of a seeded edge of its polygon, so a short run still has a turn within half an edge."""
    lay = indoor_layout(kind, seed)
    boxes, cyl, ell = lay.builder.build()
    scene = Scene(None, FlatFloor(seed), boxes, cyl, ell, int(seed), None)
    edges = np.linalg.norm(np.roll(lay.corners, -1, axis=0) - lay.corners, axis=1) - 2 * lay.turn_radius
    arcs = 0.5 * np.pi * lay.turn_radius  # the polygons are rectangles: quarter turns
    k = int(np.random.default_rng([int(seed) & 0xFFFFFFFF, 31, 9]).integers(len(edges)))
    start = float(np.sum(edges[:k]) + k * arcs + 0.5 * edges[k])
    traj: Trajectory = patrol_trajectory(lay.corners, lay.turn_radius, lay.sensor_height, max(num, 2),
                                         speed or lay.speed, start=start)
    return scene, traj, lay

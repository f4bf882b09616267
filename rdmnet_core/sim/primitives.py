"""Analytic scene primitives as structure-of-arrays, the form the batched ray caster consumes.

All solids stand upright in the world frame (z up): boxes rotate about z only (yaw), cylinders are vertical,
ellipsoids are axis-aligned. That is what a street is made of and keeps every ray test a few vector operations.
``porosity`` in [0, 1) makes vegetation semi-transparent: a ray passes with that probability, otherwise it
returns from a random depth inside the volume (tree crowns and hedges scatter, they are not shells).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import List

import numpy as np

# Object classes (for statistics, tests and per-class intensity); ground is class 0.
GROUND, CURB, BUILDING, POLE, SIGN, TRUNK, CROWN, CAR, FENCE, HEDGE, MOVING_CAR = range(11)
CLASS_NAMES = ("ground", "curb", "building", "pole", "sign", "trunk", "crown", "car", "fence", "hedge", "moving_car")


@dataclass
class Boxes:
    center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reflectivity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    porosity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int16))

    def bound_radius(self) -> np.ndarray:
        return np.linalg.norm(self.half, axis=1)


@dataclass
class Cylinders:
    center: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # x, y of the axis
    z0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    z1: np.ndarray = field(default_factory=lambda: np.zeros(0))
    radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reflectivity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int16))

    def bound_radius(self) -> np.ndarray:
        return np.hypot(self.radius, 0.5 * (self.z1 - self.z0))

    def bound_center(self) -> np.ndarray:
        return np.column_stack([self.center, 0.5 * (self.z0 + self.z1)])


@dataclass
class Ellipsoids:
    center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radii: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    reflectivity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    porosity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int16))

    def bound_radius(self) -> np.ndarray:
        return self.radii.max(axis=1)


class PrimitiveBuilder:
    """Collects primitives one object at a time (scene generation), then packs them into arrays."""

    def __init__(self) -> None:
        self._boxes: List[tuple] = []
        self._cyl: List[tuple] = []
        self._ell: List[tuple] = []

    def box(self, center, half, yaw, reflectivity, label, porosity=0.0) -> None:
        self._boxes.append((*center, *half, yaw, reflectivity, porosity, label))

    def cylinder(self, x, y, z0, z1, radius, reflectivity, label) -> None:
        self._cyl.append((x, y, z0, z1, radius, reflectivity, label))

    def ellipsoid(self, center, radii, reflectivity, label, porosity=0.0) -> None:
        self._ell.append((*center, *radii, reflectivity, porosity, label))

    def build(self):
        b = np.asarray(self._boxes, dtype=np.float64).reshape(-1, 10)
        c = np.asarray(self._cyl, dtype=np.float64).reshape(-1, 7)
        e = np.asarray(self._ell, dtype=np.float64).reshape(-1, 9)
        boxes = Boxes(b[:, 0:3].copy(), b[:, 3:6].copy(), b[:, 6].copy(), b[:, 7].copy(), b[:, 8].copy(),
                      b[:, 9].astype(np.int16))
        cyl = Cylinders(c[:, 0:2].copy(), c[:, 2].copy(), c[:, 3].copy(), c[:, 4].copy(), c[:, 5].copy(),
                        c[:, 6].astype(np.int16))
        ell = Ellipsoids(e[:, 0:3].copy(), e[:, 3:6].copy(), e[:, 6].copy(), e[:, 7].copy(), e[:, 8].astype(np.int16))
        return boxes, cyl, ell


def concat(a, b):
    """Union of two primitive sets of the same type."""
    return type(a)(**{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)]) for f in fields(a)})


def select(prims, mask: np.ndarray):
    """Same primitive set restricted to ``mask`` (boolean or index array)."""
    return type(prims)(**{f.name: getattr(prims, f.name)[mask] for f in fields(prims)})

"""The ``patrol`` trajectory: laps of a closed polygon with rounded corners, at walking / robot speed.

Indoor scenes (:mod:`rdmnet_core.sim.indoor`) give the polygon through their free space (around a table, the
centre line of a corridor ring, the aisles of a garage) and a turn radius that keeps the clearance; the sensor
stays at a constant height above the flat floor (z = 0), level, heading along the path. Laps repeat, so a long
run revisits the same places (loop closures) as the street ``loop`` does.
"""
from __future__ import annotations

import numpy as np

from .trajectory import Trajectory, TrajectoryError, _poses_from_planar_path


def _pieces(corners: np.ndarray, radius: float):
    """Straight and arc pieces of the rounded polygon: a list of (kind, data, length), kind 'line' with data
    (start, unit direction) or 'arc' with (centre, start angle, signed turn)."""
    k = len(corners)
    out = []
    for i in range(k):
        a, b, c = corners[i - 1], corners[i], corners[(i + 1) % k]
        d_in, d_out = b - a, c - b
        d_in, d_out = d_in / np.linalg.norm(d_in), d_out / np.linalg.norm(d_out)
        turn = np.arctan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], d_in @ d_out)
        cut = radius * np.tan(abs(turn) / 2)  # tangent points this far from the corner on both edges
        out.append((b - cut * d_in, b + cut * d_out, d_out, turn))
    pieces = []
    for i in range(k):
        _, start, d_out, _ = out[i]
        end, _, _, turn = out[(i + 1) % k]
        length = float(np.linalg.norm(end - start))
        if np.dot(end - start, d_out) < -1e-9:
            raise TrajectoryError("patrol: turn radius too large for the polygon's edges")
        pieces.append(("line", (start, d_out), length))
        # The arc at the next corner: its centre lies ``radius`` to the inner side of the incoming edge.
        side = np.sign(turn)
        normal = side * np.array([-d_out[1], d_out[0]])
        centre = end + radius * normal
        a0 = np.arctan2(end[1] - centre[1], end[0] - centre[0])
        pieces.append(("arc", (centre, a0, turn), radius * abs(turn)))
    return pieces


def patrol_trajectory(corners: np.ndarray, radius: float, height: float, num: int, speed: float,
                      start: float = 0.0, dt: float = 0.1) -> Trajectory:
    """``num`` samples ``dt`` apart along the rounded polygon ``corners`` (K, 2) at ``speed`` [m/s], starting
    ``start`` metres along the perimeter (measured from the first edge's start tangent point), LiDAR ``height``
    above the floor."""
    corners = np.asarray(corners, dtype=np.float64)
    if corners.ndim != 2 or corners.shape[1] != 2 or len(corners) < 3:
        raise TrajectoryError("patrol: need (K >= 3, 2) polygon corners")
    if speed <= 0 or radius <= 0 or num < 2:
        raise TrajectoryError("patrol: speed and radius must be > 0, num >= 2")
    pieces = _pieces(corners, radius)
    bounds = np.concatenate([[0.0], np.cumsum([p[2] for p in pieces])])
    s = start + np.arange(num) * speed * dt
    q = np.mod(s, bounds[-1])
    k = np.clip(np.searchsorted(bounds, q, side="right") - 1, 0, len(pieces) - 1)
    u = q - bounds[k]
    xy, heading = np.zeros((num, 2)), np.zeros(num)
    for i, (kind, data, length) in enumerate(pieces):  # vectorised over the samples on each piece
        m = k == i
        if kind == "line":
            p0, d = data
            xy[m] = p0 + u[m, None] * d
            heading[m] = np.arctan2(d[1], d[0])
        else:
            centre, a0, turn = data
            ang = a0 + np.sign(turn) * u[m] / radius
            xy[m] = centre + radius * np.column_stack([np.cos(ang), np.sin(ang)])
            heading[m] = ang + np.sign(turn) * np.pi / 2
    heading = np.unwrap(heading)
    poses = _poses_from_planar_path(xy, heading, np.full(num, float(height)), s)
    return Trajectory(np.arange(num) * dt, poses, "patrol")

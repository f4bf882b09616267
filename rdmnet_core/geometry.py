"""SE(3) helpers in numpy (float64): composition, inversion, quaternions, errors, weighted Procrustes, twists
(the exact exponential map and its adjoint)."""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a 3-vector."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (no general matrix inverse)."""
    R = T[:3, :3]
    t = T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation projected onto SO(3) (SVD).

    Registrars hand back rotations that are orthonormal only to ~1e-6 (small_gicp also keeps whatever error its
    initial guess had); chained through keyframes and exact-inverse formulas, such errors double at every keyframe.
    Every transform entering the chain is therefore re-projected.
    """
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return make_transform(R, T[:3, 3])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply 4x4 ``T`` to (N, 3) points; keeps the input dtype."""
    pts = np.asarray(points)
    out = pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(pts.dtype, copy=False)


def rotation_angle(R: np.ndarray) -> float:
    """Geodesic angle of a rotation matrix in radians.

    atan2(sin, cos) rather than arccos(cos): a float32 rotation is orthonormal only to ~3e-7, and arccos turns
    that round-off into a false angle of ~7e-4 rad near the identity.
    """
    R = np.asarray(R[:3, :3], dtype=np.float64)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.arctan2(np.linalg.norm(vee) / 2.0, (np.trace(R) - 1.0) / 2.0))


def relative_errors(T_est: np.ndarray, T_gt: np.ndarray) -> Tuple[float, float]:
    """(RRE in degrees, RTE in metres) as defined by the RDMNet/GeoTransformer evaluation."""
    rre = np.degrees(rotation_angle(T_est[:3, :3].T @ T_gt[:3, :3]))
    rte = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    return float(rre), rte


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), the ROS / TUM order, with w >= 0."""
    q = Rotation.from_matrix(R[:3, :3]).as_quat()
    return -q if q[3] < 0 else q


def from_quaternion_xyzw(q: np.ndarray, t: Optional[np.ndarray] = None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()
    if t is not None:
        T[:3, 3] = t
    return T


def log_se3_vector(T: np.ndarray) -> np.ndarray:
    """(translation, rotation vector) 6-vector of a transform: small-motion parametrisation for twists."""
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()])


def exp_se3_vector(v: np.ndarray) -> np.ndarray:
    """Inverse of :func:`log_se3_vector`."""
    return make_transform(Rotation.from_rotvec(v[3:6]).as_matrix(), v[:3])


def weighted_procrustes(src: np.ndarray, ref: np.ndarray, weights: Optional[np.ndarray] = None) -> np.ndarray:
    """Least-squares rigid transform mapping ``src`` onto ``ref`` (Kabsch/Umeyama without scale), float64.

    Returns identity when the weights carry no information (fewer than 3 effective points).
    """
    src = np.asarray(src, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    if len(src) < 3 or w.sum() <= 0:
        return np.eye(4)
    w = w / w.sum()
    cs = w @ src
    cr = w @ ref
    H = (src - cs).T @ ((ref - cr) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, cr - R @ cs)


# ------------------------------------------------------------------------ twists (the SE(3) exponential map)
def skew(w: np.ndarray) -> np.ndarray:
    """3x3 cross-product matrix: ``skew(w) @ v == np.cross(w, v)``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def twist_log(T: np.ndarray) -> np.ndarray:
    """Twist (rho, phi) with ``T = exp([rho, phi]^)``, the exact SE(3) logarithm: the constant body velocity x dt
    that produces ``T``. Not :func:`log_se3_vector`, which keeps the translation as it is (rho != t once phi != 0)."""
    phi = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-6:
        c = 1.0 / 12.0
    else:
        c = (1.0 - theta * np.sin(theta) / (2.0 * (1.0 - np.cos(theta)))) / theta**2
    V_inv = np.eye(3) - 0.5 * K + c * (K @ K)
    return np.concatenate([V_inv @ T[:3, 3], phi])


def twist_exp(xi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`twist_log`: the transform a constant body twist ``xi`` (rho, phi) produces."""
    rho, phi = np.asarray(xi[:3], float), np.asarray(xi[3:6], float)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-6:
        V = np.eye(3) + 0.5 * K + (K @ K) / 6.0
    else:
        V = np.eye(3) + (1 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * (K @ K)
    return make_transform(Rotation.from_rotvec(phi).as_matrix(), V @ rho)


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint for (translation, rotation) ordering: exp(Ad(T) xi) T = T exp(xi)."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = skew(t) @ R
    Ad[3:, 3:] = R
    return Ad

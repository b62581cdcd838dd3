"""SE(3) helpers. Poses are 4×4 ``T_a_b`` = pose of frame b in frame a (metres, radians).

Quaternions are ``wxyz`` (viser's convention) everywhere in Assent. pybullet and scipy use
``xyzw``: :func:`quat_xyzw_to_wxyz` / :func:`quat_wxyz_to_xyzw` are the one place that converts.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """4×4 homogeneous transform from a 3×3 rotation ``R`` and a translation ``p`` (m)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=float)
    if p is not None:
        T[:3, 3] = np.asarray(p, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, using Rᵀ (no general matrix inverse)."""
    T = np.asarray(T, dtype=float)
    R, p = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ p)


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map N×3 points expressed in frame b into frame a."""
    P = np.asarray(points_b, dtype=float)
    single = P.ndim == 1
    P = P.reshape(-1, 3)
    out = P @ np.asarray(T_a_b)[:3, :3].T + np.asarray(T_a_b)[:3, 3]
    return out[0] if single else out


def quat_xyzw_to_wxyz(q_xyzw) -> np.ndarray:
    """pybullet/scipy ``xyzw`` → Assent/viser ``wxyz``."""
    return np.asarray(q_xyzw, dtype=float)[..., [3, 0, 1, 2]]  # one (4,) or many (N, 4)


def quat_wxyz_to_xyzw(q_wxyz) -> np.ndarray:
    """Assent/viser ``wxyz`` → pybullet/scipy ``xyzw``."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float)
    return np.array([x, y, z, w])


def quat_wxyz_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``wxyz`` of a rotation matrix (3×3; or N×3×3 → N×4 in one call)."""
    return quat_xyzw_to_wxyz(Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat())


def R_from_quat_wxyz(q_wxyz) -> np.ndarray:
    """Rotation matrix of a quaternion given as ``wxyz``."""
    return Rotation.from_quat(quat_wxyz_to_xyzw(q_wxyz)).as_matrix()


def T_from_pq_xyzw(p, q_xyzw) -> np.ndarray:
    """4×4 transform(s) from position(s) (m) and unit quaternion(s) ``xyzw`` as pybullet gives
    them: (3,), (4,) → 4×4, or N×3, N×4 → N×4×4 — one vectorised formula, for the per-tick poses
    of every link (scipy's ``Rotation`` per link cost ~40 µs each, 1.7 ms a rig snapshot)."""
    P, Q = np.asarray(p, dtype=float), np.asarray(q_xyzw, dtype=float)
    single = Q.ndim == 1
    P, Q = P.reshape(-1, 3), Q.reshape(-1, 4)
    Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    x, y, z, w = Q.T
    T = np.zeros((len(Q), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    T[:, :3, 3] = P
    T[:, 3, 3] = 1.0
    return T[0] if single else T


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations (rad), in [0, π]."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))

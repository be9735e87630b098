"""Quaternion helpers over arrays (vectorised; the filter's per-sample scalar code is in orientation.py).

Convention (used by all of fusion/): quaternions are scalar-first (w, x, y, z), unit norm,
Hamilton product. ``q_world_sensor`` rotates a vector from sensor to world coordinates:
v_world = q * v_sensor * conj(q) = R(q) @ v_sensor. World = ENU (x east, y north, z up; north is
magnetic north).
"""
from __future__ import annotations

import numpy as np
from gyromag.acquire.jitmath import qmul_arrays

#: Hamilton product a * b for (..., 4) wxyz arrays (broadcasting); one definition for the
#: simulator and fusion (acquire/jitmath.py).
mul = qmul_arrays


def conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def row_norm(v: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """np.linalg.norm(v, axis=1): its own formula (the same numbers), without its Python layer,
    which costs more than the sum on a live batch."""
    return np.sqrt(np.add.reduce(v * v, axis=1, keepdims=keepdims))


def normalise(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz -> (..., 3, 3) rotation matrices R with v_world = R @ v_sensor."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) wxyz with w >= 0 (scipy's Rotation.from_matrix)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    shp = R.shape[:-2]
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(shp + (4,))


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q) @ v for (..., 4) and (..., 3) arrays."""
    return np.einsum("...ij,...j->...i", to_matrix(q), np.asarray(v, dtype=np.float64))


def from_axis_angle(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    h = 0.5 * np.asarray(angle_rad, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(h), np.sin(h) * axis], -1)


def from_rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, (..., 3)) -> quaternion."""
    v = np.asarray(v, dtype=np.float64)
    a = np.linalg.norm(v, axis=-1, keepdims=True)
    s = np.where(a > 1e-12, np.sin(0.5 * a) / np.where(a > 1e-12, a, 1.0), 0.5)
    return np.concatenate([np.cos(0.5 * a), s * v], -1)


def angle_rad(q: np.ndarray) -> np.ndarray:
    """Rotation angle of q in [0, pi]."""
    w = np.abs(np.asarray(q, dtype=np.float64)[..., 0])
    return 2.0 * np.arccos(np.clip(w, 0.0, 1.0))


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation between (n,4) q0 and q1 at fractions u (n,) in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    small = th < 1e-6
    sth = np.where(small, 1.0, np.sin(th))
    a = np.where(small, 1.0 - u, np.sin((1.0 - u) * th) / sth)
    b = np.where(small, u, np.sin(u * th) / sth)
    return normalise(a * q0 + b * q1)


def interp(t_s: np.ndarray, q: np.ndarray, t_query_s: np.ndarray) -> np.ndarray:
    """Slerp a quaternion series (t_s increasing) at t_query_s (clamped at the ends)."""
    t_s = np.asarray(t_s, dtype=np.float64)
    tq = np.asarray(t_query_s, dtype=np.float64)
    if len(t_s) == 1:
        return np.repeat(q[:1], len(tq), 0)
    i = np.clip(np.searchsorted(t_s, tq, side="right") - 1, 0, len(t_s) - 2)
    dt = t_s[i + 1] - t_s[i]
    u = np.clip((tq - t_s[i]) / np.where(dt > 0, dt, 1.0), 0.0, 1.0)
    return slerp(q[i], q[i + 1], u)

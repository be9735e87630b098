"""Quaternion helpers and rotation chains with exact body angular rates.

Quaternions are numpy arrays (..., 4), scalar-first (w, x, y, z), Hamilton product; q maps
vectors from the rotated (body) frame to the reference frame: v_ref = q v_body q*.
Written with numpy rather than scipy Rotation because composing rotations in scipy 1.17 costs
~5 us per element (a 600k-sample chain would take seconds); conversions still use scipy.

A chain is R(t) = F1(t) F2(t) ... Fk(t), each factor a constant quaternion or a rotation by angle
theta_i(t) about a unit axis a_i fixed in the frame of the factor before it. ``chain`` returns its
body angular rate and angular acceleration exactly (analytic, no finite differences), from the
angles' analytic derivatives.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from gyromag.acquire.jitmath import qmul_arrays
from scipy.spatial.transform import Rotation

EX, EY, EZ = np.eye(3)


#: Hamilton product p q (broadcasting over leading axes): the one array definition
qmul = qmul_arrays


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcasting); np.cross is ~4x slower on (n,3) arrays."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse for unit quaternions)."""
    return np.asarray(q, float) * _CONJ


_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (...,3) by q: q v q* (body -> reference frame)."""
    q = np.asarray(q, float)
    w, u = q[..., :1], q[..., 1:]
    v = np.asarray(v, float)
    t = cross(u, v)
    t *= 2.0
    out = cross(u, t)
    t *= w
    out += t
    out += v
    return out


def qrot_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors by q*: reference frame -> body frame (R^T v)."""
    return qrot(np.asarray(q, float) * _CONJ, v)


def axis_angle(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Quaternions (n,4) of rotations by theta (n,) rad about unit axes (3,) or (n,3)."""
    h = 0.5 * np.asarray(theta, float)
    return np.concatenate([np.cos(h)[:, None], np.sin(h)[:, None] * np.asarray(axis, float)], axis=1)


def chain(factors: Sequence, n: int, order: int = 2):
    """Compose factors left to right, R = F1 F2 ... Fk; returns (q (n,4), omega_body (n,3), alpha_body (n,3)).

    A factor is a constant quaternion (4,) / (n,4), or a tuple (axis (3,)|(n,3), theta, dtheta,
    d2theta) with theta (n,) rad and its first and second time derivatives. ``order`` 0 skips the
    rates (returned as None), 1 skips alpha. Appending F = exp(a theta) on the right of R:
        omega' = F^T omega + a theta'
        alpha' = F^T alpha + a theta'' + (F^T omega) x (a theta')
    (from R'^T dR'/dt = F^T [omega]x F + [a theta']x and d(F^T)/dt = -[a theta']x F^T).
    """
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    w = np.zeros((n, 3)) if order >= 1 else None
    al = np.zeros((n, 3)) if order >= 2 else None
    for f in factors:
        if isinstance(f, tuple):
            q, w, al = append(q, w, al, *f)
        else:
            fi = np.asarray(f, float)
            q = qmul(q, fi)
            if w is not None:
                w = qrot_inv(fi, w)
            if al is not None:
                al = qrot_inv(fi, al)
    return q, w, al


def append(q, w, al, axis, th, dth=None, d2th=None):
    """Append one rotation factor exp(axis theta) on the right of a chain (see ``chain``)."""
    axis = np.asarray(axis, float)
    fi = axis_angle(axis, th)
    q = qmul(q, fi)
    if w is None:
        return q, None, None
    wf = qrot_inv(fi, w)
    aw = axis * np.asarray(dth, float)[:, None]
    w2 = wf + aw
    if al is None:
        return q, w2, None
    al2 = qrot_inv(fi, al) + axis * np.asarray(d2th, float)[:, None] + cross(wf, aw)
    return q, w2, al2


def accel_of_body_point(q: np.ndarray, w: np.ndarray, al: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Second time derivative of R r for r fixed in the body: R (alpha x r + omega x (omega x r))."""
    r = np.broadcast_to(np.asarray(r, float), w.shape)
    return qrot(q, cross(al, r) + cross(w, cross(w, r)))


def to_wxyz(R: Rotation) -> np.ndarray:
    """scipy Rotation -> quaternions scalar-first (w, x, y, z)."""
    return R.as_quat(scalar_first=True)


def smoothstep5(x: np.ndarray):
    """Quintic smoothstep S(x) (0 below 0, 1 above 1, C2): (S, dS/dx, d2S/dx2, integral of S from 0)."""
    x = np.asarray(x, dtype=float)
    c = np.clip(x, 0.0, 1.0)
    s = c ** 3 * (10 - 15 * c + 6 * c * c)
    ds = 30 * c * c * (1 - c) ** 2
    d2s = 60 * c * (1 - c) * (1 - 2 * c)
    integ = c ** 4 * (2.5 - 3 * c + c * c) + np.maximum(x - 1.0, 0.0)
    return s, ds, d2s, integ

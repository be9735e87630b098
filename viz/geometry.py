"""Pure geometry for the viewer: plane projections, fitted-ellipse outlines, circles, spheres, quaternions.

Quaternions in gyromag are scalar-first (w, x, y, z) and rotate sensor -> world (ENU);
rerun's are (x, y, z, w).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .entities import PLANE_AXES


def project(v: np.ndarray, plane: str) -> np.ndarray:
    """(n,3) vectors -> (n,2) coordinates on ``plane`` ("xy", "yz" or "zx")."""
    return v[:, PLANE_AXES[plane]]  # fancy indexing: a contiguous (n,2) copy in one numpy call


@lru_cache(maxsize=8)
def circle(n: int = 129, radius: float = 1.0) -> np.ndarray:
    """Closed circle as an (n,2) line strip (read-only: made once per (n, radius), as each
    calibration's three outlines ask for it; 20 us of a replay's 45 us per outline)."""
    a = np.linspace(0.0, 2.0 * np.pi, n)
    out = radius * np.stack((np.cos(a), np.sin(a)), axis=1)
    out.flags.writeable = False
    return out


def sphere_wireframe(n_lat: int = 5, n_lon: int = 6, n: int = 65) -> list[np.ndarray]:
    """Latitude and longitude circles of the unit sphere, as (n,3) line strips."""
    a = np.linspace(0.0, 2.0 * np.pi, n)
    strips = []
    for lat in np.linspace(-np.pi / 2, np.pi / 2, n_lat + 2)[1:-1]:
        r, z = np.cos(lat), np.sin(lat)
        strips.append(np.stack((r * np.cos(a), r * np.sin(a), np.full(n, z)), axis=1))
    for lon in np.linspace(0.0, np.pi, n_lon, endpoint=False):
        strips.append(np.stack((np.cos(a) * np.cos(lon), np.cos(a) * np.sin(lon), np.sin(a)), axis=1))
    return strips


def ellipse_outline(offset: np.ndarray, matrix: np.ndarray, plane: str, n: int = 97) -> np.ndarray:
    """Outline on ``plane`` of the fitted ellipsoid {M : |matrix (M - offset)| = 1}.

    The ellipsoid is M = offset + W u with W = inv(matrix) and |u| = 1; its projection (shadow) on
    the plane is P offset + L c with L L^T = P W W^T P^T and c on the unit circle. The shadow is
    what contains the projected raw points, just as the unit circle contains the projected
    corrected points. Returns an (n,2) closed line strip (NaN if matrix is singular).
    """
    i, j = PLANE_AXES[plane]
    try:
        W = np.linalg.inv(np.asarray(matrix, dtype=np.float64))
    except np.linalg.LinAlgError:
        return np.full((n, 2), np.nan)
    PW = W[[i, j], :]
    S = PW @ PW.T
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return np.full((n, 2), np.nan)
    c = np.asarray(offset, dtype=np.float64)[[i, j]]
    return c + circle(n) @ L.T


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """(n,4) scalar-first -> scalar-last."""
    return np.concatenate((q[:, 1:4], q[:, 0:1]), axis=1)


def conjugate_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Inverse rotation of unit quaternions (n,4) in xyzw order."""
    out = np.array(q_xyzw, dtype=np.float64, copy=True)
    out[:, :3] *= -1.0
    return out


def calib_sigmas(res) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma of (G, B) in uT from a CalibrationResult's ``cov`` (NaN where unknown)."""
    nan = np.full(3, np.nan)
    sig = getattr(res, "sigma", None)
    if sig is None:
        return nan, nan.copy()
    sig = np.asarray(sig, dtype=np.float64)
    if sig.shape[0] == 6:  # diag model: [gain(3), offset(3)]
        return sig[:3], sig[3:6]
    if sig.shape[0] == 12:  # full model: [A row-major (9), offset(3)]; G is diag(A)
        return sig[[0, 4, 8]], sig[9:12]
    return nan, nan.copy()

"""Method 1 of the seed: offline ("manual") fits over a whole recording, pure numpy/scipy.

- ``fit_circles``: a least-squares circle per rotation plane (XY, YZ, ZX), the way the paper
  does it by hand on the jig, then per-axis offsets and gains from the three circles.
- ``fit_ellipsoid_aligned``: axis-aligned ellipsoid (the paper's diagonal G), algebraic fit then
  geometric refinement.
- ``fit_ellipsoid_full``: general ellipsoid (symmetric 3x3 soft iron), algebraic then geometric.

All return a CalibrationResult whose quality figures are computed over the input.
"""
from __future__ import annotations

import numpy as np
from gyromag.acquire.errors import UserError
from scipy.optimize import least_squares

from .coverage import coverage_fraction
from .result import CalibrationResult, apply_calibration, from_diag, from_matrix

#: Scale applied to uT before the algebraic fits (conditioning only; any constant works).
_SCALE_UT = 50.0


def _smallest_eigvec(D: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit v minimising |D v| (total least squares of an algebraic conic/quadric)."""
    w, V = np.linalg.eigh(D.T @ D)
    return V[:, 0], float(w[0])


def algebraic_aligned(mag_uT: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Axis-aligned quadric a.x^2 + d.x + g = 0 through the points; (gain, offset) uT or None if not an ellipsoid."""
    c0 = mag_uT.mean(axis=0)
    X = (mag_uT - c0) / _SCALE_UT
    D = np.column_stack([X**2, X, np.ones(len(X))])
    v, _ = _smallest_eigvec(D)
    a, d, g = v[:3], v[3:6], v[6]
    if not (np.all(a > 0) or np.all(a < 0)):
        return None
    c = -d / (2 * a)
    k = float(np.sum(a * c**2) - g)
    if k / a[0] <= 0:
        return None
    gain = np.sqrt(k / a) * _SCALE_UT
    return gain, c * _SCALE_UT + c0


def algebraic_full(mag_uT: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """General quadric x'Qx + u'x + j = 0; (A symmetric uT, offset uT) or None if not an ellipsoid."""
    c0 = mag_uT.mean(axis=0)
    X = (mag_uT - c0) / _SCALE_UT
    x, y, z = X.T
    D = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, np.ones(len(X))])
    v, _ = _smallest_eigvec(D)
    Q = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    u = 2 * v[6:9]
    c = -0.5 * np.linalg.solve(Q, u)
    k = float(c @ Q @ c - v[9])
    W = Q / k  # (x-c)' W (x-c) = 1
    w, V = np.linalg.eigh(W)
    if np.any(w <= 0):
        return None
    A = V @ np.diag(1 / np.sqrt(w)) @ V.T * _SCALE_UT  # symmetric A with A^-T A^-1 = W
    return A, c * _SCALE_UT + c0


def _quality(res: CalibrationResult, mag_uT: np.ndarray, method: str, t_s) -> CalibrationResult:
    m = apply_calibration(res, mag_uT, normalize=False)
    res.residual_norm_rms = float(np.sqrt(np.mean((np.linalg.norm(m, axis=1) - 1) ** 2)))
    res.coverage = coverage_fraction(m)
    res.method = method
    res.t_s = float(t_s[-1]) if t_s is not None and len(t_s) else float("nan")
    res.n_samples = len(mag_uT)
    res.converged = True
    return res


def _check(mag_uT: np.ndarray, need: int = 20) -> np.ndarray:
    M = np.asarray(mag_uT, dtype=np.float64)
    M = M[np.all(np.isfinite(M), axis=1)]
    if len(M) < need:
        raise UserError(f"only {len(M)} finite magnetometer samples; a batch fit needs at least {need}")
    return M


#: The smallest |m| scatter (unitless) a fit's covariance assumes: about the noise of a real
#: magnetometer (0.05 uT at a 50 uT field). A fit to fewer or noise-free samples would otherwise
#: report a zero uncertainty.
RESIDUAL_FLOOR = 1e-3


def _cov_from_jac(r: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Parameter covariance s2 (J'J)^-1; one-line error if the data leave a parameter undetermined."""
    dof = max(len(r) - J.shape[1], 1)
    s2 = max(float(r @ r) / dof, RESIDUAL_FLOOR ** 2)
    JtJ = J.T @ J
    if not np.linalg.cond(JtJ) < 1e12:
        raise UserError("the magnetometer data do not determine every calibration parameter; "
                        "rotate the sensor about all three axes")
    return np.linalg.inv(JtJ) * s2


def fit_ellipsoid_aligned(mag_uT: np.ndarray, t_s=None) -> CalibrationResult:
    """Batch axis-aligned ellipsoid (paper's G, B): minimises sum(|diag(1/G)(M-B)| - 1)^2."""
    M = _check(mag_uT)
    init = algebraic_aligned(M)
    if init is None:
        raise UserError("the magnetometer data do not form an ellipsoid; rotate the sensor about all three axes")
    p0 = np.concatenate(init)

    def resid(p):
        return np.linalg.norm((M - p[3:]) / p[:3], axis=1) - 1.0

    sol = least_squares(resid, p0, method="lm")
    res = from_diag(np.abs(sol.x[:3]), sol.x[3:], cov=_cov_from_jac(sol.fun, sol.jac))
    return _quality(res, M, "ellipsoid", t_s)


def fit_ellipsoid_full(mag_uT: np.ndarray, t_s=None) -> CalibrationResult:
    """Batch general ellipsoid with symmetric soft iron A (rotation ambiguity of A resolved as symmetric)."""
    M = _check(mag_uT)
    init = algebraic_full(M)
    if init is None:
        raise UserError("the magnetometer data do not form an ellipsoid; rotate the sensor about all three axes")
    A0, c0 = init
    Ai = np.linalg.inv(A0)
    iu = np.triu_indices(3)
    p0 = np.concatenate([Ai[iu], c0])

    def unpack(p):
        S = np.zeros((3, 3))
        S[iu] = p[:6]
        return S + np.triu(S, 1).T, p[6:]

    def resid(p):
        S, c = unpack(p)
        return np.linalg.norm((M - c) @ S, axis=1) - 1.0

    sol = least_squares(resid, p0, method="lm")
    S, c = unpack(sol.x)
    A = np.linalg.inv(S)
    res = from_matrix(A, c)
    # covariance of [A row-major, offset] by first-order propagation from the fitted [S_upper, c]
    Cp = _cov_from_jac(sol.fun, sol.jac)
    J = np.zeros((12, 9))
    eps = 1e-6
    for k in range(9):
        dp = np.zeros(9)
        dp[k] = eps
        S2, c2 = unpack(sol.x + dp)
        J[:, k] = (np.concatenate([np.linalg.inv(S2).ravel(), c2]) - np.concatenate([A.ravel(), c])) / eps
    res.cov = J @ Cp @ J.T
    return _quality(res, M, "ellipsoid-full", t_s)


def _fit_circle(u: np.ndarray, v: np.ndarray) -> tuple[float, float, float]:
    """Kasa least-squares circle: (u-a)^2 + (v-b)^2 = r^2, linear in (2a, 2b, r^2 - a^2 - b^2)."""
    D = np.column_stack([u, v, np.ones_like(u)])
    s, *_ = np.linalg.lstsq(D, u * u + v * v, rcond=None)
    a, b = s[0] / 2, s[1] / 2
    return a, b, float(np.sqrt(max(s[2] + a * a + b * b, 0.0)))


#: Planes of the jig: (in-plane axes, rotation axis).
PLANES = {"xy": ((0, 1), 2), "yz": ((1, 2), 0), "zx": ((2, 0), 1)}


def plane_segments(gyro_dps: np.ndarray, min_rate_dps: float = 20.0, dominance: float = 0.9) -> dict[str, np.ndarray]:
    """Boolean masks of the samples rotating mostly about one sensor axis (the jig's circles)."""
    g = np.asarray(gyro_dps, dtype=np.float64)
    rate = np.linalg.norm(g, axis=1)
    out = {}
    for name, (_, k) in PLANES.items():
        out[name] = (rate > min_rate_dps) & (np.abs(g[:, k]) > dominance * rate)
    return out


def fit_circles(mag_uT: np.ndarray, gyro_dps: np.ndarray, t_s=None, min_samples: int = 30) -> CalibrationResult:
    """Method 1 by hand: a circle in each rotation plane gives two offsets and a radius.

    Offsets: mean of the two circle centres of each axis. Gains: with B fixed, the three gains
    that make |diag(1/G)(M - B)| = 1 on the circle samples (the radii alone mix G with the
    unknown out-of-plane component, so the unit-norm condition is used instead).
    """
    M = np.asarray(mag_uT, dtype=np.float64)
    segs = plane_segments(gyro_dps)
    fits = {}
    for name, ((i, j), k) in PLANES.items():
        sel = segs[name] & np.all(np.isfinite(M), axis=1)
        if sel.sum() < min_samples:
            raise UserError(f"circle method needs rotations about each sensor axis; too few samples rotating in the {name.upper()} plane")
        a, b, r = _fit_circle(M[sel, i], M[sel, j])
        fits[name] = (i, j, k, a, b, r, float(M[sel, k].mean()))
    B = np.zeros(3)
    cnt = np.zeros(3)
    for i, j, k, a, b, r, mk in fits.values():
        B[i] += a
        B[j] += b
        cnt[i] += 1
        cnt[j] += 1
    B /= cnt

    sel = np.any(np.column_stack(list(segs.values())), axis=1) & np.all(np.isfinite(M), axis=1)
    Ms = M[sel]

    def resid(logG):  # with B fixed by the circles, the unit-norm condition gives the three gains
        return np.linalg.norm((Ms - B) / np.exp(logG), axis=1) - 1.0

    r0 = np.mean([f[5] for f in fits.values()])
    sol = least_squares(resid, np.log(np.full(3, r0)))
    res = from_diag(np.exp(sol.x), B)
    res.extra = {k: {"centre_uT": [v[3], v[4]], "radius_uT": v[5]} for k, v in fits.items()}
    return _quality(res, M, "circle", t_s)

"""Sensor-to-segment alignment: rest detection (standing pose) and the knee's flexion axis.

The flexion axis is found in each sensor's own frame from gyro data during gait, with the hinge
constraint of Seel, Raisch, Schauer 2014 ("IMU-based joint angle measurement for gait analysis",
Sensors 14:6891), eq. 1-3: for a hinge, the two angular rates differ only along the axis, so
e_i = |w1_i x j1| - |w2_i x j2| = 0 for all samples i; j1, j2 are unit vectors in spherical
coordinates, solved by Levenberg-Marquardt (fusion/lm.py) on normal equations that numba-compiled
loops sum in one pass (``_hinge_normal``, ``_refine_normal``; hinge_residual and hinge_jacobian
are their numpy references). The sign of each axis is undetermined by the constraint; knee.py
fixes it (documented there). Quaternions are scalar-first (w, x, y, z).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .lm import LMSettings, levenberg_marquardt


def _unit(theta, phi):
    return np.array([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)])


def _angles(j):
    j = j / np.linalg.norm(j)
    return np.arcsin(np.clip(j[2], -1, 1)), np.arctan2(j[1], j[0])


def hinge_residual(p: np.ndarray, w1: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """e_i = |w1_i x j1| - |w2_i x j2| (rad/s) with j1, j2 = unit(p[0], p[1]), unit(p[2], p[3])."""
    return np.linalg.norm(np.cross(w1, _unit(p[0], p[1])), axis=1) - np.linalg.norm(np.cross(w2, _unit(p[2], p[3])), axis=1)


def _unit_partials(theta, phi):
    """d _unit / d theta and d _unit / d phi."""
    return (np.array([-np.sin(theta) * np.cos(phi), -np.sin(theta) * np.sin(phi), np.cos(theta)]),
            np.array([-np.cos(theta) * np.sin(phi), np.cos(theta) * np.cos(phi), 0.0]))


def hinge_jacobian(p: np.ndarray, w1: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """d e / d p, (n, 4): d|w x j|/dj = ((w x j) x w) / |w x j| times dj/d(theta, phi) (Seel 2014, eq. 3)."""
    cols = []
    for w, th, ph, sign in ((w1, p[0], p[1], 1.0), (w2, p[2], p[3], -1.0)):
        u = np.cross(w, _unit(th, ph))
        g = np.cross(u, w) / np.maximum(np.linalg.norm(u, axis=1), 1e-12)[:, None]
        dth, dph = _unit_partials(th, ph)
        cols += [sign * (g @ dth), sign * (g @ dph)]
    return np.stack(cols, axis=1)


@njit(cache=True, nogil=True)
def _unit_and_partials(th, ph, j, dth, dph):  # pragma: no cover - compiled
    """_unit and _unit_partials into j, dth, dph."""
    ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    j[0], j[1], j[2] = ct * cp, ct * sp, st
    dth[0], dth[1], dth[2] = -st * cp, -st * sp, ct
    dph[0], dph[1], dph[2] = -ct * sp, ct * cp, 0.0


@njit(cache=True, nogil=True)
def _accumulate(A, g, row, r):  # pragma: no cover - compiled
    """A += row row^T, g += row r (one residual's share of J^T J and J^T f)."""
    m = row.shape[0]
    for a in range(m):
        g[a] += row[a] * r
        for b in range(m):
            A[a, b] += row[a] * row[b]


@njit(cache=True, nogil=True)
def _hinge_normal(w1, w2, u1, u2, k, p, A, g):  # pragma: no cover - compiled
    """The normal equations of the hinge fit into A (J^T J) and g (J^T e); returns 1/2 |e|^2.
    e: hinge_residual's rows (their Jacobian: hinge_jacobian), then k (u1 . j1) and k (u2 . j2)."""
    j, dth, dph = np.empty((2, 3)), np.empty((2, 3)), np.empty((2, 3))
    _unit_and_partials(p[0], p[1], j[0], dth[0], dph[0])
    _unit_and_partials(p[2], p[3], j[1], dth[1], dph[1])
    A[:] = 0.0
    g[:] = 0.0
    row = np.empty(4)
    F = 0.0
    for i in range(w1.shape[0]):
        e = 0.0
        for s in range(2):
            w = w1[i] if s == 0 else w2[i]
            sign = 1.0 if s == 0 else -1.0
            ux = w[1] * j[s, 2] - w[2] * j[s, 1]  # u = w x j
            uy = w[2] * j[s, 0] - w[0] * j[s, 2]
            uz = w[0] * j[s, 1] - w[1] * j[s, 0]
            n = np.sqrt(ux * ux + uy * uy + uz * uz)
            e += sign * n
            inv = 1.0 / max(n, 1e-12)
            gx, gy, gz = (uy * w[2] - uz * w[1]) * inv, (uz * w[0] - ux * w[2]) * inv, (ux * w[1] - uy * w[0]) * inv
            row[2 * s] = sign * (gx * dth[s, 0] + gy * dth[s, 1] + gz * dth[s, 2])
            row[2 * s + 1] = sign * (gx * dph[s, 0] + gy * dph[s, 1] + gz * dph[s, 2])
        _accumulate(A, g, row, e)
        F += e * e
    for s in range(2):  # the long axes' prior rows
        u = u1 if s == 0 else u2
        row[:] = 0.0
        row[2 * s] = k * (u[0] * dth[s, 0] + u[1] * dth[s, 1] + u[2] * dth[s, 2])
        row[2 * s + 1] = k * (u[0] * dph[s, 0] + u[1] * dph[s, 1] + u[2] * dph[s, 2])
        r = k * (u[0] * j[s, 0] + u[1] * j[s, 1] + u[2] * j[s, 2])
        _accumulate(A, g, row, r)
        F += r * r
    return 0.5 * F


@njit(cache=True, nogil=True)
def _refine_normal(R1, R2, cd, sd, p, A, g):  # pragma: no cover - compiled
    """refine_axes' normal equations into A (J^T J) and g (J^T r); returns 1/2 |r|^2, with
    r_i = R1_i j1 - Rz(delta_i + c) R2_i j2 (3 rows a sample; cd, sd: cos and sin of delta_i)."""
    j, dth, dph = np.empty((2, 3)), np.empty((2, 3)), np.empty((2, 3))
    _unit_and_partials(p[0], p[1], j[0], dth[0], dph[0])
    _unit_and_partials(p[2], p[3], j[1], dth[1], dph[1])
    cc, sc = np.cos(p[4]), np.sin(p[4])
    A[:] = 0.0
    g[:] = 0.0
    a1, a2, b = np.empty(3), np.empty((3, 3)), np.empty(3)  # a2: R2 j2, R2 dth2, R2 dph2
    J = np.empty((3, 5))
    F = 0.0
    for i in range(R1.shape[0]):
        C, S = cd[i] * cc - sd[i] * sc, sd[i] * cc + cd[i] * sc  # cos, sin of delta_i + c
        for r in range(3):
            a1[r] = R1[i, r, 0] * j[0, 0] + R1[i, r, 1] * j[0, 1] + R1[i, r, 2] * j[0, 2]
            J[r, 0] = R1[i, r, 0] * dth[0, 0] + R1[i, r, 1] * dth[0, 1] + R1[i, r, 2] * dth[0, 2]
            J[r, 1] = R1[i, r, 0] * dph[0, 0] + R1[i, r, 1] * dph[0, 1] + R1[i, r, 2] * dph[0, 2]
            a2[0, r] = R2[i, r, 0] * j[1, 0] + R2[i, r, 1] * j[1, 1] + R2[i, r, 2] * j[1, 2]
            a2[1, r] = R2[i, r, 0] * dth[1, 0] + R2[i, r, 1] * dth[1, 1] + R2[i, r, 2] * dth[1, 2]
            a2[2, r] = R2[i, r, 0] * dph[1, 0] + R2[i, r, 1] * dph[1, 1] + R2[i, r, 2] * dph[1, 2]
        b[0], b[1], b[2] = C * a2[0, 0] - S * a2[0, 1], S * a2[0, 0] + C * a2[0, 1], a2[0, 2]
        for c in range(2):  # d r / d(theta2, phi2) = -Rz R2 d j2
            J[0, 2 + c] = -(C * a2[1 + c, 0] - S * a2[1 + c, 1])
            J[1, 2 + c] = -(S * a2[1 + c, 0] + C * a2[1 + c, 1])
            J[2, 2 + c] = -a2[1 + c, 2]
        J[0, 4], J[1, 4], J[2, 4] = S * a2[0, 0] + C * a2[0, 1], -(C * a2[0, 0] - S * a2[0, 1]), 0.0  # -dRz/dc R2 j2
        for r in range(3):
            e = a1[r] - b[r]
            _accumulate(A, g, J[r], e)
            F += e * e
    return 0.5 * F


def fit_hinge_axes(gyro1_dps: np.ndarray, gyro2_dps: np.ndarray, j1_init=None, j2_init=None,
                   max_samples: int = 3000, min_rate_dps: float = 30.0, up1=None, up2=None,
                   tilt_dps: float = 30.0):
    """Seel 2014 hinge axes (j1 in sensor 1's frame, j2 in sensor 2's) from paired gyro samples.

    Uses the samples where either rate exceeds ``min_rate_dps`` (at most ``max_samples``, evenly
    spaced, so the cost is bounded). Returns (j1, j2, rms_residual_dps) or None when too few samples.

    ``up1``, ``up2``: each segment's long axis in its sensor's frame (its "up" standing, or over
    gait), or None. Given, the knee's axis is held across them: the fit starts from the dominant
    rotation axis made perpendicular to it, and an axis along it costs as much as ``tilt_dps``
    more hinge residual RMS (deg/s; sin of the tilt from perpendicular times it; default 30: a
    20 deg tilt costs 10 deg/s, under a fifth of a real knee's residual). Seel's residual is flat
    enough that a thigh which turns much about its own long axis (a loose strap) pulls j1 onto
    it: on Marpino's walks j1 came 24-33 deg from the thigh's long axis on 10 trials of one
    walker, whose other trials had it at 72-78, and their knees peaked at 31-47 deg against 59-73.
    The shank's axis was 69-90 deg from its long axis on every real walk."""
    w1, w2 = _gait(gyro1_dps, gyro2_dps, min_rate_dps)
    if len(w1) < 50:
        return None
    if len(w1) > max_samples:
        sel = np.linspace(0, len(w1) - 1, max_samples).astype(np.int64)
        w1, w2 = w1[sel], w2[sel]

    # start: the dominant rotation axis of each sensor (flexion dominates gait rates)
    def dominant(w):
        _, _, vt = np.linalg.svd(w - 0.0, full_matrices=False)
        return vt[0]

    ups = [None if u is None else np.asarray(u, float) / np.linalg.norm(u) for u in (up1, up2)]

    def across(j, u):  # j made perpendicular to u (kept as it is if it lies along u)
        if u is None:
            return j
        v = j - (j @ u) * u
        return v / np.linalg.norm(v) if np.linalg.norm(v) > 1e-6 else j

    j1_0 = across(dominant(w1), ups[0]) if j1_init is None else np.asarray(j1_init, float)
    j2_0 = across(dominant(w2), ups[1]) if j2_init is None else np.asarray(j2_init, float)
    p0 = np.r_[_angles(j1_0), _angles(j2_0)]
    # each prior row: k (u . j), k = tilt_dps in rad/s times sqrt(n), so that n (k d / sqrt n)^2 =
    # n (tilt d)^2 on the summed squares; no long axis: no row (u = 0)
    k = np.radians(tilt_dps) * np.sqrt(len(w1))
    u1, u2 = (np.zeros(3) if u is None else u for u in ups)
    w1, w2 = np.ascontiguousarray(w1), np.ascontiguousarray(w2)
    A, g = np.empty((4, 4)), np.empty(4)

    def normal(p):
        return _hinge_normal(w1, w2, u1, u2, k, p, A, g), A.copy(), g.copy()

    x, _ = levenberg_marquardt(normal, p0, LMSettings(max_iter=200))
    e = hinge_residual(x, w1, w2)
    j1, j2 = _unit(x[0], x[1]), _unit(x[2], x[3])
    return j1, j2, float(np.degrees(np.sqrt(np.mean(e ** 2))))


def _gait(gyro1_dps, gyro2_dps, min_rate_dps: float):
    """The paired rates (rad/s) where both are finite and either exceeds ``min_rate_dps``."""
    g1 = np.ascontiguousarray(gyro1_dps, dtype=np.float64)
    g2 = np.ascontiguousarray(gyro2_dps, dtype=np.float64)
    return _gait_rows(g1, g2, float(np.radians(min_rate_dps)))


@njit(cache=True, nogil=True)
def _gait_rows(g1, g2, min_rate_rad):  # pragma: no cover - compiled
    """_gait as one loop (numpy's radians, isfinite, norms and gathers of ~10 k pairs cost ~0.7 ms
    a knee refit; the same products and sums, the same bits: tests/test_fusion_lm.py)."""
    n = g1.shape[0]
    w1, w2 = np.empty((n, 3)), np.empty((n, 3))
    k = 0
    for i in range(n):
        finite = True
        for c in range(3):
            w1[k, c] = g1[i, c] * (np.pi / 180.0)
            w2[k, c] = g2[i, c] * (np.pi / 180.0)
            finite = finite and np.isfinite(w1[k, c]) and np.isfinite(w2[k, c])
        n1 = np.sqrt(w1[k, 0] * w1[k, 0] + w1[k, 1] * w1[k, 1] + w1[k, 2] * w1[k, 2])
        n2 = np.sqrt(w2[k, 0] * w2[k, 0] + w2[k, 1] * w2[k, 1] + w2[k, 2] * w2[k, 2])
        if finite and max(n1, n2) > min_rate_rad:
            k += 1
    return w1[:k], w2[:k]


def relative_hinge_residual(gyro1_dps, gyro2_dps, j1, j2, min_rate_dps: float = 30.0) -> float:
    """The hinge residual relative to the motion it explains: RMS(e_i) / RMS(sqrt((|w1 x j1|^2 +
    |w2 x j2|^2) / 2)) over the samples where either rate exceeds ``min_rate_dps`` (unitless; NaN
    without any). The absolute residual (deg/s) grows with the walking speed and the soft
    tissue; relative, a real knee at its true pairing gives 0.33-0.70 (HuGaDB, Marpino's
    walking dataset), unrelated thigh and shank rates 0.64-1.40."""
    w1, w2 = _gait(gyro1_dps, gyro2_dps, min_rate_dps)
    if not len(w1):
        return float("nan")
    e1, e2 = np.linalg.norm(np.cross(w1, j1), axis=1), np.linalg.norm(np.cross(w2, j2), axis=1)
    return float(np.sqrt(np.mean((e1 - e2) ** 2)) / max(np.sqrt(np.mean(0.5 * (e1 ** 2 + e2 ** 2))), 1e-12))


def refine_axes(q1, q2, j1, j2, delta, max_turn_deg: float = 45.0):
    """The hinge axes refined on the orientations: j1, j2 and a correction c to the relative
    heading delta (one per row, rad: the heading windows' own, as the knee applies them) that
    minimise sum |R1 j1 - Rz(delta + c) R2 j2|^2 over gait (for a hinge the axis is one vector in
    the world, whatever each segment does). Seel's gyro fit leaves j1 loose when the thigh turns
    about one axis only, and a knee that is not a pure hinge (ab/adduction, tibial rotation in
    swing) then tilts it by tens of degrees; soft tissue (the sensor wobbling on the skin, about
    the segment's long axis most) tilts both by 8-17 deg on the simulated walks, where this
    brings them to 1-2 deg: the orientations average the wobble out, the norms of rates do not.
    A refined axis more than ``max_turn_deg`` (45) from its gyro fit is not taken (both stay as
    given): the segments' long axes also meet in the world (both near vertical), and a relative
    heading that drifts (no magnetometer, one not yet calibrated) can pull the fit onto them.
    q1/q2 paired thigh and shank orientations over gait; j2 signed so that Rz(delta) R2 j2 is
    along R1 j1. Returns (j1, j2), signed as given."""
    from . import quat

    # the matrices made once, and the heading's cos and sin (one pair when it is one number)
    d = np.asarray(delta, dtype=np.float64)
    d = np.ascontiguousarray(np.broadcast_to(d, (len(q1),)))
    R1, R2 = quat.to_matrix(q1), quat.to_matrix(q2)
    cd, sd = np.cos(d), np.sin(d)
    A, g = np.empty((5, 5)), np.empty(5)

    def normal(p):
        return _refine_normal(R1, R2, cd, sd, p, A, g), A.copy(), g.copy()

    x, _ = levenberg_marquardt(normal, np.r_[_angles(j1), _angles(j2), 0.0], LMSettings(max_iter=800))
    n1, n2 = _unit(x[0], x[1]), _unit(x[2], x[3])
    n1, n2 = (n1 if float(np.dot(n1, j1)) >= 0 else -n1), (n2 if float(np.dot(n2, j2)) >= 0 else -n2)
    cos_max = np.cos(np.radians(max_turn_deg))
    if float(np.dot(n1, j1)) < cos_max * np.linalg.norm(j1) or float(np.dot(n2, j2)) < cos_max * np.linalg.norm(j2):
        return np.asarray(j1, dtype=np.float64), np.asarray(j2, dtype=np.float64)
    return n1, n2


def count_strides(shank_gyro_dps: np.ndarray, fs_hz: float, swing_dps: float = 100.0,
                  min_stride_s: float = 0.6, swing_fraction: float = 0.5) -> int:
    """Strides among evenly spaced shank gyro samples: the peaks of its rate about its main axis
    (the swing's sagittal rate, 200-500 deg/s at mid-swing) over max(``swing_dps``,
    ``swing_fraction`` x its 97th percentile), at least ``min_stride_s`` apart, highest first.

    Not |w| over a threshold: on real walks (Marpino, HuGaDB) the heel strike's spikes and the
    stance's roll-over take the shank's |w| over 100 deg/s again, about twice a stride. These
    peaks give the stride period of the |w| autocorrelation within 15 % on 131 of 132 Marpino
    legs (a hemiparetic walker's is the other), and on every HuGaDB, qmt and biomechZoo leg."""
    g = np.asarray(shank_gyro_dps, dtype=np.float64)
    if len(g) < 3:
        return 0
    x = g @ np.linalg.eigh(g.T @ g)[1][:, -1]
    if np.percentile(x, 99) < -np.percentile(x, 1):  # the swing's sign is the larger one
        x = -x
    th = max(swing_dps, swing_fraction * float(np.percentile(x, 97)))
    top = np.flatnonzero((x[1:-1] > th) & (x[1:-1] >= x[:-2]) & (x[1:-1] > x[2:])) + 1
    # scipy.signal.find_peaks(distance=...)'s rule by hand: importing scipy.signal costs 0.25 s a run
    gap = max(1, int(round(min_stride_s * fs_hz)))
    free = np.ones(len(x), dtype=bool)
    n = 0
    for i in top[np.argsort(-x[top], kind="stable")].tolist():
        if free[i]:
            n += 1
            free[max(0, i - gap + 1):i + gap] = False
    return n

"""Sensor-to-segment alignment: rest detection (standing pose) and the knee's flexion axis.

The flexion axis is found in each sensor's own frame from gyro data during gait, with the hinge
constraint of Seel, Raisch, Schauer 2014 ("IMU-based joint angle measurement for gait analysis",
Sensors 14:6891), eq. 1-3: for a hinge, the two angular rates differ only along the axis, so
e_i = |w1_i x j1| - |w2_i x j2| = 0 for all samples i; j1, j2 are unit vectors in spherical
coordinates, solved by scipy.optimize.least_squares. The sign of each axis is undetermined by
the constraint; knee.py fixes it (documented there). Quaternions are scalar-first (w, x, y, z).
"""
from __future__ import annotations

import numpy as np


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
    from scipy.optimize import (
        least_squares,  # imported on first use: 0.3 s that live start-up and process need not wait for
    )

    if ups[0] is None and ups[1] is None:
        sol = least_squares(hinge_residual, p0, jac=hinge_jacobian, args=(w1, w2), method="lm", max_nfev=200)
        e = sol.fun
    else:
        k = np.radians(tilt_dps) * np.sqrt(len(w1))  # n (k d / sqrt n)^2 = n (tilt d)^2 on the summed squares
        us = [np.zeros(3) if u is None else u for u in ups]

        def residual(p):
            return np.r_[hinge_residual(p, w1, w2), k * (us[0] @ _unit(p[0], p[1])), k * (us[1] @ _unit(p[2], p[3]))]

        def jacobian(p):
            rows = np.zeros((2, 4))
            for r, (u, c) in enumerate(((us[0], 0), (us[1], 2))):
                dth, dph = _unit_partials(p[c], p[c + 1])
                rows[r, c], rows[r, c + 1] = k * (u @ dth), k * (u @ dph)
            return np.vstack([hinge_jacobian(p, w1, w2), rows])

        sol = least_squares(residual, p0, jac=jacobian, method="lm", max_nfev=200)
        e = sol.fun[:-2]
    j1, j2 = _unit(sol.x[0], sol.x[1]), _unit(sol.x[2], sol.x[3])
    return j1, j2, float(np.degrees(np.sqrt(np.mean(e ** 2))))


def _gait(gyro1_dps, gyro2_dps, min_rate_dps: float):
    w1 = np.radians(np.asarray(gyro1_dps, dtype=np.float64))
    w2 = np.radians(np.asarray(gyro2_dps, dtype=np.float64))
    ok = np.isfinite(w1).all(1) & np.isfinite(w2).all(1)
    ok &= np.maximum(np.linalg.norm(w1, axis=1), np.linalg.norm(w2, axis=1)) > np.radians(min_rate_dps)
    return w1[ok], w2[ok]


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
    from scipy.optimize import least_squares

    from . import quat

    # quat.rotate's matrices made once, not at each of the ~36 evaluations of a fit; its einsum (the
    # same sums), and one cos and sin for a relative heading that is one number (0.50 s -> 0.27 s
    # for the 24 fits of a 10 min replay, the same bits)
    d = np.asarray(delta, dtype=np.float64)
    d = d if d.ndim == 0 else np.broadcast_to(d, (len(q1),))
    R1, R2 = quat.to_matrix(q1), quat.to_matrix(q2)

    def residual(p):
        a1 = np.einsum("nij,j->ni", R1, _unit(p[0], p[1]))
        a2 = np.einsum("nij,j->ni", R2, _unit(p[2], p[3]))
        c, s_ = np.cos(d + p[4]), np.sin(d + p[4])
        b = np.stack([c * a2[:, 0] - s_ * a2[:, 1], s_ * a2[:, 0] + c * a2[:, 1], a2[:, 2]], axis=1)
        return (a1 - b).ravel()

    sol = least_squares(residual, np.r_[_angles(j1), _angles(j2), 0.0], method="lm", max_nfev=800)
    n1, n2 = _unit(sol.x[0], sol.x[1]), _unit(sol.x[2], sol.x[3])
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

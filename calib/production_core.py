"""Per-sample core of the production calibrator (numba-compiled; the same source runs as plain
Python + numpy when ``NUMBA_DISABLE_JIT=1``, which is how the reference path is tested).

Two EKF implementations live side by side and are selected by ``Coefficients.matrix_form``:
- matrix form (reference): textbook equations with full F, H, K matrices (numpy);
- structured form (fast): the same equations exploiting that F differs from I only in the m
  rows and H has 7-13 non-zeros per row (why by hand: numpy's per-call overhead on 12x12
  matrices caps a per-sample loop at ~25k samples/s).

State x = [m(3), a(k), B(3), b(3)]: m unit field in sensor frame, a the distortion parameters
(k = 3: diag(G) in uT, the paper's model; k = 9: full A row-major, uT), B hard iron (uT),
b gyro bias (rad/s). Equations (Simon, "Optimal State Estimation", 2006):
- predict (eq. 13.47): m_t = exp(-[w dt x]) m_{t-1}, w = (g_{t-1} + g_t)/2 - b; P = F P F' + Q;
- update (eq. 13.48): y = z - h(x), S = H P H' + R, K = P H' S^-1, x = x + K y;
- Joseph form (eq. 5.19): P = (I - K H) P (I - K H)' + K R K', valid for any K, which is what
  makes the Schmidt "consider" update (rows of K for a, B zeroed when a cell is saturated) safe.

Everything that persists between samples is one record of ``state_dtype`` (x, P, the coarse fit's
normal matrix, coverage cells, counters), read from Python as ``ProductionCalibrator.state.<name>``;
the settings enter as ``Coefficients`` (a NamedTuple derived once by calib.production) and the
state vector's layout as ``Layout``. The per-sample code of the structured form allocates nothing:
its small matrices are the scratch arrays of one ``work_dtype`` record, made once per calibrator
(allocating them every sample cost more than their arithmetic). The loop is ``run``: the time step, the coarse stage, then
``_ekf_step`` (propagate, field update, norm update, clip or restore, degeneracy and convergence).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from gyromag.acquire.jitmath import inv3_to, qexp_to, qmul_to, qnormalise
from numba import njit

from .coverage import cell_index

#: stages
S_COARSE, S_EKF, S_EKF_WAIT_M = 0, 1, 2

#: Scale of the coarse fit's coordinates (uT; conditioning only).
COARSE_SCALE_UT = 50.0


class Layout(NamedTuple):
    """Where the parts of x are: m at 0..2, a at ia.., B at iB.., b at ib..; a[q] is A[pi[q], pj[q]]."""

    full: bool
    k: int
    ia: int
    iB: int
    ib: int
    pi: np.ndarray
    pj: np.ndarray


class Coefficients(NamedTuple):
    """The settings (calib.settings.CalibratorSettings) in the loop's units, derived once."""

    r_mag: float  # uT^2, R of each magnetometer row
    q_dens: float  # rad^2/s
    q_quant: float  # rad/s
    gyro_scale_error: float
    q_bias: float  # (rad/s)^2/s
    q_offset: float  # uT^2/s
    r_norm: float
    gate_chi2: float
    recovery_s: float
    max_gap_s: float
    gain_min_uT: float
    gain_max_uT: float
    offset_max_uT: float
    gyro_bias_max_rad_s: float
    gain_ratio_max: float
    field_min_uT: float
    field_max_uT: float
    init_gain_uT: float
    init_offset_uT: float
    novelty_uT: float
    novelty_rad: float
    coarse_min_points: int
    coarse_every: int
    planarity_min: float
    coarse_residual_max: float
    coarse_sigma_gain: float
    coarse_sigma_offset_uT: float
    coarse_eigengap_min: float
    sphere_after_points: int
    sphere_sigma_gain: float
    sphere_sigma_offset_uT: float
    sphere_eigengap_min: float
    handover_sigma_gain: float
    handover_sigma_offset_uT: float
    handover_sigma_m: float
    param_dt_s: float
    n_bands: int
    n_sectors: int
    cell_cap_s: float
    conv_gain_frac: float
    conv_offset_uT: float
    conv_residual: float
    conv_coverage: float
    residual_tau_s: float
    matrix_form: bool


def state_dtype(n: int, n_normal: int, n_cells: int) -> np.dtype:
    """The calibrator's state record for an n-state EKF, an n_normal-term coarse fit, n_cells cells."""
    f8, i8 = np.float64, np.int64
    return np.dtype([
        ("x", f8, n), ("P", f8, (n, n)),  # the EKF
        ("stage", i8), ("converged", np.bool_), ("converged_at_s", f8),
        ("have_t", np.bool_), ("t_prev_s", f8), ("w_prev_rad_s", f8, 3),
        ("rotation_rad", f8),  # gyro-integrated |w| dt
        ("q_rot", f8, 4), ("q_point", f8, 4),  # attitude since the start, and at the last coarse point
        # the coarse fit
        ("centre0_uT", f8, 3), ("last_point_uT", f8, 3), ("normal", f8, (n_normal, n_normal)),
        ("sum_x", f8, 3), ("sum_xx", f8, (3, 3)), ("n_points", i8), ("points_since_try", i8),
        ("n_coarse_tries", i8), ("last_planarity", f8), ("last_coarse_residual", f8),
        ("last_sigma_gain", f8), ("last_sigma_offset_uT", f8),
        ("prev_gain_uT", f8, 3), ("prev_offset_uT", f8, 3), ("coarse_stable", np.bool_),
        ("n_handovers", i8), ("n_sphere", i8), ("n_restarts", i8),
        # excitation awareness and coverage
        ("t_param_s", f8), ("cell_s", f8, n_cells), ("seen", f8, n_cells),
        # gating, residuals and counters
        # the last field update's innovation y = M - h [uT] and its covariance S = H P H' + R [uT^2],
        # and y' S^-1 y (unitless; gated at gate_chi2), kept for diagnostics as filterpy keeps y and S
        ("last_innovation_uT", f8, 3), ("last_innovation_cov_uT2", f8, (3, 3)),
        ("last_nis", f8), ("was_rejected", np.bool_), ("rejected_run_s", f8),
        ("r2_sum", f8), ("r2_n", i8), ("ema_r2", f8),
        ("n_samples", i8), ("n_rejected", i8), ("n_episodes", i8), ("n_recoveries", i8),
        ("n_frozen", i8), ("n_numeric", i8),
    ])


def work_dtype(n: int) -> np.dtype:
    """The loop's scratch arrays for an n-state EKF (nothing in it persists from one sample to the
    next); a 3-row update (the field) and a 1-row one (the norm) each have their own."""
    f8 = np.float64
    return np.dtype([
        ("dq", f8, 4),  # exp(w dt / 2) of the rotation since the start
        ("A", f8, (3, 3)), ("Ai", f8, (3, 3)),  # the distortion and its inverse
        ("Rm", f8, (3, 3)), ("Fb", f8, (3, 3)), ("T", f8, (3, n)),  # the predict's F blocks and F P
        ("H", f8, (3, n)), ("y", f8, 3), ("S", f8, (3, 3)), ("Si", f8, (3, 3)),  # the field rows
        ("PHt", f8, (n, 3)), ("Siu", f8, (3, 3)), ("K", f8, (n, 3)), ("KS", f8, (n, 3)),
        ("Hn", f8, (1, n)), ("yn", f8, 1), ("Rn", f8, (1, 1)),  # the norm row
        ("PHt1", f8, (n, 1)), ("S1", f8, (1, 1)), ("Si1", f8, (1, 1)), ("K1", f8, (n, 1)), ("KS1", f8, (n, 1)),
        ("nz", np.int64, (3, n)),  # the non-zero columns of each row of H
    ])


@njit(cache=True)
def _rot_exp_neg_to(R: np.ndarray, th0: float, th1: float, th2: float) -> None:
    """R <- exp(-[th x]) (Rodrigues): rotates a sensor-frame vector by -th (the frame turned by +th)."""
    a = math.sqrt(th0 * th0 + th1 * th1 + th2 * th2)
    R[:, :] = 0.0
    R[0, 0], R[1, 1], R[2, 2] = 1.0, 1.0, 1.0
    if a < 1e-15:
        return
    k0, k1, k2 = -th0 / a, -th1 / a, -th2 / a
    s, c = math.sin(a), 1.0 - math.cos(a)
    # R = I + s [k x] + c [k x]^2, with [k x]^2 = k k' - I written out
    R[0, 0] += c * (k0 * k0 - 1.0)
    R[1, 1] += c * (k1 * k1 - 1.0)
    R[2, 2] += c * (k2 * k2 - 1.0)
    R[0, 1] += -s * k2 + c * k0 * k1
    R[1, 0] += s * k2 + c * k0 * k1
    R[0, 2] += s * k1 + c * k0 * k2
    R[2, 0] += -s * k1 + c * k0 * k2
    R[1, 2] += -s * k0 + c * k1 * k2
    R[2, 1] += s * k0 + c * k1 * k2


@njit(cache=True)
def _amat_to(A: np.ndarray, x: np.ndarray, ia: int, pi: np.ndarray, pj: np.ndarray) -> None:
    """A <- the 3x3 distortion from the parameter states."""
    A[:, :] = 0.0
    for q in range(pi.shape[0]):
        A[pi[q], pj[q]] = x[ia + q]


# ---- the EKF, matrix form (reference) -------------------------------------------------------
@njit(cache=True)
def _predict_matrix(x, P, Rm, dt, q_ang, q_bias, q_off, im, ib):
    """P = F P F' + Q with the full F (eq. 13.47)."""
    n = x.shape[0]
    m_new = Rm @ x[im:im + 3]
    F = np.eye(n)
    F[im:im + 3, im:im + 3] = Rm
    Sk = np.array([[0.0, -m_new[2], m_new[1]], [m_new[2], 0.0, -m_new[0]], [-m_new[1], m_new[0], 0.0]])
    F[im:im + 3, ib:ib + 3] = -dt * Sk  # d m_t / d b
    Q = np.zeros((n, n))
    for r in range(3):
        Q[im + r, im + r] = q_ang
        Q[ib + r, ib + r] = q_bias
        Q[ib - 3 + r, ib - 3 + r] = q_off
    x[im:im + 3] = m_new
    P[:, :] = F @ P @ F.T + Q


@njit(cache=True)
def _update_matrix(x, P, H, y, R, keep):
    """Vector update with gain rows masked by ``keep`` (1 update, 0 consider), Joseph form."""
    n = x.shape[0]
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    for r in range(n):
        K[r, :] *= keep[r]
    x += K @ y
    IKH = np.eye(n) - K @ H
    P[:, :] = IKH @ P @ IKH.T + K @ R @ K.T


# ---- the EKF, structured form (fast) --------------------------------------------------------
@njit(cache=True)
def _predict_fast(x, P, Rm, dt, q_ang, q_bias, q_off, im, ib, Fb, T):
    """P = F P F' + Q where F = I except rows m: [Rm ... -dt[m x] ...] (same result as the matrix form);
    Fb (3,3) and T (3,n) are scratch."""
    n = x.shape[0]
    m0, m1, m2 = x[im], x[im + 1], x[im + 2]
    mn0 = Rm[0, 0] * m0 + Rm[0, 1] * m1 + Rm[0, 2] * m2
    mn1 = Rm[1, 0] * m0 + Rm[1, 1] * m1 + Rm[1, 2] * m2
    mn2 = Rm[2, 0] * m0 + Rm[2, 1] * m1 + Rm[2, 2] * m2
    # Fb = -dt [m_new x]
    Fb[0, 0], Fb[0, 1], Fb[0, 2] = 0.0, dt * mn2, -dt * mn1
    Fb[1, 0], Fb[1, 1], Fb[1, 2] = -dt * mn2, 0.0, dt * mn0
    Fb[2, 0], Fb[2, 1], Fb[2, 2] = dt * mn1, -dt * mn0, 0.0
    x[im], x[im + 1], x[im + 2] = mn0, mn1, mn2
    # T = F P: only the m rows change
    for r in range(3):
        for c in range(n):
            v = 0.0
            for k in range(3):
                v += Rm[r, k] * P[im + k, c] + Fb[r, k] * P[ib + k, c]
            T[r, c] = v
    # P' = T F': only the m columns change; m rows come from T
    for r in range(n):
        if r >= im and r < im + 3:
            continue
        a0, a1, a2 = P[r, im], P[r, im + 1], P[r, im + 2]
        b0, b1, b2 = P[r, ib], P[r, ib + 1], P[r, ib + 2]
        for c in range(3):
            v = Rm[c, 0] * a0 + Rm[c, 1] * a1 + Rm[c, 2] * a2 + Fb[c, 0] * b0 + Fb[c, 1] * b1 + Fb[c, 2] * b2
            P[r, im + c] = v
            P[im + c, r] = v
    for r in range(3):
        for c in range(3):
            v = 0.0
            for k in range(3):
                v += T[r, im + k] * Rm[c, k] + T[r, ib + k] * Fb[c, k]
            P[im + r, im + c] = v
    for r in range(3):
        P[im + r, im + r] += q_ang
        P[ib + r, ib + r] += q_bias
        P[ib - 3 + r, ib - 3 + r] += q_off


@njit(cache=True)
def _innov_fast(P, H, R, PHt, S, nz):
    """PHt <- P H' and S <- H P H' + R = H (P H') + R, skipping the zeros of H (same result as the
    matrix form); nz (p, n) int scratch: the columns of each row of H that are not 0, in order."""
    n = P.shape[0]
    p = H.shape[0]
    for j in range(p):  # for speed: H has 1-7 non-zeros a row, the loops below visit only those
        k = 0
        for c in range(n):
            if H[j, c] != 0.0:
                nz[j, k] = c
                k += 1
        if k < n:
            nz[j, k] = -1
    for r in range(n):
        for j in range(p):
            v = 0.0
            for k in range(n):
                c = nz[j, k]
                if c < 0:
                    break
                v += P[r, c] * H[j, c]
            PHt[r, j] = v
    for i in range(p):
        for j in range(p):
            v = R[i, j]
            for k in range(n):
                c = nz[i, k]
                if c < 0:
                    break
                v += H[i, c] * PHt[c, j]
            S[i, j] = v


@njit(cache=True)
def _gain_update_fast(x, P, y, keep, PHt, S, Si, K, KS):
    """Given PHt = P H' and S (``_innov_fast``): K = P H' S^-1 with the rows masked by ``keep``,
    x += K y, P' = P - K(HP) - (PH')K' + K S K' (Joseph, expanded); Si, K, KS are scratch."""
    n = x.shape[0]
    p = S.shape[0]
    if p == 1:
        Si[0, 0] = 1.0 / S[0, 0]
    elif p == 3:
        inv3_to(Si, S)
    else:
        Si[:, :] = np.linalg.inv(S)
    K[:, :] = 0.0  # the rows not kept stay 0
    for r in range(n):
        if keep[r] == 0.0:
            continue
        for j in range(p):
            v = 0.0
            for i in range(p):
                v += PHt[r, i] * Si[i, j]
            K[r, j] = v
    for r in range(n):
        v = 0.0
        for j in range(p):
            v += K[r, j] * y[j]
        x[r] += v
    for r in range(n):
        for j in range(p):
            v = 0.0
            for i in range(p):
                v += K[r, i] * S[i, j]
            KS[r, j] = v
    for r in range(n):
        for c in range(r, n):
            v = P[r, c]
            for j in range(p):
                v += -K[r, j] * PHt[c, j] - PHt[r, j] * K[c, j] + KS[r, j] * K[c, j]
            P[r, c] = v
            P[c, r] = v


@njit(cache=True)
def _update_fast(x, P, H, y, R, keep, PHt, S, Si, K, KS, nz):
    """Same as ``_update_matrix``, through ``_innov_fast`` and ``_gain_update_fast``; PHt, K, KS
    (n,p), S, Si (p,p) and nz (p,n) are scratch."""
    _innov_fast(P, H, R, PHt, S, nz)
    _gain_update_fast(x, P, y, keep, PHt, S, Si, K, KS)


# ---- coarse stage: online algebraic ellipsoid fit ---------------------------------------------
@njit(cache=True)
def _design_row(M0, M1, M2, c0, full):
    X0, X1, X2 = (M0 - c0[0]) / COARSE_SCALE_UT, (M1 - c0[1]) / COARSE_SCALE_UT, (M2 - c0[2]) / COARSE_SCALE_UT
    if full:
        return np.array([X0 * X0, X1 * X1, X2 * X2, 2 * X0 * X1, 2 * X0 * X2, 2 * X1 * X2, 2 * X0, 2 * X1, 2 * X2, 1.0])
    return np.array([X0 * X0, X1 * X1, X2 * X2, X0, X1, X2, 1.0])


@njit(cache=True)
def quadric_params(v, c0, full, gmin, gmax):
    """Quadric coefficients v -> (ok, A uT, B uT, k) for the ellipsoid (x-c)' W (x-c) = 1."""
    A = np.eye(3)
    B = np.zeros(3)
    if full:
        Q = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
        if abs(np.linalg.det(Q)) < 1e-300:
            return False, A, B, 0.0
        c = -np.linalg.solve(Q, v[6:9])
        k = c @ Q @ c - v[9]
        if k == 0.0:
            return False, A, B, 0.0
        ew, EV = np.linalg.eigh(Q / k)
        if ew[0] <= 0.0:
            return False, A, B, 0.0
        A = EV @ np.diag(1.0 / np.sqrt(ew)) @ EV.T * COARSE_SCALE_UT
        for r in range(3):
            if A[r, r] < gmin or A[r, r] > gmax:
                return False, A, B, 0.0
    else:
        a = v[0:3]
        if not ((a[0] > 0 and a[1] > 0 and a[2] > 0) or (a[0] < 0 and a[1] < 0 and a[2] < 0)):
            return False, A, B, 0.0
        c = -v[3:6] / (2.0 * a)
        k = np.sum(a * c * c) - v[6]
        if k / a[0] <= 0.0:
            return False, A, B, 0.0
        for r in range(3):
            g = math.sqrt(k / a[r]) * COARSE_SCALE_UT
            if g < gmin or g > gmax:
                return False, A, B, 0.0
            A[r, r] = g
    B = c * COARSE_SCALE_UT + c0
    return True, A, B, k


@njit(cache=True)
def coarse_solve(bn, npts, c0, full, gmin, gmax, gap_min):
    """Smallest-eigenvector quadric of the accumulated normal matrix.

    Returns (ok, A uT, B uT, rms(|m|-1), sigma_gain_frac, sigma_offset_uT). The 1-sigma figures
    are first-order: the eigenvector's uncertainty along eigenvector j is sqrt(w0 / (N w_j)),
    mapped to (A, B) by perturbing along the three weakest directions. A family of quadrics
    fitting the points (too little excitation) shows up as a large sigma, and as a small ratio
    of the second-smallest to the smallest eigenvalue (required >= ``gap_min``), which is
    scale-free and also catches correlated (non-white) residuals the sigma misses.
    """
    w, V = np.linalg.eigh(bn)
    v = V[:, 0]
    if not w[1] >= gap_min * max(w[0], 1e-300):
        return False, np.eye(3), np.zeros(3), np.inf, np.inf, np.inf
    ok, A, B, k = quadric_params(v, c0, full, gmin, gmax)
    if not ok:
        return False, A, B, np.inf, np.inf, np.inf
    res = 0.5 * math.sqrt(max(w[0], 0.0) / npts) / abs(k)
    sg = 0.0
    sb = 0.0
    for j in range(1, 4):
        dv = math.sqrt(max(w[0], 1e-300) / (npts * w[j]))
        for sgn in (-1.0, 1.0):
            v2 = v + sgn * dv * V[:, j]
            v2 = v2 / math.sqrt(np.sum(v2 * v2))
            ok2, A2, B2, k2 = quadric_params(v2, c0, full, gmin, gmax)
            if not ok2:
                return False, A, B, res, np.inf, np.inf
            for r in range(3):
                sg = max(sg, abs(A2[r, r] - A[r, r]) / A[r, r])
                sb = max(sb, abs(B2[r] - B[r]))
    return True, A, B, res, sg, sb


@njit(cache=True)
def sphere_solve(bn, npts, c0, gap_min):
    """Sphere |M - B|^2 = G^2 from the axis-aligned normal matrix (rows mapped by T: [x^2+y^2+z^2, x, y, z, 1]).

    Used when the ellipsoid is not unique yet: 4 parameters are determined by much less
    excitation; the EKF then resolves the per-axis gains with the gyro. Returns (ok, G uT, B uT).
    """
    T = np.zeros((5, 7))
    T[0, 0] = T[0, 1] = T[0, 2] = 1.0
    for r in range(4):
        T[1 + r, 3 + r] = 1.0
    Ns = T @ bn @ T.T
    w, V = np.linalg.eigh(Ns)
    v = V[:, 0]
    B = np.zeros(3)
    if not (w[1] >= gap_min * max(w[0], 1e-300)) or v[0] == 0.0:
        return False, 0.0, B
    c = -v[1:4] / (2.0 * v[0])
    k = np.sum(c * c) - v[4] / v[0]
    if k <= 0.0:
        return False, 0.0, B
    return True, math.sqrt(k) * COARSE_SCALE_UT, c * COARSE_SCALE_UT + c0


@njit(cache=True)
def planarity(sx, sxx, npts):
    """Smallest/largest eigenvalue of the raw-field scatter, and the largest (uT^2)."""
    mu = sx / npts
    C = sxx / npts - np.outer(mu, mu)
    ev = np.linalg.eigvalsh(C)
    if ev[2] <= 0.0:
        return 0.0, 0.0
    return max(ev[0], 0.0) / ev[2], ev[2]


@njit(cache=True)
def _integrate_rotation(q, dq, w0, w1, w2, dt):
    """q <- q * exp(w dt / 2): the sensor's rotation since the first sample, from the gyro alone,
    so excitation is measured from what the sensor did, never from the estimate (dq: scratch)."""
    qexp_to(dq, w0 * dt, w1 * dt, w2 * dt)
    qmul_to(q, q, dq)
    qnormalise(q)


@njit(cache=True)
def _rotated_since_point(st):
    """Angle (rad) between the sensor's attitude now and at the last coarse point."""
    d = 0.0
    for r in range(4):
        d += st.q_rot[r] * st.q_point[r]
    return 2.0 * math.acos(min(1.0, abs(d)))


@njit(cache=True)
def _zero_param_cov(P, lay):
    """Rows and columns of the parameters (a, B) in P set to 0: they are seeded afresh."""
    n = P.shape[0]
    for r in range(lay.ia, lay.ib):
        for c2 in range(n):
            P[r, c2] = 0.0
            P[c2, r] = 0.0


@njit(cache=True)
def _degenerate(x, c, lay):
    """A solution at a bound, with a gain outside the geomagnetic range, or with implausibly unequal
    gains is degenerate (never reported)."""
    gmin = math.inf
    gmax = 0.0
    for q in range(lay.k):
        if lay.pi[q] == lay.pj[q]:
            g = x[lay.ia + q]
            if g <= c.gain_min_uT * (1.0 + 1e-9) or g >= c.gain_max_uT * (1.0 - 1e-9):
                return True
            if g < c.field_min_uT or g > c.field_max_uT:
                return True
            gmin = min(gmin, g)
            gmax = max(gmax, g)
    for r in range(3):
        if abs(x[lay.iB + r]) >= c.offset_max_uT * (1.0 - 1e-9):
            return True
    return gmax > c.gain_ratio_max * gmin


@njit(cache=True)
def _restart(st, c, lay):
    """Back to the coarse stage from the arbitrary constants; the coarse points are kept."""
    for q in range(lay.k):
        st.x[lay.ia + q] = c.init_gain_uT if lay.pi[q] == lay.pj[q] else 0.0
    for r in range(3):
        st.x[lay.iB + r] = c.init_offset_uT
    _zero_param_cov(st.P, lay)
    st.cell_s[:] = 0.0
    st.stage = S_COARSE
    st.converged = False
    st.coarse_stable = False
    st.n_restarts += 1


@njit(cache=True)
def relearn(state):
    """The gyro pairing changed (the magnetometer lag was learnt, or moved): what was learnt with
    the old pairing is kept as the estimate, but every cell may update G, B again and convergence
    is decided afresh on the new pairing."""
    st = state[0]
    st.cell_s[:] = 0.0
    st.converged = False


@njit(cache=True)
def _add_point(st, c, lay, M0, M1, M2):
    """Add the sample to the coarse fit's normal matrix if it is novel: the gyro says the sensor
    turned by ``novelty_deg`` since the last point and the field moved by ``novelty_uT`` (noise at
    rest adds no points). Returns whether it was added."""
    if st.n_points == 0:
        st.centre0_uT[0], st.centre0_uT[1], st.centre0_uT[2] = M0, M1, M2
    d0, d1, d2 = M0 - st.last_point_uT[0], M1 - st.last_point_uT[1], M2 - st.last_point_uT[2]
    if not (st.n_points == 0 or (d0 * d0 + d1 * d1 + d2 * d2 >= c.novelty_uT ** 2
                                 and _rotated_since_point(st) >= c.novelty_rad)):
        return False
    st.last_point_uT[0], st.last_point_uT[1], st.last_point_uT[2] = M0, M1, M2
    st.q_point[:] = st.q_rot
    d = _design_row(M0, M1, M2, st.centre0_uT, lay.full)
    normal = st.normal
    normal += np.outer(d, d)
    rr = np.array([M0 - st.centre0_uT[0], M1 - st.centre0_uT[1], M2 - st.centre0_uT[2]])
    sum_x = st.sum_x
    sum_x += rr
    sum_xx = st.sum_xx
    sum_xx += np.outer(rr, rr)
    st.n_points += 1
    st.points_since_try += 1
    return True


@njit(cache=True)
def _seed_from_sphere(st, c, lay):
    """Fallback once ``sphere_after_points`` are in and the EKF has not started: one gain for all
    axes from a sphere fit, which needs much less excitation; the EKF resolves the rest."""
    if lay.full or st.stage != S_COARSE or c.sphere_after_points <= 0 or st.n_points < c.sphere_after_points:
        return False
    oks, Gs, Bs = sphere_solve(st.normal, st.n_points, st.centre0_uT, c.sphere_eigengap_min)
    if not (oks and Gs >= c.gain_min_uT and Gs <= c.gain_max_uT):
        return False
    _zero_param_cov(st.P, lay)
    for q in range(lay.k):
        st.x[lay.ia + q] = Gs
        st.P[lay.ia + q, lay.ia + q] = (c.sphere_sigma_gain * Gs) ** 2
    for r in range(3):
        st.x[lay.iB + r] = Bs[r]
        st.P[lay.iB + r, lay.iB + r] = c.sphere_sigma_offset_uT ** 2
    st.n_sphere += 1
    return True


@njit(cache=True)
def _seed_from_ellipsoid(st, c, lay, A, B, sgf, sgb):
    """Hand the coarse solution to the EKF: A, B with 1.5 x the fit's own 1-sigma, floored by the
    settings; it is stable when it agrees with the previous one within the convergence limits."""
    stable = st.n_handovers > 0
    for r in range(3):
        stable = stable and abs(A[r, r] - st.prev_gain_uT[r]) <= c.conv_gain_frac * A[r, r]
        stable = stable and abs(B[r] - st.prev_offset_uT[r]) <= c.conv_offset_uT
        st.prev_gain_uT[r] = A[r, r]
        st.prev_offset_uT[r] = B[r]
    st.coarse_stable = stable
    for q in range(lay.k):
        st.x[lay.ia + q] = A[lay.pi[q], lay.pj[q]]
    for r in range(3):
        st.x[lay.iB + r] = B[r]
    gmean = (A[0, 0] + A[1, 1] + A[2, 2]) / 3.0
    _zero_param_cov(st.P, lay)
    sgf2 = max(1.5 * sgf, c.handover_sigma_gain)
    sgb2 = max(1.5 * sgb, c.handover_sigma_offset_uT)
    for q in range(lay.k):
        sg = sgf2 * (A[lay.pi[q], lay.pj[q]] if lay.pi[q] == lay.pj[q] else gmean)
        st.P[lay.ia + q, lay.ia + q] = sg * sg
    for r in range(3):
        st.P[lay.iB + r, lay.iB + r] = sgb2 * sgb2
    st.n_handovers += 1


@njit(cache=True)
def _coarse_step(st, c, lay, M0, M1, M2):
    """The coarse stage: add a novel point; every ``coarse_every`` points try the fit, and on
    success seed G, B of the EKF from it (or from a sphere). Returns whether it seeded."""
    if not _add_point(st, c, lay, M0, M1, M2):
        return False
    if not (st.n_points >= c.coarse_min_points and st.points_since_try >= c.coarse_every):
        return False
    st.points_since_try = 0
    st.n_coarse_tries += 1
    pl, _lmax = planarity(st.sum_x, st.sum_xx, st.n_points)
    st.last_planarity = pl
    if pl < c.planarity_min:
        return False
    ok, A, B, res, sgf, sgb = coarse_solve(st.normal, st.n_points, st.centre0_uT, lay.full, c.gain_min_uT,
                                           c.gain_max_uT, c.coarse_eigengap_min)
    st.last_coarse_residual = res
    st.last_sigma_gain = sgf
    st.last_sigma_offset_uT = sgb
    if not (ok and res <= c.coarse_residual_max and sgf <= c.coarse_sigma_gain and sgb <= c.coarse_sigma_offset_uT):
        return _seed_from_sphere(st, c, lay)
    _seed_from_ellipsoid(st, c, lay, A, B, sgf, sgb)
    return True


# ---- the EKF's named steps ------------------------------------------------------------------------
@njit(cache=True)
def _time_step(st, c, t, g0, g1, g2):
    """dt since the last sample (0 across a gap or a step back) and the mid-point rate (rad/s)."""
    st.n_samples += 1
    if not st.have_t:
        st.q_rot[0] = 1.0
        st.q_point[0] = 1.0
        dt = 0.0
        st.w_prev_rad_s[0], st.w_prev_rad_s[1], st.w_prev_rad_s[2] = g0, g1, g2
        st.have_t = True
    else:
        dt = t - st.t_prev_s
    gap = dt > c.max_gap_s
    if not dt > 0.0 or gap:
        dt = 0.0
    w0 = 0.5 * (st.w_prev_rad_s[0] + g0)
    w1 = 0.5 * (st.w_prev_rad_s[1] + g1)
    w2 = 0.5 * (st.w_prev_rad_s[2] + g2)
    st.t_prev_s = t
    st.w_prev_rad_s[0], st.w_prev_rad_s[1], st.w_prev_rad_s[2] = g0, g1, g2
    st.rotation_rad += math.sqrt(w0 * w0 + w1 * w1 + w2 * w2) * dt
    return dt, gap, w0, w1, w2


@njit(cache=True)
def _corrected(x, lay, wk, M0, M1, M2):
    """e = M - B (raw field about the centre) and u = A^-1 e with |u|."""
    _amat_to(wk.A, x, lay.ia, lay.pi, lay.pj)
    Ai = wk.Ai
    inv3_to(Ai, wk.A)
    e0, e1, e2 = M0 - x[lay.iB], M1 - x[lay.iB + 1], M2 - x[lay.iB + 2]
    u0 = Ai[0, 0] * e0 + Ai[0, 1] * e1 + Ai[0, 2] * e2
    u1 = Ai[1, 0] * e0 + Ai[1, 1] * e1 + Ai[1, 2] * e2
    u2 = Ai[2, 0] * e0 + Ai[2, 1] * e1 + Ai[2, 2] * e2
    return e0, e1, e2, u0, u1, u2, math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)


@njit(cache=True)
def _reinit_m(st, c, u0, u1, u2, nu):
    """m from the field itself, its covariance reset: after a hand-over, a gap, or ``recovery_s``
    of continuous rejection (counted as a recovery)."""
    if st.stage == S_EKF and st.rejected_run_s > c.recovery_s:
        st.n_recoveries += 1
    st.rejected_run_s = 0.0
    st.x[0], st.x[1], st.x[2] = u0 / nu, u1 / nu, u2 / nu
    n = st.P.shape[0]
    for r in range(n):
        for c2 in range(3):
            st.P[r, c2] = 0.0
            st.P[c2, r] = 0.0
    for r in range(3):
        st.P[r, r] = c.handover_sigma_m ** 2
    st.stage = S_EKF


@njit(cache=True)
def _propagate(st, c, lay, wk, w0, w1, w2, dt):
    """Predict: m_t = exp(-[(w - b) dt x]) m_{t-1}, P = F P F' + Q (eq. 13.47)."""
    x = st.x
    wb0, wb1, wb2 = w0 - x[lay.ib], w1 - x[lay.ib + 1], w2 - x[lay.ib + 2]
    wn = math.sqrt(wb0 * wb0 + wb1 * wb1 + wb2 * wb2)
    Rm = wk.Rm
    _rot_exp_neg_to(Rm, wb0 * dt, wb1 * dt, wb2 * dt)
    sq = c.q_quant * dt
    sf = c.gyro_scale_error * wn * dt
    q_ang = c.q_dens * dt + sq * sq + sf * sf
    if dt > 0.0:
        if c.matrix_form:
            _predict_matrix(x, st.P, Rm, dt, q_ang, c.q_bias * dt, c.q_offset * dt, 0, lay.ib)
        else:
            _predict_fast(x, st.P, Rm, dt, q_ang, c.q_bias * dt, c.q_offset * dt, 0, lay.ib, wk.Fb, wk.T)


@njit(cache=True)
def _field_model(x, lay, wk, M0, M1, M2):
    """h = A m + B, its Jacobian H (3 x n) and the innovation y = M - h (in wk)."""
    H, y = wk.H, wk.y
    H[:, :] = 0.0
    Mv = (M0, M1, M2)
    for r in range(3):
        hr = x[lay.iB + r]
        for q in range(lay.k):
            if lay.pi[q] == r:
                hr += x[lay.ia + q] * x[lay.pj[q]]
                H[r, lay.pj[q]] += x[lay.ia + q]
                H[r, lay.ia + q] = x[lay.pj[q]]
        H[r, lay.iB + r] = 1.0
        y[r] = Mv[r] - hr
    return H, y


@njit(cache=True)
def _gate(st, c, wk, H, y, R_mag, dt):
    """Chi-square gate on y' S^-1 y (3 dof); a rejected sample is counted and only propagates m.
    Returns whether the sample is accepted."""
    S, Si = wk.S, wk.Si
    if c.matrix_form:
        S[:, :] = H @ st.P @ H.T + R_mag
    else:
        _innov_fast(st.P, H, R_mag, wk.PHt, S, wk.nz)  # its P H' and S serve the update too (P, H unchanged)
    inv3_to(Si, S)
    nis = 0.0
    for r in range(3):
        for c2 in range(3):
            nis += y[r] * Si[r, c2] * y[c2]
    st.last_innovation_uT[:] = y
    st.last_innovation_cov_uT2[:, :] = S
    st.last_nis = nis
    if nis > c.gate_chi2:
        st.n_rejected += 1
        if not st.was_rejected:
            st.n_episodes += 1
        st.was_rejected = True
        st.rejected_run_s += dt
        return False
    st.was_rejected = False
    st.rejected_run_s = 0.0
    return True


@njit(cache=True)
def _learning_mask(st, c, t, e0, e1, e2, keep_m, keep_all):
    """Which states this sample may update: G, B at most every ``param_dt`` (their information per
    second does not grow with the sample rate) and for ``cell_cap_s`` per direction cell
    (excitation awareness); otherwise m and the gyro bias only (Schmidt consider update).
    Coverage: the raw field's direction about the estimated centre, never the corrected field
    (whose noise a collapsing gain would inflate until it covers the sphere)."""
    cell = cell_index(e0, e1, e2, c.n_bands, c.n_sectors)
    if cell < 0:
        return keep_m
    st.seen[cell] = 1.0
    if not t - st.t_param_s >= c.param_dt_s * 0.999:
        return keep_m
    if st.cell_s[cell] >= c.cell_cap_s:
        st.n_frozen += 1
        return keep_m
    st.cell_s[cell] += c.param_dt_s
    st.t_param_s = t
    return keep_all


@njit(cache=True)
def _field_update(st, c, wk, H, y, R_mag, keep):
    """The magnetometer rows h = A m + B (eq. 13.48, Joseph form); called after ``_gate`` accepted
    the sample, whose P H' and S (in wk) it uses."""
    if c.matrix_form:
        _update_matrix(st.x, st.P, H, y, R_mag, keep)
    else:
        _gain_update_fast(st.x, st.P, y, keep, wk.PHt, wk.S, wk.Siu, wk.K, wk.KS)


@njit(cache=True)
def _norm_update(st, c, wk, keep, nu, dt):
    """The |m| residual statistics, then the paper's 4th observation row |m|^2 = 1."""
    r1 = nu - 1.0
    st.r2_sum += r1 * r1
    st.r2_n += 1
    alpha = dt / (c.residual_tau_s + dt) if st.r2_n > 1 else 1.0
    st.ema_r2 += alpha * (r1 * r1 - st.ema_r2)
    x, Hn, yn, Rn = st.x, wk.Hn, wk.yn, wk.Rn
    Hn[0, :] = 0.0
    Hn[0, 0], Hn[0, 1], Hn[0, 2] = 2 * x[0], 2 * x[1], 2 * x[2]
    yn[0] = 1.0 - (x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
    Rn[0, 0] = 1.0 * c.r_norm  # np.eye(1) * r_norm
    if c.matrix_form:
        _update_matrix(x, st.P, Hn, yn, Rn, keep)
    else:
        _update_fast(x, st.P, Hn, yn, Rn, keep, wk.PHt1, wk.S1, wk.Si1, wk.K1, wk.KS1, wk.nz)


@njit(cache=True)
def _clip_or_restore(st, c, lay, xs, Ps):
    """States clipped to their bounds, P symmetrised; a non-finite or lost state is replaced by the
    last good one (counted). Returns |m|."""
    x, P = st.x, st.P
    for q in range(lay.k):
        lo = c.gain_min_uT if lay.pi[q] == lay.pj[q] else -c.gain_max_uT
        x[lay.ia + q] = min(max(x[lay.ia + q], lo), c.gain_max_uT)
    for r in range(3):
        x[lay.iB + r] = min(max(x[lay.iB + r], -c.offset_max_uT), c.offset_max_uT)
        x[lay.ib + r] = min(max(x[lay.ib + r], -c.gyro_bias_max_rad_s), c.gyro_bias_max_rad_s)
    n = x.shape[0]
    nm = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
    ok = nm > 0.5 and nm < 2.0
    for r in range(n):
        ok = ok and math.isfinite(x[r]) and P[r, r] >= 0.0
        for c2 in range(r + 1, n):
            v = 0.5 * (P[r, c2] + P[c2, r])
            P[r, c2] = v
            P[c2, r] = v
            ok = ok and math.isfinite(v)
    if not ok:
        st.n_numeric += 1
        x[:] = xs
        P[:, :] = Ps
        nm = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
    return nm


@njit(cache=True)
def _check_convergence(st, c, lay, t):
    """Converged: the |m| residual, every gain and offset 1-sigma and the coverage within the
    settings, and two successive ellipsoid solutions agreeing (not needed from a prior or sphere)."""
    okc = math.sqrt(st.ema_r2) <= c.conv_residual and st.r2_n > 1
    okc = okc and (st.coarse_stable or st.n_handovers == 0)
    for q in range(lay.k):
        if lay.pi[q] == lay.pj[q]:
            okc = okc and math.sqrt(st.P[lay.ia + q, lay.ia + q]) <= c.conv_gain_frac * st.x[lay.ia + q]
    for r in range(3):
        okc = okc and math.sqrt(st.P[lay.iB + r, lay.iB + r]) <= c.conv_offset_uT
    if okc:
        cov = 0.0
        for c2 in range(st.seen.shape[0]):
            cov += st.seen[c2]
        okc = cov / st.seen.shape[0] >= c.conv_coverage
    if okc:
        st.converged = True
        st.converged_at_s = t


@njit(cache=True)
def _ekf_step(st, c, lay, wk, t, M0, M1, M2, w0, w1, w2, dt, gap, R_mag, keep_m, keep_all, xs, Ps, out_i):
    """One sample of the EKF stage: propagate, the field update, the norm update, clip or restore,
    the degeneracy and convergence checks."""
    e0, e1, e2, u0, u1, u2, nu = _corrected(st.x, lay, wk, M0, M1, M2)
    if st.stage == S_EKF_WAIT_M or gap or st.rejected_run_s > c.recovery_s:
        _reinit_m(st, c, u0, u1, u2, nu)
        out_i[0], out_i[1], out_i[2] = st.x[0], st.x[1], st.x[2]
        return
    xs[:] = st.x
    Ps[:, :] = st.P
    _propagate(st, c, lay, wk, w0, w1, w2, dt)
    H, y = _field_model(st.x, lay, wk, M0, M1, M2)
    if _gate(st, c, wk, H, y, R_mag, dt):
        keep = _learning_mask(st, c, t, e0, e1, e2, keep_m, keep_all)
        _field_update(st, c, wk, H, y, R_mag, keep)
        _norm_update(st, c, wk, keep, nu, dt)
    nm = _clip_or_restore(st, c, lay, xs, Ps)
    if _degenerate(st.x, c, lay):
        _restart(st, c, lay)
    elif not st.converged:
        _check_convergence(st, c, lay, t)
    out_i[0], out_i[1], out_i[2] = st.x[0] / nm, st.x[1] / nm, st.x[2] / nm


# ---- the per-sample loop ------------------------------------------------------------------------
@njit(cache=True, nogil=True)  # nogil: two sensors can run in two threads
def run(t_s, gyro_dps, mag_uT, out, state, coef, lay, work):
    """Process samples in order; all state persists in ``state`` (one record of ``state_dtype``),
    so any batch split gives identical results. ``coef`` is ``jitmath.as_record(Coefficients)``;
    ``work`` one record of ``work_dtype`` (scratch)."""
    st = state[0]
    c = coef[0]
    wk = work[0]
    d2r = math.pi / 180.0
    n = st.x.shape[0]
    R_mag = np.eye(3) * c.r_mag
    keep_all = np.ones(n)
    keep_m = np.ones(n)
    keep_m[lay.ia:lay.ib] = 0.0
    xs = st.x.copy()
    Ps = st.P.copy()
    for i in range(t_s.shape[0]):
        t = t_s[i]
        M0, M1, M2 = mag_uT[i, 0], mag_uT[i, 1], mag_uT[i, 2]
        g0, g1, g2 = gyro_dps[i, 0] * d2r, gyro_dps[i, 1] * d2r, gyro_dps[i, 2] * d2r
        if not math.isfinite(M0 + M1 + M2 + g0 + g1 + g2 + t):
            nm = math.sqrt(st.x[0] ** 2 + st.x[1] ** 2 + st.x[2] ** 2)
            for r in range(3):
                out[i, r] = st.x[r] / nm if nm > 0 else math.nan
            continue
        dt, gap, w0, w1, w2 = _time_step(st, c, t, g0, g1, g2)
        _integrate_rotation(st.q_rot, wk.dq, w0 - st.x[lay.ib], w1 - st.x[lay.ib + 1], w2 - st.x[lay.ib + 2], dt)
        if not st.converged and _coarse_step(st, c, lay, M0, M1, M2) and st.stage == S_COARSE:
            st.stage = S_EKF_WAIT_M
        if st.stage == S_COARSE:
            _e0, _e1, _e2, u0, u1, u2, nu = _corrected(st.x, lay, wk, M0, M1, M2)
            if nu > 0:
                st.x[0], st.x[1], st.x[2] = u0 / nu, u1 / nu, u2 / nu
            out[i, 0], out[i, 1], out[i, 2] = st.x[0], st.x[1], st.x[2]
            continue
        _ekf_step(st, c, lay, wk, t, M0, M1, M2, w0, w1, w2, dt, gap, R_mag, keep_m, keep_all, xs, Ps, out[i])

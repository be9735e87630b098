"""Per-sample core of the production calibrator (numba-compiled; the same source runs as plain
Python + numpy when ``NUMBA_DISABLE_JIT=1``, which is how the reference path is tested).

Two EKF implementations live side by side and are selected by ``cfg[C_MATRIX]``:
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
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .coverage import cell_index

# ---- st: persistent scalar state (float64 array) ------------------------------------------------
T_PREV, W_PREV, STAGE, CONV_AT, REJ_RUN, R2_SUM, R2_N, EMA_R2, ROT_ANGLE, LAST_M = 0, 1, 4, 5, 6, 7, 8, 9, 10, 11
C0, NB_ACC, N_REJ, N_SAMPLES, N_RECOV, CONVERGED, N_FROZEN, N_EPISODES, NB_SINCE, WAS_REJ = 14, 17, 18, 19, 20, 21, 22, 23, 24, 25
N_COARSE_TRIES, LAST_PLANARITY, LAST_COARSE_RES, N_NUMERIC, HAVE_T, LAST_SIG_G, LAST_SIG_B, N_HANDOVERS = 26, 27, 28, 29, 30, 31, 32, 33
PREV_G, PREV_B, COARSE_STABLE = 36, 39, 42  # last coarse solution (diag of A, B) and its agreement flag
T_PARAM = 43  # time of the last sample allowed to update G, B
N_SPHERE = 44  # sphere-seeded hand-overs
Q_ROT = 46  # (4) gyro-integrated rotation q_start_sensor (w, x, y, z): physical excitation, never the estimate
Q_PT = 50  # (4) Q_ROT at the last coarse point (novelty is rotation since then)
N_RESTARTS = 54  # degenerate solutions (a bound reached, implausible gains) that restarted the calibrator
ST_SIZE = 55
#: stages
S_COARSE, S_EKF, S_EKF_WAIT_M = 0, 1, 2

# ---- cfg: settings as floats ----------------------------------------------------------------
(C_FS, C_R_MAG, C_Q_DENS, C_Q_QUANT, C_SF, C_Q_BIAS, C_R_NORM, C_GATE, C_RECOV, C_GMIN, C_GMAX, C_BMAX,
 C_BIASMAX, C_NOVELTY, C_MINPTS, C_EVERY, C_PLANAR, C_FITRES, C_SIG_G, C_SIG_B, C_SIG_M, C_CELLCAP,
 C_NBANDS, C_NSECT, C_CONV_G, C_CONV_B, C_CONV_RES, C_CONV_COV, C_TAU, C_MAXGAP, C_G0, C_B0, C_MATRIX, C_CSIG_G, C_CSIG_B, C_EIGGAP, C_Q_OFF, C_PARAM_DT, C_SPHERE_N, C_SPHERE_SG, C_SPHERE_SB, C_SPHERE_GAP, C_NOVELTY_RAD, C_GRATIO, C_FMIN, C_FMAX) = range(46)
CFG_SIZE = 46

#: Scale of the coarse fit's coordinates (uT; conditioning only).
COARSE_SCALE_UT = 50.0


@njit(cache=True)
def _rot_exp_neg(th0: float, th1: float, th2: float) -> np.ndarray:
    """exp(-[th x]) (Rodrigues): rotates a sensor-frame vector by -th (the frame turned by +th)."""
    a = math.sqrt(th0 * th0 + th1 * th1 + th2 * th2)
    R = np.eye(3)
    if a < 1e-15:
        return R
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
    return R


@njit(cache=True)
def _amat(x: np.ndarray, ia: int, pi: np.ndarray, pj: np.ndarray) -> np.ndarray:
    """The 3x3 distortion A from the parameter states."""
    A = np.zeros((3, 3))
    for q in range(pi.shape[0]):
        A[pi[q], pj[q]] = x[ia + q]
    return A


@njit(cache=True)
def _inv3(A: np.ndarray) -> np.ndarray:
    """3x3 inverse by cofactors (A is well conditioned: bounded gains)."""
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    co00, co01, co02 = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * co00 + b * co01 + c * co02
    out = np.empty((3, 3))
    out[0, 0], out[1, 0], out[2, 0] = co00 / det, co01 / det, co02 / det
    out[0, 1], out[1, 1], out[2, 1] = -(b * i - c * h) / det, (a * i - c * g) / det, -(a * h - b * g) / det
    out[0, 2], out[1, 2], out[2, 2] = (b * f - c * e) / det, -(a * f - c * d) / det, (a * e - b * d) / det
    return out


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
def _predict_fast(x, P, Rm, dt, q_ang, q_bias, q_off, im, ib):
    """P = F P F' + Q where F = I except rows m: [Rm ... -dt[m x] ...] (same result as the matrix form)."""
    n = x.shape[0]
    m0, m1, m2 = x[im], x[im + 1], x[im + 2]
    mn0 = Rm[0, 0] * m0 + Rm[0, 1] * m1 + Rm[0, 2] * m2
    mn1 = Rm[1, 0] * m0 + Rm[1, 1] * m1 + Rm[1, 2] * m2
    mn2 = Rm[2, 0] * m0 + Rm[2, 1] * m1 + Rm[2, 2] * m2
    Fb = np.empty((3, 3))  # -dt [m_new x]
    Fb[0, 0], Fb[0, 1], Fb[0, 2] = 0.0, dt * mn2, -dt * mn1
    Fb[1, 0], Fb[1, 1], Fb[1, 2] = -dt * mn2, 0.0, dt * mn0
    Fb[2, 0], Fb[2, 1], Fb[2, 2] = dt * mn1, -dt * mn0, 0.0
    x[im], x[im + 1], x[im + 2] = mn0, mn1, mn2
    # T = F P: only the m rows change
    T = np.empty((3, n))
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
def _innov_cov_fast(P, H, R):
    """S = H P H' + R skipping the zeros of H (same result as the matrix form)."""
    n = P.shape[0]
    p = H.shape[0]
    S = R.copy()
    for i in range(p):
        for a in range(n):
            ha = H[i, a]
            if ha == 0.0:
                continue
            for j in range(p):
                v = 0.0
                for b in range(n):
                    hb = H[j, b]
                    if hb != 0.0:
                        v += P[a, b] * hb
                S[i, j] += ha * v
    return S


@njit(cache=True)
def _update_fast(x, P, H, y, R, keep):
    """Same as ``_update_matrix`` with P' = P - K(HP) - (PH')K' + K S K' (Joseph, expanded)."""
    n = x.shape[0]
    p = H.shape[0]
    PHt = np.zeros((n, p))
    for r in range(n):
        for j in range(p):
            v = 0.0
            for c in range(n):
                hc = H[j, c]
                if hc != 0.0:
                    v += P[r, c] * hc
            PHt[r, j] = v
    S = np.zeros((p, p))
    for i in range(p):
        for j in range(p):
            v = R[i, j]
            for c in range(n):
                hc = H[i, c]
                if hc != 0.0:
                    v += hc * PHt[c, j]
            S[i, j] = v
    if p == 1:
        Si = np.empty((1, 1))
        Si[0, 0] = 1.0 / S[0, 0]
    elif p == 3:
        Si = _inv3(S)
    else:
        Si = np.linalg.inv(S)
    K = np.zeros((n, p))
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
    KS = np.zeros((n, p))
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
def _integrate_rotation(st, w0, w1, w2, dt):
    """Q_ROT <- Q_ROT * exp(w dt / 2): the sensor's rotation since the first sample, from the gyro
    alone, so excitation is measured from what the sensor did, never from the estimate."""
    a0, a1, a2, a3 = st[Q_ROT], st[Q_ROT + 1], st[Q_ROT + 2], st[Q_ROT + 3]
    h0, h1, h2 = 0.5 * w0 * dt, 0.5 * w1 * dt, 0.5 * w2 * dt
    hn = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
    c = math.cos(hn)
    sc = math.sin(hn) / hn if hn > 1e-12 else 1.0
    b0, b1, b2, b3 = c, sc * h0, sc * h1, sc * h2
    q0 = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
    q1 = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
    q2 = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
    q3 = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0
    qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    st[Q_ROT], st[Q_ROT + 1], st[Q_ROT + 2], st[Q_ROT + 3] = q0 / qn, q1 / qn, q2 / qn, q3 / qn


@njit(cache=True)
def _rotated_since_point(st):
    """Angle (rad) between the sensor's attitude now and at the last coarse point."""
    d = 0.0
    for r in range(4):
        d += st[Q_ROT + r] * st[Q_PT + r]
    return 2.0 * math.acos(min(1.0, abs(d)))


@njit(cache=True)
def _degenerate(x, ia, pi, pj, cfg):
    """A solution at a bound, with a gain outside the geomagnetic range, or with implausibly unequal
    gains is degenerate (never reported)."""
    gmin = math.inf
    gmax = 0.0
    for q in range(pi.shape[0]):
        if pi[q] == pj[q]:
            g = x[ia + q]
            if g <= cfg[C_GMIN] * (1.0 + 1e-9) or g >= cfg[C_GMAX] * (1.0 - 1e-9):
                return True
            if g < cfg[C_FMIN] or g > cfg[C_FMAX]:
                return True
            gmin = min(gmin, g)
            gmax = max(gmax, g)
    iB = ia + pi.shape[0]
    for r in range(3):
        if abs(x[iB + r]) >= cfg[C_BMAX] * (1.0 - 1e-9):
            return True
    return gmax > cfg[C_GRATIO] * gmin


@njit(cache=True)
def _restart(x, P, st, cfg, pi, pj, cell_t):
    """Back to the coarse stage from the arbitrary constants; the coarse points are kept."""
    k = pi.shape[0]
    n = x.shape[0]
    ia, iB = 3, 3 + k
    for q in range(k):
        x[ia + q] = cfg[C_G0] if pi[q] == pj[q] else 0.0
    for r in range(3):
        x[iB + r] = cfg[C_B0]
    for r in range(ia, iB + 3):
        for c2 in range(n):
            P[r, c2] = 0.0
            P[c2, r] = 0.0
    cell_t[:] = 0.0
    st[STAGE] = S_COARSE
    st[CONVERGED] = 0.0
    st[COARSE_STABLE] = 0.0
    st[N_RESTARTS] += 1.0


@njit(cache=True)
def _coarse_step(M0, M1, M2, x, P, st, cfg, pi, pj, bn, sx, sxx, full):
    """Add a novel raw point to the coarse fit; every ``coarse_every`` points try it, and on
    success write its A, B and covariance into (x, P) (cross-covariances to them zeroed).
    A point is novel when the gyro says the sensor turned by ``novelty_deg`` since the last one
    and the field moved by ``novelty_uT``: noise at rest adds no points."""
    if st[NB_ACC] == 0.0:
        st[C0], st[C0 + 1], st[C0 + 2] = M0, M1, M2
    d0, d1, d2 = M0 - st[LAST_M], M1 - st[LAST_M + 1], M2 - st[LAST_M + 2]
    if not (st[NB_ACC] == 0.0 or (d0 * d0 + d1 * d1 + d2 * d2 >= cfg[C_NOVELTY] ** 2
                                  and _rotated_since_point(st) >= cfg[C_NOVELTY_RAD])):
        return False
    st[LAST_M], st[LAST_M + 1], st[LAST_M + 2] = M0, M1, M2
    for r in range(4):
        st[Q_PT + r] = st[Q_ROT + r]
    d = _design_row(M0, M1, M2, st[C0:C0 + 3], full)
    bn += np.outer(d, d)
    rr = np.array([M0 - st[C0], M1 - st[C0 + 1], M2 - st[C0 + 2]])
    sx += rr
    sxx += np.outer(rr, rr)
    st[NB_ACC] += 1.0
    st[NB_SINCE] += 1.0
    if not (st[NB_ACC] >= cfg[C_MINPTS] and st[NB_SINCE] >= cfg[C_EVERY]):
        return False
    st[NB_SINCE] = 0.0
    st[N_COARSE_TRIES] += 1.0
    pl, _lmax = planarity(sx, sxx, st[NB_ACC])
    st[LAST_PLANARITY] = pl
    if pl < cfg[C_PLANAR]:
        return False
    ok, A, B, res, sgf, sgb = coarse_solve(bn, st[NB_ACC], st[C0:C0 + 3], full, cfg[C_GMIN], cfg[C_GMAX], cfg[C_EIGGAP])
    st[LAST_COARSE_RES] = res
    st[LAST_SIG_G] = sgf
    st[LAST_SIG_B] = sgb
    if not (ok and res <= cfg[C_FITRES] and sgf <= cfg[C_CSIG_G] and sgb <= cfg[C_CSIG_B]):
        # fallback: a sphere seed once enough points are in and the EKF has not started
        if full or st[STAGE] != S_COARSE or cfg[C_SPHERE_N] <= 0.0 or st[NB_ACC] < cfg[C_SPHERE_N]:
            return False
        oks, Gs, Bs = sphere_solve(bn, st[NB_ACC], st[C0:C0 + 3], cfg[C_SPHERE_GAP])
        if not (oks and Gs >= cfg[C_GMIN] and Gs <= cfg[C_GMAX]):
            return False
        k = pi.shape[0]
        n = x.shape[0]
        ia, iB, ib = 3, 3 + k, 6 + k
        for r in range(ia, ib):
            for c2 in range(n):
                P[r, c2] = 0.0
                P[c2, r] = 0.0
        for q in range(k):
            x[ia + q] = Gs
            P[ia + q, ia + q] = (cfg[C_SPHERE_SG] * Gs) ** 2
        for r in range(3):
            x[iB + r] = Bs[r]
            P[iB + r, iB + r] = cfg[C_SPHERE_SB] ** 2
        st[N_SPHERE] += 1.0
        return True
    # stable when this solution agrees with the previous one within the convergence limits
    stable = st[N_HANDOVERS] > 0.0
    for r in range(3):
        stable = stable and abs(A[r, r] - st[PREV_G + r]) <= cfg[C_CONV_G] * A[r, r]
        stable = stable and abs(B[r] - st[PREV_B + r]) <= cfg[C_CONV_B]
        st[PREV_G + r] = A[r, r]
        st[PREV_B + r] = B[r]
    st[COARSE_STABLE] = 1.0 if stable else 0.0
    k = pi.shape[0]
    n = x.shape[0]
    ia, iB, ib = 3, 3 + k, 6 + k
    for q in range(k):
        x[ia + q] = A[pi[q], pj[q]]
    for r in range(3):
        x[iB + r] = B[r]
    gmean = (A[0, 0] + A[1, 1] + A[2, 2]) / 3.0
    for r in range(ia, ib):
        for c2 in range(n):
            P[r, c2] = 0.0
            P[c2, r] = 0.0
    # hand-over covariance: 1.5 x the fit's own 1-sigma, floored by the settings
    sgf2 = max(1.5 * sgf, cfg[C_SIG_G])
    sgb2 = max(1.5 * sgb, cfg[C_SIG_B])
    for q in range(k):
        sg = sgf2 * (A[pi[q], pj[q]] if pi[q] == pj[q] else gmean)
        P[ia + q, ia + q] = sg * sg
    for r in range(3):
        P[iB + r, iB + r] = sgb2 * sgb2
    st[N_HANDOVERS] += 1.0
    return True


# ---- the per-sample loop ------------------------------------------------------------------------
@njit(cache=True, nogil=True)  # nogil: two sensors can run in two threads
def run(t_s, gyro_dps, mag_uT, out, x, P, st, cfg, pi, pj, bn, sx, sxx, cell_t, seen, full):
    """Process samples in order; all state persists in the arrays, so any batch split is identical."""
    n = x.shape[0]
    k = pi.shape[0]
    im, ia, iB, ib = 0, 3, 3 + k, 6 + k
    d2r = math.pi / 180.0
    nb, ns = int(cfg[C_NBANDS]), int(cfg[C_NSECT])
    matrix = cfg[C_MATRIX] != 0.0
    Rmag = np.eye(3) * cfg[C_R_MAG]
    Rn = np.eye(1) * cfg[C_R_NORM]
    keep_all = np.ones(n)
    keep_m = np.ones(n)
    for q in range(ia, ib):
        keep_m[q] = 0.0
    xs = x.copy()
    Ps = P.copy()
    for i in range(t_s.shape[0]):
        t = t_s[i]
        M0, M1, M2 = mag_uT[i, 0], mag_uT[i, 1], mag_uT[i, 2]
        g0, g1, g2 = gyro_dps[i, 0] * d2r, gyro_dps[i, 1] * d2r, gyro_dps[i, 2] * d2r
        finite = math.isfinite(M0 + M1 + M2 + g0 + g1 + g2 + t)
        if not finite:
            nm = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
            for r in range(3):
                out[i, r] = x[r] / nm if nm > 0 else math.nan
            continue
        st[N_SAMPLES] += 1.0
        if st[HAVE_T] == 0.0:
            st[Q_ROT] = st[Q_PT] = 1.0
            dt = 0.0
            st[W_PREV], st[W_PREV + 1], st[W_PREV + 2] = g0, g1, g2
            st[HAVE_T] = 1.0
        else:
            dt = t - st[T_PREV]
        gap = dt > cfg[C_MAXGAP]
        if not dt > 0.0 or gap:
            dt = 0.0
        w0 = 0.5 * (st[W_PREV] + g0)
        w1 = 0.5 * (st[W_PREV + 1] + g1)
        w2 = 0.5 * (st[W_PREV + 2] + g2)
        st[T_PREV] = t
        st[W_PREV], st[W_PREV + 1], st[W_PREV + 2] = g0, g1, g2
        st[ROT_ANGLE] += math.sqrt(w0 * w0 + w1 * w1 + w2 * w2) * dt
        # excitation from the gyro alone (coarse-point novelty)
        _integrate_rotation(st, w0 - x[ib], w1 - x[ib + 1], w2 - x[ib + 2], dt)
        stage = int(st[STAGE])

        # --- coarse fit: runs until convergence; each valid solution (re)seeds G, B -------------
        if st[CONVERGED] == 0.0:
            if _coarse_step(M0, M1, M2, x, P, st, cfg, pi, pj, bn, sx, sxx, full):
                if stage == S_COARSE:
                    stage = S_EKF_WAIT_M
                    st[STAGE] = S_EKF_WAIT_M
        if stage == S_COARSE:
            Ai = _inv3(_amat(x, ia, pi, pj))
            u0 = Ai[0, 0] * (M0 - x[iB]) + Ai[0, 1] * (M1 - x[iB + 1]) + Ai[0, 2] * (M2 - x[iB + 2])
            u1 = Ai[1, 0] * (M0 - x[iB]) + Ai[1, 1] * (M1 - x[iB + 1]) + Ai[1, 2] * (M2 - x[iB + 2])
            u2 = Ai[2, 0] * (M0 - x[iB]) + Ai[2, 1] * (M1 - x[iB + 1]) + Ai[2, 2] * (M2 - x[iB + 2])
            nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            if nu > 0:
                x[0], x[1], x[2] = u0 / nu, u1 / nu, u2 / nu
            out[i, 0], out[i, 1], out[i, 2] = x[0], x[1], x[2]
            continue

        # --- EKF stages ------------------------------------------------------------------------
        A = _amat(x, ia, pi, pj)
        Ai = _inv3(A)
        e0, e1, e2 = M0 - x[iB], M1 - x[iB + 1], M2 - x[iB + 2]
        u0 = Ai[0, 0] * e0 + Ai[0, 1] * e1 + Ai[0, 2] * e2
        u1 = Ai[1, 0] * e0 + Ai[1, 1] * e1 + Ai[1, 2] * e2
        u2 = Ai[2, 0] * e0 + Ai[2, 1] * e1 + Ai[2, 2] * e2
        nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        if stage == S_EKF_WAIT_M or gap or st[REJ_RUN] > cfg[C_RECOV]:
            if stage == S_EKF and st[REJ_RUN] > cfg[C_RECOV]:
                st[N_RECOV] += 1.0
            st[REJ_RUN] = 0.0
            x[0], x[1], x[2] = u0 / nu, u1 / nu, u2 / nu
            for r in range(n):
                for c2 in range(3):
                    P[r, c2] = 0.0
                    P[c2, r] = 0.0
            for r in range(3):
                P[r, r] = cfg[C_SIG_M] ** 2
            st[STAGE] = S_EKF
            out[i, 0], out[i, 1], out[i, 2] = x[0], x[1], x[2]
            continue

        for r in range(n):
            xs[r] = x[r]
            for c2 in range(n):
                Ps[r, c2] = P[r, c2]
        # predict
        wb0, wb1, wb2 = w0 - x[ib], w1 - x[ib + 1], w2 - x[ib + 2]
        wn = math.sqrt(wb0 * wb0 + wb1 * wb1 + wb2 * wb2)
        Rm = _rot_exp_neg(wb0 * dt, wb1 * dt, wb2 * dt)
        sq = cfg[C_Q_QUANT] * dt
        sf = cfg[C_SF] * wn * dt
        q_ang = cfg[C_Q_DENS] * dt + sq * sq + sf * sf
        if dt > 0.0:
            if matrix:
                _predict_matrix(x, P, Rm, dt, q_ang, cfg[C_Q_BIAS] * dt, cfg[C_Q_OFF] * dt, im, ib)
            else:
                _predict_fast(x, P, Rm, dt, q_ang, cfg[C_Q_BIAS] * dt, cfg[C_Q_OFF] * dt, im, ib)
        # magnetometer update: h = A m + B
        H = np.zeros((3, n))
        y = np.empty(3)
        Mv = (M0, M1, M2)
        for r in range(3):
            hr = x[iB + r]
            for q in range(k):
                if pi[q] == r:
                    hr += x[ia + q] * x[pj[q]]
                    H[r, pj[q]] += x[ia + q]
                    H[r, ia + q] = x[pj[q]]
            H[r, iB + r] = 1.0
            y[r] = Mv[r] - hr
        if matrix:
            S = H @ P @ H.T + Rmag
        else:
            S = _innov_cov_fast(P, H, Rmag)
        Si = _inv3(S)
        nis = 0.0
        for r in range(3):
            for c2 in range(3):
                nis += y[r] * Si[r, c2] * y[c2]
        if nis > cfg[C_GATE]:
            st[N_REJ] += 1.0
            if st[WAS_REJ] == 0.0:
                st[N_EPISODES] += 1.0
            st[WAS_REJ] = 1.0
            st[REJ_RUN] += dt
        else:
            st[WAS_REJ] = 0.0
            st[REJ_RUN] = 0.0
            # coverage: the raw field's direction about the estimated centre (never the corrected
            # field, whose noise a collapsing gain would inflate until it covers the sphere)
            c = cell_index(e0, e1, e2, nb, ns)
            keep = keep_m
            if c >= 0:
                seen[c] = 1.0
                # G, B learn at most every param_dt (their information per second does not grow
                # with the sample rate: the field errors are correlated in time) and at most
                # cell_cap_s per cell (excitation awareness)
                if t - st[T_PARAM] >= cfg[C_PARAM_DT] * 0.999:
                    if cell_t[c] >= cfg[C_CELLCAP]:
                        st[N_FROZEN] += 1.0
                    else:
                        keep = keep_all
                        cell_t[c] += cfg[C_PARAM_DT]
                        st[T_PARAM] = t
            if matrix:
                _update_matrix(x, P, H, y, Rmag, keep)
            else:
                _update_fast(x, P, H, y, Rmag, keep)
            r1 = nu - 1.0
            st[R2_SUM] += r1 * r1
            st[R2_N] += 1.0
            alpha = dt / (cfg[C_TAU] + dt) if st[R2_N] > 1 else 1.0
            st[EMA_R2] += alpha * (r1 * r1 - st[EMA_R2])
            # |m|^2 = 1 pseudo-measurement (the paper's 4th observation row)
            Hn = np.zeros((1, n))
            Hn[0, 0], Hn[0, 1], Hn[0, 2] = 2 * x[0], 2 * x[1], 2 * x[2]
            yn = np.array([1.0 - (x[0] ** 2 + x[1] ** 2 + x[2] ** 2)])
            if matrix:
                _update_matrix(x, P, Hn, yn, Rn, keep)
            else:
                _update_fast(x, P, Hn, yn, Rn, keep)
        # bounds, symmetry, finiteness
        for q in range(k):
            if pi[q] == pj[q]:
                x[ia + q] = min(max(x[ia + q], cfg[C_GMIN]), cfg[C_GMAX])
            else:
                x[ia + q] = min(max(x[ia + q], -cfg[C_GMAX]), cfg[C_GMAX])
        for r in range(3):
            x[iB + r] = min(max(x[iB + r], -cfg[C_BMAX]), cfg[C_BMAX])
            x[ib + r] = min(max(x[ib + r], -cfg[C_BIASMAX]), cfg[C_BIASMAX])
        nm = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
        ok = nm > 0.5 and nm < 2.0
        for r in range(n):
            ok = ok and math.isfinite(x[r]) and P[r, r] >= 0.0
            for c2 in range(r + 1, n):
                v = 0.5 * (P[r, c2] + P[c2, r])
                P[r, c2] = v
                P[c2, r] = v
                ok = ok and math.isfinite(v)
        if not ok:  # numerically lost: restore the last good state, count it
            st[N_NUMERIC] += 1.0
            for r in range(n):
                x[r] = xs[r]
                for c2 in range(n):
                    P[r, c2] = Ps[r, c2]
            nm = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
        if _degenerate(x, ia, pi, pj, cfg):
            _restart(x, P, st, cfg, pi, pj, cell_t)
            out[i, 0], out[i, 1], out[i, 2] = x[0] / nm, x[1] / nm, x[2] / nm
            continue
        # convergence
        if st[CONVERGED] == 0.0:
            okc = math.sqrt(st[EMA_R2]) <= cfg[C_CONV_RES] and st[R2_N] > 1
            okc = okc and (st[COARSE_STABLE] != 0.0 or st[N_HANDOVERS] == 0.0)  # (no ellipsoid hand-over: prior or sphere start)
            for q in range(k):
                if pi[q] == pj[q]:
                    okc = okc and math.sqrt(P[ia + q, ia + q]) <= cfg[C_CONV_G] * x[ia + q]
            for r in range(3):
                okc = okc and math.sqrt(P[iB + r, iB + r]) <= cfg[C_CONV_B]
            if okc:
                cov = 0.0
                for c2 in range(seen.shape[0]):
                    cov += seen[c2]
                okc = cov / seen.shape[0] >= cfg[C_CONV_COV]
            if okc:
                st[CONVERGED] = 1.0
                st[CONV_AT] = t
        out[i, 0], out[i, 1], out[i, 2] = x[0] / nm, x[1] / nm, x[2] / nm

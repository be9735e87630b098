"""Per-sensor orientation: a quaternion EKF in the style of Saito et al. 2020.

Output: ``q_world_sensor``, the sensor-to-world rotation, unit quaternion, scalar-first
(w, x, y, z); v_world = R(q) v_sensor. World = ENU: x east, y north, z up; north is *magnetic*
north (the horizontal direction of the calibrated field). Without a magnetometer (6-axis mode)
the heading is the gyro's integral from an arbitrary start (the sensor x axis points east at the
first sample).

Model (Saito, Kizawa, Kobayashi, Miyawaki 2020, "Pose estimation by extended Kalman filter using
noise covariance matrices based on sensor output", ROBOMECH J. 7:36; notation of filterpy):

- state x = (q, b): orientation q and gyro bias b (rad/s). The covariance P (6x6) is kept on the
  error state (dtheta, db), dtheta a small rotation in *world* axes, q_true = exp(dtheta) * q.
  (Saito's 4x4 covariance of an additive quaternion is singular under the unit-norm constraint;
  the multiplicative form, Markley 2003, keeps its measurement models and noise rules.)
- predict (gyro drives it):  q <- q * exp(0.5 (w_m - b) dt),  F = [[I, -R dt], [0, I]],
  P <- F P F^T + Q.  [eq. P1, P2]
- Q from the gyro output (Saito's rule: rotation shows up in the gyro):
  Q_theta = dt (sigma_g^2 + (k_s |w|)^2) I,  Q_b = sigma_bw^2 dt I.  [eq. Q]
- accelerometer low-pass in an inertial frame (VQF, Laidig & Seel 2023): v <- R(dq)^T v, then
  v <- v + (dt / tau) (a - v), dq the predict step's rotation; gravity is constant in that frame,
  linear and centripetal acceleration average out (tau = ``acc_lp_tau_s``; 0: v = a).  [eq. A0]
- gravity update:  z = v / |v|,  h = R^T e_z,  H = [R^T [e_z]x, 0].  [eq. A1]
  R_a = (sigma_a^2 + (k_n (|v| - 1))^2 + (k_w |w|)^2 + (k_h |a - v|)^2) / dt I, skipped when the raw | |a| - 1 |
  exceeds ``acc_reject_g``. [eq. A2]
- magnetometer latency (``mag_delay_s`` = d behind the gyro): the field sample is carried forward
  over d at the current rate, m <- R(exp((w_m - b) d))^T m.  [eq. M0]
- heading update (magnetometer; heading only, so a disturbed field cannot tilt roll/pitch):
  m_w = R m,  z = atan2(m_w,x, m_w,y) (the heading error about world z),  h = dtheta_z,
  H = [0 0 1 0 0 0], and the roll/pitch gains K[0:2] (and, by default, the bias gains K[3:6])
  are set to 0 (Joseph form keeps P
  consistent with the gain actually used).  [eq. M1]
  R_m = (sigma_m^2 + (k_mn d|m|)^2 + (k_md d_dip)^2 + (k_mw |w|)^2) / (cos(dip)^2 dt), where d|m| and d_dip are the
  departures of |m| and of the dip angle from references learnt from accepted samples; skipped
  beyond ``mag_reject_norm`` / ``mag_reject_dip_deg`` and by an innovation gate. [eq. M2]
- field consistency: c = EMA of min(d|m|, 0.5)^2 over the samples turning faster than
  ``mag_consistency_rate_dps`` (tau ``mag_consistency_tau_s``); in eq. M2,
  k_mw = k_mw0 + k_mc max(0, sqrt(c) - c_free). A field whose norm changes as the sensor turns is
  not calibrated (or is disturbed, or carries a magnet), so it is kept out of fast motion; a
  consistent one is trusted there, latency compensated. [eq. M3]
- rest (low gyro and acc variation for ``rest_time_s``): zero-rate update z = w_m, h = b,
  H = [0, I], R = sigma_r^2 I.  [eq. B1]
- every update: y = z - h, S = H P H^T + R, K = P H^T S^-1, x <- x (+) K y,
  P <- (I - K H) P  [eq. K1-K3]; the heading update uses the Joseph form
  P <- (I - K H) P (I - K H)^T + K R K^T [eq. K3'] because its gain is not the optimal one.

The per-sample loop is written once (``_run``) and executed two ways: compiled with numba
(``run`` / :class:`OrientationFilter`, < 10 us per sample) and as plain Python+numpy
(``run_reference``). The 3x3/6x6 products go through ``_mm``/``_mv``: numpy ``@`` in Python,
explicit loops in numba (numba's ``@`` would call BLAS, whose per-call overhead dominates at
this size). tests/test_fusion_orientation.py checks that both agree.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
from numba import njit
from numba.extending import overload, register_jitable

D2R = np.pi / 180.0

# flags per output sample (bit mask)
FLAG_REST = 1  #: rest detected (zero-rate update applied)
FLAG_ACC = 2  #: gravity update applied
FLAG_MAG = 4  #: heading update applied
FLAG_MAG_DISTURBED = 8  #: a magnetometer sample was present but rejected


@dataclass
class Settings:
    """Every tuning parameter of the orientation filter (unit, default)."""

    gyro_noise_dps_sqrt_s: float = 0.02
    """sigma_g, orientation random walk entering Q (deg/s/sqrt(Hz) = deg/sqrt(s)); default 0.02."""
    gyro_scale_error_sqrt_s: float = 0.003
    """k_s, Q growth with the rate, for scale/misalignment errors (sqrt(s)); default 0.003."""
    bias_sigma_init_dps: float = 1.0
    """initial std of the gyro bias (deg/s); default 1.0."""
    bias_walk_dps_sqrt_s: float = 0.003
    """sigma_bw, bias random walk (deg/s per sqrt(s)); default 0.003."""
    acc_noise_g_sqrt_s: float = 0.003
    """sigma_a, noise density of the normalised accelerometer direction (g*sqrt(s); R_a = sigma^2/dt,
    so the filter's time constants do not depend on the sample rate); default 0.003."""
    acc_norm_gain_sqrt_s: float = 1.0
    """k_n, R_a inflation per g of | |v| - 1 g |, v the low-passed vector [eq. A0] (sqrt(s)); default 1."""
    acc_rate_gain_s_sqrt_s: float = 0.0
    """k_w, R_a inflation per rad/s of |w| (s*sqrt(s)); default 0 (with the inertial low-pass,
    ``acc_lp_tau_s``, centripetal and linear acceleration average out, so fast rotation needs no
    extra inflation; 0.3 was the value for the raw samples)."""
    acc_hp_gain_sqrt_s: float = 0.0
    """k_h, R_a inflation per g of |a - v|, the acceleration the low-pass removes (a fraction,
    ~1/(2 pi f tau) at frequency f, leaks through) (sqrt(s)); default 0 (0.2 brings the synthetic
    walk's per-sensor error back to the raw-sample filter's, but costs BROAD; docs/fusion.md)."""
    acc_reject_g: float = 3.0
    """skip the gravity update when | |a| - 1 g | exceeds this (g); default 3."""
    acc_lp_tau_s: float = 3.0
    """tau of the accelerometer low-pass in an inertial frame [eq. A0], whose output the gravity
    update uses: linear acceleration averages out, gravity does not (s; 0 = raw samples); default 3
    (VQF's tau_acc)."""
    mag_noise_sqrt_s: float = 0.003
    """sigma_m, noise density of the normalised field direction (sqrt(s); R_m = sigma^2/dt); with the
    gyro noise this sets the heading's time constant, about 9 s; default 0.003."""
    mag_norm_gain_sqrt_s: float = 0.3
    """k_mn, R_m inflation per relative departure of |m| from its reference (sqrt(s)); default 0.3."""
    mag_dip_gain_sqrt_s: float = 0.3
    """k_md, R_m inflation per rad of dip departure (sqrt(s)); default 0.3."""
    mag_rate_gain_s_sqrt_s: float = 0.02
    """k_mw0, R_m inflation per rad/s of |w| (s*sqrt(s)) for a consistent field [eq. M2, M3]: what is
    left of its timing error once the latency is compensated (the Processor learns it online,
    calib.latency); default 0.02, chosen across the BROAD dev categories and experiment 2
    (docs/fusion.md). (1.0, the old default, kept every field out of fast motion: it hid an
    unknown latency but let the heading drift through long motion.)"""
    mag_reject_norm: float = 0.15
    """reject a magnetometer sample when | |m|/ref - 1 | exceeds this (unitless); default 0.15."""
    mag_reject_dip_deg: float = 10.0
    """reject a magnetometer sample when the dip departs more than this (deg); default 10."""
    mag_delay_s: float = 0.0
    """latency of the magnetometer behind the gyro (s): the field sample is carried forward by the
    rotation over this time at the current rate, m <- R(exp(w d))^T m, before it is compared
    with the orientation; default 0."""
    mag_bias_coupling: bool = False
    """let the heading update correct the gyro bias (False: a miscalibrated or disturbed field can
    only move the heading, never the bias and through it roll/pitch); default False (True gains
    under 0.1 deg on BROAD but lets an uncalibrated field tilt a walking leg: exp2's knee error rose
    from 1.2 to 2.2 deg)."""
    mag_gate_chi2: float = 16.0
    """innovation gate on the heading, y^2/S (unitless); default 16."""
    mag_recovery_s: float = 20.0
    """after this long with every sample rejected, the |m| and dip references are re-learnt from
    the current field and the innovation gate opens (s); default 20."""
    mag_ref_tau_s: float = 20.0
    """time constant of the |m| and dip references learnt from accepted samples (s); default 20."""
    rest_gyro_dps: float = 1.5
    """rest: |w_m - lowpass(w_m)| below this (deg/s); default 1.5."""
    rest_acc_g: float = 0.02
    """rest: |a - lowpass(a)| below this (g); default 0.02."""
    rest_time_s: float = 1.0
    """rest: both conditions held this long (s); default 1.0."""
    rest_lp_tau_s: float = 0.5
    """time constant of the rest detector's low-pass filters (s); default 0.5."""
    rest_noise_dps: float = 0.3
    """sigma_r, noise of the zero-rate (bias) measurement at rest (deg/s); default 0.3."""
    init_tilt_sigma_deg: float = 3.0
    """initial std of roll/pitch (deg); default 3."""
    init_heading_sigma_deg: float = 5.0
    """initial std of heading (deg); default 5 (the first valid magnetometer sample sets it)."""
    mag_consistency_tau_s: float = 10.0
    """time constant of the field's consistency figure: the RMS of |m|'s departure from its
    reference while the sensor turns [eq. M3] (s); default 10."""
    mag_consistency_rate_dps: float = 30.0
    """the consistency figure learns only while the sensor turns faster than this (deg/s); default 30."""
    mag_consistency_free: float = 0.05
    """consistency RMS (relative |m| departure) a usable field may show in motion, with no effect
    below it (unitless); default 0.05 (BROAD's vendor-calibrated fields: 0.017-0.03, 0.14 with the
    magnet attached and uncalibrated; an uncalibrated synthetic field: 0.08-0.3)."""
    mag_consistency_gain_s_sqrt_s: float = 40.0
    """k_mc, rate gain added per unit of consistency RMS above ``mag_consistency_free`` [eq. M3]: an
    inconsistent field (uncalibrated, disturbed, a magnet) is kept out of fast motion, as
    ``mag_rate_gain_s_sqrt_s`` = 1 did for every field (s*sqrt(s)); default 40."""

    def to_array(self) -> np.ndarray:
        """Pack into the float vector the compiled loop reads (order = field order)."""
        return np.array([float(v) for v in asdict(self).values()], dtype=np.float64)


_P = {f.name: i for i, f in enumerate(fields(Settings))}
(
    _GN, _GS, _BI, _BW, _AN, _ANG, _ARG, _AHP, _AREJ, _ALPT, _MN, _MNG, _MDG, _MRG, _MRN, _MRD, _MDLY, _MBIAS, _MCHI, _MREC, _MTAU,
    _RG, _RA, _RT, _RTAU, _RN, _ITS, _IHS, _MCT, _MCR, _MCF, _MCG,
) = range(len(_P))

# auxiliary state vector layout
_AUX_N = 18
(_X_REST_T, _X_GLP, _X_ALP, _X_NREF, _X_DREF, _X_HINIT, _X_GATED_T, _X_INIT, _X_AIN, _X_CONS) = (0, 1, 4, 7, 8, 9, 10, 11, 14, 17)


# ---- small linear algebra: numpy in Python, loops in numba -----------------------------------
def _mm(A, B):
    return A @ B


def _mv(A, v):
    return A @ v


@overload(_mm)
def _mm_nb(A, B):
    def impl(A, B):
        n, k = A.shape
        m = B.shape[1]
        C = np.zeros((n, m))
        for i in range(n):
            for j in range(m):
                s = 0.0
                for t in range(k):
                    s += A[i, t] * B[t, j]
                C[i, j] = s
        return C

    return impl


@overload(_mv)
def _mv_nb(A, v):
    def impl(A, v):
        n, k = A.shape
        out = np.zeros(n)
        for i in range(n):
            s = 0.0
            for t in range(k):
                s += A[i, t] * v[t]
            out[i] = s
        return out

    return impl


# ---- scalar quaternion pieces (shared by both executions) ------------------------------------
@register_jitable
def _qmul(a, b):
    return np.array(
        [
            a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
        ]
    )


@register_jitable
def _qexp(v):
    """Rotation vector (rad) -> unit quaternion."""
    a = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if a < 1e-12:
        q = np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    else:
        s = np.sin(0.5 * a) / a
        q = np.array([np.cos(0.5 * a), s * v[0], s * v[1], s * v[2]])
    return q / np.sqrt(np.sum(q * q))


@register_jitable
def _qmat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@register_jitable
def _qfrom_mat(R):
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    if q[0] < 0:
        q = -q
    return q / np.sqrt(np.sum(q * q))


@register_jitable
def _initial_q(a, m, use_m):
    """TRIAD from one accelerometer (and magnetometer) sample: rows of R are E, N, U in sensor axes."""
    up = a / np.sqrt(np.sum(a * a))
    if use_m:
        ref = m
    else:
        ref = np.array([1.0, 0.0, 0.0])  # heading 0: the sensor x axis points east
        if abs(np.sum(ref * up)) > 0.9:
            ref = np.array([0.0, 1.0, 0.0])
    if use_m:
        e = np.cross(ref, up)
    else:
        e = ref - np.sum(ref * up) * up
    e = e / np.sqrt(np.sum(e * e))
    nth = np.cross(up, e)
    R = np.empty((3, 3))
    R[0, :] = e
    R[1, :] = nth
    R[2, :] = up
    return _qfrom_mat(R)


@register_jitable
def _inv3(S):
    """3x3 inverse by cofactors (S symmetric positive definite here)."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, k = S[2, 0], S[2, 1], S[2, 2]
    A = e * k - f * h
    B = -(d * k - f * g)
    C = d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty((3, 3))
    out[0, 0] = A / det
    out[1, 0] = B / det
    out[2, 0] = C / det
    out[0, 1] = -(b * k - c * h) / det
    out[1, 1] = (a * k - c * g) / det
    out[2, 1] = -(a * h - b * g) / det
    out[0, 2] = (b * f - c * e) / det
    out[1, 2] = -(a * f - c * d) / det
    out[2, 2] = (a * e - b * d) / det
    return out


@register_jitable
def _joseph(P, K, H, R):
    """P <- (I - K H) P (I - K H)^T + K R K^T  [eq. K3']."""
    IKH = np.eye(P.shape[0]) - _mm(K, H)
    return _mm(_mm(IKH, P), IKH.T) + _mm(_mm(K, R), K.T)


@register_jitable
def _apply(q, b, dx):
    """x <- x (+) dx: q <- exp(dtheta) * q (world-axis error), b <- b + db."""
    qn = _qmul(_qexp(dx[0:3]), q)
    q[:] = qn / np.sqrt(np.sum(qn * qn))
    b[:] = b + dx[3:6]


@register_jitable
def _run(q, b, P, aux, acc_g, gyro_dps, mag, dt_s, mag_delay_s, p, q_out, b_out, flags_out):
    """Filter n samples in place (q, b, P, aux carry the state between calls).

    acc_g (n,3) g; gyro_dps (n,3) deg/s; mag (n,3) calibrated field in any unit (NaN row = no
    magnetometer sample); dt_s (n,) step before each sample (s); mag_delay_s (n,) the field's
    latency behind the gyro at each sample (s) [eq. M0]; p = Settings.to_array().
    """
    n = acc_g.shape[0]
    for i in range(n):
        a = acc_g[i].copy()
        wm = gyro_dps[i] * D2R
        m = mag[i].copy()
        dt = dt_s[i]
        has_m = not (np.isnan(m[0]) or np.isnan(m[1]) or np.isnan(m[2]))
        if has_m and np.sum(m * m) < 1e-18:
            has_m = False
        anorm = np.sqrt(np.sum(a * a))
        flags = 0
        if aux[_X_INIT] == 0.0:
            # first sample: tilt from gravity, heading from the field if present
            if anorm < 1e-9:
                q_out[i] = q
                b_out[i] = b
                flags_out[i] = 0
                continue
            q[:] = _initial_q(a, m, has_m)
            aux[_X_INIT] = 1.0
            aux[_X_GLP:_X_GLP + 3] = wm
            aux[_X_ALP:_X_ALP + 3] = a
            aux[_X_AIN:_X_AIN + 3] = a
            if has_m:
                mn = np.sqrt(np.sum(m * m))
                mw = _mv(_qmat(q), m) / mn
                aux[_X_NREF] = mn
                aux[_X_DREF] = np.arcsin(min(1.0, max(-1.0, mw[2])))
                aux[_X_HINIT] = 1.0
            q_out[i] = q
            b_out[i] = b
            flags_out[i] = 0
            continue

        # ---- predict [eq. P1, P2, Q] ----
        w = wm - b
        wn = np.sqrt(np.sum(w * w))
        dq = _qexp(w * dt)
        qn = _qmul(q, dq)
        q[:] = qn / np.sqrt(np.sum(qn * qn))
        Rm = _qmat(q)
        # accelerometer low-pass in an inertial frame [eq. A0]: carry the filtered vector into the
        # new sensor axes (v <- R(dq)^T v), then a first-order step towards the new sample
        ain = _mv(_qmat(dq).T, aux[_X_AIN:_X_AIN + 3].copy())
        if p[_ALPT] > 0.0:
            ain = ain + min(1.0, dt / p[_ALPT]) * (a - ain)
        else:
            ain = a.copy()
        aux[_X_AIN:_X_AIN + 3] = ain
        dhp = a - ain
        hp = np.sqrt(np.sum(dhp * dhp))
        F = np.eye(6)
        F[0:3, 3:6] = -Rm * dt
        Q = np.zeros((6, 6))
        sg = p[_GN] * D2R
        qth = dt * (sg * sg + (p[_GS] * wn) ** 2)
        qb = (p[_BW] * D2R) ** 2 * dt
        for k in range(3):
            Q[k, k] = qth
            Q[3 + k, 3 + k] = qb
        P[:, :] = _mm(_mm(F, P), F.T) + Q

        # ---- rest detection and zero-rate update [eq. B1] ----
        al = min(1.0, dt / p[_RTAU])
        aux[_X_GLP:_X_GLP + 3] = aux[_X_GLP:_X_GLP + 3] + al * (wm - aux[_X_GLP:_X_GLP + 3])
        aux[_X_ALP:_X_ALP + 3] = aux[_X_ALP:_X_ALP + 3] + al * (a - aux[_X_ALP:_X_ALP + 3])
        dg = wm - aux[_X_GLP:_X_GLP + 3]
        da = a - aux[_X_ALP:_X_ALP + 3]
        if np.sqrt(np.sum(dg * dg)) < p[_RG] * D2R and np.sqrt(np.sum(da * da)) < p[_RA]:
            aux[_X_REST_T] += dt
        else:
            aux[_X_REST_T] = 0.0
        if aux[_X_REST_T] >= p[_RT]:
            H = np.zeros((3, 6))
            for k in range(3):
                H[k, 3 + k] = 1.0
            Rr = np.eye(3) * (p[_RN] * D2R) ** 2
            y = wm - b
            S = _mm(_mm(H, P), H.T) + Rr
            K = _mm(_mm(P, H.T), _inv3(S))
            _apply(q, b, _mv(K, y))
            P[:, :] = P - _mm(K, _mm(H, P))
            flags |= 1
            Rm = _qmat(q)

        # ---- gravity update [eq. A1, A2] (on the inertial low-pass [eq. A0]) ----
        ainn = np.sqrt(np.sum(ain * ain))
        dev = abs(ainn - 1.0)
        if ainn > 1e-9 and abs(anorm - 1.0) < p[_AREJ]:
            z = ain / ainn
            h = Rm[2, :].copy()  # R^T e_z
            H = np.zeros((3, 6))
            H[:, 0] = Rm[1, :]  # R^T [e_z]x: columns R^T e_y, -R^T e_x, 0
            H[:, 1] = -Rm[0, :]
            sa2 = (p[_AN] ** 2 + (p[_ANG] * dev) ** 2 + (p[_ARG] * wn) ** 2 + (p[_AHP] * hp) ** 2) / dt
            Ra = np.eye(3) * sa2
            y = z - h
            S = _mm(_mm(H, P), H.T) + Ra
            K = _mm(_mm(P, H.T), _inv3(S))
            _apply(q, b, _mv(K, y))
            P[:, :] = P - _mm(K, _mm(H, P))
            flags |= 2
            Rm = _qmat(q)

        # ---- heading update [eq. M1, M2] ----
        if has_m:
            if mag_delay_s[i] > 0.0:
                m = _mv(_qmat(_qexp(w * mag_delay_s[i])).T, m)  # latency: the field as it is now [eq. M0]
            mn = np.sqrt(np.sum(m * m))
            mw = _mv(Rm, m) / mn
            dip = np.arcsin(min(1.0, max(-1.0, mw[2])))
            hh = np.sqrt(mw[0] * mw[0] + mw[1] * mw[1])
            if aux[_X_HINIT] == 0.0:
                # first field sample after a 6-axis start: set the heading directly
                if hh > 0.05:
                    dth = np.zeros(6)
                    dth[2] = np.arctan2(mw[0], mw[1])
                    _apply(q, b, dth)
                    for k in range(6):
                        P[2, k] = 0.0
                        P[k, 2] = 0.0
                    P[2, 2] = (p[_IHS] * D2R) ** 2
                    aux[_X_NREF] = mn
                    aux[_X_DREF] = dip
                    aux[_X_HINIT] = 1.0
            else:
                if np.isnan(aux[_X_NREF]) or aux[_X_GATED_T] >= p[_MREC]:
                    # calibration changed, or every sample rejected for mag_recovery_s: the field
                    # as it is now becomes the reference (a lasting change is the new normal)
                    aux[_X_NREF] = mn
                    aux[_X_DREF] = dip
                dn = abs(mn / aux[_X_NREF] - 1.0)
                dd = abs(dip - aux[_X_DREF])
                if wn > p[_MCR] * D2R:  # field consistency in motion [eq. M3]
                    aux[_X_CONS] += min(1.0, dt / p[_MCT]) * (min(dn, 0.5) ** 2 - aux[_X_CONS])
                k_mw = p[_MRG] + p[_MCG] * max(0.0, np.sqrt(aux[_X_CONS]) - p[_MCF])
                ok = dn < p[_MRN] and dd < p[_MRD] * D2R and hh > 0.05
                y0 = 0.0
                rh = 1.0
                s0 = 1.0
                if ok:
                    y0 = np.arctan2(mw[0], mw[1])
                    rh = (p[_MN] ** 2 + (p[_MNG] * dn) ** 2 + (p[_MDG] * dd) ** 2 + (k_mw * wn) ** 2) / (hh * hh * dt)
                    s0 = P[2, 2] + rh
                    if y0 * y0 / s0 > p[_MCHI] and aux[_X_GATED_T] < p[_MREC]:
                        ok = False
                if ok:
                    H = np.zeros((1, 6))
                    H[0, 2] = 1.0
                    Rh = np.full((1, 1), rh)
                    K = P[:, 2:3] / s0
                    K[0, 0] = 0.0  # heading only: roll/pitch untouched by the field [eq. M1]
                    K[1, 0] = 0.0
                    if p[_MBIAS] == 0.0:
                        K[3:6, 0] = 0.0  # and the field may not teach the gyro bias either
                    _apply(q, b, K[:, 0] * y0)
                    P[:, :] = _joseph(P, K, H, Rh)
                    al = min(1.0, dt / p[_MTAU])
                    aux[_X_NREF] += al * (mn - aux[_X_NREF])
                    aux[_X_DREF] += al * (dip - aux[_X_DREF])
                    aux[_X_GATED_T] = 0.0
                    flags |= 4
                else:
                    aux[_X_GATED_T] += dt
                    flags |= 8
        P[:, :] = 0.5 * (P + P.T)
        q_out[i] = q
        b_out[i] = b
        flags_out[i] = flags


_run_nb = njit(cache=True, nogil=True)(_run)  # nogil: two sensors can run in two threads


def initial_state(settings: Settings) -> dict:
    """A fresh filter state (before the first sample): q, b (rad/s), P, aux."""
    P = np.zeros((6, 6))
    t = (settings.init_tilt_sigma_deg * D2R) ** 2
    P[0, 0] = P[1, 1] = t
    P[2, 2] = (settings.init_heading_sigma_deg * D2R) ** 2
    bs = (settings.bias_sigma_init_dps * D2R) ** 2
    P[3, 3] = P[4, 4] = P[5, 5] = bs
    return {"q": np.array([1.0, 0.0, 0.0, 0.0]), "b": np.zeros(3), "P": P, "aux": np.zeros(_AUX_N)}


def _per_sample(v, n):
    """A scalar or (n,) float array as a contiguous (n,) float64 array."""
    if not (isinstance(v, np.ndarray) and v.shape == (n,) and v.dtype == np.float64):
        v = np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))
    return np.ascontiguousarray(v)


def _prep(acc_g, gyro_dps, mag, dt_s):
    acc_g = np.ascontiguousarray(acc_g, dtype=np.float64)
    gyro_dps = np.ascontiguousarray(gyro_dps, dtype=np.float64)
    n = acc_g.shape[0]
    if mag is None:
        mag = np.full((n, 3), np.nan)
    mag = np.ascontiguousarray(mag, dtype=np.float64)
    return acc_g, gyro_dps, mag, _per_sample(dt_s, n), n


class OrientationFilter:
    """One sensor's online filter. ``update`` is called with each new batch of that sensor's samples;
    any batch split gives identical output (the state carries over exactly)."""

    def __init__(self, settings: Settings | None = None, reference: bool = False):
        self.settings = settings or Settings()
        self._p = self.settings.to_array()
        self.state = initial_state(self.settings)
        self._run = _run if reference else _run_nb

    def update(self, acc_g, gyro_dps, mag=None, dt_s=0.01, mag_delay_s=None):
        """Filter a batch. Returns (q_world_sensor (n,4) wxyz, gyro_bias_dps (n,3), flags (n,) uint8).

        mag: calibrated field (n,3) (any unit; direction and relative norm are used) or None
        (6-axis); NaN rows mean no field sample. dt_s: scalar or (n,) time step before each sample.
        mag_delay_s: scalar or (n,) field latency behind the gyro (s); default the settings'
        ``mag_delay_s`` (the Processor passes the one learnt online, calib.latency).
        """
        acc_g, gyro_dps, mag, dt_s, n = _prep(acc_g, gyro_dps, mag, dt_s)
        dly = _per_sample(self.settings.mag_delay_s if mag_delay_s is None else mag_delay_s, n)
        q_out = np.empty((n, 4))
        b_out = np.empty((n, 3))
        f_out = np.zeros(n, dtype=np.int64)
        s = self.state
        self._run(s["q"], s["b"], s["P"], s["aux"], acc_g, gyro_dps, mag, dt_s, dly, self._p, q_out, b_out, f_out)
        return q_out, b_out / D2R, f_out.astype(np.uint8)


    def reopen_heading(self, sigma_deg: float) -> None:
        """Called when the field's calibration changes abruptly (online calibration converged):
        the heading becomes uncertain, so the next field samples re-set it (no innovation gate)."""
        P = self.state["P"]
        P[2, :] = 0.0
        P[:, 2] = 0.0
        P[2, 2] = (sigma_deg * D2R) ** 2
        self.state["aux"][_X_GATED_T] = 0.0
        if self.state["aux"][_X_HINIT] != 0.0:
            self.state["aux"][_X_NREF] = np.nan  # re-learn |m| and dip from the new calibration
            self.state["aux"][_X_CONS] = self.settings.mag_consistency_free ** 2  # and its consistency


def run(acc_g, gyro_dps, mag=None, dt_s=0.01, settings: Settings | None = None):
    """Whole-recording convenience (compiled): (q (n,4) wxyz sensor-to-ENU, bias_dps (n,3), flags)."""
    return OrientationFilter(settings).update(acc_g, gyro_dps, mag, dt_s)


def run_reference(acc_g, gyro_dps, mag=None, dt_s=0.01, settings: Settings | None = None):
    """The same loop executed as plain Python+numpy (slow; the reference for the compiled path)."""
    return OrientationFilter(settings, reference=True).update(acc_g, gyro_dps, mag, dt_s)

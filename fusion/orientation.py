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
(``run`` / :class:`OrientationFilter`, about 0.4 us per sample) and as plain Python+numpy
(``run_reference``). The 3x3/6x6 products go through jitmath's ``mm_to``/``mv_to``: numpy ``@``
in Python, explicit loops in numba (numba's ``@`` would call BLAS, whose per-call overhead
dominates at this size). They write into the scratch arrays of one WORK_DTYPE record, made once
per filter, so the per-sample code allocates nothing (allocating its small temporaries cost more
than their arithmetic). Compiled, the three products with structured matrices (F P F^T, the
updates' H P with H's zero columns, the heading's Joseph form) skip the zero terms and the ones
(``_fpft_to``, ``jitmath.mm_inner_to``, ``_joseph_heading``): the same sums in the same order,
so the same bits as the full products, which the Python execution keeps; and the per-sample
functions are inlined (``inline="always"``: no calls, no reference counts).
tests/test_fusion_orientation.py checks that both executions agree;
benchmarks/bench_orientation_kernel.py times the compiled loop next to VQF and prints a digest
of its outputs.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from gyromag.acquire.jitmath import (
    as_record,
    inv3_to,
    mm_inner_to,
    mm_to,
    mv,
    mv_to,
    qexp_to,
    qfrom_mat,
    qmat,
    qmat_to,
    qmul_to,
    qnormalise,
)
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
    mag_horizontal_min: float = 0.05
    """the field's horizontal part, as a fraction of its norm, below which it gives no heading:
    the heading is neither set from it nor corrected by it (unitless); default 0.05 (a field
    within 3 deg of vertical, where atan2's heading is mostly noise: at the poles, or a sensor's
    field taken over by a magnet)."""


class Coefficients(NamedTuple):
    """The settings in the units the loop uses, derived once (``coefficients``); names follow the
    equations of the module docstring."""

    sigma_g: float  # rad/sqrt(s) [eq. Q]
    k_s: float  # sqrt(s) [eq. Q]
    sigma_bw: float  # rad/s/sqrt(s) [eq. Q]
    sigma_a: float  # g sqrt(s) [eq. A2]
    k_n: float
    k_w: float
    k_h: float
    acc_reject_g: float
    acc_lp_tau_s: float  # [eq. A0]
    sigma_m: float  # sqrt(s) [eq. M2]
    k_mn: float
    k_md: float
    k_mw0: float  # [eq. M3]
    mag_reject_norm: float
    mag_reject_dip_rad: float
    mag_bias_coupling: bool
    mag_gate_chi2: float
    mag_recovery_s: float
    mag_ref_tau_s: float
    rest_gyro_rad_s: float  # [eq. B1]
    rest_acc_g: float
    rest_time_s: float
    rest_lp_tau_s: float
    sigma_r: float  # rad/s
    init_heading_sigma_rad: float
    consistency_tau_s: float  # [eq. M3]
    consistency_rate_rad_s: float
    consistency_free: float
    k_mc: float
    mag_horizontal_min: float


def coefficients(s: Settings) -> Coefficients:
    """Settings -> the loop's coefficients (degrees to radians; nothing else is derived)."""
    return Coefficients(
        sigma_g=s.gyro_noise_dps_sqrt_s * D2R, k_s=s.gyro_scale_error_sqrt_s, sigma_bw=s.bias_walk_dps_sqrt_s * D2R,
        sigma_a=s.acc_noise_g_sqrt_s, k_n=s.acc_norm_gain_sqrt_s, k_w=s.acc_rate_gain_s_sqrt_s,
        k_h=s.acc_hp_gain_sqrt_s, acc_reject_g=s.acc_reject_g, acc_lp_tau_s=s.acc_lp_tau_s,
        sigma_m=s.mag_noise_sqrt_s, k_mn=s.mag_norm_gain_sqrt_s, k_md=s.mag_dip_gain_sqrt_s,
        k_mw0=s.mag_rate_gain_s_sqrt_s, mag_reject_norm=s.mag_reject_norm, mag_reject_dip_rad=s.mag_reject_dip_deg * D2R,
        mag_bias_coupling=bool(s.mag_bias_coupling), mag_gate_chi2=s.mag_gate_chi2, mag_recovery_s=s.mag_recovery_s,
        mag_ref_tau_s=s.mag_ref_tau_s, rest_gyro_rad_s=s.rest_gyro_dps * D2R, rest_acc_g=s.rest_acc_g,
        rest_time_s=s.rest_time_s, rest_lp_tau_s=s.rest_lp_tau_s, sigma_r=s.rest_noise_dps * D2R,
        init_heading_sigma_rad=s.init_heading_sigma_deg * D2R, consistency_tau_s=s.mag_consistency_tau_s,
        consistency_rate_rad_s=s.mag_consistency_rate_dps * D2R, consistency_free=s.mag_consistency_free,
        k_mc=s.mag_consistency_gain_s_sqrt_s, mag_horizontal_min=s.mag_horizontal_min)


#: The filter's state, one record per sensor, read from Python as ``OrientationFilter.state.<name>``.
STATE_DTYPE = np.dtype([
    ("q", np.float64, 4),  # q_world_sensor (w, x, y, z)
    ("gyro_bias_rad_s", np.float64, 3),  # b
    ("P", np.float64, (6, 6)),  # covariance of the error state (dtheta in world axes, db)
    ("initialised", np.bool_),  # the first sample (tilt from gravity) has been seen
    ("heading_set", np.bool_),  # the heading has been set from a field sample
    ("acc_inertial_g", np.float64, 3),  # v, the accelerometer low-passed in an inertial frame [eq. A0]
    ("gyro_lp_rad_s", np.float64, 3),  # rest detector's low-passed gyro [eq. B1]
    ("acc_lp_g", np.float64, 3),  # rest detector's low-passed accelerometer
    ("rest_s", np.float64),  # how long the rest conditions have held
    ("mag_norm_ref", np.float64),  # reference |m| learnt from accepted samples (NaN: re-learn) [eq. M2]
    ("dip_ref_rad", np.float64),  # reference dip
    ("mag_rejected_s", np.float64),  # how long every field sample has been rejected
    ("mag_consistency", np.float64),  # c, EMA of d|m|^2 in motion [eq. M3]
    # the last update of each kind, kept for diagnostics (y, S and y'S^-1 y, as filterpy keeps them)
    ("gravity_innovation", np.float64, 3),
    ("heading_innovation_rad", np.float64),
    ("heading_innovation_var", np.float64),
    ("heading_nis", np.float64),
])


#: The loop's scratch arrays, one record per filter, made once (for speed: the per-sample code
#: then allocates nothing; allocating its ~95 small temporaries cost more than their arithmetic).
WORK_DTYPE = np.dtype((np.record, [
    ("wm", np.float64, 3),  # w_m, the gyro sample (rad/s)
    ("w", np.float64, 3),  # w = w_m - b
    ("dq", np.float64, 4),  # exp(0.5 w dt), the predict step's rotation
    ("e", np.float64, 4),  # exp(dtheta) of an update, or the latency's rotation [eq. M0]
    ("v", np.float64, 3),  # R(dq)^T v [eq. A0]
    ("y", np.float64, 3),  # an update's innovation
    ("m", np.float64, 3),  # the field as it is now [eq. M0]
    ("mw", np.float64, 3),  # m_w = R m / |m|
    ("dx", np.float64, 6),  # K y
    ("Rm", np.float64, (3, 3)),  # a rotation matrix R
    ("F", np.float64, (6, 6)),  # [[I, -R dt], [0, I]]: the identity parts set once
    ("AP", np.float64, (6, 6)),  # F P, or (I - K H) P (not "T": a numpy record attribute)
    ("IKH", np.float64, (6, 6)),  # K H, then I - K H
    ("KHP", np.float64, (6, 6)),  # K H P, or K R K^T
    ("H_acc", np.float64, (3, 6)),  # gravity H: columns 2-5 stay 0
    ("H_rest", np.float64, (3, 6)),  # zero-rate H = [0, I], constant
    ("R", np.float64, (3, 3)),
    ("HP", np.float64, (3, 6)),
    ("PHt", np.float64, (6, 3)),
    ("S", np.float64, (3, 3)),
    ("Si", np.float64, (3, 3)),  # S^-1
    ("K", np.float64, (6, 3)),
    ("H_mag", np.float64, (1, 6)),  # heading H = [0 0 1 0 0 0], constant
    ("K_mag", np.float64, (6, 1)),
    ("R_mag", np.float64, (1, 1)),
    ("KR_mag", np.float64, (6, 1)),
]))


@register_jitable
def _workspace():
    """A one-record array of WORK_DTYPE with the constant parts of F, H_rest, H_mag set."""
    work = np.zeros(1, dtype=WORK_DTYPE)
    ws = work[0]
    for k in range(6):
        ws.F[k, k] = 1.0
    for k in range(3):
        ws.H_rest[k, 3 + k] = 1.0
    ws.H_mag[0, 2] = 1.0
    return work


@register_jitable(inline="always")
def _norm3(v):
    """|v| of a 3-vector."""
    return np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@register_jitable(inline="always")
def _eye_times(R, r):
    """R <- I r, as np.eye(n) * r computes it (0 * r off the diagonal)."""
    for i in range(R.shape[0]):
        for j in range(R.shape[1]):
            R[i, j] = (1.0 if i == j else 0.0) * r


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
    return qfrom_mat(R)


def _joseph_heading(P, K, ws):
    """P <- (I - K H) P (I - K H)^T + K R K^T  [eq. K3'] for the heading's H = [0 0 1 0 0 0]
    (ws.H_mag) and R = ws.R_mag, in place through ws. In Python the full products (the twin);
    compiled, ``_joseph_heading_nb``."""
    IKH, KRKt = ws.IKH, ws.KHP
    mm_to(IKH, K, ws.H_mag)
    for i in range(6):
        for j in range(6):
            IKH[i, j] = (1.0 if i == j else 0.0) - IKH[i, j]  # I - K H
    mm_to(ws.AP, IKH, P)
    mm_to(P, ws.AP, IKH.T)
    mm_to(ws.KR_mag, K, ws.R_mag)
    mm_to(KRKt, ws.KR_mag, K.T)
    for i in range(6):
        for j in range(6):
            P[i, j] += KRKt[i, j]


@overload(_joseph_heading)
def _joseph_heading_nb(P, K, ws):
    """The same products with H's one nonzero column (2) written out: I - K H is the identity but
    for its column 2, so each entry of (I - K H) P and of that times (I - K H)^T has at most two
    nonzero terms, added in the full product's order (t ascending from +0.0; a zero term changes
    no bit of such a sum): 72 multiplications instead of 432, the same bits."""
    def impl(P, K, ws):
        AP, KRKt = ws.AP, ws.KHP
        r = ws.R_mag[0, 0]
        c = ws.IKH[:, 2]  # column 2 of I - K H: delta_i2 - (0.0 + K[i] * 1.0); the rest is I
        for i in range(6):
            c[i] = (1.0 if i == 2 else 0.0) - (0.0 + K[i, 0])
        for j in range(6):
            p2 = P[2, j]
            for i in range(6):
                if i < 2:
                    AP[i, j] = (0.0 + P[i, j]) + c[i] * p2
                elif i == 2:
                    AP[i, j] = 0.0 + c[i] * p2
                else:
                    AP[i, j] = (0.0 + c[i] * p2) + P[i, j]
        for i in range(6):
            a2 = AP[i, 2]
            for j in range(6):
                if j < 2:
                    P[i, j] = (0.0 + AP[i, j]) + a2 * c[j]
                elif j == 2:
                    P[i, j] = 0.0 + a2 * c[j]
                else:
                    P[i, j] = (0.0 + a2 * c[j]) + AP[i, j]
        for i in range(6):
            kr = 0.0 + K[i, 0] * r
            for j in range(6):
                KRKt[i, j] = 0.0 + kr * K[j, 0]
                P[i, j] += KRKt[i, j]

    return impl


@register_jitable(inline="always")
def _apply(st, ws, dx):
    """x <- x (+) dx: q <- exp(dtheta) * q (world-axis error), b <- b + db."""
    qexp_to(ws.e, dx[0], dx[1], dx[2])
    qmul_to(st.q, ws.e, st.q)
    qnormalise(st.q)
    for k in range(3):
        st.gyro_bias_rad_s[k] += dx[3 + k]


@register_jitable(inline="always")
def _kalman_update(st, ws, H, R, y, lo, hi):
    """S = H P H^T + R, K = P H^T S^-1, x <- x (+) K y, P <- (I - K H) P  [eq. K1-K3]; H's
    columns outside [lo, hi) are zero (the products skip them: jitmath.mm_inner_to)."""
    P, S, K, HP, KHP = st.P, ws.S, ws.K, ws.HP, ws.KHP
    mm_inner_to(HP, H, P, lo, hi)
    mm_inner_to(S, HP, H.T, lo, hi)
    for i in range(3):
        for j in range(3):
            S[i, j] += R[i, j]
    mm_inner_to(ws.PHt, P, H.T, lo, hi)
    inv3_to(ws.Si, S)
    mm_to(K, ws.PHt, ws.Si)
    mv_to(ws.dx, K, y)
    _apply(st, ws, ws.dx)
    mm_to(KHP, K, HP)  # HP: P is not changed by _apply
    for i in range(6):
        for j in range(6):
            P[i, j] -= KHP[i, j]


@register_jitable
def _initialise(st, a, wm, m, has_m):
    """First sample: tilt from gravity, heading from the field if present."""
    st.q[:] = _initial_q(a, m, has_m)
    st.initialised = True
    st.gyro_lp_rad_s[:] = wm
    st.acc_lp_g[:] = a
    st.acc_inertial_g[:] = a
    if has_m:
        mn = np.sqrt(np.sum(m * m))
        mw = mv(qmat(st.q), m) / mn
        st.mag_norm_ref = mn
        st.dip_ref_rad = np.arcsin(min(1.0, max(-1.0, mw[2])))
        st.heading_set = True


def _fpft_to(P, F, AP):
    """P <- F P F^T through AP [eq. P2], F = [[I, G], [0, I]] (G = -R dt). In Python the full
    products (the twin); compiled, ``_fpft_to_nb``."""
    mm_to(AP, F, P)
    mm_to(P, AP, F.T)


@overload(_fpft_to)
def _fpft_to_nb(P, F, AP):
    """The same products with F's zeros and ones written out: each entry's nonzero terms added in
    the full product's order (t ascending from +0.0; a zero term changes no bit of such a sum, and
    1.0 * x is x): 108 multiplications instead of 432, the same bits."""
    def impl(P, F, AP):
        for j in range(6):
            p3, p4, p5 = P[3, j], P[4, j], P[5, j]
            for i in range(3):
                AP[i, j] = (((0.0 + P[i, j]) + F[i, 3] * p3) + F[i, 4] * p4) + F[i, 5] * p5
            for i in range(3, 6):
                AP[i, j] = 0.0 + P[i, j]
        for i in range(6):
            a3, a4, a5 = AP[i, 3], AP[i, 4], AP[i, 5]
            for j in range(3):
                P[i, j] = (((0.0 + AP[i, j]) + a3 * F[j, 3]) + a4 * F[j, 4]) + a5 * F[j, 5]
            for j in range(3, 6):
                P[i, j] = 0.0 + AP[i, j]

    return impl


@register_jitable(inline="always")
def _predict(st, c, ws, dt):
    """q <- q * exp(0.5 (w_m - b) dt), P <- F P F^T + Q [eq. P1, P2, Q]. Leaves w and dq in ws;
    returns |w|."""
    w, F, P = ws.w, ws.F, st.P
    for k in range(3):
        w[k] = ws.wm[k] - st.gyro_bias_rad_s[k]
    wn = _norm3(w)
    qexp_to(ws.dq, w[0] * dt, w[1] * dt, w[2] * dt)
    qmul_to(st.q, st.q, ws.dq)
    qnormalise(st.q)
    qmat_to(ws.Rm, st.q)
    for i in range(3):
        for j in range(3):
            F[i, 3 + j] = -ws.Rm[i, j] * dt  # F = [[I, -R dt], [0, I]]: only this block changes
    _fpft_to(P, F, ws.AP)
    q_theta = dt * (c.sigma_g * c.sigma_g + (c.k_s * wn) ** 2)
    q_b = c.sigma_bw ** 2 * dt
    for k in range(3):  # + Q, which is diagonal (+ 0.0 elsewhere changes no bit of a sum)
        P[k, k] += q_theta
        P[3 + k, 3 + k] += q_b
    return wn


@register_jitable(inline="always")
def _accel_lowpass(st, c, ws, a, dt):
    """v <- R(dq)^T v, then v <- v + (dt / tau) (a - v) [eq. A0]. Returns |a - v| (g)."""
    v = ws.v
    qmat_to(ws.Rm, ws.dq)
    mv_to(v, ws.Rm.T, st.acc_inertial_g)
    if c.acc_lp_tau_s > 0.0:
        al = min(1.0, dt / c.acc_lp_tau_s)
        for k in range(3):
            v[k] = v[k] + al * (a[k] - v[k])
    else:
        v[:] = a
    st.acc_inertial_g[:] = v
    d0, d1, d2 = a[0] - v[0], a[1] - v[1], a[2] - v[2]
    return np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@register_jitable(inline="always")
def _zero_rate_update(st, c, ws, a, dt):
    """Rest detection, and at rest z = w_m, h = b, H = [0, I], R = sigma_r^2 I [eq. B1]."""
    wm, w_lp, a_lp = ws.wm, st.gyro_lp_rad_s, st.acc_lp_g
    al = min(1.0, dt / c.rest_lp_tau_s)
    for k in range(3):
        w_lp[k] += al * (wm[k] - w_lp[k])
        a_lp[k] += al * (a[k] - a_lp[k])
    dg0, dg1, dg2 = wm[0] - w_lp[0], wm[1] - w_lp[1], wm[2] - w_lp[2]  # w_m - lowpass(w_m), unrolled
    da0, da1, da2 = a[0] - a_lp[0], a[1] - a_lp[1], a[2] - a_lp[2]
    if np.sqrt(dg0 * dg0 + dg1 * dg1 + dg2 * dg2) < c.rest_gyro_rad_s \
            and np.sqrt(da0 * da0 + da1 * da1 + da2 * da2) < c.rest_acc_g:
        st.rest_s += dt
    else:
        st.rest_s = 0.0
    if st.rest_s < c.rest_time_s:
        return False
    y = ws.y
    for k in range(3):
        y[k] = wm[k] - st.gyro_bias_rad_s[k]
    _eye_times(ws.R, c.sigma_r ** 2)
    _kalman_update(st, ws, ws.H_rest, ws.R, y, 3, 6)
    return True


@register_jitable(inline="always")
def _gravity_update(st, c, ws, anorm, wn, hp, dt):
    """z = v / |v|, h = R^T e_z, H = [R^T [e_z]x, 0], R_a per eq. A2 [eq. A1, A2]."""
    v = st.acc_inertial_g
    vn = _norm3(v)
    if not (vn > 1e-9 and abs(anorm - 1.0) < c.acc_reject_g):
        return False
    Rm, H, y = ws.Rm, ws.H_acc, ws.y
    qmat_to(Rm, st.q)
    for k in range(3):
        H[k, 0] = Rm[1, k]  # R^T [e_z]x: columns R^T e_y, -R^T e_x, 0
        H[k, 1] = -Rm[0, k]
    dev = abs(vn - 1.0)
    sa2 = (c.sigma_a ** 2 + (c.k_n * dev) ** 2 + (c.k_w * wn) ** 2 + (c.k_h * hp) ** 2) / dt
    for k in range(3):
        y[k] = v[k] / vn - Rm[2, k]
    st.gravity_innovation[:] = y
    _eye_times(ws.R, sa2)
    _kalman_update(st, ws, H, ws.R, y, 0, 2)
    return True


@register_jitable(inline="always")
def _set_heading(st, c, ws, mw, mn, dip):
    """First field sample after a 6-axis start: the heading is set directly."""
    dth = ws.dx
    dth[:] = 0.0
    dth[2] = np.arctan2(mw[0], mw[1])
    _apply(st, ws, dth)
    for k in range(6):
        st.P[2, k] = 0.0
        st.P[k, 2] = 0.0
    st.P[2, 2] = c.init_heading_sigma_rad ** 2
    st.mag_norm_ref = mn
    st.dip_ref_rad = dip
    st.heading_set = True


@register_jitable(inline="always")
def _field_consistency(st, c, dn, wn, dt):
    """c <- c + (dt / tau) (min(d|m|, 0.5)^2 - c) while turning; returns k_mw [eq. M3]."""
    if wn > c.consistency_rate_rad_s:
        st.mag_consistency += min(1.0, dt / c.consistency_tau_s) * (min(dn, 0.5) ** 2 - st.mag_consistency)
    return c.k_mw0 + c.k_mc * max(0.0, np.sqrt(st.mag_consistency) - c.consistency_free)


@register_jitable(inline="always")
def _field_now(st, ws, m, delay_s):
    """The field carried forward over the latency, m <- R(exp(w d))^T m [eq. M0], into ws.m, and
    m_w = R m / |m| into ws.mw. Returns |m|."""
    if delay_s > 0.0:
        w = ws.w
        qexp_to(ws.e, w[0] * delay_s, w[1] * delay_s, w[2] * delay_s)
        qmat_to(ws.Rm, ws.e)
        mv_to(ws.m, ws.Rm.T, m)
    else:
        ws.m[:] = m
    mn = _norm3(ws.m)
    qmat_to(ws.Rm, st.q)
    mv_to(ws.mw, ws.Rm, ws.m)
    for k in range(3):
        ws.mw[k] = ws.mw[k] / mn
    return mn


@register_jitable(inline="always")
def _heading_gain_update(st, c, ws, y, r_h, S):
    """K = P H^T / S with K[0:2] (and, without bias coupling, K[3:6]) = 0, x <- x (+) K y,
    Joseph form [eq. M1, K3']."""
    K = ws.K_mag
    for k in range(6):
        K[k, 0] = st.P[k, 2] / S
    K[0, 0] = 0.0  # heading only: roll/pitch untouched by the field [eq. M1]
    K[1, 0] = 0.0
    if not c.mag_bias_coupling:
        K[3:6, 0] = 0.0  # and the field may not teach the gyro bias either
    for k in range(6):
        ws.dx[k] = K[k, 0] * y
    _apply(st, ws, ws.dx)
    ws.R_mag[0, 0] = r_h
    _joseph_heading(st.P, K, ws)


@register_jitable(inline="always")
def _heading_update(st, c, ws, m, wn, dt, delay_s):
    """z = atan2(m_w,x, m_w,y), h = dtheta_z, heading-only gain, Joseph form [eq. M0-M3, K3'].
    Returns the flag of what happened (FLAG_MAG, FLAG_MAG_DISTURBED or 0)."""
    mn = _field_now(st, ws, m, delay_s)
    mw = ws.mw
    dip = np.arcsin(min(1.0, max(-1.0, mw[2])))
    hh = np.sqrt(mw[0] * mw[0] + mw[1] * mw[1])
    if not st.heading_set:
        if hh > c.mag_horizontal_min:
            _set_heading(st, c, ws, mw, mn, dip)
        return 0
    if np.isnan(st.mag_norm_ref) or st.mag_rejected_s >= c.mag_recovery_s:
        # calibration changed, or every sample rejected for mag_recovery_s: the field as it is now
        # becomes the reference (a lasting change is the new normal)
        st.mag_norm_ref = mn
        st.dip_ref_rad = dip
    dn = abs(mn / st.mag_norm_ref - 1.0)
    dd = abs(dip - st.dip_ref_rad)
    k_mw = _field_consistency(st, c, dn, wn, dt)
    ok = dn < c.mag_reject_norm and dd < c.mag_reject_dip_rad and hh > c.mag_horizontal_min
    y = 0.0
    r_h = 1.0
    S = 1.0
    if ok:
        y = np.arctan2(mw[0], mw[1])
        r_h = (c.sigma_m ** 2 + (c.k_mn * dn) ** 2 + (c.k_md * dd) ** 2 + (k_mw * wn) ** 2) / (hh * hh * dt)  # [eq. M2]
        S = st.P[2, 2] + r_h
        st.heading_innovation_rad = y
        st.heading_innovation_var = S
        st.heading_nis = y * y / S
        ok = not (y * y / S > c.mag_gate_chi2 and st.mag_rejected_s < c.mag_recovery_s)
    if not ok:
        st.mag_rejected_s += dt
        return FLAG_MAG_DISTURBED
    _heading_gain_update(st, c, ws, y, r_h, S)
    al = min(1.0, dt / c.mag_ref_tau_s)
    st.mag_norm_ref += al * (mn - st.mag_norm_ref)
    st.dip_ref_rad += al * (dip - st.dip_ref_rad)
    st.mag_rejected_s = 0.0
    return FLAG_MAG


@register_jitable(inline="always")
def _symmetrise(P):
    """P <- 0.5 (P + P^T), in place."""
    for i in range(6):
        for j in range(i, 6):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v


@register_jitable  # not inline="always" like its callees: numba 0.68 inlining it into _run changes its outputs
def _step(st, c, ws, a, m, dt, delay_s):
    """One sample (the gyro's in ws.wm), as FusionAhrsUpdate reads: predict, the accelerometer
    low-pass, the zero-rate, gravity and heading updates. Returns the sample's flags."""
    has_m = not (np.isnan(m[0]) or np.isnan(m[1]) or np.isnan(m[2]))
    if has_m and m[0] * m[0] + m[1] * m[1] + m[2] * m[2] < 1e-18:
        has_m = False
    anorm = _norm3(a)
    if not st.initialised:
        if anorm >= 1e-9:
            _initialise(st, a, ws.wm, m, has_m)
        return 0
    flags = 0
    wn = _predict(st, c, ws, dt)
    hp = _accel_lowpass(st, c, ws, a, dt)
    if _zero_rate_update(st, c, ws, a, dt):
        flags |= FLAG_REST
    if _gravity_update(st, c, ws, anorm, wn, hp, dt):
        flags |= FLAG_ACC
    if has_m:
        flags |= _heading_update(st, c, ws, m, wn, dt, delay_s)
    _symmetrise(st.P)
    return flags


@register_jitable
def _run(state, c, work, acc_g, gyro_dps, mag, dt_s, mag_delay_s, q_out, b_out, flags_out):
    """Filter n samples in place; ``state`` (one STATE_DTYPE record) carries over between calls;
    ``work`` is the filter's scratch record (``_workspace()``, made once: nothing in it carries
    from one sample to the next but its constant parts).

    acc_g (n,3) g; gyro_dps (n,3) deg/s; mag (n,3) calibrated field in any unit (NaN row = no
    magnetometer sample); dt_s (n,) step before each sample (s); mag_delay_s (n,) the field's
    latency behind the gyro at each sample (s) [eq. M0]; c = coefficients(settings).
    """
    st = state[0]
    ws = work[0]
    for i in range(acc_g.shape[0]):
        for k in range(3):
            ws.wm[k] = gyro_dps[i, k] * D2R
        flags_out[i] = _step(st, c, ws, acc_g[i], mag[i], dt_s[i], mag_delay_s[i])
        q_out[i] = st.q
        b_out[i] = st.gyro_bias_rad_s


@njit(cache=True, nogil=True)  # nogil: two sensors can run in two threads
def _run_nb(state, coef, work, acc_g, gyro_dps, mag, dt_s, mag_delay_s, q_out, b_out, flags_out):
    """``_run`` compiled; ``coef`` is ``as_record(coefficients(settings))`` (one pointer to unbox
    per call instead of a 29-field tuple)."""
    _run(state, coef[0], work, acc_g, gyro_dps, mag, dt_s, mag_delay_s, q_out, b_out, flags_out)


def initial_state(settings: Settings) -> np.recarray:
    """A fresh filter state (before the first sample): a one-record array of STATE_DTYPE."""
    st = np.zeros(1, dtype=STATE_DTYPE).view(np.recarray)
    st.q[0] = (1.0, 0.0, 0.0, 0.0)
    t = (settings.init_tilt_sigma_deg * D2R) ** 2
    P = st.P[0]
    P[0, 0] = P[1, 1] = t
    P[2, 2] = (settings.init_heading_sigma_deg * D2R) ** 2
    bs = (settings.bias_sigma_init_dps * D2R) ** 2
    P[3, 3] = P[4, 4] = P[5, 5] = bs
    for name in ("heading_innovation_rad", "heading_innovation_var", "heading_nis"):
        st[name] = np.nan
    st.gravity_innovation[0] = np.nan
    return st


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
    any batch split gives identical output (the state carries over exactly). ``state`` is the
    filter's STATE_DTYPE record, readable and writable by name (``state.q``, ``state.P``,
    ``state.gyro_bias_rad_s``, ``state.heading_nis``, ...)."""

    def __init__(self, settings: Settings | None = None, reference: bool = False):
        self.settings = settings or Settings()
        self.coefficients = coefficients(self.settings)
        self._coef_record = as_record(self.coefficients)  # what the compiled loop takes
        self._state = initial_state(self.settings)
        self._array = self._state.view(np.ndarray)  # what the compiled loop takes, made once (the same memory)
        self._work = _workspace()  # the loop's scratch, made once (allocating it per call cost ~0.4 us)
        self._reference = reference

    @property
    def state(self) -> np.record:
        """The state record now (a view: writing a field changes the filter)."""
        return self._state[0]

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
        f_out = np.zeros(n, dtype=np.uint8)
        if self._reference:  # plain Python on the record array (attribute access)
            _run(self._state, self.coefficients, self._work, acc_g, gyro_dps, mag, dt_s, dly, q_out, b_out, f_out)
        else:
            _run_nb(self._array, self._coef_record, self._work, acc_g, gyro_dps, mag, dt_s, dly, q_out, b_out, f_out)
        return q_out, np.divide(b_out, D2R, out=b_out), f_out

    def reopen_heading(self, sigma_deg: float) -> None:
        """Called when the field's calibration changes abruptly (online calibration converged):
        the heading becomes uncertain, so the next field samples re-set it (no innovation gate)."""
        st = self.state
        st.P[2, :] = 0.0
        st.P[:, 2] = 0.0
        st.P[2, 2] = (sigma_deg * D2R) ** 2
        st.mag_rejected_s = 0.0
        if st.heading_set:
            st.mag_norm_ref = np.nan  # re-learn |m| and dip from the new calibration
            st.mag_consistency = self.settings.mag_consistency_free ** 2  # and its consistency


def run(acc_g, gyro_dps, mag=None, dt_s=0.01, settings: Settings | None = None):
    """Whole-recording convenience (compiled): (q (n,4) wxyz sensor-to-ENU, bias_dps (n,3), flags)."""
    return OrientationFilter(settings).update(acc_g, gyro_dps, mag, dt_s)


def run_reference(acc_g, gyro_dps, mag=None, dt_s=0.01, settings: Settings | None = None):
    """The same loop executed as plain Python+numpy (slow; the reference for the compiled path)."""
    return OrientationFilter(settings, reference=True).update(acc_g, gyro_dps, mag, dt_s)

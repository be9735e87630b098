"""Calibration epochs: the stretches of a recording over which one magnetometer calibration holds.

A magnet stuck to the sensor, a strap moved, a phone put in a pocket: each adds a field that turns
with the sensor, a new hard iron. The model here: within an epoch the raw field is the base
calibration's plus a constant sensor-frame offset change ``delta_uT`` (0 in the base epochs).

Evidence, per window of ``window_s`` of samples (compiled accumulation, ``WindowAccumulator``):
- the gyro: with R_i the sensor's rotation since the window's first sample (the gyro delayed by
  the magnetometer's lag, as the calibrator pairs them), the calibrated field u_i = matrix (M_i -
  offset) of a consistent field satisfies R_i u_i = f (the field, fixed in the window's frame);
  a hard iron d (calibrated units) gives R_i u_i = f + R_i d. Linear least squares in (f, d)
  [eq. E1]: it needs rotation, and then sees all three components of d;
- the norm and the dip: |f| = 1 and dip(f) = the recording's dip [eq. E2], linearised at the
  window's mean field; at rest they are the only evidence (two components of d: a new hard
  iron along the third, horizontal and across the field, moves only the heading).
After eliminating f, each window gives an information matrix J_k and vector b_k on d [eq. E3],
whose 1-sigma is floored at ``window_floor`` (the calibration's own orientation-dependent error
does not average out within a window).

Epochs (offline, ``find_epochs``): d is piecewise constant; the change points are those of the
optimal partition (PELT, Killick et al. 2012) of sum_k (d_k - d_seg)' W_k (d_k - d_seg) with
``penalty`` per change [eq. E4]. Each segment is then the base (its change below
``change_min_uT`` or not significant), calibrated (changed, at least ``epoch_min_s`` long, and
its change determined to ``change_sigma_max_uT``: the base calibration with the offset moved by
the change), or rejected (changed but not determined: too little rotation, or too short, a
disturbance passing by). An epoch whose change matches an earlier one's is that one again.

Causal (live, replay): ``EpochTracker`` applies the same test to the windows as they close.

Units: d is in calibrated units (the field's norm is 1); the offset change in uT is A d, A the
base calibration's distortion (inverse of its matrix).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np
from gyromag.acquire.jitmath import qexp_to, qmat_to, qmul_to, qnormalise
from numba import njit

from .settings import EpochSettings

#: One closed window's sufficient statistics of the RAW field (so that any calibration can be
#: tested on them afterwards): R_i the rotation since the window's first sample (sensor -> that
#: sample's frame), M_i the raw field (uT), a_i the accelerometer (g); sums over the samples with
#: a field.
WINDOW_DTYPE = np.dtype([
    ("t0_s", np.float64), ("t1_s", np.float64),  # first and last sample's time (s)
    ("n", np.int64),  # samples with a field
    ("turn_rad", np.float64),  # integral of |w| dt over the window (rad)
    ("SR", np.float64, (3, 3)),  # sum R_i
    ("S", np.float64, (3, 3, 3)),  # S[p, j, k] = sum R_i[p, j] M_i[k] (uT)
    ("SM", np.float64, 3),  # sum M_i (uT)
    ("SMM", np.float64, (3, 3)),  # sum M_i M_i' (uT^2)
    ("SRa", np.float64, 3),  # sum R_i a_i (g): gravity in the window's frame, times n
])

#: The accumulator's state between batches: the open window and the integration.
_STATE_DTYPE = np.dtype([
    ("win", WINDOW_DTYPE), ("open", np.bool_), ("have_t", np.bool_), ("t_prev_s", np.float64),
    ("w_prev", np.float64, 3), ("q", np.float64, 4), ("dq", np.float64, 4), ("R", np.float64, (3, 3)),
])


@njit(cache=True)
def _open(st, t):
    w = st.win
    w.t0_s = t
    w.t1_s = t
    w.n = 0
    w.turn_rad = 0.0
    w.SR[:, :] = 0.0
    w.S[:, :, :] = 0.0
    w.SM[:] = 0.0
    w.SMM[:, :] = 0.0
    w.SRa[:] = 0.0
    st.q[:] = 0.0
    st.q[0] = 1.0
    st.open = True


@njit(cache=True)
def _close(st, out, k):
    """Emit the open window into out[k] (when it has a field sample); returns the next free index."""
    st.open = False
    if st.win.n == 0:
        return k
    out[k] = st.win
    return k + 1


@njit(cache=True, nogil=True)
def _accumulate(t_s, gyro_rad_s, mag_uT, acc_g, state, out, window_s, max_gap_s):
    """Add samples in time order (gyro already paired with its field sample); closed windows go to
    ``out`` in order. Returns how many were closed. Batch-split invariant."""
    st = state[0]
    k = 0
    for i in range(t_s.shape[0]):
        t = t_s[i]
        g0, g1, g2 = gyro_rad_s[i, 0], gyro_rad_s[i, 1], gyro_rad_s[i, 2]
        if not math.isfinite(t + g0 + g1 + g2):
            continue
        if not st.have_t:
            st.have_t = True
            _open(st, t)
        else:
            dt = t - st.t_prev_s
            if not (dt > 0.0) or dt > max_gap_s:  # a gap (or a step back): the window ends there
                if st.open:
                    k = _close(st, out, k)
                _open(st, t)
            else:
                if t - st.win.t0_s >= window_s:
                    k = _close(st, out, k)
                    _open(st, t)
                else:
                    w0 = 0.5 * (st.w_prev[0] + g0)
                    w1 = 0.5 * (st.w_prev[1] + g1)
                    w2 = 0.5 * (st.w_prev[2] + g2)
                    qexp_to(st.dq, w0 * dt, w1 * dt, w2 * dt)
                    qmul_to(st.q, st.q, st.dq)
                    qnormalise(st.q)
                    st.win.turn_rad += math.sqrt(w0 * w0 + w1 * w1 + w2 * w2) * dt
        st.t_prev_s = t
        st.w_prev[0], st.w_prev[1], st.w_prev[2] = g0, g1, g2
        M0, M1, M2 = mag_uT[i, 0], mag_uT[i, 1], mag_uT[i, 2]
        if not math.isfinite(M0 + M1 + M2):
            continue
        w = st.win
        R = st.R
        qmat_to(R, st.q)
        M = (M0, M1, M2)
        a = (acc_g[i, 0], acc_g[i, 1], acc_g[i, 2])
        a_ok = math.isfinite(a[0] + a[1] + a[2])
        for p in range(3):
            for j in range(3):
                w.SR[p, j] += R[p, j]
                for c in range(3):
                    w.S[p, j, c] += R[p, j] * M[c]
            w.SM[p] += M[p]
            for c in range(3):
                w.SMM[p, c] += M[p] * M[c]
            if a_ok:
                w.SRa[p] += R[p, 0] * a[0] + R[p, 1] * a[1] + R[p, 2] * a[2]
        w.n += 1
        w.t1_s = t
    return k


class WindowAccumulator:
    """One sensor's windows, fed in batches (``update``), closed ones returned; ``finish`` closes
    the last. The gyro is delayed by the magnetometer's lag in force at each sample (lag_samples,
    -1: unknown, the default), so each field sample meets the rotation it was measured with."""

    dtype = WINDOW_DTYPE

    def __init__(self, settings: EpochSettings | None = None, max_lag: int = 8, default_lag: int = 0):
        self.settings = settings or EpochSettings()
        self.max_lag = int(max_lag)
        self.default_lag = int(default_lag)
        self._state = np.zeros(1, _STATE_DTYPE)
        self._hist = None

    def _delayed(self, g: np.ndarray, lag) -> np.ndarray:
        h = self.max_lag
        if self._hist is None:
            self._hist = np.repeat(g[:1], h, axis=0)
        gg = np.concatenate([self._hist, g])
        self._hist = gg[len(gg) - h:]
        lag = np.clip(np.where(np.asarray(lag) >= 0, lag, self.default_lag), 0, h)
        return gg[h + np.arange(len(g)) - lag]

    def update(self, t_s, gyro_dps, mag_uT, acc_g, lag_samples=-1) -> np.ndarray:
        """Add a batch; returns the windows it closed (WINDOW_DTYPE)."""
        t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
        if not len(t):
            return np.zeros(0, WINDOW_DTYPE)
        g = np.radians(np.asarray(gyro_dps, dtype=np.float64).reshape(-1, 3))
        g = np.ascontiguousarray(self._delayed(g, np.broadcast_to(lag_samples, (len(t),))))
        M = np.ascontiguousarray(mag_uT, dtype=np.float64).reshape(-1, 3)
        a = np.ascontiguousarray(acc_g, dtype=np.float64).reshape(-1, 3)
        s = self.settings
        d = np.diff(t)
        bound = int(max(0.0, t[-1] - t[0]) / s.window_s) + 2 + int(np.count_nonzero((d <= 0) | (d > s.max_gap_s)))
        out = np.zeros(bound, WINDOW_DTYPE)
        k = _accumulate(t, g, M, a, self._state, out, s.window_s, s.max_gap_s)
        return out[:k]

    def finish(self) -> np.ndarray:
        """The open window, closed (end of the stream)."""
        st = self._state[0]
        if not st["open"] or st["win"]["n"] == 0:
            return np.zeros(0, WINDOW_DTYPE)
        st["open"] = False
        return self._state["win"].copy()


# ---- evidence per window: eq. E1-E3 ----------------------------------------------------------------
@dataclass
class WindowEvidence:
    """Per window (K of them): information on the hard iron d (calibrated units) [eq. E3]."""

    t0_s: np.ndarray  # (K,) s
    t1_s: np.ndarray  # (K,) s
    J: np.ndarray  # (K, 3, 3) information matrix of d, floored
    b: np.ndarray  # (K, 3) information vector
    c: np.ndarray  # (K,) b' J^+ b: the window's own chi-square about d = 0
    residual: np.ndarray  # (K,) RMS of R_i u_i - f - R_i d (calibrated units)
    turn_deg: np.ndarray  # (K,)


def _field_sums(win: np.ndarray, matrix: np.ndarray, offset: np.ndarray):
    """Sums of u_i = matrix (M_i - offset) from the raw sums: (n, sum R u, sum u, sum |u|^2);
    ``offset`` (3,) or one per window (K, 3)."""
    W = np.asarray(matrix, float)
    B = np.broadcast_to(np.asarray(offset, float), (len(win), 3))
    n = win["n"].astype(float)
    WB = B @ W.T
    SRu = np.einsum("jk,wpjk->wp", W, win["S"]) - np.einsum("wpj,wj->wp", win["SR"], WB)
    Su = (win["SM"] - n[:, None] * B) @ W.T
    C = (win["SMM"] - win["SM"][:, :, None] * B[:, None, :] - B[:, :, None] * win["SM"][:, None, :]
         + n[:, None, None] * np.einsum("wi,wj->wij", B, B))
    Suu = np.einsum("ij,wjk,ik->w", W, C, W)
    return n, SRu, Su, Suu


def window_dips_rad(win: np.ndarray, matrix, offset) -> np.ndarray:
    """(K,) the dip of each window's mean calibrated field (rad; positive: the field points down);
    NaN where the window has no gravity. ``offset`` (3,)."""
    B = np.empty((len(win), 3))
    B[:] = offset
    f = [np.array(win[k], dtype=np.float64, order="C") for k in ("n", "S", "SR", "SRa")]  # one layout (evidence's note)
    return _window_dips(*f, np.array(matrix, dtype=np.float64, order="C"), B)


def window_dips_reference(win: np.ndarray, matrix, offset) -> np.ndarray:
    """window_dips_rad as numpy array expressions (its reference, tests/test_calib_epochs.py)."""
    n, SRu, _, _ = _field_sums(win, matrix, offset)
    f = SRu / n[:, None]
    g = win["SRa"]
    gn = np.linalg.norm(g, axis=1)
    fn = np.linalg.norm(f, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = -np.einsum("wi,wi->w", f, g) / (fn * gn)
    return np.where((gn > 0) & (fn > 0), np.arcsin(np.clip(s, -1.0, 1.0)), np.nan)


@njit(cache=True, nogil=True)
def _sum_Ru_to(SRu, WB, W, B, S, SR):  # pragma: no cover - compiled
    """SRu <- sum R_i u_i of one window, u_i = W (M_i - B), from its raw sums S and SR (WB: W B)."""
    for i in range(3):
        WB[i] = W[i, 0] * B[0] + W[i, 1] * B[1] + W[i, 2] * B[2]
    for p in range(3):
        acc = 0.0
        for j in range(3):
            for k in range(3):
                acc += W[j, k] * S[p, j, k]
        SRu[p] = acc - (SR[p, 0] * WB[0] + SR[p, 1] * WB[1] + SR[p, 2] * WB[2])


@njit(cache=True, nogil=True)
def _window_dips(n, S, SR, SRa, W, B):  # pragma: no cover - compiled
    """window_dips_reference as one loop over the windows (the same sums in another order: equal
    to ~1e-15 rad): numpy's was ~80 us of each raw-field check, after every window."""
    K = n.shape[0]
    out = np.empty(K)
    SRu, WB = np.zeros(3), np.zeros(3)
    for w in range(K):
        _sum_Ru_to(SRu, WB, W, B[w], S[w], SR[w])
        f0, f1, f2 = SRu[0] / n[w], SRu[1] / n[w], SRu[2] / n[w]
        g0, g1, g2 = SRa[w, 0], SRa[w, 1], SRa[w, 2]
        gn, fn = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2), np.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if gn > 0 and fn > 0:
            out[w] = np.arcsin(min(max(-(f0 * g0 + f1 * g1 + f2 * g2) / (fn * gn), -1.0), 1.0))
        else:
            out[w] = np.nan
    return out


def dip_reference_rad(win: np.ndarray, matrix, offset, s: EpochSettings) -> float:
    """The recording's dip: the median over the windows turning less than ``rest_turn_deg`` (still:
    gravity and the field both well measured), else over all."""
    dips = window_dips_rad(win, matrix, offset)
    still = win["turn_rad"] < math.radians(s.rest_turn_deg)
    use = dips[still & np.isfinite(dips)]
    if len(use) < 3:
        use = dips[np.isfinite(dips)]
    return float(np.median(use)) if len(use) else float("nan")


def _normal_matrix(win: np.ndarray, s: EpochSettings) -> np.ndarray:
    """(K, 6, 6) each window's normal matrix of (f, d) [eq. E1]: [[n I, SR], [SR', n I]]; a window
    that turned less than ``min_turn_deg`` is taken as still (SR = n I). It does not depend on
    the calibration."""
    n = win["n"].astype(float)
    turned = win["turn_rad"] >= math.radians(s.min_turn_deg)
    SR = np.where(turned[:, None, None], win["SR"], n[:, None, None] * np.eye(3))
    N6 = np.zeros((len(win), 6, 6))
    N6[:, :3, :3] = n[:, None, None] * np.eye(3)
    N6[:, 3:, 3:] = n[:, None, None] * np.eye(3)
    N6[:, :3, 3:] = SR
    N6[:, 3:, :3] = np.swapaxes(SR, 1, 2)
    return N6


#: The causal tracker's windows: WINDOW_DTYPE and the pseudo-inverse of each one's normal matrix,
#: worked out once as the window closes (a third of ``evidence``'s time, and the tracker tests the
#: same window against every calibration in question for track_windows windows).
TRACKED_DTYPE = np.dtype(WINDOW_DTYPE.descr + [("N6_pinv", np.float64, (6, 6))])


def tracked_windows(win: np.ndarray, s: EpochSettings) -> np.ndarray:
    """Windows (WINDOW_DTYPE) as TRACKED_DTYPE, with their normal matrices' pseudo-inverses;
    windows already TRACKED_DTYPE as they are."""
    if win.dtype == TRACKED_DTYPE:
        return win
    out = np.zeros(len(win), TRACKED_DTYPE)
    for name in WINDOW_DTYPE.names:
        out[name] = win[name]
    out["N6_pinv"] = np.linalg.pinv(_normal_matrix(win, s), rcond=1e-9)
    return out


@njit(cache=True)
def _information(n, turn_rad, SR, S, SM, SMM, SRa, t0_s, t1_s, N6_pinv, W, B, dip_ref_rad, min_turn_rad,
                 residual_min, effective_rate_hz, sigma_norm, sigma_dip_rad):
    """Per window: the information I6 (6x6) and vector r6 on (f, d) [eq. E1, E2], and sigma^2.
    Written as one loop over the windows: as numpy it was some 40 calls on arrays of ~30
    windows, each one's dispatch costing more than its arithmetic (0.2 ms of the 0.36 ms)."""
    K = n.shape[0]
    I6 = np.zeros((K, 6, 6))
    r6 = np.zeros((K, 6))
    sigma2 = np.zeros(K)
    WB, SRu, Su, x, fh, up, Hd = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(6), np.zeros(3), np.zeros(3), np.zeros(3)
    C = np.zeros((3, 3))
    for w in range(K):
        nw = float(n[w])
        # field sums of u_i = W (M_i - B) from the raw sums (_field_sums)
        _sum_Ru_to(SRu, WB, W, B[w], S[w], SR[w])
        for i in range(3):
            Su[i] = ((SM[w, 0] - nw * B[w, 0]) * W[i, 0] + (SM[w, 1] - nw * B[w, 1]) * W[i, 1]
                     + (SM[w, 2] - nw * B[w, 2]) * W[i, 2])
        for j in range(3):
            for k in range(3):
                C[j, k] = SMM[w, j, k] - SM[w, j] * B[w, k] - B[w, j] * SM[w, k] + nw * (B[w, j] * B[w, k])
        Suu = 0.0
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    Suu += W[i, j] * C[j, k] * W[i, k]
        # a window that turned less than min_turn_rad is taken as still (R_i = I: f + d is its
        # mean field, and only the norm and the dip tell d)
        turned = turn_rad[w] >= min_turn_rad
        for i in range(3):
            if not turned:
                SRu[i] = Su[i]
            r6[w, i], r6[w, 3 + i] = SRu[i], Su[i]
        xr = 0.0
        for i in range(6):
            acc = 0.0
            for j in range(6):
                acc += N6_pinv[w, i, j] * r6[w, j]
            x[i] = acc  # [eq. E1]
            xr += x[i] * r6[w, i]
        rss = max(Suu - xr, 0.0)
        sig2 = max(rss / max(3.0 * nw - 6.0, 1.0), residual_min ** 2)
        sigma2[w] = sig2
        dur = max(t1_s[w] - t0_s[w], 1e-3)
        scale = max(1.0, effective_rate_hz * dur) / nw / sig2  # correlated samples: fewer independent ones
        for i in range(3):
            I6[w, i, i] = nw * scale
            I6[w, 3 + i, 3 + i] = nw * scale
            for j in range(3):
                srij = SR[w, i, j] if turned else (nw if i == j else 0.0)
                I6[w, i, 3 + j] = srij * scale
                I6[w, 3 + j, i] = srij * scale
        for i in range(6):
            r6[w, i] *= scale
        # eq. E2: |f| = 1 and dip(f) = dip_ref, linearised at f0 = the window's mean field (d = 0)
        fn = math.sqrt((SRu[0] / nw) ** 2 + (SRu[1] / nw) ** 2 + (SRu[2] / nw) ** 2)
        gn = math.sqrt(SRa[w, 0] ** 2 + SRa[w, 1] ** 2 + SRa[w, 2] ** 2)
        ok = fn > 0.2 and gn > 0
        if not ok:
            continue
        fu = 0.0
        for i in range(3):
            fh[i] = SRu[i] / nw / fn
            up[i] = SRa[w, i] / gn
            fu += fh[i] * up[i]
        gam = math.asin(min(max(-fu, -1.0), 1.0))
        hf = 0.0
        for i in range(3):
            Hd[i] = -(up[i] - fu * fh[i]) / (fn * max(math.cos(gam), 1e-3))
            hf += Hd[i] * (SRu[i] / nw)
        zd = dip_ref_rad - gam + hf
        # a window whose field is not one constant vector plus a hard iron (a magnet being attached
        # within it, a disturbance passing) has no one norm and dip: their 1-sigma grows with its residual
        resid = math.sqrt(sig2)
        sn2 = max(sigma_norm, resid) ** 2
        sd2 = max(sigma_dip_rad, resid) ** 2
        dip = math.isfinite(dip_ref_rad)
        for i in range(3):
            for j in range(3):
                I6[w, i, j] += (1.0 / sn2) * (fh[i] * fh[j])
                if dip:
                    I6[w, i, j] += (1.0 / sd2) * (Hd[i] * Hd[j])
            r6[w, i] += (1.0 / sn2) * fh[i]  # z = 1 (the norm)
            if dip:
                r6[w, i] += (zd / sd2) * Hd[i]
    return I6, r6, sigma2


def evidence(win: np.ndarray, matrix, offset, dip_ref_rad: float, s: EpochSettings) -> WindowEvidence:
    """Each window's information on the hard iron d under the calibration (matrix, offset).
    ``win``: WINDOW_DTYPE, or TRACKED_DTYPE (its pseudo-inverses are then used, not worked out)."""
    N6_pinv = win["N6_pinv"] if "N6_pinv" in win.dtype.names else np.linalg.pinv(_normal_matrix(win, s), rcond=1e-9)
    W = np.array(matrix, dtype=np.float64, order="C")
    B = np.empty((len(win), 3))
    B[:] = offset
    # every array a C-contiguous writable copy, so the kernel has one type signature: a structured
    # array's fields are strided views, but one window's are contiguous, and each layout would be
    # compiled apart (the second one at a replay's first single new window, not in gyromag compile)
    f = [np.array(win[k], order="C") for k in ("n", "turn_rad", "SR", "S", "SM", "SMM", "SRa", "t0_s", "t1_s")]
    I6, r6, sigma2 = _information(*f, np.array(N6_pinv, order="C"), W, B, float(dip_ref_rad),
                                  math.radians(s.min_turn_deg), s.residual_min, s.effective_rate_hz, s.sigma_norm,
                                  math.radians(s.sigma_dip_deg))
    Jf, bf, c = _eliminate_floored(I6, r6, float(s.window_floor))
    return WindowEvidence(win["t0_s"].copy(), win["t1_s"].copy(), Jf, bf, c, np.sqrt(sigma2), np.degrees(win["turn_rad"]))


def eliminate(I6: np.ndarray, r6: np.ndarray):
    """eq. E3: f eliminated from each window's (I6, r6) (the Schur complement): (J, b) on d."""
    Iff, Ifd, Idd = I6[:, :3, :3], I6[:, :3, 3:], I6[:, 3:, 3:]
    Iffi = np.linalg.inv(Iff)
    J = Idd - np.einsum("wji,wjk,wkl->wil", Ifd, Iffi, Ifd)
    b = r6[:, 3:] - np.einsum("wji,wjk,wk->wi", Ifd, Iffi, r6[:, :3])
    return 0.5 * (J + np.swapaxes(J, 1, 2)), b


@njit(cache=True, nogil=True)
def _eliminate_floored(I6, r6, floor):  # pragma: no cover - compiled
    """floored(*eliminate(I6, r6), floor) as one loop over the windows (the same sums, in another
    order: equal to ~1e-13, tests/test_calib_epochs.py): as numpy it was 15 calls on arrays of
    a few windows, whose dispatch cost ~0.05 ms of each window's 0.1 ms."""
    K = I6.shape[0]
    Jf, bf, c = np.zeros((K, 3, 3)), np.zeros((K, 3)), np.zeros(K)
    T, J, b = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    for w in range(K):
        Iffi = np.linalg.inv(np.ascontiguousarray(I6[w, :3, :3]))
        for i in range(3):  # T = Ifd' Iff^-1 (by hand: numba's @ calls BLAS, whose overhead dominates at 3x3)
            for j in range(3):
                T[i, j] = I6[w, 0, 3 + i] * Iffi[0, j] + I6[w, 1, 3 + i] * Iffi[1, j] + I6[w, 2, 3 + i] * Iffi[2, j]
        for i in range(3):  # J = Idd - T Ifd, b = r_d - T r_f
            b[i] = r6[w, 3 + i] - (T[i, 0] * r6[w, 0] + T[i, 1] * r6[w, 1] + T[i, 2] * r6[w, 2])
            for j in range(3):
                J[i, j] = I6[w, 3 + i, 3 + j] - (T[i, 0] * I6[w, 0, 3 + j] + T[i, 1] * I6[w, 1, 3 + j]
                                                 + T[i, 2] * I6[w, 2, 3 + j])
        J = 0.5 * (J + J.T)
        lam, U = np.linalg.eigh(J)
        top = max(lam[2], 1e-300)
        ub = U.T @ b
        for k in range(3):
            if lam[k] > 1e-3 * top:
                shrink = 1.0 / (1.0 + floor * floor * lam[k])
                for i in range(3):
                    bf[w, i] += U[i, k] * ub[k] * shrink
                    for j in range(3):
                        Jf[w, i, j] += U[i, k] * (lam[k] * shrink) * U[j, k]
                c[w] += ub[k] * ub[k] * shrink / lam[k]
    return Jf, bf, c


def floored(J: np.ndarray, b: np.ndarray, floor: float):
    """The information with the window's covariance floored: C = J^+ + floor^2 I in the directions J
    sees (the others carry none); returns (J', b', b' J^+ (I + floor^2 J)^-1 b). With
    ``eliminate``, the numpy reference of ``_eliminate_floored``."""
    lam, U = np.linalg.eigh(J)
    lam = np.where(lam > 1e-3 * np.maximum(lam[:, -1:], 1e-300), lam, 0.0)
    shrink = np.where(lam > 0, 1.0 / (1.0 + floor ** 2 * lam), 0.0)
    Jf = np.einsum("wik,wk,wjk->wij", U, lam * shrink, U)
    ub = np.einsum("wki,wk->wi", U, b)
    bf = np.einsum("wik,wk->wi", U, ub * shrink)
    c = np.sum(np.where(lam > 0, ub ** 2 * shrink / np.where(lam > 0, lam, 1.0), 0.0), axis=1)
    return Jf, bf, c


# ---- change points: eq. E4 -------------------------------------------------------------------------
def segments(ev: WindowEvidence, s: EpochSettings) -> list[tuple[int, int]]:
    """Optimal partition of the windows into stretches of constant d (PELT [eq. E4]): [(a, b)] of
    window indices, b exclusive, in order."""
    K = len(ev.c)
    if K == 0:
        return []
    PJ = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(ev.J, axis=0)])
    Pb = np.concatenate([np.zeros((1, 3)), np.cumsum(ev.b, axis=0)])
    Pc = np.concatenate([[0.0], np.cumsum(ev.c)])
    prior = np.eye(3) / s.prior_change ** 2
    F = np.full(K + 1, np.inf)
    F[0] = -s.penalty
    last = np.zeros(K + 1, dtype=np.int64)
    cand = np.array([0], dtype=np.int64)
    for end in range(1, K + 1):
        Js = PJ[end] - PJ[cand] + prior
        bs = Pb[end] - Pb[cand]
        d = np.linalg.solve(Js, bs[..., None])[..., 0]
        cost = Pc[end] - Pc[cand] - np.einsum("wi,wi->w", bs, d)
        vals = F[cand] + cost + s.penalty
        j = int(np.argmin(vals))
        F[end], last[end] = vals[j], cand[j]
        cand = np.concatenate([cand[vals - s.penalty <= F[end]], [end]])  # PELT's pruning
    out, end = [], K
    while end > 0:
        out.append((int(last[end]), end))
        end = int(last[end])
    return out[::-1]


def _solve(ev: WindowEvidence, a: int, b: int, s: EpochSettings):
    """d and its covariance over windows a..b-1 (with the prior)."""
    Js = ev.J[a:b].sum(axis=0) + np.eye(3) / s.prior_change ** 2
    cov = np.linalg.inv(Js)
    return cov @ ev.b[a:b].sum(axis=0), cov


# ---- epochs -----------------------------------------------------------------------------------------
BASE, CALIBRATED, REJECTED = "base", "calibrated", "rejected"


@dataclass
class Epoch:
    """One stretch of a recording with one calibration (times on the sensor's device clock)."""

    start_s: float
    end_s: float  # exclusive
    kind: str  # BASE (the calibration as it is), CALIBRATED (offset moved by change_uT), REJECTED (field not used)
    change_uT: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the hard-iron change (sensor frame, uT)
    sigma_uT: float = 0.0  # the change's largest 1-sigma (uT)
    same_as: int | None = None  # index of an earlier epoch with the same field (a return to it)
    reason: str = ""  # why REJECTED

    def describe(self) -> str:
        a = "start" if not math.isfinite(self.start_s) else f"{self.start_s:.1f} s"
        b = "end" if not math.isfinite(self.end_s) else f"{self.end_s:.1f} s"
        span = f"{a} to {b}"
        if self.kind == BASE:
            return f"{span}: the calibration as it is"
        if self.kind == CALIBRATED:
            again = f" (the field of epoch {self.same_as + 1} again)" if self.same_as is not None else ""
            return (f"{span}: hard iron changed by {np.linalg.norm(self.change_uT):.1f} uT "
                    f"(+/- {self.sigma_uT:.1f}), calibrated{again}")
        return f"{span}: field rejected ({self.reason}); heading from the gyro"

    def to_json(self) -> dict:
        def t(v):  # the first epoch starts at -inf and the last ends at +inf: null in JSON
            return round(float(v), 6) if math.isfinite(v) else None

        return {"start_s": t(self.start_s), "end_s": t(self.end_s), "kind": self.kind,
                "change_uT": [round(float(v), 6) for v in self.change_uT], "sigma_uT": round(float(self.sigma_uT), 6),
                "same_as": self.same_as, "reason": self.reason}

    @staticmethod
    def from_json(d: dict) -> "Epoch":
        start = -math.inf if d.get("start_s") is None else float(d["start_s"])
        end = math.inf if d.get("end_s") is None else float(d["end_s"])
        return Epoch(start, end, str(d["kind"]), np.asarray(d.get("change_uT", [0, 0, 0]), float),
                     float(d.get("sigma_uT", 0.0)), d.get("same_as"), str(d.get("reason", "")))


def _refined(win: np.ndarray, matrix, offset, dip_ref_rad: float, s: EpochSettings):
    """The hard-iron change of one stretch of windows, the evidence re-linearised at the estimate
    (Gauss-Newton: the norm and dip rows are linear only near d = 0, and a magnet at 2 cm changes
    the field by more than half of it). Returns (change uT, its covariance uT^2)."""
    A = np.linalg.inv(np.asarray(matrix, float))
    change = np.zeros(3)
    cov = np.eye(3)
    for _ in range(s.refine_iterations):
        ev = evidence(win, matrix, np.asarray(offset, float) + change, dip_ref_rad, s)
        d, cov_d = _solve(ev, 0, len(win), s)
        step = A @ d
        change = change + step
        cov = A @ cov_d @ A.T
        if np.linalg.norm(step) < 0.01 * s.change_min_uT:
            break
    return change, cov


def _largest_sigma(cov_uT: np.ndarray) -> float:
    return float(np.sqrt(max(np.linalg.eigvalsh(cov_uT)[-1], 0.0)))


def _seen_part(change: np.ndarray, cov_uT: np.ndarray, sigma_max_uT: float) -> np.ndarray:
    """The change's component in the directions its 1-sigma there is at most sigma_max_uT: at rest,
    the norm and the dip see two directions; the third is the prior's, not the data's."""
    lam, U = np.linalg.eigh(cov_uT)
    seen = np.sqrt(np.clip(lam, 0.0, None)) <= sigma_max_uT
    return U[:, seen] @ (U[:, seen].T @ change)


@njit(cache=True, nogil=True)
def _suffix_sums(x, a0, a1):  # pragma: no cover - compiled
    """[x[a:].sum(axis=0) for a in a0..a1-1] stacked, each summed from x[a] on as numpy's axis-0
    sum adds them (the same bits: tests/test_calib_epochs.py); a loop of those sums cost ~0.15 ms a
    window, as many numpy calls as starts."""
    K = x.shape[0]
    out = np.empty((a1 - a0,) + x.shape[1:])
    for a in range(a0, a1):
        acc = x[a].copy()
        for r in range(a + 1, K):
            acc += x[r]
        out[a - a0] = acc
    return out


def _change_since(ev: WindowEvidence, A: np.ndarray, s: EpochSettings):
    """The causal test [eq. E4]: over the starts a of the last track_windows windows, a change since
    a (``_solve`` over a..K-1, in uT: A d, A cov A') whose chi-square exceeds detect_chi2 and whose
    part in the directions it is determined in (``_seen_part``) is at least change_min_uT
    (change_min_still_uT where it is not determined in every direction). Returns (its chi-square,
    a) for the largest (the first of equal ones), or None. The starts' 3x3 solves are done as one
    stack each (numpy's stacked linalg runs the same LAPACK call per matrix, and the stacked
    products are the same sums: the same bits as a loop of them, ~1 ms a window less)."""
    K = len(ev.c)
    a0, a1 = max(0, K - s.track_windows), K - s.detect_windows_min + 1
    if a1 <= a0:
        return None
    covs = np.linalg.inv(_suffix_sums(np.ascontiguousarray(ev.J), a0, a1) + np.eye(3) / s.prior_change ** 2)
    bs = _suffix_sums(np.ascontiguousarray(ev.b), a0, a1)
    chs = (A @ (covs @ bs[:, :, None]))[:, :, 0]
    cus = A @ covs @ A.T
    nis = (chs[:, None, :] @ np.linalg.solve(cus, chs[:, :, None]))[:, 0, 0]
    still = np.sqrt(np.maximum(np.linalg.eigvalsh(cus)[:, -1], 0.0)) > s.change_sigma_max_uT
    best = None
    for j in np.flatnonzero(nis > s.detect_chi2).tolist():  # in order of a: the first of equal ones
        seen = _seen_part(chs[j], cus[j], s.change_sigma_still_uT if still[j] else s.change_sigma_max_uT)
        if np.linalg.norm(seen) >= (s.change_min_still_uT if still[j] else s.change_min_uT):
            if best is None or nis[j] > best[0]:
                best = (float(nis[j]), a0 + j)
    return best


def classify(win: np.ndarray, ev: WindowEvidence, segs, matrix, offset, dip_ref_rad: float,
             s: EpochSettings) -> list[Epoch]:
    """Each segment as an epoch (module docstring), neighbours of one kind and field merged."""
    epochs: list[Epoch] = []
    A = np.linalg.inv(np.asarray(matrix, float))
    for a, b in segs:
        d, cov = _solve(ev, a, b, s)
        change, cov_uT = A @ d, A @ cov @ A.T
        if np.linalg.norm(change) >= s.change_min_uT and _largest_sigma(cov_uT) <= s.change_sigma_max_uT:
            change, cov_uT = _refined(win[a:b], matrix, offset, dip_ref_rad, s)
        sig = _largest_sigma(cov_uT)
        nis = float(change @ np.linalg.solve(cov_uT, change))
        t0, t1 = float(ev.t0_s[a]), float(ev.t1_s[b - 1])
        still = sig > s.change_sigma_max_uT  # not determined in every direction
        seen = _seen_part(change, cov_uT, s.change_sigma_max_uT if not still else s.change_sigma_still_uT)
        if np.linalg.norm(seen) < (s.change_min_still_uT if still else s.change_min_uT) or nis < s.change_chi2:
            ep = Epoch(t0, t1, BASE)
        elif t1 - t0 < s.epoch_min_s:
            ep = Epoch(t0, t1, REJECTED, change, sig, reason=f"a disturbance shorter than {s.epoch_min_s:g} s")
        elif still:
            ep = Epoch(t0, t1, REJECTED, change, sig, reason="the field changed, with too little rotation to calibrate it")
        else:
            ep = Epoch(t0, t1, CALIBRATED, change, sig)
        epochs.append(ep)
    _inherit(epochs, segs, ev, A, s)
    return _merge(epochs, s)


def _inherit(epochs: list[Epoch], segs, ev: WindowEvidence, A: np.ndarray, s: EpochSettings) -> None:
    """A stretch rejected for too little rotation (a rest within a magnet's epoch) whose evidence
    agrees with a calibrated neighbour's change takes that change: what it does show (the norm and
    the dip) is that field, and the rest is the same magnet still attached."""
    for i, (e, (a, b)) in enumerate(zip(epochs, segs)):
        if e.kind != REJECTED or e.end_s - e.start_s < s.epoch_min_s:
            continue
        for j in (i - 1, i + 1):
            if not 0 <= j < len(epochs) or epochs[j].kind != CALIBRATED:
                continue
            c = np.linalg.solve(A, epochs[j].change_uT)  # the neighbour's change, calibrated units
            J, bb = ev.J[a:b].sum(axis=0), ev.b[a:b].sum(axis=0)
            # chi-square of the stretch's evidence about c: (d - c)' J (d - c), d = J^+ b
            chi2 = float(ev.c[a:b].sum() - 2.0 * bb @ c + c @ J @ c)
            if chi2 < s.change_chi2 * max(1, b - a) ** 0.5:
                e.kind, e.change_uT, e.sigma_uT, e.reason = CALIBRATED, epochs[j].change_uT.copy(), epochs[j].sigma_uT, ""
                break


def _agree(a: Epoch, b: Epoch, s: EpochSettings) -> bool:
    """Two calibrated epochs' changes are one: within change_min_uT, or within 3 of their joint 1-sigma."""
    return float(np.linalg.norm(a.change_uT - b.change_uT)) < max(s.change_min_uT,
                                                                   3.0 * math.hypot(a.sigma_uT, b.sigma_uT))


def _merge(epochs: list[Epoch], s: EpochSettings) -> list[Epoch]:
    """Adjacent epochs of one kind merged (calibrated ones when their changes agree); calibrated
    epochs that only a passing disturbance (a rejected epoch shorter than epoch_min_s: a tap, a
    magnet passing by) separates, and whose changes agree, get one change (duration-weighted); a
    calibrated epoch whose change matches an earlier one's is marked as that one."""
    out: list[Epoch] = []
    for e in epochs:
        if out and out[-1].kind == e.kind and (e.kind != CALIBRATED or _agree(out[-1], e, s)):
            p = out[-1]
            if e.kind == CALIBRATED:  # duration-weighted (both are determined)
                wp, we = p.end_s - p.start_s, e.end_s - e.start_s
                p.change_uT = (wp * p.change_uT + we * e.change_uT) / (wp + we)
                p.sigma_uT = max(p.sigma_uT, e.sigma_uT)
            p.end_s = e.end_s
            continue
        out.append(e)
    for i in range(2, len(out)):  # CALIBRATED, a short REJECTED, CALIBRATED: one field around a transient
        a, r, b = out[i - 2], out[i - 1], out[i]
        if (a.kind == b.kind == CALIBRATED and r.kind == REJECTED and r.end_s - r.start_s < s.epoch_min_s
                and _agree(a, b, s)):
            wa, wb = a.end_s - a.start_s, b.end_s - b.start_s
            a.change_uT = b.change_uT = (wa * a.change_uT + wb * b.change_uT) / (wa + wb)
            a.sigma_uT = b.sigma_uT = max(a.sigma_uT, b.sigma_uT)
    for i, e in enumerate(out):
        if e.kind != CALIBRATED:
            continue
        for j in range(i):
            if out[j].kind == CALIBRATED and _agree(out[j], e, s):
                e.same_as = out[j].same_as if out[j].same_as is not None else j
                break
    return out


def find_epochs(win: np.ndarray, matrix, offset, s: EpochSettings | None = None) -> list[Epoch]:
    """The epochs of one sensor's recording (its closed windows ``win``) under the calibration
    (matrix, offset): offline, from the whole recording."""
    return _find(win, np.asarray(matrix, float), np.asarray(offset, float), s or EpochSettings(), False)[1]


def find_epochs_raw(win: np.ndarray, s: EpochSettings | None = None) -> tuple[np.ndarray, list[Epoch]]:
    """``find_epochs`` on the raw field (no correction): its scale, the field's norm, taken from the
    base epochs' windows. Returns (the raw field's matrix, I / norm; the epochs)."""
    s = s or EpochSettings()
    F = raw_field_norm_uT(win[win["n"] >= s.min_window_samples])
    if not F > 0:
        return np.eye(3), []
    return _find(win, np.eye(3) / F, np.zeros(3), s, True)


def _find(win, matrix, offset, s: EpochSettings, rescale: bool):
    """The partition and its epochs, then again with the dip (and, ``rescale``, the raw field's norm)
    taken from the base epochs' windows only: from all of them, a long epoch with a magnet moves
    both, and the base itself then looks changed by a few uT."""
    win = win[win["n"] >= s.min_window_samples]
    if not len(win):
        return matrix, []
    use = np.ones(len(win), dtype=bool)
    eps: list[Epoch] = []
    for _ in range(2):
        if rescale:
            F = raw_field_norm_uT(win[use])
            matrix = np.eye(3) / F if F > 0 else matrix
        dip = dip_reference_rad(win[use], matrix, offset, s)
        ev, segs = _partition(win, matrix, offset, dip, s)
        eps = classify(win, ev, segs, matrix, offset, dip, s)
        base = np.zeros(len(win), dtype=bool)
        for e in eps:
            if e.kind == BASE:
                base |= (win["t0_s"] >= e.start_s) & (win["t1_s"] <= e.end_s)
        if base.all() or not base.any() or (base == use).all():
            break
        use = base
    return matrix, _extend(eps)


def _partition(win: np.ndarray, matrix, offset, dip_ref_rad: float, s: EpochSettings):
    """Segments of constant hard iron, the evidence of each window re-linearised at its segment's
    estimate and the partition found again (``refine_iterations`` times at most): linearised at
    d = 0 alone, a large change splits into pieces whose linearisation errors differ. Returns the
    evidence on the total change (linearised at the last estimates) and the segments."""
    W = np.asarray(matrix, float)
    A = np.linalg.inv(W)
    K = len(win)
    lin_uT = np.zeros((K, 3))  # per window: the change the evidence is linearised at
    segs: list[tuple[int, int]] = []
    for _ in range(max(1, s.refine_iterations)):
        ev = evidence(win, W, np.asarray(offset, float) + lin_uT, dip_ref_rad, s)
        d_lin = lin_uT @ W.T  # calibrated units
        ev.b = ev.b + np.einsum("wij,wj->wi", ev.J, d_lin)  # information on the total change
        new = segments(ev, s)
        lin_new = np.zeros((K, 3))
        long, changed = [False] * len(new), [False] * len(new)
        for i, (a, b) in enumerate(new):
            d, cov = _solve(ev, a, b, s)
            ch, cov_uT = A @ d, A @ cov @ A.T
            changed[i] = np.linalg.norm(ch) >= s.change_min_uT
            # only a change seen in every direction: linearising at a direction no window sees would
            # move the norm and dip rows' geometry and walk the estimate off along it
            if changed[i] and _largest_sigma(cov_uT) <= s.change_sigma_max_uT:
                lin_new[a:b] = ch
                long[i] = ev.t1_s[b - 1] - ev.t0_s[a] >= s.epoch_min_s
        for i, (a, b) in enumerate(new):  # a short changed piece next to a long changed epoch: tried at
            if changed[i] and not long[i]:  # its change (at its own, a large change can stay a local optimum)
                for j in (i - 1, i + 1):
                    if 0 <= j < len(new) and long[j]:
                        lin_new[a:b] = lin_new[new[j][0]]
                        break
        if new == segs and np.allclose(lin_new, lin_uT, atol=0.01 * s.change_min_uT):
            break
        segs, lin_uT = new, lin_new
    return ev, segs


def _extend(eps: list[Epoch]) -> list[Epoch]:
    """Epochs that tile the time axis: each ends where the next starts, the first from -inf and the
    last to +inf (the samples before the first window and after the last belong to them)."""
    for a, b in zip(eps[:-1], eps[1:]):
        a.end_s = b.start_s
    if eps:
        eps[0].start_s = -math.inf
        eps[-1].end_s = math.inf
    return eps


def adjust_for_epochs(t_s: np.ndarray, m_cal: np.ndarray, matrix, epochs: list[Epoch]) -> np.ndarray:
    """The field already calibrated with the base calibration (m_cal = matrix (M - offset)), moved to
    each epoch's own: matrix (M - offset - change) in calibrated epochs, NaN in rejected ones."""
    if not epochs or all(e.kind == BASE for e in epochs):
        return m_cal
    t = np.asarray(t_s, dtype=np.float64)
    W = np.asarray(matrix, float)
    out = None
    for e in epochs:
        if e.kind == BASE or not len(t) or e.end_s <= t[0] or e.start_s > t[-1]:
            continue
        m = (t >= e.start_s) & (t < e.end_s)
        if not m.any():
            continue
        if out is None:
            out = np.array(m_cal, dtype=np.float64, copy=True)
        if e.kind == REJECTED:
            out[m] = np.nan
        else:
            out[m] -= W @ e.change_uT
    return m_cal if out is None else out


def apply_epochs(t_s: np.ndarray, mag_uT: np.ndarray, matrix, offset, epochs: list[Epoch]) -> np.ndarray:
    """The calibrated field (n,3), unnormalised (|m| ~ 1): matrix (M - offset - change) in calibrated
    epochs, NaN in rejected ones."""
    m = (np.asarray(mag_uT, dtype=np.float64) - offset) @ np.asarray(matrix, float).T
    return adjust_for_epochs(t_s, m, matrix, epochs)


# ---- offline plan: the base calibration and its epochs ------------------------------------------------
RAW_BASE, CALIBRATION_BASE = "raw", "calibration"


def median_window_chi2(win: np.ndarray, matrix, offset, s: EpochSettings, cache: EvidenceCache | None = None) -> float:
    """The ``raw_quantile`` quantile over the windows that turned (``min_turn_deg``) of each one's
    chi-square about no hard-iron change [eq. E3]: how consistent the field is under (matrix,
    offset) when seen from several directions, robust to epochs that hold most of the motion (a
    magnet attached for half of it). NaN with fewer than ``raw_windows_min`` such windows: a
    sensor at rest shows one direction, which any hard iron fits. ``cache``: for a sliding run
    of windows asked again and again (EpochTracker.raw_consistent)."""
    win = win[win["n"] >= s.min_window_samples]
    dip = dip_reference_rad(win, matrix, offset, s) if len(win) else math.nan
    win = win[win["turn_rad"] >= math.radians(s.min_turn_deg)]
    if len(win) < s.raw_windows_min:
        return math.nan
    ev = evidence(win, matrix, offset, dip, s) if cache is None else cache.evidence(win, matrix, offset, dip, s)
    return _quantile(ev.c, s.raw_quantile)


def _quantile(x: np.ndarray, q: float) -> float:
    """np.quantile(x, q) of a 1-D float array (its default, linear method, written out: its order
    statistics, index and interpolation, the same bits; tests/test_calib_epochs.py) without its
    Python layer, ~40 us of each raw-field check after every window."""
    n = len(x)  # q in 0..1, as np.quantile requires
    if n == 0 or np.isnan(x).any():
        return math.nan
    v = (n - 1) * q
    if v >= n - 1:
        return float(np.max(x))
    lo = int(math.floor(v))
    t = v - lo
    p = np.partition(x, (lo, lo + 1))
    a, b = float(p[lo]), float(p[lo + 1])
    d = b - a
    return b - d * (1 - t) if t >= 0.5 else a + d * t


def raw_field_norm_uT(win: np.ndarray) -> float:
    """The raw field's norm: the median over the windows of each one's RMS |M| (uT); the median,
    so that an epoch with a magnet (under half of the recording) does not move it."""
    n = np.maximum(win["n"], 1)
    rms = np.sqrt(np.trace(win["SMM"], axis1=1, axis2=2) / n)
    rms = rms[(win["n"] > 0) & np.isfinite(rms)]
    return float(np.median(rms)) if len(rms) else math.nan


def raw_is_calibrated(win: np.ndarray, s: EpochSettings, cache: EvidenceCache | None = None) -> bool:
    """The raw field is already calibrated: its median window chi-square about no change, over the
    windows that turned, at most ``raw_chi2_max`` (a vendor-calibrated magnetometer)."""
    F = raw_field_norm_uT(win[win["n"] >= s.min_window_samples])
    if not F > 0:
        return False
    raw = median_window_chi2(win, np.eye(3) / F, np.zeros(3), s, cache)
    return bool(math.isfinite(raw) and raw <= s.raw_chi2_max)


def choose_base(win: np.ndarray, calibration, s: EpochSettings | None = None) -> tuple[str, bool]:
    """(the base, whether it is trusted). RAW_BASE when the raw field is already calibrated
    (``raw_is_calibrated``), else CALIBRATION_BASE when a calibration converged, else RAW_BASE
    untrusted (the raw field, as calib.result.safe_to_apply gives it: epochs are found on a
    trusted base only). Recalibrating an already calibrated magnetometer can only add the fit's
    own error, which moves the heading (BROAD's undisturbed trials: 0.6-0.9 deg on average)."""
    s = s or EpochSettings()
    if raw_is_calibrated(win, s):
        return RAW_BASE, True
    if calibration is not None and calibration.converged:
        return CALIBRATION_BASE, True
    return RAW_BASE, False


# ---- causal: live and replay ---------------------------------------------------------------------------
class EvidenceCache:
    """``evidence`` of a sliding run of windows (each call's: the last one's, less some at its
    start, more at its end), worked out only for the windows new since the last call under the
    same calibration and dip: each window's evidence is its own, so these are the same bits. The
    raw field's check asks it after every window of ~raw_windows windows, under a field norm and
    dip (medians) that stay the same on ~3 in 4 of them."""

    def __init__(self):
        self._key = None
        self._ev = None

    def evidence(self, win: np.ndarray, matrix, offset, dip_ref_rad: float, s: EpochSettings) -> WindowEvidence:
        key = (np.asarray(matrix, dtype=np.float64).tobytes(), np.asarray(offset, dtype=np.float64).tobytes(),
               dip_ref_rad)  # s: the owner's, the same at every call
        t1, old = win["t1_s"], None
        if self._key == key:
            old = self._ev
            i0 = int(np.searchsorted(old.t1_s, t1[0])) if len(t1) else len(old.t1_s)
            m = len(old.t1_s) - i0
            if m > len(t1) or not np.array_equal(old.t1_s[i0:], t1[:m]):
                old = None
        if old is None:
            ev = evidence(win, matrix, offset, dip_ref_rad, s)
        else:
            new = evidence(win[m:], matrix, offset, dip_ref_rad, s)
            ev = WindowEvidence(*(np.concatenate([getattr(old, f.name)[i0:], getattr(new, f.name)])
                                  for f in fields(WindowEvidence)))
        self._key, self._ev = key, ev
        return ev


class EpochTracker:
    """The epochs of one sensor found causally, window by window (live, replay; ``find_epochs`` is
    the offline twin). ``see_raw(windows)`` and ``add(windows)`` after each batch, each window
    once; ``epoch`` is the one in force.

    While the field agrees with the epoch in force (BASE, or CALIBRATED with its change), nothing
    happens. A change is declared when the windows since some recent one, taken together, show a
    hard iron that differs from the epoch's: chi-square above ``detect_chi2`` and a change of at
    least ``change_min_uT`` in the directions they see (a generalised likelihood-ratio test over
    the last ``track_windows`` windows, the causal form of eq. E4). Then:
    - if the windows since the change match an earlier epoch (the base included), that one is in
      force again (a return to the old field, recognised);
    - else the new epoch's field is REJECTED (the heading runs on the gyro) until its change is
      determined to ``change_sigma_max_uT`` over at least ``epoch_min_s``, and then CALIBRATED.
    The base calibration is given with ``set_base`` (the online calibration when it converges);
    before it, ``raw_consistent`` says whether the raw field is already calibrated (the same test
    as the offline ``choose_base``, on the windows so far)."""

    def __init__(self, settings: EpochSettings | None = None):
        self.s = settings or EpochSettings()
        self.matrix = None
        self.offset = None
        self._win = np.zeros(0, TRACKED_DTYPE)  # recent windows (track_windows at most)
        self._raw = np.zeros(0, TRACKED_DTYPE)  # windows for the raw field's consistency (raw_windows at most)
        self._raw_consistent = False
        self._raw_stale = False  # _raw has changed since raw_consistent was worked out
        self.dip_ref_rad = math.nan
        self.epochs: list[Epoch] = []  # every epoch so far, the one in force last
        self._start_of_change = None  # window index (in _win) where the change in force began
        self._ev_cache = EvidenceCache()  # _evidence's
        self._raw_cache = EvidenceCache()  # raw_consistent's

    @property
    def epoch(self) -> Epoch | None:
        return self.epochs[-1] if self.epochs else None

    def set_base(self, matrix, offset, t_s: float) -> None:
        """The base calibration from device time t_s on (the epochs found before are kept, as history)."""
        self.matrix = np.asarray(matrix, dtype=np.float64)
        self.offset = np.asarray(offset, dtype=np.float64)
        self._win = np.zeros(0, TRACKED_DTYPE)
        self.dip_ref_rad = math.nan
        self.epochs.append(Epoch(t_s, math.inf, BASE))

    @property
    def raw_consistent(self) -> bool:
        """The raw field is already calibrated on the windows so far (``raw_is_calibrated``), worked
        out when asked: every batch's windows change it, and it is read far less often (~1 ms a
        time, half of the tracker's cost in a replay)."""
        if self._raw_stale:
            self._raw_consistent = raw_is_calibrated(self._raw, self.s, self._raw_cache)
            self._raw_stale = False
        return self._raw_consistent

    def see_raw(self, win: np.ndarray) -> None:
        """Closed windows in order, for ``raw_consistent`` (the last ``raw_windows`` are kept)."""
        s = self.s
        self._raw = np.concatenate([self._raw, tracked_windows(win[win["n"] >= s.min_window_samples], s)])[-s.raw_windows:]
        self._raw_stale = True

    def add(self, win: np.ndarray) -> list[tuple[float, Epoch]]:
        """Closed windows in order; returns [(device time from which it holds, epoch)] for each epoch
        taking over (the time: the end of the window that decided)."""
        s = self.s
        out = []
        if self.matrix is None:
            return out
        for w in tracked_windows(win[win["n"] >= s.min_window_samples], s):
            self._win = np.concatenate([self._win, w[None]])[-s.track_windows:]
            if not math.isfinite(self.dip_ref_rad) and len(self._win) >= s.raw_windows_min:
                self.dip_ref_rad = dip_reference_rad(self._win, self.matrix, self.offset, s)
            if not math.isfinite(self.dip_ref_rad):
                continue
            new = self._decide(float(w["t1_s"]))
            if new is not None:  # a snapshot: the epoch in force goes on changing (end, calibration)
                out.append((float(w["t1_s"]), replace(new, change_uT=new.change_uT.copy())))
        return out

    def _evidence(self, change_uT: np.ndarray) -> WindowEvidence:
        """``evidence`` of the windows kept under the epoch's calibration (the tracker asks this of
        ~track_windows windows each time one closes)."""
        return self._ev_cache.evidence(self._win, self.matrix, self.offset + change_uT, self.dip_ref_rad, self.s)

    def _decide(self, t: float) -> Epoch | None:
        s, cur = self.s, self.epoch
        A = np.linalg.inv(self.matrix)
        if cur.kind == REJECTED:  # a new field: calibrated once its change is determined
            return self._settle(t)
        ev = self._evidence(cur.change_uT)
        best = _change_since(ev, A, s)
        if best is None:
            return None
        a = best[1]
        t0 = float(self._win["t0_s"][a])
        for j, e in enumerate(self.epochs[:-1]):  # a return to an earlier field?
            if e.kind == REJECTED:
                continue
            evj = evidence(self._win[a:], self.matrix, self.offset + e.change_uT, self.dip_ref_rad, s)
            d, cov = _solve(evj, 0, len(evj.c), s)
            ch, cov_uT = A @ d, A @ cov @ A.T
            if float(ch @ np.linalg.solve(cov_uT, ch)) < s.change_chi2 or np.linalg.norm(ch) < s.change_min_uT:
                cur.end_s = t0
                self._win = self._win[a:]
                again = Epoch(t0, math.inf, e.kind, e.change_uT.copy(), e.sigma_uT,
                              same_as=e.same_as if e.same_as is not None else j)
                self.epochs.append(again)
                return again
        if cur.kind == CALIBRATED:  # the same magnet, its change better known now: refined, not a new epoch
            new_change, new_cov = _refined(self._win[a:], self.matrix, self.offset, self.dip_ref_rad, s)
            if (_largest_sigma(new_cov) <= s.change_sigma_max_uT
                    and np.linalg.norm(new_change - cur.change_uT) < max(s.change_min_uT, s.refine_fraction
                                                                         * np.linalg.norm(cur.change_uT))):
                change, cov_uT = _refined(self._win, self.matrix, self.offset, self.dip_ref_rad, s)
                cur.change_uT, cur.sigma_uT = change, _largest_sigma(cov_uT)
                return None
        cur.end_s = t0
        self._win = self._win[a:]
        new = Epoch(t0, math.inf, REJECTED, reason="the field changed; calibrating it")
        self.epochs.append(new)
        return self._settle(t) or new

    def _settle(self, t: float) -> Epoch | None:
        """A rejected epoch's change, once determined: the epoch is CALIBRATED from now on."""
        s, cur = self.s, self.epoch
        if t - cur.start_s < s.epoch_min_s:
            return None
        change, cov_uT = _refined(self._win, self.matrix, self.offset, self.dip_ref_rad, s)
        if _largest_sigma(cov_uT) > s.change_sigma_max_uT:
            return None
        cur.change_uT, cur.sigma_uT = change, _largest_sigma(cov_uT)
        if np.linalg.norm(change) < s.change_min_uT:  # it was the base field after all
            cur.kind = BASE
            cur.change_uT = np.zeros(3)
        else:
            cur.kind = CALIBRATED
            for j, e in enumerate(self.epochs[:-1]):
                if e.kind == CALIBRATED and np.linalg.norm(e.change_uT - change) < s.change_min_uT:
                    cur.same_as = e.same_as if e.same_as is not None else j
                    break
        cur.reason = ""
        return cur

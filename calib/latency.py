"""Magnetometer latency behind the gyro (gyromag.calib.latency), learnt online from the data (no device profile).

A rotating sensor sees the field turn: dM/dt = -A (w x m) = -w x (M - B) when the gains are
alike (A ~ g I; unequal gains only add the same small error at every lag). A magnetometer that
lags its gyro by L samples pairs the field's change at sample k with the rate at k - L. So for
each candidate lag L in 0..``max_lag`` the estimator solves, by linear least squares,

    y_k = dM_k/dt + w_{k-L} x M_k = w_{k-L} x B = [w_{k-L}]x B        (B, uT, unknown)

and the lag is the one whose fit leaves the smallest residual. dM/dt is the central difference
over +-``half_span`` samples, so sample k is used once sample k + half_span has arrived (causal).
The normal equations N_L = sum [w]x' [w]x, b_L = sum [w]x' y and sum y'y are accumulated per
lag with exponential forgetting (``tau_s``): O(1) memory, and any batch split gives the same
numbers. The fractional lag is the vertex of the parabola through the residuals around the
minimum. Once seen, the lag is kept (a device constant) and refined whenever the data show it
again; stretches that show nothing (rest, constant-rate turns) leave it as it is. The whole-sample
lag handed out moves only when the estimate is 0.75 sample away from it (no flicker at x.5).

The lag is *seen* once the minimum is distinct: the residual curve's relative second difference
at the best lag is at least ``contrast_min``, the best lag held within half a sample for
``hold_s`` of used samples, the rotation was about more than one axis (``conditioning_min``),
and the sensor turned enough to show it
(``rotation_min_deg`` of gyro-integrated rotation within the forgetting window). Until then
``seen`` is False and the caller keeps its default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from gyromag.acquire.jitcall import entry_point
from gyromag.acquire.jitmath import as_record
from numba import njit


@dataclass
class LatencySettings:
    """Settings of the latency estimator (unit, default)."""

    max_lag: int = 8
    """largest lag tried (samples); default 8 (28 ms at 286 Hz, 80 ms at 100 Hz)."""
    half_span: int = 2
    """dM/dt is the central difference over +- this many samples (samples); default 2."""
    tau_s: float = 60.0
    """forgetting time constant of the accumulated normal equations (s); default 60."""
    rate_min_dps: float = 30.0
    """samples turning slower than this carry no usable timing and are skipped (deg/s); default 30."""
    contrast_min: float = 0.001
    """the residual curve's second difference at the best lag, relative to its minimum, must be at
    least this (unitless): a sharp minimum, not a flat one (constant-rate rotation carries no timing
    and gives about 0.0003 on the synthetic jig; BROAD's trials 0.0014-0.039); default 0.001."""
    hold_s: float = 1.0
    """the best lag must stay distinct and within half a sample of itself for this long of used
    samples before it counts as seen (s): a start-up transient, when B and the lag are still
    confounded, is not taken for the lag; default 1."""
    conditioning_min: float = 0.05
    """smallest / largest eigenvalue of sum [w]x' [w]x the best lag's fit needs (unitless): rotation
    about one axis only leaves the offset along it, and with it the lag, undetermined; default 0.05."""
    rotation_min_deg: float = 360.0
    """gyro-integrated rotation of the used samples, within the forgetting window, needed before
    the lag counts as seen (deg); default 360."""


class _LoopSettings(NamedTuple):
    """LatencySettings as the compiled loop reads them."""

    max_lag: int
    half_span: int
    tau_s: float
    rate_min_dps: float
    contrast_min: float
    hold_s: float
    conditioning_min: float
    rotation_min_deg: float


def settings_record(s: LatencySettings) -> np.ndarray:
    """The settings as the compiled loop takes them: one record (jitmath.as_record)."""
    return as_record(_LoopSettings(int(s.max_lag), int(s.half_span), float(s.tau_s), float(s.rate_min_dps),
                                   float(s.contrast_min), float(s.hold_s), float(s.conditioning_min),
                                   float(s.rotation_min_deg)))


#: the residual curve is read every this many used samples (the accumulators change slowly; reading
#: it costs nine 3x3 solves)
_DECIDE_EVERY = 8


def state_dtype(n_lags: int, n_ring: int) -> np.dtype:
    """The estimator's state: per lag the normal equations of y = [w]x B (N' = [w]x' [w]x as its six
    distinct entries, b = [w]x' y, y'y), and the ring of the last samples."""
    f8 = np.float64
    return np.dtype([
        ("N", f8, (n_lags, 6)),  # xx, yy, zz, xy, xz, yz
        ("b", f8, (n_lags, 3)), ("yy", f8, n_lags),
        ("ring_t_s", f8, n_ring), ("ring_w_rad_s", f8, (n_ring, 3)), ("ring_mag_uT", f8, (n_ring, 3)),
        ("head", np.int64), ("filled", np.int64),
        ("rotation_deg", f8),  # gyro-integrated rotation of the used samples, forgetting-weighted
        ("best_lag", np.int64),  # the lag with the smallest residual (-1 before any usable sample)
        ("candidate_lag", f8), ("candidate_s", f8),  # the distinct lag being held, and for how long
        ("seen", np.bool_), ("lag_samples", f8),  # latched once held; the fractional lag
        ("lag_in_force", np.int64),  # the whole-sample lag handed out (-1 until seen), with hysteresis
        ("n_used", np.int64), ("used_s", f8),  # used samples, and their time since the last decision
    ])


@njit(cache=True)
def _solve_residual(N, b, yy):
    """Residual sum y'y - b' N^-1 b of one lag's accumulators (inf when N is singular)."""
    n00, n11, n22, n01, n02, n12 = N[0], N[1], N[2], N[3], N[4], N[5]
    c00 = n11 * n22 - n12 * n12
    c01 = -(n01 * n22 - n12 * n02)
    c02 = n01 * n12 - n11 * n02
    det = n00 * c00 + n01 * c01 + n02 * c02
    if not det > 1e-300:
        return math.inf
    c11 = n00 * n22 - n02 * n02
    c12 = -(n00 * n12 - n01 * n02)
    c22 = n00 * n11 - n01 * n01
    b0, b1, b2 = b[0], b[1], b[2]
    q = (b0 * (c00 * b0 + c01 * b1 + c02 * b2) + b1 * (c01 * b0 + c11 * b1 + c12 * b2)
         + b2 * (c02 * b0 + c12 * b1 + c22 * b2)) / det
    return yy - q


@njit(cache=True)
def _accumulate(st, L, w0, w1, w2, y0, y1, y2, decay):
    """Lag L's accumulators <- decay * them + ([w]x' [w]x, [w]x' y, y'y) of one sample."""
    N, b = st.N[L], st.b[L]
    for r in range(6):
        N[r] *= decay
    for r in range(3):
        b[r] *= decay
    st.yy[L] *= decay
    # [w]x' [w]x = |w|^2 I - w w'
    ww = w0 * w0 + w1 * w1 + w2 * w2
    N[0] += ww - w0 * w0
    N[1] += ww - w1 * w1
    N[2] += ww - w2 * w2
    N[3] -= w0 * w1
    N[4] -= w0 * w2
    N[5] -= w1 * w2
    # [w]x' y = -(w x y)
    b[0] -= w1 * y2 - w2 * y1
    b[1] -= w2 * y0 - w0 * y2
    b[2] -= w0 * y1 - w1 * y0
    st.yy[L] += y0 * y0 + y1 * y1 + y2 * y2


@njit(cache=True)
def _conditioning(N):
    """Smallest / largest eigenvalue of the lag's normal matrix [w]x' [w]x: near 0 when the rotation
    was about one axis only, which leaves B along it, and so the lag, undetermined."""
    A = np.empty((3, 3))
    A[0, 0], A[1, 1], A[2, 2] = N[0], N[1], N[2]
    A[0, 1] = A[1, 0] = N[3]
    A[0, 2] = A[2, 0] = N[4]
    A[1, 2] = A[2, 1] = N[5]
    ev = np.linalg.eigvalsh(A)
    return ev[0] / ev[2] if ev[2] > 0.0 else 0.0


@njit(cache=True)
def _decide(st, max_lag, contrast_min, rot_min, hold_s, conditioning_min, dt_s):
    """Best lag, its fractional refinement and whether it is seen, from the residual curve."""
    best = -1
    rbest = math.inf
    res = np.empty(max_lag + 1)
    for L in range(max_lag + 1):
        res[L] = _solve_residual(st.N[L], st.b[L], st.yy[L])
        if res[L] < rbest:
            rbest = res[L]
            best = L
    if best < 0 or not math.isfinite(rbest):
        return
    if best == max_lag:
        st.best_lag = best
        st.candidate_s = 0.0
        return  # the minimum is not inside the tried range
    hi = res[best + 1]
    frac = float(best)
    if best > 0:
        lo = res[best - 1]
        curv = lo - 2.0 * rbest + hi
        if curv > 0.0:
            frac = best + 0.5 * (lo - hi) / curv
    else:
        curv = 2.0 * (hi - rbest)  # one-sided: a parabola with its vertex at lag 0
    st.best_lag = best
    if not (curv >= contrast_min * max(rbest, 1e-300) and st.rotation_deg >= rot_min
            and _conditioning(st.N[best]) >= conditioning_min):
        st.candidate_s = 0.0
        return
    if abs(frac - st.candidate_lag) <= 0.5:
        st.candidate_s += dt_s
    else:
        st.candidate_lag = frac
        st.candidate_s = 0.0
    if st.candidate_s >= hold_s or st.seen:
        # latched: a device constant, kept through later stretches that show nothing
        st.seen = True
        st.lag_samples = frac


@njit(cache=True)
def _push(st, t, g, M):
    """The newest sample into the ring; returns its slot."""
    nring = st.ring_t_s.shape[0]
    h = st.head % nring
    st.ring_t_s[h] = t
    for r in range(3):
        st.ring_w_rad_s[h, r] = g[r] * (math.pi / 180.0)
        st.ring_mag_uT[h, r] = M[r]
    st.head = h + 1
    st.filled = min(st.filled + 1, nring)
    return h


@njit(cache=True)
def _use_centre(st, h, max_lag, half_span, tau_s, rate_min_rad_s):
    """Sample c = newest - half_span, with dM/dt from the central difference, into every lag's
    normal equations (its gyro taken at c - L). Returns its time step (s), 0 when not used."""
    nring = st.ring_t_s.shape[0]
    c = (h - half_span) % nring
    a = (h - 2 * half_span) % nring
    span = st.ring_t_s[h] - st.ring_t_s[a]
    ok = span > 0.0 and math.isfinite(span)
    for r in range(3):
        ok = ok and math.isfinite(st.ring_mag_uT[h, r] + st.ring_mag_uT[a, r] + st.ring_mag_uT[c, r])
    if not ok:
        return 0.0
    w = st.ring_w_rad_s
    wn = math.sqrt(w[c, 0] * w[c, 0] + w[c, 1] * w[c, 1] + w[c, 2] * w[c, 2])
    dtc = span / (2 * half_span)
    if not (wn >= rate_min_rad_s and math.isfinite(wn)):
        return 0.0
    decay = math.exp(-dtc / tau_s)
    st.rotation_deg = st.rotation_deg * decay + wn * dtc / (math.pi / 180.0)
    m = st.ring_mag_uT
    d0, d1, d2 = (m[h, 0] - m[a, 0]) / span, (m[h, 1] - m[a, 1]) / span, (m[h, 2] - m[a, 2]) / span
    M0, M1, M2 = m[c, 0], m[c, 1], m[c, 2]
    for L in range(max_lag + 1):
        g = (c - L) % nring
        w0, w1, w2 = w[g, 0], w[g, 1], w[g, 2]
        # y = dM/dt + w x M
        _accumulate(st, L, w0, w1, w2, d0 + (w1 * M2 - w2 * M1), d1 + (w2 * M0 - w0 * M2),
                    d2 + (w0 * M1 - w1 * M0), decay)
    return dtc


@njit(cache=True, nogil=True)
def run(t_s, gyro_dps, mag_uT, state, settings, lag_out):
    """Feed samples in order; lag_out[i] gets the lag (samples) in force after sample i (-1 until
    seen; int64). ``state`` is one record of ``state_dtype``; ``settings`` the LatencySettings as
    one record (``settings_record``: one argument to unbox instead of eight)."""
    st = state[0]
    c = settings[0]
    max_lag, half_span, tau_s, contrast_min = c.max_lag, c.half_span, c.tau_s, c.contrast_min
    rot_min, hold_s, conditioning_min = c.rotation_min_deg, c.hold_s, c.conditioning_min
    rate_min = c.rate_min_dps * (math.pi / 180.0)
    for i in range(t_s.shape[0]):
        h = _push(st, t_s[i], gyro_dps[i], mag_uT[i])
        if st.filled >= st.ring_t_s.shape[0]:
            dt_used = _use_centre(st, h, max_lag, half_span, tau_s, rate_min)
            if dt_used > 0.0:
                st.n_used += 1
                st.used_s += dt_used
                if st.n_used % _DECIDE_EVERY == 0:  # the curve moves slowly: read it every few samples
                    _decide(st, max_lag, contrast_min, rot_min, hold_s, conditioning_min, st.used_s)
                    st.used_s = 0.0
        if st.seen and (st.lag_in_force < 0 or abs(st.lag_samples - st.lag_in_force) > 0.75):
            st.lag_in_force = math.floor(st.lag_samples + 0.5)  # hysteresis: no flicker at x.5
        lag_out[i] = st.lag_in_force


class LatencyEstimator:
    """Online magnetometer-latency estimate of one sensor; ``update`` per batch, any split.
    ``state`` is its record (``state.N``, ``state.rotation_deg``, ``state.best_lag``, ...)."""

    def __init__(self, settings: LatencySettings | None = None):
        self.settings = s = settings or LatencySettings()
        self._state = np.zeros(1, state_dtype(s.max_lag + 1, 2 * s.half_span + s.max_lag + 1)).view(np.recarray)
        self._state.best_lag = -1
        self._state.lag_samples = np.nan
        self._state.candidate_lag = np.nan
        self._state.lag_in_force = -1
        # the same memory as a plain structured array: what the compiled loop takes, and field
        # reads without the recarray's Python attribute lookup (per live batch)
        self._array = self._state.view(np.ndarray)
        self._settings_arg = settings_record(s)
        e, e3 = np.empty(0), np.empty((0, 3))
        self._run = entry_point(run, e, e3, e3, self._array, self._settings_arg, np.empty(0, np.int64))

    @property
    def state(self) -> np.record:
        """The state record now (a view)."""
        return self._state[0]

    def update(self, t_s, gyro_dps, mag_uT) -> np.ndarray:
        """Feed a batch (device time s, gyro deg/s, raw field uT); returns the lag in samples in
        force after each sample (-1 while not seen)."""
        t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
        g = np.ascontiguousarray(gyro_dps, dtype=np.float64).reshape(-1, 3)
        M = np.ascontiguousarray(mag_uT, dtype=np.float64).reshape(-1, 3)
        if not (len(t) == len(g) == len(M)):
            raise ValueError("t_s, gyro_dps and mag_uT must have the same length")
        return self.update_arrays(t, g, M)

    def update_arrays(self, t: np.ndarray, g: np.ndarray, M: np.ndarray) -> np.ndarray:
        """``update`` of arrays already as it makes them: float64, C-contiguous, (n,), (n, 3) and
        (n, 3) (what ProductionCalibrator.update has made; the compiled loop is called without
        numba's dispatch, so other arrays must not come here)."""
        out = np.empty(len(t), np.int64)
        if len(t):
            self._run(t, g, M, self._array, self._settings_arg, out)
        return out

    @property
    def seen(self) -> bool:
        """Whether the data have shown the lag yet."""
        return bool(self._array["seen"][0])

    @property
    def lag_samples(self) -> float:
        """Fractional lag (samples) last seen; NaN until the data have shown it."""
        return float(self._array["lag_samples"][0]) if self.seen else math.nan

    def residuals(self) -> np.ndarray:
        """Residual per candidate lag (uT^2/s^2, forgetting-weighted): the curve the lag is read from."""
        st = self.state
        return np.array([_solve_residual.py_func(st.N[L], st.b[L], st.yy[L]) for L in range(len(st.yy))])

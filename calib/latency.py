"""Magnetometer latency behind the gyro, learnt online from the data (no device profile).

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
again; stretches that show nothing (rest, constant-rate turns) leave it as it is.

The lag is *seen* once the minimum is distinct: the residual curve's relative second difference
at the best lag is at least ``contrast_min``, and the sensor turned enough to show it
(``rotation_min_deg`` of gyro-integrated rotation within the forgetting window). Until then
``seen`` is False and the caller keeps its default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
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
    rotation_min_deg: float = 360.0
    """gyro-integrated rotation of the used samples, within the forgetting window, needed before
    the lag counts as seen (deg); default 360."""


# state vector layout: per lag [N (6: xx, yy, zz, xy, xz, yz), b (3), yy (1)] then scalars
_PER = 10
_ROT, _FILLED, _HEAD, _BEST, _SEEN, _FRAC = 0, 1, 2, 3, 4, 5
_NSCAL = 6


@njit(cache=True)
def _solve_residual(acc):
    """Residual sum y'y - b' N^-1 b of one lag's accumulators (inf when N is singular)."""
    n00, n11, n22, n01, n02, n12 = acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]
    c00 = n11 * n22 - n12 * n12
    c01 = -(n01 * n22 - n12 * n02)
    c02 = n01 * n12 - n11 * n02
    det = n00 * c00 + n01 * c01 + n02 * c02
    if not det > 1e-300:
        return math.inf
    c11 = n00 * n22 - n02 * n02
    c12 = -(n00 * n12 - n01 * n02)
    c22 = n00 * n11 - n01 * n01
    b0, b1, b2 = acc[6], acc[7], acc[8]
    q = (b0 * (c00 * b0 + c01 * b1 + c02 * b2) + b1 * (c01 * b0 + c11 * b1 + c12 * b2)
         + b2 * (c02 * b0 + c12 * b1 + c22 * b2)) / det
    return acc[9] - q


@njit(cache=True)
def _accumulate(acc, w0, w1, w2, y0, y1, y2, decay):
    """acc <- decay * acc + ([w]x' [w]x, [w]x' y, y'y) for one sample and one lag."""
    for r in range(_PER):
        acc[r] *= decay
    # [w]x' [w]x = |w|^2 I - w w'
    ww = w0 * w0 + w1 * w1 + w2 * w2
    acc[0] += ww - w0 * w0
    acc[1] += ww - w1 * w1
    acc[2] += ww - w2 * w2
    acc[3] -= w0 * w1
    acc[4] -= w0 * w2
    acc[5] -= w1 * w2
    # [w]x' y = -(w x y)
    acc[6] -= w1 * y2 - w2 * y1
    acc[7] -= w2 * y0 - w0 * y2
    acc[8] -= w0 * y1 - w1 * y0
    acc[9] += y0 * y0 + y1 * y1 + y2 * y2


@njit(cache=True)
def _decide(state, acc, max_lag, contrast_min, rot_min):
    """Best lag, its fractional refinement and whether it is seen, from the residual curve."""
    best = -1
    rbest = math.inf
    res = np.empty(max_lag + 1)
    for L in range(max_lag + 1):
        res[L] = _solve_residual(acc[L])
        if res[L] < rbest:
            rbest = res[L]
            best = L
    if best < 0 or not math.isfinite(rbest):
        return
    if best == max_lag:
        state[_SEEN] = 0.0  # the minimum is not inside the tried range
        return
    hi = res[best + 1]
    frac = float(best)
    if best > 0:
        lo = res[best - 1]
        curv = lo - 2.0 * rbest + hi
        if curv > 0.0:
            frac = best + 0.5 * (lo - hi) / curv
    else:
        curv = 2.0 * (hi - rbest)  # one-sided: a parabola with its vertex at lag 0
    state[_BEST] = best
    if curv >= contrast_min * max(rbest, 1e-300) and state[_ROT] >= rot_min:
        # latched: a device constant, kept through later stretches that show nothing
        state[_SEEN] = 1.0
        state[_FRAC] = frac


@njit(cache=True, nogil=True)
def run(t_s, gyro_dps, mag_uT, ring_t, ring_w, ring_m, acc, state, max_lag, half_span, tau_s,
        rate_min, contrast_min, rot_min, best_out):
    """Feed samples in order; best_out[i] gets the lag (samples) in force after sample i
    (-1 until seen). The ring buffers hold the last ``len(ring_t)`` samples."""
    d2r = math.pi / 180.0
    nring = ring_t.shape[0]
    for i in range(t_s.shape[0]):
        h = int(state[_HEAD]) % nring
        ring_t[h] = t_s[i]
        for r in range(3):
            ring_w[h, r] = gyro_dps[i, r] * d2r
            ring_m[h, r] = mag_uT[i, r]
        state[_HEAD] = h + 1
        state[_FILLED] = min(state[_FILLED] + 1.0, float(nring))
        if state[_FILLED] >= nring:
            # centre sample c = newest - half_span; its gyro at c - L for each lag
            c = (h - half_span) % nring
            a = (h - 2 * half_span) % nring
            span = ring_t[h] - ring_t[a]
            ok = span > 0.0 and math.isfinite(span)
            for r in range(3):
                ok = ok and math.isfinite(ring_m[h, r] + ring_m[a, r] + ring_m[c, r])
            if ok:
                wc0, wc1, wc2 = ring_w[c, 0], ring_w[c, 1], ring_w[c, 2]
                wn = math.sqrt(wc0 * wc0 + wc1 * wc1 + wc2 * wc2)
                dtc = span / (2 * half_span)
                if wn >= rate_min * d2r and math.isfinite(wn):
                    decay = math.exp(-dtc / tau_s)
                    state[_ROT] = state[_ROT] * decay + wn * dtc / d2r
                    d0 = (ring_m[h, 0] - ring_m[a, 0]) / span
                    d1 = (ring_m[h, 1] - ring_m[a, 1]) / span
                    d2 = (ring_m[h, 2] - ring_m[a, 2]) / span
                    M0, M1, M2 = ring_m[c, 0], ring_m[c, 1], ring_m[c, 2]
                    for L in range(max_lag + 1):
                        g = (c - L) % nring
                        w0, w1, w2 = ring_w[g, 0], ring_w[g, 1], ring_w[g, 2]
                        # y = dM/dt + w x M
                        y0 = d0 + (w1 * M2 - w2 * M1)
                        y1 = d1 + (w2 * M0 - w0 * M2)
                        y2 = d2 + (w0 * M1 - w1 * M0)
                        _accumulate(acc[L], w0, w1, w2, y0, y1, y2, decay)
                    _decide(state, acc, max_lag, contrast_min, rot_min)
        best_out[i] = math.floor(state[_FRAC] + 0.5) if state[_SEEN] != 0.0 else -1.0


class LatencyEstimator:
    """Online magnetometer-latency estimate of one sensor; ``update`` per batch, any split."""

    def __init__(self, settings: LatencySettings | None = None):
        self.settings = s = settings or LatencySettings()
        nring = 2 * s.half_span + s.max_lag + 1
        self._ring_t = np.zeros(nring)
        self._ring_w = np.zeros((nring, 3))
        self._ring_m = np.zeros((nring, 3))
        self._acc = np.zeros((s.max_lag + 1, _PER))
        self._state = np.zeros(_NSCAL)
        self._state[_BEST] = -1.0

    def update(self, t_s, gyro_dps, mag_uT) -> np.ndarray:
        """Feed a batch (device time s, gyro deg/s, raw field uT); returns the lag in samples in
        force after each sample (-1 while not seen)."""
        s = self.settings
        t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
        g = np.ascontiguousarray(gyro_dps, dtype=np.float64).reshape(-1, 3)
        M = np.ascontiguousarray(mag_uT, dtype=np.float64).reshape(-1, 3)
        out = np.empty(len(t))
        if len(t):
            run(t, g, M, self._ring_t, self._ring_w, self._ring_m, self._acc, self._state, s.max_lag,
                s.half_span, s.tau_s, s.rate_min_dps, s.contrast_min, s.rotation_min_deg, out)
        return out.astype(np.int64)

    @property
    def seen(self) -> bool:
        """Whether the data have shown the lag yet."""
        return bool(self._state[_SEEN])

    @property
    def lag_samples(self) -> float:
        """Fractional lag (samples) last seen; NaN until the data have shown it."""
        return float(self._state[_FRAC]) if self.seen else math.nan

    @property
    def best_lag_samples(self) -> int:
        """The lag with the smallest residual so far, seen or not (-1 before any usable sample)."""
        return int(self._state[_BEST])

    def residuals(self) -> np.ndarray:
        """Residual per candidate lag (uT^2/s^2, forgetting-weighted): the curve the lag is read from."""
        return np.array([_solve_residual(a) for a in self._acc])

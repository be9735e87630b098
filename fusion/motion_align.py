"""Two sensors' device clocks aligned from the motion alone, for inputs without host times (a
.bin dump, vendor CSVs): both sensors sit on one leg, so what the leg does shows in both gyros at
the same instant.

Two steps:
1. candidates: the peaks of the normalised cross-correlation of |w| (any lag, by FFT). Steady
   gait repeats every stride, so the true offset and the offsets a stride or two away all give
   peaks; thigh and shank |w| also peak at different phases of the stride, so each sits up to
   a few tenths of a second off an offset.
2. the hinge decides: near each candidate, the offset at which the two gyros best satisfy the
   knee's hinge constraint (segment.fit_hinge_axes, Seel 2014) is found; paired at the wrong
   instant, no pair of axes explains both rates, so the true offset's residual is a few deg/s
   and a stride-slipped one's tens. The confidence is how far the best residual stands below
   the next candidate's.

The result, ``offset_s``, is sensor B's device time minus sensor A's at the same instant (s).
A single offset: the clocks' relative drift (tens of ppm) is not modelled, which over an hour
is ~0.1 s; ``docs/fusion.md`` says so.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .segment import fit_hinge_axes


@dataclass
class MotionAlignment:
    """Where one sensor's device clock sits against another's, from their gyros alone."""

    offset_s: float = float("nan")
    """device time of sensor B minus device time of sensor A at the same instant (s); NaN: not found."""
    peak: float = float("nan")
    """normalised cross-correlation of the two |w| series at the best candidate (-1..1)."""
    confidence: float = 0.0
    """1 - (best hinge residual) / (the next candidate's) (0..1); 1 with one candidate only."""
    reason: str = ""
    """why no offset was found ("" when found)."""
    hinge_residual_dps: float = float("nan")
    """the hinge-constraint residual at the offset found (deg/s): a few deg/s for a good pairing."""

    @property
    def found(self) -> bool:
        return self.offset_s == self.offset_s


@dataclass
class MotionAlignmentSettings:
    """Parameters of ``align_from_motion`` (unit, default)."""

    grid_hz: float = 200.0
    """|w| is resampled on a uniform grid at this rate (Hz; capped at the sensors' rate); default 200."""
    min_overlap_s: float = 10.0
    """offsets that overlap the two recordings less than this are not considered (s); default 10."""
    min_peak: float = 0.5
    """a best correlation below this is no alignment (unitless); default 0.5."""
    candidate_ratio: float = 0.8
    """correlation peaks at least this fraction of the best are candidates (unitless); default 0.8."""
    candidate_span_s: float = 3.0
    """... within this of the best peak (s); default 3 (a few strides either side)."""
    max_candidates: int = 6
    """at most this many candidates, the highest peaks first; default 6."""
    separation_s: float = 0.5
    """candidates are at least this far apart (s); default 0.5 (half a stride)."""
    max_hinge_residual_dps: float = 25.0
    """a best hinge residual above this is no alignment (deg/s); default 25 (good pairings give
    1-16, a stride-slipped one 30 or more)."""
    min_confidence: float = 0.3
    """a next-best candidate's residual within this fraction of the best's is no alignment
    (unitless); default 0.3."""
    search_s: float = 0.4
    """the hinge step searches this far either side of a candidate (s); default 0.4."""
    coarse_step_s: float = 0.02
    """its coarse scan's step (s); default 0.02."""
    fine_step_s: float = 0.002
    """its fine scan's step, refined by a parabola (s); default 0.002."""
    gait_rate_dps: float = 30.0
    """sensor A's samples above this |w| enter the hinge fit (deg/s); default 30."""
    hinge_samples: int = 1500
    """at most this many of them, evenly spaced (bounds the cost); default 1500."""


def _gyro_norm_on_grid(t_s, gyro_dps, dt_s):
    t = np.asarray(t_s, dtype=np.float64)
    grid = np.arange(t[0], t[-1], dt_s)
    w = np.interp(grid, t, np.linalg.norm(np.asarray(gyro_dps, dtype=np.float64), axis=1))
    return grid, w - w.mean()


def align_from_motion(t_a_s, gyro_a_dps, t_b_s, gyro_b_dps,
                      settings: MotionAlignmentSettings | None = None) -> MotionAlignment:
    """The offset between sensor A's and sensor B's device clocks (module docstring). Device
    times (s), gyros (deg/s); returns a MotionAlignment (offset_s: B's clock minus A's)."""
    st = settings or MotionAlignmentSettings()
    ta, tb = np.asarray(t_a_s, dtype=np.float64), np.asarray(t_b_s, dtype=np.float64)
    ga, gb = np.asarray(gyro_a_dps, dtype=np.float64), np.asarray(gyro_b_dps, dtype=np.float64)
    if len(ta) < 10 or len(tb) < 10:
        return MotionAlignment(reason="too few samples")
    cands, peak, why = _candidates(ta, ga, tb, gb, st)
    if why:
        return MotionAlignment(peak=peak, reason=why)
    fits = [f for f in (_hinge_offset(ta, ga, tb, gb, o, st) for o in cands) if f is not None]
    if not fits:
        return MotionAlignment(peak=peak, reason="too little gait to pair the sensors by the knee's hinge")
    fits.sort(key=lambda f: f[1])
    best, resid = fits[0]
    conf = 1.0 - resid / fits[1][1] if len(fits) > 1 and fits[1][1] > 0 else 1.0
    if resid > st.max_hinge_residual_dps:
        return MotionAlignment(peak=peak, confidence=conf, hinge_residual_dps=resid,
                               reason=f"no offset satisfies the knee's hinge (best residual {resid:.0f} deg/s)")
    if conf < st.min_confidence:
        return MotionAlignment(peak=peak, confidence=conf, hinge_residual_dps=resid,
                               reason=f"two offsets a stride apart fit about equally (confidence {conf:.2f})")
    return MotionAlignment(best, peak, conf, hinge_residual_dps=resid)


def _candidates(ta, ga, tb, gb, st: MotionAlignmentSettings):
    """Step 1: candidate offsets (B's clock minus A's) at the highest peaks of the normalised
    cross-correlation of |w|. Returns (offsets, best correlation, reason or "")."""
    from scipy.signal import correlate, correlation_lags

    rate = min(st.grid_hz, 1.0 / np.median(np.diff(ta)), 1.0 / np.median(np.diff(tb)))
    dt = 1.0 / rate
    grid_a, wa = _gyro_norm_on_grid(ta, ga, dt)
    grid_b, wb = _gyro_norm_on_grid(tb, gb, dt)
    c = correlate(wb, wa, mode="full", method="fft")
    lags = correlation_lags(len(wb), len(wa), mode="full")  # c[k] = sum_n wb[n + lags[k]] wa[n]
    r, ok = _normalised(c, lags, wa, wb, dt, st.min_overlap_s)
    if not ok.any():
        return [], float("nan"), f"the recordings overlap less than {st.min_overlap_s:g} s"
    k = int(np.argmax(r))
    peak = float(r[k])
    if peak < st.min_peak:
        return [], peak, f"the two gyros do not move together (correlation {peak:.2f})"
    inner = np.arange(1, len(r) - 1)
    local = inner[(r[inner] >= r[inner - 1]) & (r[inner] >= r[inner + 1])]
    local = local[(r[local] >= st.candidate_ratio * peak) & (np.abs(lags[local] - lags[k]) * dt <= st.candidate_span_s)]
    chosen: list[int] = []
    for i in local[np.argsort(-r[local])]:
        if all(abs(int(lags[i]) - int(lags[j])) * dt >= st.separation_s for j in chosen):
            chosen.append(int(i))
        if len(chosen) == st.max_candidates:
            break
    # wb[n + lag] ~ wa[n]: B's grid time grid_b[0] + (n + lag) dt is A's grid_a[0] + n dt
    return [float(grid_b[0] - grid_a[0] + lags[i] * dt) for i in chosen], peak, ""


def _normalised(c, lags, wa, wb, dt, min_overlap_s):
    """The correlation normalised by the overlap's own energies (running sums, so short overlaps
    are not favoured), and which lags overlap at least ``min_overlap_s``."""
    ea, eb = np.concatenate(([0.0], np.cumsum(wa * wa))), np.concatenate(([0.0], np.cumsum(wb * wb)))
    lo = np.clip(-lags, 0, len(wa))
    hi = np.clip(len(wb) - lags, 0, len(wa))
    energy_a = ea[hi] - ea[lo]
    energy_b = eb[np.clip(hi + lags, 0, len(wb))] - eb[np.clip(lo + lags, 0, len(wb))]
    ok = ((hi - lo) * dt >= min_overlap_s) & (energy_a > 0) & (energy_b > 0)
    return np.where(ok, c / np.sqrt(np.where(ok, energy_a * energy_b, 1.0)), -np.inf), ok


def _hinge_offset(ta, ga, tb, gb, offset0_s, st: MotionAlignmentSettings):
    """Step 2: the offset near ``offset0_s`` with the smallest hinge residual: a coarse scan, a
    fine one around its best, and a parabola through the fine minimum. Returns (offset_s,
    residual at it in deg/s) or None without enough gait."""
    moving = np.linalg.norm(ga, axis=1) > st.gait_rate_dps
    inside = (ta + offset0_s - st.search_s >= tb[0]) & (ta + offset0_s + st.search_s <= tb[-1])
    idx = np.flatnonzero(moving & inside)
    if len(idx) < 100:
        return None
    idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), st.hinge_samples)).astype(np.int64)]
    t1, w1 = ta[idx], ga[idx]
    axes = [None, None]

    def residual(o):
        w2 = np.stack([np.interp(t1 + o, tb, gb[:, i]) for i in range(3)], axis=1)
        r = fit_hinge_axes(w1, w2, axes[0], axes[1], max_samples=len(w1), min_rate_dps=0.0)
        if r is None:
            return np.inf
        axes[0], axes[1] = r[0], r[1]  # warm start for the next offset
        return r[2]

    best = offset0_s
    for step, half in ((st.coarse_step_s, st.search_s), (st.fine_step_s, st.coarse_step_s)):
        grid = best + np.arange(-half, half + step / 2, step)
        res = np.array([residual(o) for o in grid])
        k = int(np.argmin(res))
        best = float(grid[k])
    if 0 < k < len(grid) - 1:
        den = res[k - 1] - 2 * res[k] + res[k + 1]
        if den > 0:
            best += float(0.5 * (res[k - 1] - res[k + 1]) / den) * st.fine_step_s
    return best, float(residual(best))

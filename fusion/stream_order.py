"""Two sensors' clocks from the order of their frames in one stream (a .bin dump, one port of a
session log, a samples CSV exported from either): frames that come through one port arrive in
the order they were sent, so a frame of sensor B that arrives between two frames of sensor A was
sent between them. Where there are no host times, that order relates the two device clocks to
within about a frame period (docs/fusion.md, "Clocks").

For each frame of B with a frame of A before and after it in the stream, the offset
``off = t_B - t_A`` at one instant (B's device time minus A's) lies in the bracket
``[t_B - t_A,next, t_B - t_A,prev]``. The brackets are gathered per window of B's device time
(``OrderBrackets``, chunk by chunk: memory a few numbers a window), and a line (an offset and a
drift) is fitted through the windows: in each window the middle of the brackets' intersection
(where they intersect; else the mean bracket middle), a Theil-Sen line through those, then a
check that the line passes through the brackets of most windows. A stream whose sensors do not
interleave (two files one after the other, vendor CSVs) gives no brackets and no line.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .clock_line import ClockLine


@dataclass
class StreamOrderSettings:
    """Parameters of ``order_line`` (unit, default)."""

    window_s: float = 1.0
    """brackets are gathered per window of this much of B's device time (s); default 1."""
    min_windows: int = 5
    """a line needs at least this many windows with brackets; default 5 (5 s)."""
    min_cover: float = 0.5
    """... covering at least this share of the time both sensors stream (unitless); default 0.5."""
    max_width_s: float = 0.25
    """the brackets' median width is at most this (s): wider, the sensors come in bursts too long
    to pair by order; default 0.25 (25 frames at 100 Hz; one frame period on the streams seen:
    the simulator's, BROAD's one-sensor dumps have none, real two-sensor .bin dumps 1-2 periods)."""
    min_consistent: float = 0.9
    """the line passes through (within half the median width of) the brackets of at least this
    share of the windows (unitless); default 0.9. A stream whose order does not follow the
    clocks (two recordings concatenated, a buffered transport) fails it."""
    max_drift_ppm: float = 1000.0
    """a line steeper than this is no clock (ppm); default 1000 (crystals: tens of ppm)."""
    min_shared: float = 0.9
    """where at least this share of B's bracketed frames carry the device time of A's frame next
    to it in the stream (unitless; default 0.9), the two sensors stamp the same instants: one
    clock (synchronised sensors, one logger), and the offset is 0 where the brackets admit it.
    The brackets alone put it half a frame off (the middle of [-period, 0]): 5 ms on
    biomechZoo's synchronised walk, which took the knee's RMSE against Vicon from 4.27 / 3.78
    to 4.96 / 4.47 deg. Independent clocks, which drift, stamp the same microsecond rarely."""


class OrderBrackets:
    """The order brackets of every ordered pair of sensors in a stream, fed chunk by chunk
    (``add``) in arrival order. Memory: five numbers per window per pair, plus the frames after
    each sensor's last frame in the current chunk (at most ``max_pending`` per pair)."""

    def __init__(self, window_s: float = 1.0, max_pending: int = 4096) -> None:
        self.window_s = float(window_s)
        self.max_pending = int(max_pending)
        self.last_s: dict[int, float] = {}  # sensor -> device time of its last frame so far
        self.pending: dict[tuple, list] = {}  # (a, b) -> [(t_b, t_a_prev) arrays] waiting for A's next frame
        self.windows: dict[tuple, dict] = {}  # (a, b) -> {window: [n, sum of mids, max lo, min hi, sum widths,
        #                                                          frames whose time is its neighbour's]}
        self.span_s: dict[int, list] = {}  # sensor -> [first, last] device time

    def add(self, sensor_id: np.ndarray, device_time_s: np.ndarray) -> None:
        """One chunk of a stream: every frame's sensor id and device time (s), in arrival order."""
        sid = np.asarray(sensor_id)
        t = np.asarray(device_time_s, dtype=np.float64)
        if not len(t):
            return
        ids = np.unique(sid).tolist()
        for s in ids:
            ts = t[sid == s]
            sp = self.span_s.setdefault(int(s), [float(ts[0]), float(ts[-1])])
            sp[1] = float(ts[-1])
        known = sorted(set(self.last_s) | set(int(s) for s in ids))
        for a in known:
            pos_a = np.flatnonzero(sid == a)
            for b in known:
                if b == a:
                    continue
                self._pair(a, b, sid, t, pos_a)
        for s in ids:
            self.last_s[int(s)] = float(t[np.flatnonzero(sid == s)[-1]])

    def _pair(self, a: int, b: int, sid, t, pos_a) -> None:
        key = (a, b)
        waiting = self.pending.pop(key, None)
        if waiting is not None and len(pos_a):  # frames of B from earlier chunks: A's first frame here follows them
            tb, prev = waiting
            self._bracket(key, tb, t[pos_a[0]], prev)
        elif waiting is not None:
            self.pending[key] = waiting
        pos_b = np.flatnonzero(sid == b)
        if not len(pos_b):
            return
        k = np.searchsorted(pos_a, pos_b)  # A's frames before each B frame
        prev = np.where(k > 0, t[pos_a[np.maximum(k - 1, 0)]] if len(pos_a) else np.nan,
                        self.last_s.get(a, np.nan))
        has_next = k < len(pos_a)
        nxt = t[pos_a[np.minimum(k, len(pos_a) - 1)]] if len(pos_a) else np.full(len(pos_b), np.nan)
        ok = has_next & np.isfinite(prev)
        self._bracket(key, t[pos_b[ok]], nxt[ok], prev[ok])
        tail = ~has_next
        if tail.any():
            old = self.pending.get(key)
            tb, pv = t[pos_b[tail]], prev[tail]
            if old is not None:
                tb, pv = np.concatenate((old[0], tb)), np.concatenate((old[1], pv))
            self.pending[key] = (tb[-self.max_pending:], pv[-self.max_pending:])

    def _bracket(self, key, t_b, t_a_next, t_a_prev) -> None:
        t_b = np.asarray(t_b, dtype=np.float64)
        ok = np.isfinite(t_a_prev) & np.isfinite(t_a_next)
        if not ok.any():
            return
        t_b = t_b[ok]
        lo = t_b - np.broadcast_to(t_a_next, ok.shape)[ok]
        hi = t_b - np.asarray(t_a_prev, dtype=np.float64)[ok]
        w = np.floor(t_b / self.window_s).astype(np.int64)
        win = self.windows.setdefault(key, {})
        uw, inv = np.unique(w, return_inverse=True)
        n = np.bincount(inv)
        mid = np.bincount(inv, 0.5 * (lo + hi))
        width = np.bincount(inv, hi - lo)
        mx = np.full(len(uw), -np.inf)
        np.maximum.at(mx, inv, lo)
        mn = np.full(len(uw), np.inf)
        np.minimum.at(mn, inv, hi)
        same = np.bincount(inv, (np.abs(lo) < 1e-6) | (np.abs(hi) < 1e-6))  # B's time is a neighbour's of A
        for i, wi in enumerate(uw.tolist()):
            r = win.get(wi)
            if r is None:
                win[wi] = [int(n[i]), float(mid[i]), float(mx[i]), float(mn[i]), float(width[i]), float(same[i])]
            else:
                r[0] += int(n[i]); r[1] += float(mid[i]); r[2] = max(r[2], float(mx[i]))
                r[3] = min(r[3], float(mn[i])); r[4] += float(width[i]); r[5] += float(same[i])


@dataclass
class OrderLine(ClockLine):
    """A ClockLine from the frames' order; ``width_s``: the brackets' median width (s)."""

    method: str = "order"
    width_s: float = float("nan")
    windows: int = 0
    consistent: float = 0.0
    """share of the windows whose brackets the line passes through."""
    shared: bool = False
    """the two sensors stamp the same instants (StreamOrderSettings.min_shared): offset 0, no drift."""

    def describe(self) -> str:
        if self.shared:
            return (f"from the frames' order in the stream: the two sensors stamp the same instants, one clock "
                    f"({self.windows} windows, {self.consistent * 100:.0f} % consistent)")
        return (f"from the frames' order in the stream (one frame of either within {self.width_s * 1e3:.0f} ms; "
                f"{self.windows} windows, {self.consistent * 100:.0f} % consistent)")


def order_line(br: OrderBrackets | None, a: int, b: int, settings: StreamOrderSettings | None = None) -> OrderLine:
    """The line relating B's device clock to A's from the order brackets (module docstring);
    ``found`` False with the reason when the order does not tell it."""
    from .clock import theil_sen  # the project's (scipy.stats costs seconds to import)

    st = settings or StreamOrderSettings()
    rows = (br.windows.get((a, b)) if br is not None else None) or {}
    if len(rows) < st.min_windows:
        return OrderLine(reason="the two sensors' frames do not interleave in one stream")
    v = np.array([rows[w] for w in sorted(rows)], dtype=np.float64)
    n, mid_sum, max_lo, min_hi, width_sum, same = v.T
    cross = max_lo <= min_hi
    est = np.where(cross, 0.5 * (max_lo + min_hi), mid_sum / n)
    t_b = (np.array(sorted(rows), dtype=np.float64) + 0.5) * br.window_s
    t_a = t_b - est
    width = float(np.median(width_sum / n))
    spans = [br.span_s[s] for s in (a, b)]
    overlap = min(spans[0][1], spans[1][1]) - max(spans[0][0], spans[1][0])
    cover = len(rows) * br.window_s / max(overlap, br.window_s)
    if cover < st.min_cover:
        return OrderLine(reason=f"the two sensors' frames interleave over {cover * 100:.0f} % of the stream only",
                         width_s=width, windows=len(rows))
    if width > st.max_width_s:
        return OrderLine(reason=f"the frames come in bursts of {width:.2f} s: too coarse to pair them",
                         width_s=width, windows=len(rows))
    t_ref = 0.5 * float(t_a[0] + t_a[-1])
    slope, intercept = theil_sen(t_a - t_ref, est)
    line = intercept + slope * (t_a - t_ref)
    tol = 0.5 * width
    inside = (line >= max_lo - tol) & (line <= min_hi + tol)
    consistent = float(inside.mean())
    if abs(slope) * 1e6 > st.max_drift_ppm or consistent < st.min_consistent:
        return OrderLine(reason=f"the frames' order does not follow one pair of clocks ({consistent * 100:.0f} % of "
                         "the windows agree)", width_s=width, windows=len(rows), consistent=consistent)
    # the offset at t_ref: the line through the windows' estimates, refined on the consistent ones;
    # a drift only where it moves the pairing by more than a quarter of a bracket over the span
    # (the windows' scatter): over a short recording the slope is noise
    if inside.sum() >= 2:
        p = np.polyfit(t_a[inside] - t_ref, est[inside], 1)
        slope, intercept = float(p[0]), float(p[1])
    if abs(slope) * float(np.ptp(t_a)) < 0.25 * width:
        slope, intercept = 0.0, float(np.median(est[inside] if inside.any() else est))
    shared = float(same.sum()) >= st.min_shared * float(n.sum()) and float(np.mean(
        (max_lo <= 1e-6) & (min_hi >= -1e-6))) >= st.min_consistent  # 0 inside the brackets
    if shared:
        slope, intercept = 0.0, 0.0
    return OrderLine(offset_s=float(intercept), drift_ppm=float(slope) * 1e6, t_ref_s=t_ref, width_s=width,
                     windows=len(rows), consistent=consistent, shared=shared)

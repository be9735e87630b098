"""The causal knee (live, replay): thigh and shank paired on the common time axis, the standing
zero, the flexion-axis and relative-heading fits on a schedule counted in knee samples (so batch
splits do not matter), and the flexion per thigh sample (fusion/knee.py has the math,
fusion/segment.py the hinge fit). Quaternions are scalar-first (w, x, y, z), sensor-to-ENU.

The schedule: the standing pose (both sensors still for ``zero_rest_s``) gives the zero (until
one is seen, the knee's extension through the latest gait, re-taken at each axis fit); after
``axis_min_motion_s`` of gait the first axis fit, published once it passes the gate (a relative
hinge residual within ``poor_hinge_ratio``, ``min_strides`` strides), else tried again after
``axis_retry_s``; then refits at intervals that double from the first one up to
``axis_refit_s`` (so a 10 s lab walk gets several); the relative heading every
``heading_refit_s``. Each taken solution is checked as the whole recording's is
(knee.check_solution: the flexion's direction, its range and zero), and what fails is an event.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
from gyromag.acquire.events import Event

from . import knee, quat, segment
from .quat import row_norm


@dataclass
class CausalKneeSettings(knee.KneeGates):
    """Parameters of the causal knee (unit, default); the checks both knees make are knee.KneeGates'."""

    axis_min_motion_s: float = 3.0
    """the first flexion-axis fit after this much gait (either |w| > gait_dps) (s); default 3
    (2-3 strides at 1.0-1.4 s a stride: public lab walks have 5-6 strides per leg inside the
    capture volume, and the first value must come within 4 of them)."""
    axis_refit_s: float = 30.0
    """later fits come at intervals that double from the first fit's time since the knee began,
    up to this (s of knee samples); default 30."""
    axis_retry_s: float = 1.0
    """a first axis fit that failed the gate is tried again this much later (s); default 1."""
    min_strides: int = 3
    """gate: a first axis fit needs at least this many strides among its pairs (the shank's swing
    peaks, segment.count_strides); default 3. On Marpino's walks (standing starts) the first
    value then comes 3 strides in on 131 of 132 legs (benchmarks/real_walks.py --causal)."""
    max_shank_gap_s: float = 0.1
    """no knee where the shank's samples are further apart than this, or have ended (s); default 0.1
    (a lost frame or two is interpolated, a stopped or stuck shank never is)."""
    change_event_deg: float = 3.0
    """a later axis fit that moves the last 2 heading_refit_s of knee angles by more than this RMS
    is an event (deg); default 3."""
    axis_window_s: float = 120.0
    """pairs kept for the axis fit: the last this many seconds (s); default 120."""
    axis_pairs_hz: float = 100.0
    """thigh/shank pairs are kept for the axis and relative-heading fits at about this rate (Hz;
    every round(fs / this)-th sample), which bounds their memory and cost at high sample rates;
    default 100 (all samples at 100 Hz)."""
    align_relative_heading: bool = True
    """estimate and remove the relative heading of the two sensors from the hinge axes
    (knee.heading_offsets); False: trust both filters' headings as they are (the knee then depends
    on both magnetometers' calibration, as in the paper); default True."""
    heading_refit_s: float = 5.0
    """re-estimate the relative heading of the two sensors (knee.heading_offsets) every this many
    seconds of knee samples, from the last this many seconds of gait (s); default 5."""
    heading_min_pairs: int = 10
    """a relative heading is fitted from at least this many gait pairs (else the last one is
    kept); default 10 (0.1 s at 100 Hz)."""
    refine_min_pairs: int = 200
    """the axes are refined on the orientations (segment.refine_axes) from at least
    this many gait pairs since the latest heading re-open; default 200 (2 s at 100 Hz)."""
    refine_max_pairs: int = 3000
    """the axes are refined on at most this many of those pairs, evenly spaced, as the gyro fit
    takes at most 3000 (segment.fit_hinge_axes): a refit's cost stays bounded on long walks (a
    10 min replay: 0.36 s -> 0.1 s for its 24 refits) and a lab walk (under 30 s of gait at 100 Hz)
    uses all of its pairs; default 3000."""
    reopens_kept: int = 8
    """the latest this many heading re-opens are remembered for withholding the knee while it
    settles (they come one per sensor and calibration: a few a session); default 8."""


@dataclass
class KneeOutput:
    time_s: np.ndarray
    """the thigh sample's device time (s)."""
    knee_deg: np.ndarray
    axis_known: np.ndarray
    timeline_s: np.ndarray
    """the thigh sample's host-time timeline (SensorOutput.timeline_s) (s)."""


@dataclass
class KneeInput:
    """One sensor's batch as the knee reads it (the Processor's SensorOutput has more)."""

    device_time_s: np.ndarray
    timeline_s: np.ndarray
    common_time_s: np.ndarray
    q_world_sensor: np.ndarray
    gyro_dps: np.ndarray
    heading_reopened_s: float = float("nan")
    """common time at which this batch re-opened the sensor's heading (NaN: none)."""

    @classmethod
    def of(cls, o) -> KneeInput:
        """The knee's part of a processor.SensorOutput."""
        return cls(o.device_time_s, o.timeline_s, o.common_time_s, o.q_world_sensor, o.gyro_dps, o.heading_reopened_s)

    def since(self, start_device_s: float) -> KneeInput:
        """The samples at or after ``start_device_s`` (this sensor's device time)."""
        k = self.device_time_s >= start_device_s
        c = self.common_time_s[k]
        reopened = self.heading_reopened_s if len(c) and self.heading_reopened_s >= c[0] else np.nan
        return KneeInput(self.device_time_s[k], self.timeline_s[k], c, self.q_world_sensor[k], self.gyro_dps[k],
                         reopened)


class _Stream:
    """One sensor's batches waiting for the knee: device time, timeline, common time, orientation
    and gyro, kept as lists of arrays and concatenated once per run (``taken``)."""

    FIELDS = ("device_time_s", "timeline_s", "common_time_s", "q_world_sensor", "gyro_dps")
    SHAPES = ((), (), (), (4,), (3,))

    def __init__(self) -> None:
        self.parts = {f: [] for f in self.FIELDS}

    def add(self, o: KneeInput) -> None:
        for f in self.FIELDS:
            self.parts[f].append(getattr(o, f))

    def taken(self) -> dict:
        """Every field as one array (the lists collapsed to it)."""
        out = {}
        for f, shape in zip(self.FIELDS, self.SHAPES):
            lst = self.parts[f]
            if len(lst) > 1:
                lst[:] = [np.concatenate(lst)]
            out[f] = lst[0] if lst else np.zeros((0,) + shape)
        return out

    def keep_from(self, i: int, arrays: dict) -> None:
        """Keep the rows from ``i`` on of ``arrays`` (as ``taken`` gave them)."""
        for f in self.FIELDS:
            v = arrays[f]
            self.parts[f] = [v[i:]] if i < len(v) else []


class _PairWindow:
    """The last ``capacity`` kept (thigh gyro, shank gyro, q_thigh, q_shank, common time) rows, one every
    ``stride`` knee samples (counted from the first, so batch splits do not matter). A
    preallocated ring: adding a batch copies only the batch (re-concatenating a 120 s window on
    every 30 ms live batch was ~0.4 GB/s of memory traffic at 1 kHz)."""

    def __init__(self, capacity: int, stride: int) -> None:
        self.buf = np.empty((capacity, 15))
        self.stride = stride
        self.n = 0  # rows written
        self.k = 0  # knee samples offered

    def add(self, g1, g2, q1, q2, t_s) -> None:
        # the knee samples k + i with (k + i) % stride == 0: a slice (no index arrays per live batch)
        keep = slice(-self.k % self.stride, None, self.stride)
        self.k += len(g1)
        kept = (g1[keep], g2[keep], q1[keep], q2[keep], np.asarray(t_s, dtype=np.float64)[keep, None])
        rows = np.concatenate(kept, axis=1)
        cap = len(self.buf)
        self.n += max(0, len(rows) - cap)
        rows = rows[-cap:]
        # into the ring from slot n % cap on: at most two slices (the end of the buffer, its start)
        i = self.n % cap
        j = min(cap, i + len(rows))
        self.buf[i:j] = rows[:j - i]
        self.buf[:len(rows) - (j - i)] = rows[j - i:]
        self.n += len(rows)

    def last(self, count: int | None = None, since_s: float = -np.inf):
        """The newest ``count`` rows (default all) in time order, none from before ``since_s``
        (common time), as (g1, g2, q1, q2)."""
        cap = len(self.buf)
        c = min(self.n, cap) if count is None else min(count, self.n, cap)
        i = (self.n - c) % cap  # the oldest wanted row's slot: up to the end, then from the start
        # a copy either way (a view of the ring would change under its holders, a zero among them);
        # two slices, not index arrays modulo the capacity: the same rows at half the cost
        r = self.buf[i:i + c].copy() if i + c <= cap else np.concatenate((self.buf[i:], self.buf[:i + c - cap]))
        if since_s > -np.inf:
            r = r[r[:, 14] >= since_s]
        return r[:, 0:3], r[:, 3:6], r[:, 6:10], r[:, 10:14]


#: which of two events at one knee sample comes first (settled before delta: it also resets the delta schedule)
_EVENT_ORDER = {"zero": 0, "first": 1, "fit": 1, "settled": 2, "delta": 3}


@dataclass
class _Solution:
    """The knee's state in force: zero, axes, relative heading (knee.py's definitions)."""

    zero: tuple | None = None  # (q_thigh, q_shank) at the standing pose
    zero_final: bool = False  # the standing pose was seen (else the zero is provisional)
    zero_gait: bool = False  # no standing pose seen yet: the zero is the knee's extension through gait
    delta0_gait: float = 0.0  # ... made at this relative heading (rad), its delta0 while it holds
    j1: np.ndarray | None = None
    j2: np.ndarray | None = None
    delta: float = 0.0  # relative heading of the world frames (rad), knee.heading_offsets
    delta0: float = 0.0  # ... at the standing pose
    flip: bool | None = None  # its 180-deg branch for the current axes (None: not chosen yet)

    def set_from(self, other: "_Solution") -> None:
        """Every field as ``other``'s (a solution not taken puts the one before back)."""
        for f in fields(self):
            setattr(self, f.name, getattr(other, f.name))


class KneeSchedule:
    """Thigh/shank pairing, standing zero, axis and relative-heading schedule (see knee.py); fed
    by the Processor with each sensor's KneeInput (``push``), run once per batch (``run``)."""

    def __init__(self, fs_hz: float, ks: CausalKneeSettings, heading_settle_s: float, thigh_id: int | None = None,
                 start_device_s: float = -np.inf):
        self.ks = ks
        self.fs = fs_hz
        self.thigh_id = thigh_id  # the knee's events are timed on the thigh's clock
        #: the knee starts at this thigh device time (s): earlier thigh samples are not used
        #: (+inf: held; Processor.start_knee starts a fresh schedule)
        self.start_device_s = float(start_device_s)
        self.thigh, self.shank = _Stream(), _Stream()
        self.sol = _Solution()
        self.still_q1 = self.still_q2 = np.zeros((0, 4))  # still samples carried over batches
        self.k = 0  # knee samples emitted
        self.next_fit = None  # knee sample of the next axis fit (None: before the first)
        self.first_fit_k = None  # knee sample of the first taken solution
        self.next_delta = -1
        self.reopens: list[float] = []  # heading re-opens (common time, either sensor) not reached yet
        self.reopen_at: dict[float, int] = {}  # re-open (common time) -> knee sample index where it is reached
        self.n_settle = max(1, int(round(heading_settle_s * fs_hz)))  # knee samples a re-opened heading settles
        self.no_zero_said = False
        self.checks_said: set[str] = set()  # check warnings already given (once each)
        self.no_shank = np.zeros(0, bool)  # this batch's thigh samples the shank's data does not cover
        self.gap_start = None  # (timeline, thigh device time) where the current stretch without shank began
        self.gap_said = False
        self.reopen_c = -np.inf  # the latest one reached: relative-heading fits use no older pairs
        self.moving = 0  # gait samples counted before the first fit
        self.last_rejection = ""  # why the latest first-fit attempt was not taken
        self.rejections_said: set[str] = set()  # kinds of first-fit rejection already an event
        self.stride = max(1, int(round(fs_hz / ks.axis_pairs_hz)))
        self.pairs = _PairWindow(max(1, int(round(ks.axis_window_s * fs_hz / self.stride))), self.stride)

    def push(self, th: KneeInput | None, sh: KneeInput | None):
        if self.start_device_s == np.inf:
            return  # held: nothing is kept
        if th is not None and len(th.device_time_s) and th.device_time_s[0] < self.start_device_s:
            th = th.since(self.start_device_s)
        for o in (th, sh):
            if o is not None and o.heading_reopened_s == o.heading_reopened_s:
                self.reopens = sorted(self.reopens + [o.heading_reopened_s])
        if th is not None and len(th.device_time_s):
            self.thigh.add(th)
        if sh is not None and len(sh.device_time_s):
            self.shank.add(sh)

    def run(self, final: bool, events: list) -> KneeOutput:
        """The knee for every thigh sample the shank has reached (all of them when ``final``): the
        state (zero, axes, relative heading) changes only at a few events, which are found in
        order and applied between segments."""
        p = self._paired(final)
        if p is None:
            return KneeOutput(np.zeros(0), np.zeros(0), np.zeros(0, bool), np.zeros(0))
        tt, th, c, q1, q2, g1, g2 = p
        n = len(c)
        sol, ks = self.sol, self.ks
        counting = self.next_fit is None  # gait is counted only until the first axis fit
        if counting or not sol.zero_final:
            w1, w2 = row_norm(g1), row_norm(g2)
            still = (w1 < ks.zero_gyro_dps) & (w2 < ks.zero_gyro_dps)
            moving = np.maximum(w1, w2) > ks.gait_dps
        if sol.zero is None:
            sol.zero = (q1[0], q2[0])  # provisional zero until the standing pose is seen
        marks = [] if sol.zero_final else self._zero_mark(q1, q2, still)
        cm = self.moving + np.cumsum(moving) if counting else None
        z1, z2 = np.empty((n, 4)), np.empty((n, 4))
        axes = np.full((n, 3), np.nan)
        delta, delta0 = np.empty(n), np.empty(n)
        k0 = self.k
        for r in self.reopens:  # where each pending re-open is reached, in knee samples
            i = int(np.searchsorted(c, r))
            if r not in self.reopen_at and i < n:
                self.reopen_at[r] = k0 + i
        seg_start = pk = pos = 0
        while (ev := self._next_event(pos, marks, cm, c, k0, n)) is not None:
            kk, kind = ev
            self._fill(z1, z2, delta, delta0, axes, seg_start, kk)
            seg_start = kk
            if kind == "zero":
                self._set_zero(marks[0], (th[kk], tt[kk]), events)
                marks = []
                pos = kk
                continue
            self.pairs.add(g1[pk:kk], g2[pk:kk], q1[pk:kk], q2[pk:kk], c[pk:kk])
            pk = kk
            self._refit(kind, k0 + kk, (th[kk], tt[kk]), events)
            pos = kk + 1
        self._fill(z1, z2, delta, delta0, axes, seg_start, n)
        if counting:
            self.moving = int(cm[-1])
        self.k = k0 + n
        self.pairs.add(g1[pk:], g2[pk:], q1[pk:], q2[pk:], c[pk:])
        out = knee.flexion_compiled(q1, q2, z1, z2, delta, delta0, axes)  # NaN before the flexion axis is known
        hold = self._settling(k0, n)
        if hold is not None:
            out[hold] = np.nan
        self._shank_gap_events(self.no_shank, th, tt, events)
        out[self.no_shank] = np.nan
        if final and n and (sol.j1 is None or not (sol.zero_final or sol.zero_gait)):
            self._no_knee_event((th[-1], tt[-1]), events)
        return KneeOutput(tt.copy(), out, np.isfinite(out), th.copy())

    def _shank_gap_events(self, gap, th, tt, events):
        """One event per stretch of thigh samples the shank's data does not cover (a gap, or its
        end), once the stretch is longer than max_shank_gap_s (a sample or two past the
        shank's last one at the end of a stream is not worth one)."""
        if not np.count_nonzero(gap):  # the usual batch (count_nonzero: cheaper than .any())
            self.gap_start = None
            return
        for i in range(len(gap)):  # written as a loop: stretches are rare, and span batches
            if not gap[i]:
                self.gap_start = None
                continue
            if self.gap_start is None:
                self.gap_start, self.gap_said = (th[i], tt[i]), False
            if not self.gap_said and tt[i] - self.gap_start[1] > self.ks.max_shank_gap_s:
                self.gap_said = True
                events.append(self._event("knee-no-shank", f"knee: no shank data from {self.gap_start[1]:.2f} s "
                                          "(thigh clock): no knee until it is back", self.gap_start, "WARN"))

    def _no_knee_event(self, at, events):
        """At the end of a stream that never gave a knee: why (the viewer's event log and stderr)."""
        if not self.sol.zero_final:
            why = f"no standing pose was found (both sensors still for {self.ks.zero_rest_s:g} s)"
        elif self.next_fit is None:
            why = (f"the recording has {self.moving / self.fs:.1f} s of gait; the flexion axis needs "
                   f"{self.ks.axis_min_motion_s:g} s")
        else:
            why = f"no flexion-axis solution passed the gate ({self.last_rejection or 'too little gait'})"
        events.append(self._event("knee-none", f"knee: no knee angle in this recording: {why}", at, "WARN"))

    def _settling(self, k0, n):
        """Knee samples k0..k0+n-1 within heading_settle_s of samples after a heading re-open:
        the relative heading is the old one until the settled refit, and the knee there can be
        tens of degrees off, so it is withheld (NaN) rather than published. None: no such sample."""
        near = [g for g in list(self.reopen_at.values())[-self.ks.reopens_kept:] if g < k0 + n and g + self.n_settle > k0]
        if not near:  # the usual batch
            return None
        k = k0 + np.arange(n)
        hold = np.zeros(n, bool)
        for g in near:
            hold |= (k >= g) & (k < g + self.n_settle)
        return hold

    def _paired(self, final: bool):
        """The thigh samples the shank has reached, with the shank's orientation at their times:
        (thigh time, thigh timeline, common time, q_thigh, q_shank, thigh gyro, shank gyro), or None.
        What no later knee sample needs is dropped from the buffers."""
        a, b = self.thigh.taken(), self.shank.taken()
        tc, sc = a["common_time_s"], b["common_time_s"]
        if len(sc) == 0 or len(tc) == 0:
            return None
        # (the searchsorted methods: np.searchsorted's Python layer costs more per live batch)
        i1 = len(tc) if final else int(tc.searchsorted(sc[-1], side="right"))
        if i1 == 0:
            return None
        c = tc[:i1]
        q2 = knee.interp_compiled(sc, b["q_world_sensor"], c)  # quat.interp
        # the shank's gyro interpolated to the thigh's times, as process pairs it (pairing.py): its
        # sample at or after each one was up to a sample late, which moved the hinge fit (on
        # biomechZoo's walk, whose two clocks tick together, a 1 ms jitter in the host times
        # took one leg's knee from 9.1 to 4.1 deg RMSE against Vicon)
        gb = b["gyro_dps"]
        g2 = np.column_stack([np.interp(c, sc, gb[:, i]) for i in range(3)])
        self.no_shank = knee.unpaired_compiled(sc, b["device_time_s"], c, self.ks.max_shank_gap_s)
        out = (a["device_time_s"][:i1], a["timeline_s"][:i1], c, a["q_world_sensor"][:i1], q2, a["gyro_dps"][:i1], g2)
        # drop what no later knee sample needs: done thigh samples (none left: an empty list, which
        # the next run need not concatenate), shank samples before them
        self.thigh.keep_from(i1, a)
        self.shank.keep_from(max(0, int(sc.searchsorted(tc[i1 - 1], side="right")) - 2), b)
        return out

    def _zero_mark(self, q1, q2, still) -> list:
        """The standing pose: both sensors still for zero_rest_s (the still run may have begun in an
        earlier batch). Returns [(index, "zero", q_thigh run, q_shank run)] or []."""
        nz = max(1, int(round(self.ks.zero_rest_s * self.fs)))
        n = len(q1)
        idx = np.arange(n)
        last_break = np.maximum.accumulate(np.where(~still, idx, -1))
        carried = len(self.still_q1)
        run = np.where(still, idx - last_break + np.where(last_break < 0, carried, 0), 0)
        hit = np.nonzero(run >= nz)[0]
        if len(hit):
            kk = int(hit[0])
            lo = max(0, kk - nz + 1)
            zq1 = np.concatenate([self.still_q1, q1[lo:kk + 1]])[-nz:]
            zq2 = np.concatenate([self.still_q2, q2[lo:kk + 1]])[-nz:]
            return [(kk, "zero", zq1, zq2)]
        if last_break[-1] < 0:
            self.still_q1 = np.concatenate([self.still_q1, q1])[-nz:]
            self.still_q2 = np.concatenate([self.still_q2, q2])[-nz:]
        else:
            self.still_q1 = q1[last_break[-1] + 1:][-nz:]
            self.still_q2 = q2[last_break[-1] + 1:][-nz:]
        return []

    def _next_event(self, pos, marks, cm, c, k0, n):
        """The first event at or after local index ``pos``: (index, kind) or None. Kinds: zero (the
        standing pose), first / fit (axis fits), delta (relative-heading refit), settled (the
        refit after a heading re-open)."""
        cand = [m[:2] for m in marks if m[0] >= pos]
        if self.next_fit is None:
            hit = np.nonzero(cm[pos:] >= int(round(self.ks.axis_min_motion_s * self.fs)))[0]
            if len(hit):
                cand.append((pos + int(hit[0]), "first"))
        else:
            cand.append((self.next_fit - k0, "fit"))
            if self.sol.j1 is not None:
                cand.append((self.next_delta - k0, "delta"))
                if self.reopens and self.reopens[0] in self.reopen_at:  # a heading re-opened: refit once it has settled
                    cand.append((max(pos, self.reopen_at[self.reopens[0]] + self.n_settle - k0), "settled"))
        cand = [c_ for c_ in cand if pos <= c_[0] < n]
        if not cand:
            return None
        return min(cand, key=lambda x: (x[0], _EVENT_ORDER[x[1]]))

    def _set_zero(self, mark, at, events):
        """The standing pose found: the zero is the mean orientation of its still run.
        ``at``: (host timeline, thigh device time) of the knee sample (s)."""
        self.sol.zero = (knee.mean_quat(mark[2]), knee.mean_quat(mark[3]))
        self.sol.zero_final, self.sol.zero_gait = True, False
        if self.sol.j1 is not None:  # it replaces a zero taken from gait: the relative heading at it
            self._fit_delta()
        self.still_q1 = self.still_q2 = np.zeros((0, 4))
        events.append(Event("knee-standing-pose", f"knee: standing pose found at {at[1]:.1f} s (thigh clock)",
                            time_s=float(at[0]), device_time_s=float(at[1]), sensor_id=self.thigh_id))

    def _fit_interval(self, k: int, retry: bool) -> int:
        """Knee samples to the next axis fit after one at knee sample k: axis_retry_s after a
        failed first one; else the time since the first solution, doubling, within
        axis_retry_s..axis_refit_s."""
        ks = self.ks
        if retry or self.first_fit_k is None:
            return max(1, int(round(ks.axis_retry_s * self.fs)))
        span = max(k - self.first_fit_k, int(round(ks.axis_min_motion_s * self.fs)))
        return max(1, min(span, int(round(ks.axis_refit_s * self.fs))))

    def _refit(self, kind, k, at, events):
        """At knee sample k: an axis fit (first / fit) or a relative-heading refit (delta, settled)."""
        if kind in ("first", "fit"):
            taken = self._fit_axis(at, events)
            if taken and self.first_fit_k is None:
                self.first_fit_k = k
            self.next_fit = k + self._fit_interval(k, self.sol.j1 is None and not taken)
            if taken and not self.sol.zero_final and not self.no_zero_said:
                self.no_zero_said = True
                events.append(self._event("knee-no-standing-pose", "knee: no standing pose found yet (both sensors "
                                          f"still for {self.ks.zero_rest_s:g} s): the zero is the knee's extension "
                                          "through gait, as process takes it, and the angle's offset is uncertain "
                                          "until one is", at, "WARN"))
        else:
            if kind == "settled":
                self.reopen_c = self.reopens.pop(0)
            self._fit_delta()
        # after a re-open, refit again 1 s later, on more pairs since it
        dn = max(1, int(round(self.ks.heading_refit_s * self.fs)))
        self.next_delta = k + (max(1, int(round(self.fs))) if kind == "settled" else dn)

    def _fill(self, z1, z2, delta, delta0, axes, a, b):
        """Samples a..b-1 use the state in force now; no axis (no value) while the zero is only the
        provisional one (the first samples'): a standing pose, or the extension through gait once
        an axis is known, replaces it."""
        sol = self.sol
        z1[a:b], z2[a:b] = sol.zero
        delta[a:b], delta0[a:b] = sol.delta, sol.delta0
        if sol.j1 is not None and (sol.zero_final or sol.zero_gait):
            axes[a:b] = sol.j1

    def _heading_pairs(self):
        """The gait pairs of the last heading_refit_s since the latest heading re-open: the relative
        heading is fitted on them, and a zero from gait is taken and checked on them."""
        return self._gait_pairs(max(1, int(round(self.ks.heading_refit_s * self.fs / self.stride))),
                                since_s=self.reopen_c)

    def _gait_pairs(self, count=None, since_s: float = -np.inf):
        """The kept pairs (``_PairWindow.last``) where either |w| exceeds gait_dps."""
        g1, g2, q1, q2 = self.pairs.last(count, since_s)
        mv = np.maximum(row_norm(g1), row_norm(g2)) > self.ks.gait_dps
        return g1[mv], g2[mv], q1[mv], q2[mv]

    def _fit_delta(self):
        """Relative heading from the last heading_refit_s of gait pairs, none from before the latest
        heading re-open."""
        sol = self.sol
        _, _, q1, q2 = self._heading_pairs()
        if len(q1) >= self.ks.heading_min_pairs and self.ks.align_relative_heading:
            sol.delta, sol.delta0, sol.flip = knee.heading_offsets(q1, q2, sol.j1, sol.j2, sol.zero, sol.flip)
            if sol.zero_gait:  # that zero is a relative orientation made at delta0_gait: not re-derived from
                sol.delta0 = sol.delta0_gait  # its pair's axes, which the first fits leave 20 deg off

    def _fit_axis(self, at, events) -> bool:
        """An axis fit on the kept pairs: the gyro hinge fit, its thigh axis refined on the
        orientations, the relative heading and its branch, the flexion sign. A first solution is
        taken only if it passes the gate (relative hinge residual, strides); a later one that
        moves the angle by more than ``change_event_deg`` is an event. Returns whether it was taken."""
        sol, ks = self.sol, self.ks
        g1, g2, q1, q2 = self.pairs.last()
        up1, up2 = self._long_axes(q1, q2)
        r = segment.fit_hinge_axes(g1, g2, sol.j1, sol.j2, min_rate_dps=ks.gait_dps, up1=up1, up2=up2)
        if r is None:
            self.last_rejection = "too few gait pairs"
            return False
        j1, j2, resid = r
        ratio = segment.relative_hinge_residual(g1, g2, j1, j2, ks.gait_dps)
        strides = segment.count_strides(g2, self.fs / self.stride)
        first = sol.j1 is None
        if ratio > (ks.poor_hinge_ratio if first else ks.no_hinge_ratio) or (first and strides < ks.min_strides):
            limit = ks.poor_hinge_ratio if first else ks.no_hinge_ratio
            self.last_rejection = (f"relative hinge residual {ratio:.2f}, at most {limit:g}; {strides} strides, "
                                   f"{ks.min_strides} needed")
            self._rejected("hinge" if ratio > limit else "strides", first, at, events)
            return False
        old = replace(sol)
        sol.j1, sol.j2 = j1, j2
        sol.flip = None  # new axes: choose the relative-heading branch afresh
        self._fit_delta()
        self._refine_axes()
        if not sol.zero_final:
            self._zero_from_gait()
        recent = max(1, int(round(2 * ks.heading_refit_s * self.fs / self.stride)))  # pairs in today's frames
        q1r, q2r = q1[-recent:], q2[-recent:]
        if sol.zero_gait:  # checked where that zero holds: the gait it was taken from, at its heading
            _, _, q1r, q2r = self._heading_pairs()
        span = self._sign_and_check(q1r, q2r, ratio, at, events)
        if span is not None:  # no knee's flexion (as knee_offline refuses it): not taken
            sol.set_from(old)
            self.last_rejection = (f"the flexion would span {span[0]:.0f} to {span[1]:.0f} deg, outside a knee's "
                                   f"{ks.possible_flexion_deg[0]:g} to {ks.possible_flexion_deg[1]:g}")
            self._rejected("range", first, at, events)
            return False
        if first:
            events.append(self._event("knee-axis", f"knee: flexion axis estimated (relative hinge residual {ratio:.2f}, "
                                      f"{resid:.0f} deg/s; {strides} strides, relative heading "
                                      f"{np.degrees(sol.delta):.1f} deg)", at))
        else:
            self._change_event(old, q1r, q2r, ratio, strides, at, events)
        return True

    def _rejected(self, kind: str, first: bool, at, events):
        """The event for a fit not used (last_rejection says why): every later one, and a first one
        once per kind (hinge, strides, range), not at each retry axis_retry_s apart. A first fit
        with too few strides alone is INFO: the schedule waits for more gait, as on most real
        walks (the first try after axis_min_motion_s found too few strides on 93 of 154 real
        legs), and nothing is wrong with the data."""
        if first and kind in self.rejections_said:
            return
        if first:
            self.rejections_said.add(kind)
        events.append(self._event("knee-axis-rejected", f"knee: flexion-axis fit not used ({self.last_rejection})"
                                  + ("; no knee until one passes" if first else "; the previous one is kept"), at,
                                  "INFO" if first and kind == "strides" else "WARN"))

    def _long_axes(self, q1, q2):
        """Each segment's long axis in its sensor's frame, for the hinge fit's prior
        (segment.fit_hinge_axes): the world's up seen from the sensor at the standing pose, or
        its mean over the kept pairs until one is seen (as process takes the accelerometer's)."""
        z = np.array([0.0, 0.0, 1.0])
        if self.sol.zero_final:
            q1, q2 = self.sol.zero[0][None], self.sol.zero[1][None]
        return tuple(quat.rotate(quat.conj(q), np.broadcast_to(z, (len(q), 3))).mean(axis=0) for q in (q1, q2))

    def _sign_and_check(self, q1, q2, ratio, at, events):
        """j1's sign for positive flexion on the recent pairs, and the solution's checks
        (knee.check_solution), each failed one an event once. Returns the flexion's (1st, 99th)
        percentiles where they are outside possible_flexion_deg (the fit is then not taken, and
        no check is said), else None."""
        sol = self.sol
        q_rel, q_rel0 = knee.relative_pair(q1, q2, sol.zero[0], sol.zero[1], sol.delta, sol.delta0)
        j1 = sol.j1
        sol.j1 = knee.orient_axis(q_rel, q_rel0, j1)
        if float(np.dot(sol.j1, j1)) < 0:
            sol.flip = None  # j1 flipped: so does the branch
            self._fit_delta()
        if not (sol.zero_final or sol.zero_gait):
            return None  # the range and the zero mean nothing against a provisional zero
        f = knee.flexion_deg(*knee.relative_pair(q1, q2, sol.zero[0], sol.zero[1], sol.delta, sol.delta0), sol.j1)
        f = f[np.isfinite(f)]
        if not len(f):
            return None
        p1, p99 = np.percentile(f, (1, 99))
        lo, hi = self.ks.possible_flexion_deg
        if not (lo <= p1 and p99 <= hi):
            return float(p1), float(p99)
        for kind, w in knee.check_solution(self.ks, ratio, float(p99), float(p1)).items():
            if kind == "zero" and sol.zero_gait:
                continue  # a zero from gait is no straight stance, and the no-standing-pose event says so
            if kind not in self.checks_said:  # one event per kind of warning, not per fit
                self.checks_said.add(kind)
                events.append(self._event("knee-uncertain", w, at, "WARN"))
        return None

    def _zero_from_gait(self):
        """No standing pose seen: the zero becomes the knee's most extended posture over the last
        heading_refit_s of gait (knee_offline._zero_at_extension's rule: the mean relative
        orientation where the flexion is within 2 deg of its 2nd percentile), with j1 signed by
        knee.flexion_sign's rule for a zero in gait (the flexion's long tail is positive). The
        flexion here is the twist about j1 from the window's first relative orientation, at the
        relative heading in force: no zero pair, whose relative heading the first fits leave
        tens of degrees off, enters it."""
        sol = self.sol
        _, _, q1, q2 = self._heading_pairs()
        if len(q1) < self.ks.heading_min_pairs:
            return
        q_rel = knee.relative(q1, quat.mul(knee.rz(np.full(len(q1), sol.delta)), q2))
        f = knee.flexion_deg(q_rel, q_rel[0], sol.j1)
        if knee.flexion_sign(*np.percentile(f, (1, 99, 50))) < 0:
            # j1 and the branch flip together: the relative heading stays (knee.heading_offsets)
            sol.j1, sol.flip, f = -sol.j1, (None if sol.flip is None else not sol.flip), -f
        p2 = np.percentile(f, 2)
        q_rel0 = knee.mean_quat(q_rel[knee.extension_rows(f, p2)])
        # as a pair of world orientations whose relative one is q_rel0 at the relative heading in
        # force (the thigh's at the most extended sample), held at that heading (delta0_gait)
        z1 = q1[int(np.argmin(np.abs(f - p2)))]
        sol.zero = (z1, quat.mul(knee.rz(-sol.delta), quat.mul(z1, q_rel0)))
        sol.zero_gait = True
        sol.delta0 = sol.delta0_gait = sol.delta

    def _refine_axes(self):
        """segment.refine_axes on the gait pairs since the latest heading re-open (one relative
        heading holds across them), then the relative heading again."""
        sol = self.sol
        _, _, q1, q2 = self._gait_pairs(since_s=self.reopen_c)
        if len(q1) < self.ks.refine_min_pairs:
            return
        if len(q1) > self.ks.refine_max_pairs:
            sel = np.linspace(0, len(q1) - 1, self.ks.refine_max_pairs).astype(np.int64)
            q1, q2 = q1[sel], q2[sel]
        sign = -1.0 if sol.flip else 1.0  # j2's sign for which Rz(delta) R2 j2 is R1 j1
        sol.j1, j2 = segment.refine_axes(q1, q2, sol.j1, sign * sol.j2, sol.delta)
        sol.j2 = sign * j2
        self._fit_delta()

    def _change_event(self, old, q1, q2, ratio, strides, at, events):
        """An event when the new solution moves the recent knee angles by more than change_event_deg."""
        sol = self.sol
        if old.j1 is None or not len(q1):
            return
        before = knee.flexion_deg(*knee.relative_pair(q1, q2, old.zero[0], old.zero[1], old.delta, old.delta0), old.j1)
        after = knee.flexion_deg(*knee.relative_pair(q1, q2, sol.zero[0], sol.zero[1], sol.delta, sol.delta0), sol.j1)
        change = float(np.sqrt(np.mean((after - before) ** 2)))
        if change > self.ks.change_event_deg:
            events.append(self._event("knee-solution-changed", f"knee: new flexion-axis solution moves the angle by "
                                      f"{change:.1f} deg RMS over the last {2 * self.ks.heading_refit_s:g} s (relative "
                                      f"hinge residual {ratio:.2f}, {strides} strides)", at, "WARN"))

    def _event(self, kind, text, at, level="INFO") -> Event:
        return Event(kind, text, level, self.thigh_id, float(at[0]), float(at[1]))

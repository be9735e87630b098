"""The knee's scheduling: thigh and shank paired on the common time axis, the standing zero, the
flexion-axis and relative-heading fits on a schedule counted in knee samples (so batch splits do
not matter), and the flexion per thigh sample (fusion/knee.py has the math, fusion/segment.py the
hinge fit). Quaternions are scalar-first (w, x, y, z), sensor-to-ENU.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from gyromag.acquire.events import Event

from . import knee, segment
from .quat import row_norm

if TYPE_CHECKING:
    from .processor import ProcessorSettings, SensorOutput


@dataclass
class KneeOutput:
    time_s: np.ndarray
    """the thigh sample's device time (s)."""
    knee_deg: np.ndarray
    axis_known: np.ndarray
    timeline_s: np.ndarray
    """the thigh sample's host-time timeline (SensorOutput.timeline_s) (s)."""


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
        c = min(self.n, len(self.buf)) if count is None else min(count, self.n, len(self.buf))
        r = self.buf[(self.n - c + np.arange(c)) % len(self.buf)]
        if since_s > -np.inf:
            r = r[r[:, 14] >= since_s]
        return r[:, 0:3], r[:, 3:6], r[:, 6:10], r[:, 10:14]


#: which of two events at one knee sample comes first (settled before delta: it also resets the delta schedule)
_EVENT_ORDER = {"zero": 0, "first": 1, "fit": 1, "settled": 2, "delta": 3}


def _since(o: SensorOutput, start_device_s: float):
    """The samples of ``o`` at or after ``start_device_s`` (its device time), as the knee reads them."""
    from types import SimpleNamespace

    k = o.device_time_s >= start_device_s
    c = o.common_time_s[k]
    reopened = o.heading_reopened_s if len(c) and o.heading_reopened_s >= c[0] else np.nan
    return SimpleNamespace(device_time_s=o.device_time_s[k], timeline_s=o.timeline_s[k], common_time_s=c,
                           q_world_sensor=o.q_world_sensor[k], gyro_dps=o.gyro_dps[k], heading_reopened_s=reopened)


class KneeSchedule:
    """Thigh/shank pairing, standing zero, axis and relative-heading schedule (see knee.py); fed
    by the Processor with each sensor's SensorOutput (``push``), run once per batch (``run``)."""

    def __init__(self, fs_hz: float, ps: ProcessorSettings, thigh_id: int | None = None,
                 start_device_s: float = -np.inf):
        self.ps = ps
        self.thigh_id = thigh_id  # the knee's events are timed on the thigh's clock
        #: the knee starts at this thigh device time (s): earlier thigh samples are not used
        #: (+inf: held; Processor.start_knee starts a fresh schedule)
        self.start_device_s = float(start_device_s)
        self.fs = fs_hz
        self.th = {k: [] for k in ("t", "h", "c", "q", "g")}
        self.sh = {k: [] for k in ("t", "c", "q", "g")}
        self.zero = None  # (q_thigh, q_shank) at the standing pose
        self.zero_final = False
        self.still_q1 = self.still_q2 = np.zeros((0, 4))  # still samples carried over batches
        self.j1 = self.j2 = None
        self.delta = self.delta0 = 0.0  # relative heading of the world frames (rad), knee.heading_offsets
        self.flip = None  # its 180-deg branch for the current axes (None: not chosen yet)
        self.k = 0  # knee samples emitted
        self.next_fit = None
        self.next_delta = -1
        self.reopens: list[float] = []  # heading re-opens (common time, either sensor) not reached yet
        self.reopen_at: dict[float, int] = {}  # re-open (common time) -> knee sample index where it is reached
        self.n_settle = max(1, int(round(ps.heading_settle_s * fs_hz)))  # knee samples a re-opened heading settles
        self.no_zero_said = False
        self.no_shank = np.zeros(0, bool)  # this batch's thigh samples the shank's data does not cover
        self.gap_start = None  # (timeline, thigh device time) where the current stretch without shank began
        self.gap_said = False
        self.reopen_c = -np.inf  # the latest one reached: relative-heading fits use no older pairs
        self.moving = 0
        self.stride = max(1, int(round(fs_hz / ps.axis_pairs_hz)))
        self.pairs = _PairWindow(max(1, int(round(ps.axis_window_s * fs_hz / self.stride))), self.stride)

    def push(self, th: SensorOutput | None, sh: SensorOutput | None):
        if self.start_device_s == np.inf:
            return  # held: nothing is kept
        if th is not None and len(th.device_time_s) and th.device_time_s[0] < self.start_device_s:
            th = _since(th, self.start_device_s)
        for o in (th, sh):
            if o is not None and o.heading_reopened_s == o.heading_reopened_s:
                self.reopens = sorted(self.reopens + [o.heading_reopened_s])
        if th is not None and len(th.device_time_s):
            self.th["t"].append(th.device_time_s); self.th["h"].append(th.timeline_s)
            self.th["c"].append(th.common_time_s)
            self.th["q"].append(th.q_world_sensor); self.th["g"].append(th.gyro_dps)
        if sh is not None and len(sh.device_time_s):
            self.sh["t"].append(sh.device_time_s); self.sh["c"].append(sh.common_time_s)
            self.sh["q"].append(sh.q_world_sensor); self.sh["g"].append(sh.gyro_dps)

    @staticmethod
    def _cat(lst, shape):
        if len(lst) > 1:
            lst[:] = [np.concatenate(lst)]
        return lst[0] if lst else np.zeros((0,) + shape)

    def run(self, final: bool, events: list) -> KneeOutput:
        """The knee for every thigh sample the shank has reached (all of them when ``final``): the
        state (zero, axes, relative heading) changes only at a few events, which are found in
        order and applied between segments."""
        p = self._paired(final)
        if p is None:
            return KneeOutput(np.zeros(0), np.zeros(0), np.zeros(0, bool), np.zeros(0))
        tt, th, c, q1, q2, g1, g2 = p
        n = len(c)
        counting = self.next_fit is None  # gait is counted only until the first axis fit
        if counting or not self.zero_final:
            w1, w2 = row_norm(g1), row_norm(g2)
            still = (w1 < self.ps.zero_gyro_dps) & (w2 < self.ps.zero_gyro_dps)
            moving = np.maximum(w1, w2) > 30.0
        if self.zero is None:
            self.zero = (q1[0], q2[0])  # provisional zero until the standing pose is seen
        marks = [] if self.zero_final else self._zero_mark(q1, q2, still)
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
            self._add_pairs(g1[pk:kk], g2[pk:kk], q1[pk:kk], q2[pk:kk], c[pk:kk])
            pk = kk
            self._refit(kind, k0 + kk, (th[kk], tt[kk]), events)
            pos = kk + 1
        self._fill(z1, z2, delta, delta0, axes, seg_start, n)
        if counting:
            self.moving = int(cm[-1])
        self.k = k0 + n
        self._add_pairs(g1[pk:], g2[pk:], q1[pk:], q2[pk:], c[pk:])
        out = knee.flexion_compiled(q1, q2, z1, z2, delta, delta0, axes)  # NaN before the flexion axis is known
        hold = self._settling(k0, n)
        if hold is not None:
            out[hold] = np.nan
        self._shank_gap_events(self.no_shank, th, tt, events)
        out[self.no_shank] = np.nan
        if final and n and (self.j1 is None or not self.zero_final):
            self._no_knee_event((th[-1], tt[-1]), events)
        return KneeOutput(tt.copy(), out, np.isfinite(out), th.copy())

    def _shank_gap_events(self, gap, th, tt, events):
        """One event per stretch of thigh samples the shank's data does not cover (a gap, or its
        end), once the stretch is longer than knee_max_shank_gap_s (a sample or two past the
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
            if not self.gap_said and tt[i] - self.gap_start[1] > self.ps.knee_max_shank_gap_s:
                self.gap_said = True
                events.append(self._event("knee-no-shank", f"knee: no shank data from {self.gap_start[1]:.2f} s "
                                          "(thigh clock): no knee until it is back", self.gap_start, "WARN"))

    def _no_knee_event(self, at, events):
        """At the end of a stream that never gave a knee: why (the viewer's event log and stderr)."""
        if not self.zero_final:
            why = f"no standing pose was found (both sensors still for {self.ps.zero_rest_s:g} s)"
        elif self.next_fit is None:
            why = (f"the recording has {self.moving / self.fs:.1f} s of gait; the flexion axis needs "
                   f"{self.ps.axis_min_motion_s:g} s")
        else:
            why = "no flexion-axis solution passed the quality test"
        events.append(self._event("knee-none", f"knee: no knee angle in this recording: {why}", at, "WARN"))

    def _settling(self, k0, n):
        """Knee samples k0..k0+n-1 within heading_settle_s of samples after a heading re-open:
        the relative heading is the old one until the settled refit, and the knee there can be
        tens of degrees off, so it is withheld (NaN) rather than published. None: no such sample."""
        near = [g for g in list(self.reopen_at.values())[-8:] if g < k0 + n and g + self.n_settle > k0]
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
        tt, th, tc, tq, tg = (self._cat(self.th[k], s) for k, s in
                              (("t", ()), ("h", ()), ("c", ()), ("q", (4,)), ("g", (3,))))
        st_, sc, sq, sg = (self._cat(self.sh[k], s) for k, s in (("t", ()), ("c", ()), ("q", (4,)), ("g", (3,))))
        if len(sc) == 0 or len(tt) == 0:
            return None
        # (the searchsorted methods: np.searchsorted's Python layer costs more per live batch)
        i1 = len(tt) if final else int(tc.searchsorted(sc[-1], side="right"))
        if i1 == 0:
            return None
        c = tc[:i1]
        q2 = knee.interp_compiled(sc, sq, c)  # quat.interp
        j = np.minimum(sc.searchsorted(c), len(sc) - 1)  # searchsorted is >= 0 (np.clip's Python layer costs more)
        self.no_shank = knee.unpaired_compiled(sc, st_, c, self.ps.knee_max_shank_gap_s)
        out = (tt[:i1], th[:i1], c, tq[:i1], q2, tg[:i1], sg[j])
        # drop what no later knee sample needs: done thigh samples (none left: an empty list, which
        # the next _cat need not concatenate), shank samples before them
        keep_s = max(0, int(sc.searchsorted(tc[i1 - 1], side="right")) - 2)
        for key, v in zip(("t", "h", "c", "q", "g"), (tt, th, tc, tq, tg)):
            self.th[key] = [v[i1:]] if i1 < len(v) else []
        for key, v in zip(("t", "c", "q", "g"), (st_, sc, sq, sg)):
            self.sh[key] = [v[keep_s:]]
        return out

    def _zero_mark(self, q1, q2, still) -> list:
        """The standing pose: both sensors still for zero_rest_s (the still run may have begun in an
        earlier batch). Returns [(index, "zero", q_thigh run, q_shank run)] or []."""
        nz = max(1, int(round(self.ps.zero_rest_s * self.fs)))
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
        ps = self.ps
        cand = [m[:2] for m in marks if m[0] >= pos]
        if self.next_fit is None:
            hit = np.nonzero(cm[pos:] >= int(round(ps.axis_min_motion_s * self.fs)))[0]
            if len(hit):
                cand.append((pos + int(hit[0]), "first"))
        else:
            cand.append((self.next_fit - k0, "fit"))
            if self.j1 is not None:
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
        self.zero = (knee.mean_quat(mark[2]), knee.mean_quat(mark[3]))
        self.zero_final = True
        self.still_q1 = self.still_q2 = np.zeros((0, 4))
        events.append(Event("knee-standing-pose", f"knee: standing pose found at {at[1]:.1f} s (thigh clock)",
                            time_s=float(at[0]), device_time_s=float(at[1]), sensor_id=self.thigh_id))

    def _refit(self, kind, k, at, events):
        """At knee sample k: an axis fit (first / fit) or a relative-heading refit (delta, settled)."""
        if kind in ("first", "fit"):
            taken = self._fit_axis(at, events)
            retry = self.j1 is None and not taken  # a first solution failed the quality test: try again soon
            self.next_fit = k + max(1, int(round((self.ps.axis_retry_s if retry else self.ps.axis_refit_s) * self.fs)))
            if taken and not self.zero_final and not self.no_zero_said:
                self.no_zero_said = True
                events.append(self._event("knee-no-standing-pose", "knee: no standing pose found yet (both sensors "
                                          f"still for {self.ps.zero_rest_s:g} s): no knee until one is", at, "WARN"))
        else:
            if kind == "settled":
                self.reopen_c = self.reopens.pop(0)
            self._fit_delta()
        # after a re-open, refit again 1 s later, on more pairs since it
        dn = max(1, int(round(self.ps.heading_refit_s * self.fs)))
        self.next_delta = k + (max(1, int(round(self.fs))) if kind == "settled" else dn)

    def _fill(self, z1, z2, delta, delta0, axes, a, b):
        """Samples a..b-1 use the state in force now; no axis (no value) while the zero is only the
        provisional one, so no angle is published against a standing pose not seen."""
        z1[a:b], z2[a:b] = self.zero
        delta[a:b], delta0[a:b] = self.delta, self.delta0
        if self.j1 is not None and self.zero_final:
            axes[a:b] = self.j1

    def _add_pairs(self, g1, g2, q1, q2, c):
        """Keep the last axis_window_s of (thigh gyro, shank gyro, q_thigh, q_shank) pairs, with their
        common time c."""
        self.pairs.add(g1, g2, q1, q2, c)

    def _fit_delta(self):
        """Relative heading from the last heading_refit_s of gait pairs, none from before the latest
        heading re-open."""
        g1, g2, q1, q2 = self.pairs.last(max(1, int(round(self.ps.heading_refit_s * self.fs / self.stride))),
                                         since_s=self.reopen_c)
        mv = np.maximum(np.linalg.norm(g1, axis=1), np.linalg.norm(g2, axis=1)) > 30.0
        if mv.sum() >= 10 and self.ps.align_relative_heading:
            self.delta, self.delta0, self.flip = knee.heading_offsets(q1[mv], q2[mv], self.j1, self.j2,
                                                                      self.zero, self.flip)

    def _fit_axis(self, at, events) -> bool:
        """An axis fit on the kept pairs: the gyro hinge fit, its thigh axis refined on the
        orientations, the relative heading, the flexion sign. A first solution is taken only if
        it passes the quality test (hinge residual, strides); a later one that moves the angle
        by more than ``knee_change_event_deg`` is an event. Returns whether it was taken."""
        g1, g2, q1, q2 = self.pairs.last()
        r = segment.fit_hinge_axes(g1, g2, self.j1, self.j2)
        if r is None:
            return False
        j1, j2, resid = r
        strides = segment.count_strides(g2, self.fs / self.stride)
        first = self.j1 is None
        if first and (resid > self.ps.knee_max_residual_dps or strides < self.ps.knee_min_strides):
            events.append(self._event("knee-axis-rejected", f"knee: flexion-axis fit not used yet (hinge residual "
                                      f"{resid:.1f} deg/s, limit {self.ps.knee_max_residual_dps:g}; {strides} strides, "
                                      f"{self.ps.knee_min_strides} needed); no knee until one passes", at, "WARN"))
            return False
        old = (self.j1, self.j2, self.delta, self.delta0, self.flip)
        self.j1, self.j2 = j1, j2
        self.flip = None  # new axes: choose the relative-heading branch afresh
        self._fit_delta()
        self._refine_thigh_axis()
        recent = max(1, int(round(2 * self.ps.heading_refit_s * self.fs / self.stride)))  # pairs in today's frames
        q1r, q2r = q1[-recent:], q2[-recent:]
        q_rel, q_rel0 = knee.relative_pair(q1r, q2r, self.zero[0], self.zero[1], self.delta, self.delta0)
        j1 = self.j1
        self.j1 = knee.orient_axis(q_rel, q_rel0, j1)
        if float(np.dot(self.j1, j1)) < 0:
            self.flip = None  # j1 flipped: so does the branch
            self._fit_delta()
        if first:
            events.append(self._event("knee-axis", f"knee: flexion axis estimated (hinge residual {resid:.1f} deg/s, "
                                      f"{strides} strides, relative heading {np.degrees(self.delta):.1f} deg)", at))
        else:
            self._change_event(old, q1r, q2r, resid, strides, at, events)
        return True

    def _refine_thigh_axis(self):
        """segment.refine_thigh_axis on the gait pairs since the latest heading re-open (one
        relative heading holds across them), then the relative heading again."""
        g1, g2, q1, q2 = self.pairs.last(since_s=self.reopen_c)
        mv = np.maximum(np.linalg.norm(g1, axis=1), np.linalg.norm(g2, axis=1)) > 30.0
        if mv.sum() < 200:
            return
        j2 = -self.j2 if self.flip else self.j2  # the sign for which Rz(delta) R2 j2 is R1 j1
        self.j1 = segment.refine_thigh_axis(q1[mv], q2[mv], self.j1, j2, self.delta)
        self.flip = None
        self._fit_delta()

    def _change_event(self, old, q1, q2, resid, strides, at, events):
        """An event when the new solution moves the recent knee angles by more than knee_change_event_deg."""
        j1o, _, do, d0o, _ = old
        if j1o is None or not len(q1):
            return
        before = knee.flexion_deg(*knee.relative_pair(q1, q2, self.zero[0], self.zero[1], do, d0o), j1o)
        after = knee.flexion_deg(*knee.relative_pair(q1, q2, self.zero[0], self.zero[1], self.delta, self.delta0), self.j1)
        change = float(np.sqrt(np.mean((after - before) ** 2)))
        if change > self.ps.knee_change_event_deg:
            events.append(self._event("knee-solution-changed", f"knee: new flexion-axis solution moves the angle by "
                                      f"{change:.1f} deg RMS over the last {2 * self.ps.heading_refit_s:g} s (hinge "
                                      f"residual {resid:.1f} deg/s, {strides} strides)", at, "WARN"))

    def _event(self, kind, text, at, level="INFO") -> Event:
        return Event(kind, text, level, self.thigh_id, float(at[0]), float(at[1]))

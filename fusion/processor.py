"""The online pipeline after the decoder: calibrate -> orient -> align clocks -> knee.

``gyromag process``, live view and replay all drive this one class, so they show the same
numbers. Quaternions are scalar-first (w, x, y, z), sensor-to-ENU (see orientation.py).

Determinism: every output value depends only on the samples (in per-sensor order), never on how
they were split into batches. What makes that so:
- calibrator and orientation filter are per-sample online loops whose state carries over;
- the online calibrator's parameters are taken up at fixed chunk boundaries (``calib_chunk_s``
  of that sensor's samples): each chunk's raw field is corrected with the parameters at the end
  of the previous chunk once they have converged (the raw field before), and the heading is
  re-opened where the first converged parameters take over;
- each sensor's clock fit is refreshed at every multiple of ``clock_refit_s`` of host time, from
  its own samples before that point; every sample gets its common time from the fit then in force;
- the knee at a thigh sample is computed once the shank has reached that common time (or at
  ``finish``, clamped to the shank's last sample), and the flexion axis is refitted on a schedule
  in thigh-knee sample counts from the pairs before that point.

Knee before the axis is known: NaN (no estimate) until ``knee.axis_min_motion_s`` of gait has
accumulated and the first axis fit passed its gate (knee_schedule.py); from then on the signed
flexion about the estimated axis. The zero (standing pose) is the mean relative orientation over
the first ``knee.zero_rest_s`` in which both sensors are still; no angle is published before it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from gyromag.acquire.events import INFO, WARN, Event
from gyromag.acquire.samples import DEFAULT_FS_HZ, by_sensor, estimate_fs_hz
from gyromag.calib import apply_calibration
from gyromag.calib.latency import LatencyEstimator, LatencySettings
from gyromag.calib.epochs import (
    BASE,
    REJECTED,
    EpochTracker,
    WindowAccumulator,
    adjust_for_epochs,
    raw_field_norm_uT,
    tracked_windows,
)
from gyromag.calib.result import no_correction
from gyromag.calib.production import ProductionCalibrator, may_be_saturated, saturated
from gyromag.calib.settings import CalibratorSettings, EpochSettings

from . import clock
from .backends import VqfSettings, make_filter
from .knee_schedule import CausalKneeSettings, KneeInput, KneeOutput, KneeSchedule
from .legs import knee_ids
from .orientation import FLAG_MAG_DISTURBED, Settings
from .quat import row_norm

#: field samples with an axis at or beyond this are saturated (calib.settings documents it)
_SATURATION_UT = CalibratorSettings().mag_saturation_uT


_RATE_SAMPLES = 3
"""Samples a sensor without a given rate waits for before its rate is told from them."""


@dataclass
class ProcessorSettings:
    """Pipeline parameters (unit, default). The filter's own are in ``orientation``."""

    orientation: Settings = field(default_factory=Settings)
    """orientation filter settings (orientation.Settings)."""
    fs_hz: float = DEFAULT_FS_HZ
    """nominal sample rate (Hz) of a sensor whose rate is neither given (Processor's fs_hz) nor
    told by its first _RATE_SAMPLES samples (a stream that ends before); the per-sensor schedules
    (calibration chunks, clock refits, the knee's) count samples at this rate. Default 100."""
    max_dt_s: float = 0.5
    """a device-time step beyond this (gap, clock jump) is integrated as 1/fs_hz (s); default 0.5."""
    clock_window_s: float = 1.0
    """lower-envelope window of the clock fit (s); default 1."""
    clock_refit_s: float = 5.0
    """refresh each sensor's clock fit at every multiple of this much host time, the same
    instants for every sensor (fusion.clock.ClockTracker) (s); default 5."""
    device_rate_x: float = 1.0
    """the device clocks run this many times as fast as the host's, which the clock fit assumes
    until its first refit (unitless); default 1 (real sensors: ppm apart); ``live --simulate
    --sim-speed N`` sets N."""
    knee: CausalKneeSettings = field(default_factory=CausalKneeSettings)
    """the causal knee's settings (knee_schedule.CausalKneeSettings)."""
    heading_settle_s: float = 0.3
    """after either sensor's heading is re-opened (its calibration converged), the knee's relative
    heading is refitted this long later and again 1 s after, from the pairs since then only, so the
    knee does not carry the old heading until the regular refit; the knee is withheld (NaN) until
    the first of those refits (s); default 0.3 (the re-opened heading settles within a few field
    samples; each 0.1 s longer adds ~0.5 deg to the knee RMSE of the 15 s around the hand-over on
    the simulated walk)."""
    heading_reopen_sigma_deg: float = 60.0
    """heading std set when the online calibration converges, so the field re-sets it (deg); default 60."""
    calib_chunk_s: float = 1.0
    """the online calibrator's parameters are taken up every this many seconds of a sensor's
    samples (fixed chunks, so batch-independent) (s); default 1."""
    mag_before_converged: bool = True
    """before the online calibration has converged, feed the filter the raw field (True), or use
    the calibrator's field only for the first heading and hold it with the gyro (False); default True."""
    use_magnetometer: bool = True
    """False: 6-axis mode, the heading is the gyro's integral (experiment-2 baseline); default True."""
    disturbance_event_s: float = 1.0
    """report a magnetic disturbance once the field has been rejected this long (s); default 1."""
    mag_latency_s: float = 0.0
    """how far the magnetometer sample lags the gyro sample of the same frame, assumed until the
    data show it (s); default 0. The lag is learnt online from the motion (calib.latency); once
    seen, the learnt one is used. The calibrator gets the gyro delayed by the lag in whole samples,
    and the orientation filter carries the field forward over it (its ``mag_delay_s``, when set,
    overrides both). See fusion/profiles.py for measured devices."""
    filter: str = "vqf"
    """the orientation backend (fusion/backends.py): "vqf" (VQF, online, with our calibration,
    epochs and latency in front) or "ekf" (our quaternion EKF, fusion/orientation.py; experiment 2
    uses it); ``process`` also takes "vqf-offline". Default "vqf", chosen by leave-one-out over
    the twelve BROAD dev trials by category (docs/fusion.md)."""
    vqf: VqfSettings = field(default_factory=VqfSettings)
    """VQF's parameters (fusion/backends.py)."""
    epochs: EpochSettings = field(default_factory=EpochSettings)
    """calibration epochs (calib/epochs.py)."""


@dataclass
class SensorOutput:
    device_time_s: np.ndarray
    host_time_s: np.ndarray
    mag_raw_uT: np.ndarray
    mag_unit: np.ndarray
    q_world_sensor: np.ndarray
    gyro_bias_dps: np.ndarray
    flags: np.ndarray
    common_time_s: np.ndarray
    timeline_s: np.ndarray
    """host receive time, or without host times its stand-in (fusion.clock.host_timeline_s):
    the viewer's host_time timeline (s)."""
    calib: object = None
    heading_reopened_s: float = float("nan")  # common time at which this batch re-opened the heading (NaN: none)
    gyro_dps: np.ndarray | None = None  # the batch's gyro (the knee's hinge fit uses it)
    field_used: np.ndarray | None = None  # (n,3) the calibrated field handed to the filter (NaN: not used)
    mag_delay_s: np.ndarray | None = None  # (n,) the field's latency behind the gyro the filter compensated (s)
    acc_g: np.ndarray | None = None  # (n,3) the batch's accelerometer


@dataclass
class Output:
    sensors: dict = field(default_factory=dict)
    knee: KneeOutput | None = None
    events: list = field(default_factory=list)


def _make_calibrator(fs_hz: float, default_lag_samples: int = 0):
    """calib's production calibrator (``make_calibrator("ekf")``)."""
    from gyromag.calib import make_calibrator

    return make_calibrator("ekf", fs_hz=fs_hz, prior=None, default_lag_samples=default_lag_samples)


class _Sensor:
    """Per-sensor online state: calibrator, filter, clock fit."""

    def __init__(self, sid: int, fs_hz: float, calibration, ps: ProcessorSettings, factory=None, epochs=None,
                 lag_samples: int | None = None, track_epochs: bool = True):
        """epochs: [calib.epochs.Epoch] to apply on top of the fixed ``calibration`` (process's pass 2);
        lag_samples: the magnetometer lag to use throughout (process's pass 2: pass 1's), not learnt."""
        self.sid, self.fs, self.ps = sid, fs_hz, ps
        self.fixed_cal = calibration
        self.epochs = epochs
        self.cal = None
        # the magnetometer's lag behind the gyro: learnt online (calib.latency), one estimate for
        # the calibrator's gyro pairing and the filter's field carry-forward; until it is seen,
        # the device profile's value (ProcessorSettings.mag_latency_s, default 0)
        # the default lag, in whole samples, within the estimator's range of lags
        self.default_lag = min(LatencySettings().max_lag, int(round(ps.mag_latency_s * fs_hz)))
        self.fixed_lag = None if lag_samples is None else min(LatencySettings().max_lag, max(0, int(lag_samples)))
        if calibration is None:
            self.cal = factory(sid, fs_hz) if factory else _make_calibrator(fs_hz, self.default_lag)
        # the production calibrator's own estimator is the one (its results report the lag); this
        # Processor feeds it and hands the calibrator the lags (update(..., lag_samples=...))
        self.latency = self.cal.latency if isinstance(self.cal, ProductionCalibrator) else LatencyEstimator()
        self.chunk = max(1, int(round(ps.calib_chunk_s * fs_hz)))
        self.n_cal = 0
        self.cal_params = None  # converged calibration in force for the current chunk
        self.last_res = None  # the calibrator's result at the last chunk boundary (SensorOutput.calib)
        self.pending_reopen = False
        self.filt = make_filter(ps.filter, fs_hz, ps.orientation, ps.vqf)
        # the windows of evidence for calibration epochs (calib.epochs), kept for process's pass 1
        self.windows = WindowAccumulator(ps.epochs, LatencySettings().max_lag, self.default_lag)
        self.closed_windows: list[np.ndarray] = []
        # causal epochs (live, replay; calib.epochs.EpochTracker) on the base calibration in force:
        # the raw field once it is found already calibrated, or the online calibration once it
        # converges; process's pass 2 applies its offline epochs instead (``epochs``)
        self.tracker = EpochTracker(ps.epochs) if track_epochs and epochs is None else None
        self.t_raw_ok = None  # device time from which the raw field was found already calibrated
        self.raw_base = False  # the base in force is the raw field (no correction)
        self._trusted = False  # a base (raw or calibrated) has been in force: VQF may take the field
        self.t_first_turn = None  # device time of the end of the first window that turned (min_turn_deg)
        self._base_changes: list[tuple] = []  # (device time, matrix, offset) not yet given to the tracker
        self.epoch_now = None  # the tracker's epoch in force (None: the base)
        self.epoch_log: list = []  # (device time, calib.epochs.Epoch) each epoch taking over, for the events
        self.last_t = None
        self.t0_device_s = None  # first device time (the host-time stand-in counts from it)
        self.clock = clock.ClockTracker(ps.clock_refit_s, ps.clock_window_s, ps.device_rate_x)
        self.rej_s = 0.0
        self.lag_event = False
        self.saturation_event = False
        self.absent_event = False

    def calib_result(self):
        return self.fixed_cal if self.cal is None else self.cal.result()

    def _dt(self, t):
        dt = np.empty_like(t)
        dt[0] = t[0] - (t[0] - 1.0 / self.fs if self.last_t is None else self.last_t)
        np.subtract(t[1:], t[:-1], out=dt[1:])
        ok = (dt > 0) & (dt <= self.ps.max_dt_s)
        if np.count_nonzero(ok) < len(dt):  # the usual batch has no gap (count_nonzero: cheaper than .all())
            dt[~ok] = 1.0 / self.fs
        return dt

    def _event(self, kind, text, level, timeline, t, i, fields=None) -> Event:
        """An Event of this sensor at batch index ``i`` (its host timeline and device times)."""
        if not len(t):
            return Event(kind, text, level, self.sid, fields=fields or {})
        return Event(kind, text, level, self.sid, float(timeline[i]), float(t[i]), fields=fields or {})

    def _online_field(self, t, timeline, gyro, mag, lag, events):
        """Run the calibrator in fixed chunks of ``calib_chunk_s`` (counted in this sensor's samples,
        so the boundaries do not depend on the batches). Each chunk's field is corrected with the
        parameters at the end of the previous chunk once they have converged (the raw field
        before, see ``mag_before_converged``). Returns (field, indices where the heading re-opens)."""
        parts = []  # the field of each chunk (the usual live batch: one)
        reopen = []
        i = 0
        while i < len(t):
            k = min(len(t), i + self.chunk - self.n_cal % self.chunk)
            if self.cal_params is not None:
                parts.append(apply_calibration(self.cal_params, mag[i:k], normalize=False))
            elif self.ps.mag_before_converged or self.n_cal == 0:
                parts.append(mag[i:k])  # first heading (and, by default, the heading until convergence)
            else:
                parts.append(np.full((k - i, 3), np.nan))
            if isinstance(self.cal, ProductionCalibrator):
                self.cal.update(t[i:k], gyro[i:k], mag[i:k], lag_samples=lag[i:k])
            else:
                self.cal.update(t[i:k], gyro[i:k], mag[i:k])
            self.n_cal += k - i
            if self.n_cal % self.chunk == 0:
                res = self.last_res = self.cal.result()
                raw_ok = self.t_raw_ok is not None and self.t_raw_ok < t[k - 1]
                if res.converged:
                    if self.cal_params is None or (self.raw_base and not raw_ok):
                        at = res.converged_at_s if res.converged_at_s is not None else float(t[k - 1])
                        events.append(self._event("calibration-converged", f"sensor {self.sid}: calibration "
                                                  f"converged at {at:.1f} s (sensor clock)", INFO, timeline, t, k - 1))
                    if raw_ok:  # the raw field is already calibrated: it stays (calib.epochs.choose_base)
                        self._set_raw_base(t, k, reopen, timeline, events)
                    else:
                        if self.cal_params is None or self.raw_base:
                            reopen.append(k)
                            self._base_changes.append((float(t[k - 1]), res.matrix, res.offset, True))
                        else:
                            self._base_changes.append((float(t[k - 1]), res.matrix, res.offset, False))
                        self.raw_base = False
                        self.cal_params = res
                elif raw_ok:
                    self._set_raw_base(t, k, reopen, timeline, events)
            i = k
        if len(parts) == 1:
            return parts[0], reopen
        return (np.concatenate(parts) if parts else np.empty_like(mag)), reopen

    def _untrusted(self, t, reopen: list) -> np.ndarray | None:
        """The batch's samples VQF must not take: a raw field before any base is in force (before the
        first re-open of this batch, or all of it), once the sensor has turned (at rest a raw field
        sets the first heading well; in motion only a field found calibrated is followed). None: none
        (and always for the EKF, whose consistency figure, eq. M3, keeps an uncalibrated field out
        of fast motion itself)."""
        if self.ps.filter == "ekf" or self._trusted or self.t_first_turn is None:
            return None
        n = reopen[0] if reopen else (len(t) if self.cal_params is None else 0)
        if reopen:
            self._trusted = True
        mask = np.zeros(len(t), dtype=bool)
        mask[:n] = t[:n] > self.t_first_turn
        return mask if mask.any() else None

    def _set_raw_base(self, t, k, reopen, timeline, events) -> None:
        """From sample k on, the raw field is the base (no correction): it was found already calibrated."""
        if self.raw_base:
            return
        self.raw_base = True
        F = raw_field_norm_uT(self.tracker._raw) if self.tracker is not None else float("nan")
        self.cal_params = no_correction(F if F > 0 else None, method="none", converged=True)
        reopen.append(k)
        self._base_changes.append((float(t[k - 1]), self.cal_params.matrix, self.cal_params.offset, True))
        events.append(self._event("calibration-base", f"sensor {self.sid}: the raw field is already calibrated (it "
                                  "agrees with the gyro); no correction applied", INFO, timeline, t, k - 1))

    def _raw_check(self, closed: np.ndarray) -> None:
        """The raw field's consistency on the windows as they close (a latch: once found calibrated);
        each window is seen once (EpochTracker.see_raw)."""
        if self.tracker is None or not len(closed):
            return
        if self.t_raw_ok is not None:
            self.tracker.see_raw(closed)
            return
        if self.t_first_turn is None:
            turned = closed[closed["turn_rad"] >= np.radians(self.ps.epochs.min_turn_deg)]
            if len(turned):
                self.t_first_turn = float(turned["t1_s"][0])
        for i in range(len(closed)):
            self.tracker.see_raw(closed[i:i + 1])
            if self.tracker.raw_consistent:
                self.t_raw_ok = float(closed["t1_s"][i])
                self.tracker.see_raw(closed[i + 1:])
                return

    def _track_epochs(self, t, closed, m_used, timeline, events):
        """The tracker fed the closed windows (the base changes put between them in time order), and
        the field moved to the epoch in force at each sample (NaN in a rejected one)."""
        if self.tracker is None:
            return m_used
        changes = []  # (device time from which, epoch)
        bases = self._base_changes
        for w in closed:
            while bases and bases[0][0] < w["t1_s"]:
                tb, W, B, fresh = bases.pop(0)
                if fresh or self.tracker.matrix is None:
                    self.tracker.set_base(W, B, tb)
                    changes.append((tb, None))
                else:
                    self.tracker.matrix, self.tracker.offset = np.asarray(W, float), np.asarray(B, float)
            changes += self.tracker.add(w[None])
        for tb, W, B, fresh in bases:  # changes after the last window
            if fresh or self.tracker.matrix is None:
                self.tracker.set_base(W, B, tb)
                changes.append((tb, None))
            else:
                self.tracker.matrix, self.tracker.offset = np.asarray(W, float), np.asarray(B, float)
        self._base_changes = []
        if not changes and (self.epoch_now is None or self.epoch_now.kind == BASE):
            return m_used
        out = np.array(m_used, copy=True)
        W = self.tracker.matrix
        cuts = [0] + [int(np.searchsorted(t, tc, side="right")) for tc, _ in changes] + [len(t)]
        for j, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
            if j > 0:
                tc, e = changes[j - 1]
                self.epoch_now = e
                if e is not None:
                    self.epoch_log.append((tc, e))
                    events.append(self._event("calibration-epoch", f"sensor {self.sid}: {e.describe()}", INFO,
                                              timeline, t, min(a, len(t) - 1)))
            e = self.epoch_now
            if e is None or e.kind == BASE or b <= a:
                continue
            if e.kind == REJECTED:
                out[a:b] = np.nan
            else:
                out[a:b] -= W @ e.change_uT
        return out

    def update(self, s: np.ndarray, events: list) -> SensorOutput:
        """One batch of this sensor: the usable field, its latency, the calibrated field, the
        filter, the disturbance events and the common time."""
        t = s["device_time_s"].astype(np.float64)
        gyro = s["gyro_dps"].astype(np.float64)
        mag_raw = s["mag_uT"].astype(np.float64)
        host = s["host_time_s"].astype(np.float64)
        if self.t0_device_s is None and len(t):
            self.t0_device_s = float(t[0])
        timeline = clock.host_timeline_s(t, host, self.t0_device_s)
        mag = self._usable_field(mag_raw, timeline, t, events)
        lag = self._latency(t, timeline, gyro, mag, events)
        closed = self.windows.update(t, gyro, mag, s["acc_g"], lag)
        if len(closed):
            self.closed_windows.append(closed)
            if self.tracker is not None:  # their pseudo-inverses worked out once, for both of the tracker's tests
                closed = tracked_windows(closed, self.ps.epochs)
        self._raw_check(closed)
        # the first sample of this batch whose field is calibrated (len(t): none)
        calibrated_from = 0 if self.cal is None or self.cal_params is not None else len(t)
        if self.cal is not None:
            m_shown, reopen = self._online_field(t, timeline, gyro, mag, lag, events)
            untrusted = self._untrusted(t, reopen)
            m_used = self._track_epochs(t, closed, m_shown, timeline, events)
            if untrusted is not None:  # VQF follows a raw field it cannot know to be uncalibrated: none until trusted
                m_used = np.array(m_used, copy=True) if m_used is m_shown else m_used
                m_used[untrusted] = np.nan
            if reopen and calibrated_from:
                calibrated_from = reopen[0]
            # the snapshot taken at the last chunk boundary (a fresh result() every live batch
            # cost ~1.5 % CPU at 2 x 1 kHz); a fresh one before the first boundary
            res = self.last_res if self.last_res is not None else self.cal.result()
        else:
            m_used, reopen = apply_calibration(self.fixed_cal, mag, normalize=False), []
            m_shown = m_used
            if self.epochs:
                m_used = adjust_for_epochs(t, m_used, self.fixed_cal.matrix, self.epochs)
            elif self.tracker is not None:  # --calibration: the base from the first sample
                if self.tracker.matrix is None and len(t):
                    self._base_changes.append((float(t[0]) - 1.0, self.fixed_cal.matrix, self.fixed_cal.offset, True))
                m_used = self._track_epochs(t, closed, m_used, timeline, events)
            res = self.fixed_cal
        # the field shown (the viewer's sphere): the calibrated one, also where the filter does not take it
        m_unit = m_shown / row_norm(m_shown, keepdims=True)
        if not self.ps.use_magnetometer:
            m_used = np.full_like(mag, np.nan)
        dt = self._dt(t)
        delay_s = np.where(lag >= 0, lag, self.default_lag) / self.fs if self.ps.orientation.mag_delay_s == 0 \
            else np.full(len(t), self.ps.orientation.mag_delay_s)
        q, bias, flags, reopened = self._filter(s["acc_g"], gyro, m_used, dt, delay_s, reopen)
        if len(t):
            self.last_t = float(t[-1])
        self._disturbance_events(flags, dt, timeline, t, calibrated_from, events)
        common = self.clock.common_time(t, host) if len(t) else np.zeros(0)
        return SensorOutput(t, host, mag_raw, m_unit, q, bias, flags, common, timeline, res,
                            float(common[reopened[-1]]) if reopened else float("nan"), gyro, m_used, delay_s,
                            s["acc_g"])

    def finish_windows(self) -> np.ndarray:
        """Every window of evidence this sensor closed (calib.epochs.WINDOW_DTYPE), the open one too
        (end of the stream)."""
        last = self.windows.finish()
        if len(last):
            self.closed_windows.append(last)
        if not self.closed_windows:
            return np.zeros(0, WindowAccumulator.dtype)
        return np.concatenate(self.closed_windows)

    def _usable_field(self, mag, timeline, t, events):
        """A field sample at full scale has no direction, and one that reads exactly 0 on every axis
        comes from no magnetometer (a 6-axis sensor, or one that failed: no real field reads 0
        to within 0.15 uT on three axes at once): both NaN (not used), with one event each. A
        sensor whose every field sample is absent runs 6-axis (the gyro's heading), and the knee
        takes its relative heading from the joint (knee.heading_offsets)."""
        absent = ~mag.any(axis=1)
        if np.count_nonzero(absent):
            mag = mag.copy()
            mag[absent] = np.nan
            if not self.absent_event:
                self.absent_event = True
                events.append(self._event(
                    "magnetometer-absent", f"sensor {self.sid}: no magnetometer data (the field reads 0): heading from "
                    "the gyro alone (6-axis); the knee takes its relative heading from the joint", WARN,
                    timeline, t, int(np.argmax(absent))))
        if not may_be_saturated(mag, _SATURATION_UT):  # the usual batch
            return mag
        clipped = saturated(mag, _SATURATION_UT)
        if clipped.any():
            mag = mag.copy()
            mag[clipped] = np.nan
            if not self.saturation_event:
                self.saturation_event = True
                events.append(self._event(
                    "magnetometer-saturated", f"sensor {self.sid}: magnetometer at its full scale ({_SATURATION_UT:.0f} "
                    "uT): a magnet too close to the sensor; those field samples are not used", WARN,
                    timeline, t, int(np.argmax(clipped))))
        return mag

    def _latency(self, t, timeline, gyro, mag, events):
        """The magnetometer lag in force at each sample (-1: not seen yet), with one event once seen."""
        lag = self.latency.update(t, gyro, mag)
        if self.fixed_lag is not None:  # process's pass 2: the lag pass 1 learnt, from the first sample
            lag = np.full(len(t), self.fixed_lag, dtype=np.int64)
            self.lag_event = True
        if not self.lag_event and self.latency.seen:
            self.lag_event = True
            events.append(self._event(
                "magnetometer-latency", f"sensor {self.sid}: magnetometer latency {self.latency.lag_samples:.1f} "
                f"samples ({1e3 * self.latency.lag_samples / self.fs:.1f} ms) behind the gyro, learnt from the motion",
                INFO, timeline, t, len(t) - 1, {"latency_ms": 1e3 * self.latency.lag_samples / self.fs}))
        return lag

    def _filter(self, acc, gyro, m_used, dt, delay_s, reopen):
        """The orientation filter over the batch, its heading re-opened where the calibration took over.
        Returns (q, bias, flags, the indices where the heading was re-opened)."""
        n = len(dt)
        if not reopen and not self.pending_reopen:  # the usual batch: one stretch
            return (*self.filt.update(acc, gyro, m_used, dt, delay_s), [])
        if self.pending_reopen:
            reopen = [0] + reopen
            self.pending_reopen = False
        parts = []
        reopened = []
        cuts = [0] + [r for r in reopen if 0 < r < n] + [n]
        for j, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
            if j > 0 or (reopen and reopen[0] == 0):
                self.filt.reopen_heading(self.ps.heading_reopen_sigma_deg)
                reopened.append(a)
            if b > a:
                parts.append(self.filt.update(acc[a:b], gyro[a:b], m_used[a:b], dt[a:b], delay_s[a:b]))
        if reopen and reopen[-1] == n:
            self.pending_reopen = True
        if len(parts) == 1:
            return (*parts[0], reopened)
        return (np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 4)),
                np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 3)),
                np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, np.uint8), reopened)

    def _disturbance_events(self, flags, dt, timeline, t, calibrated_from, events):
        """One event once the field has been rejected for ``disturbance_event_s`` without a break:
        a magnetic disturbance once the field is calibrated; before that, a rejection says only
        that the raw field disagrees with the heading (after a turn, say), so it is named so."""
        disturbed = flags & FLAG_MAG_DISTURBED
        if not np.count_nonzero(disturbed):  # the usual batch: no rejected field sample
            self.rej_s = 0.0
            return
        rej_s, limit_s = self.rej_s, self.ps.disturbance_event_s  # locals: the loop runs per sample
        for i, (f, d) in enumerate(zip(disturbed.tolist(), dt.tolist())):
            if not f:
                rej_s = 0.0
                continue
            before, rej_s = rej_s, rej_s + d
            if before < limit_s <= rej_s:
                events.append(self._rejection_event(timeline, t, i, i >= calibrated_from))
        self.rej_s = rej_s

    def _rejection_event(self, timeline, t, i, calibrated: bool) -> Event:
        if calibrated:
            return self._event("magnetic-disturbance", f"sensor {self.sid}: magnetic disturbance, field rejected",
                               WARN, timeline, t, i)
        return self._event("field-rejected-uncalibrated", f"sensor {self.sid}: raw field rejected for "
                           f"{self.ps.disturbance_event_s:g} s before the calibration converged (it disagrees "
                           "with the heading; not necessarily a disturbance)", INFO, timeline, t, i)


class Processor:
    """The online pipeline. ``update`` with every batch of decoded samples (any sensors, arrival
    order); ``finish`` once at the end of the stream."""

    def __init__(self, calibration: dict | None = None, thigh_id: int | None = None,
                 shank_id: int | None = None, fs_hz: float | dict | None = None,
                 settings: ProcessorSettings | None = None, calibrator_factory=None, threads: int = 1,
                 knee: bool = True, knee_start_device_s: float = -np.inf, epochs: dict | None = None,
                 lag_samples: dict | None = None, track_epochs: bool = True):
        """calibration: {sid: CalibrationResult} to apply, or None to calibrate online with
        ``calibrator_factory(sid, fs_hz)`` (default calib.make_calibrator("ekf")).
        epochs: {sid: [calib.epochs.Epoch]} applied on top of ``calibration`` (process's pass 2);
        lag_samples: {sid: the magnetometer lag in samples} used throughout instead of learnt;
        track_epochs: find calibration epochs causally (calib.epochs.EpochTracker) where ``epochs``
        gives none (False: process's pass 1, which only calibrates).
        fs_hz: nominal rate (one value or {sid: Hz}); a sensor without one: from the median device-time
        step of its first samples (held over batches until there are 3; ProcessorSettings.fs_hz if
        the stream ends before).
        threads: run the sensors of a batch in up to this many threads (their compiled loops
        release the GIL); worth it for large batches (``process``), not for 50 ms live batches.
        The output is the same for any value; call ``close`` (or ``finish``) to stop them.
        knee: False computes no knee (the sensors only).
        knee_start_device_s: the knee uses thigh samples from this thigh device time on (s);
        +inf holds it until ``start_knee`` (a session that calibrates before the sensors are
        strapped on)."""
        self.factory = calibrator_factory
        self.settings = settings or ProcessorSettings()
        self.calibration = calibration
        self.thigh_id, self.shank_id = thigh_id, shank_id
        self.fs_hz = fs_hz
        self.sensors: dict[int, _Sensor] = {}
        self._knee: KneeSchedule | None = None
        self._knee_enabled = knee
        self._knee_start_device_s = float(knee_start_device_s)
        self._pending = {}  # sid -> [SensorOutput] not yet given to the knee
        self._early: dict[int, np.ndarray] = {}  # sid -> samples of a new sensor held until its rate can be told
        self._finished = False
        self._threads = max(1, int(threads))
        self._pool = None
        self._epochs = epochs or {}
        self._lags = lag_samples or {}
        self._track_epochs = track_epochs

    def _given_fs(self, sid) -> float | None:
        given = self.fs_hz.get(sid) if isinstance(self.fs_hz, dict) else self.fs_hz
        return float(given) if given else None

    def _fs(self, sid, first=None):
        """Sensor ``sid``'s rate: as given, else from its first samples ``first`` (the median step
        of their device times: live from a port whose device-info frame was not seen yet), else
        settings.fs_hz."""
        given = self._given_fs(sid)
        if given:
            return given
        if first is not None and len(first) >= _RATE_SAMPLES:  # to whole Hz, as a device-info frame tells it
            return float(max(1, round(estimate_fs_hz(first["device_time_s"], self.settings.fs_hz))))
        return float(self.settings.fs_hz)

    def _until_rate_known(self, split: dict) -> dict:
        """A new sensor without a given rate waits until it has _RATE_SAMPLES samples to tell the
        rate from: fewer (a live session's first drain can catch one or two) are held over to
        the next batch, and processed at the default rate by ``finish`` if no more come."""
        out = {}
        for sid, s in split.items():
            if sid in self.sensors or self._given_fs(sid):
                out[sid] = s
                continue
            held = self._early.pop(sid, None)
            s = s if held is None else np.concatenate((held, s))
            if len(s) >= _RATE_SAMPLES:
                out[sid] = s
            else:
                self._early[sid] = s
        return out

    def _sensor(self, sid, first=None) -> _Sensor:
        if sid not in self.sensors:
            cal = None
            if self.calibration is not None:
                cal = self.calibration.get(sid)
                if cal is None:
                    from gyromag.acquire.errors import UserError

                    raise UserError(f"the calibration has no entry for sensor {sid}; "
                                    f"recalibrate or process without --calibration")
            self.sensors[sid] = _Sensor(sid, self._fs(sid, first), cal, self.settings, self.factory,
                                        self._epochs.get(sid), self._lags.get(sid), self._track_epochs)
        return self.sensors[sid]

    def _knee_ids(self):
        """Thigh and shank among the sensors seen, by the one rule (fusion.legs.knee_ids)."""
        return knee_ids(self.sensors, self.thigh_id, self.shank_id)

    def update(self, samples: np.ndarray | dict) -> Output:
        """Process one batch; returns this batch's per-sensor outputs, new knee samples and events.
        ``samples``: a sample table (any sensors, arrival order), or {sensor id: table} already
        split by sensor (the live rings are per sensor).

        With ``threads`` > 1 the knee of the previous batches is computed while the sensor threads
        run this one, so the knee samples (and knee events) come one batch later; their values
        are the same (``finish`` flushes the rest)."""
        out = Output()
        knee_events: list = []
        knee_done = False
        if samples is not None and len(samples):
            split = samples if isinstance(samples, dict) else by_sensor(samples)
            if self._early or any(sid not in self.sensors for sid in split):
                split = self._until_rate_known(split)
            groups = [(sid, self._sensor(sid, split[sid]), split[sid]) for sid in sorted(split)]
            events = [[] for _ in groups]  # per sensor, merged in sensor order: same for any threads
            if self._threads > 1 and len(groups) > 1:
                if self._pool is None:
                    from concurrent.futures import ThreadPoolExecutor

                    self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix="gyromag-sensor")
                futs = [self._pool.submit(sen.update, s, ev) for (_, sen, s), ev in zip(groups, events)]
                out.knee = self._run_knee(False, knee_events)  # the previous batches', meanwhile
                knee_done = True
                outs = [f.result() for f in futs]
            else:
                outs = [sen.update(s, ev) for (_, sen, s), ev in zip(groups, events)]
            for (sid, _, s), o, ev in zip(groups, outs, events):
                out.events += ev
                out.sensors[sid] = o
                self._pending.setdefault(sid, []).append(o)
        if not knee_done:
            out.knee = self._run_knee(False, knee_events)
        out.events += knee_events
        return out

    def close(self) -> None:
        """Stop the sensor threads (if any); the Processor can still be used single-threaded."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _run_knee(self, final: bool, events: list):
        th, sh = self._knee_ids()
        if not self._knee_enabled:
            self._pending = {}
            return None
        if th is None or sh is None or th not in self.sensors or sh not in self.sensors:
            return None
        if self._knee is None:
            self._knee = KneeSchedule(self.sensors[th].fs, self.settings.knee, self.settings.heading_settle_s, th,
                                      self._knee_start_device_s)
        for sid, lst in list(self._pending.items()):
            for o in lst:
                if sid == th:
                    self._knee.push(KneeInput.of(o), None)
                elif sid == sh:
                    self._knee.push(None, KneeInput.of(o))
        self._pending = {}
        return self._knee.run(final, events)

    def start_knee(self, thigh_device_time_s: float) -> None:
        """The sensors are on the leg from ``thigh_device_time_s`` (the thigh's device clock, s): the
        knee starts afresh there (its standing zero, axis and heading fits use no earlier
        samples). Call it before the batch that holds that time, so the same samples are used
        whatever the batching."""
        self._knee_start_device_s = float(thigh_device_time_s)
        self._knee = None

    def finish(self) -> Output:
        """End of stream: flush the knee samples still waiting for the shank."""
        out = Output()
        if self._early:  # sensors that never had _RATE_SAMPLES samples: at the default rate
            early, self._early = self._early, {}
            for sid in sorted(early):
                out.sensors[sid] = self._sensor(sid).update(early[sid], out.events)
                self._pending.setdefault(sid, []).append(out.sensors[sid])
        out.knee = self._run_knee(True, out.events)
        self.close()
        return out

    def calibrations(self) -> dict:
        """The calibration in use per sensor now ({sid: CalibrationResult})."""
        return {sid: s.calib_result() for sid, s in self.sensors.items()}

"""Logging the pipeline's output to rerun, batch by batch (docs/viewer.md explains the costs).

``RerunSink.log_output`` is called by the processing loop once per batch (live: every drain of
the rings; replay: every batch of data time). Everything per sample (norms, the plane and
sphere points, the orientation; decimated to ``max_points_hz``) is sent as columns, one row per
sample, in one record batch per sensor per flush, and computed at the flush from the buffered
batches; the knee likewise. Calibration parameters, fitted ellipses, the field vector and
health at most every ``slow_period_s``. A live viewer (no flush period) gets the time series
(|M| / |m|, knee) every batch, one chunk per entity (``columns.send_chunk``); the point clouds
and the pose as one ``rr.log`` row per entity with the batches at least ``points_period_s``
apart (every batch of one port; see ``_send_points``); the health rows as they come (5 Hz); the
slow rows as columns every ``viewer_slow_flush_s`` (1 s).
Every rerun chunk costs CPU on the way to a viewer, so what is for the eye is sent seldom.
Never one ``rr.log`` per sample. Which rows are logged depends
only on the data (device and host times), so the same input batches give the same logged data
(tests/test_viz_replay.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import rerun as rr
from gyromag.acquire.events import Event
from gyromag.calib import apply_calibration
from rerun_bindings import reset_time, set_time_duration_nanos

from . import entities as E
from . import geometry as geo
from .columns import (
    ARROWS3D,
    CLASS_IDS2D,
    POINTS2D,
    POINTS3D,
    QUATERNION,
    SCALARS,
    STRIPS2D,
    ColumnBatch,
    log_row,
    send_chunk,
)
from .health import LatencyStats

RAW_COLOR = (255, 140, 0)  # orange
CORRECTED_COLOR = (30, 144, 255)  # blue
FIT_COLOR = (220, 30, 30)  # red
UNIT_COLOR = (160, 160, 160)  # grey
AXIS_COLORS = ((230, 60, 60), (60, 200, 60), (70, 110, 255))  # x/E red, y/N green, z/U blue


@dataclass
class SinkSettings:
    """What the sink logs and how often."""

    raw_scale_uT: float = 50.0
    """Raw field M is drawn divided by this (uT), so raw and corrected share the planes' axes. Default 50."""
    max_points_hz: float = 200.0
    """Per-sample entities are decimated to at most this rate per sensor (Hz, by device time). Default 200."""
    slow_period_s: float = 0.2
    """Calibration parameters, fitted ellipses, field vector and health: at most one row per this (s). Default 0.2."""
    fit_points: int = 97
    """Points per fitted-ellipse outline. Default 97."""
    points_period_s: float = 0.035
    """Live viewer (flush_period_s 0): the point clouds, sphere points and pose go out with a batch
    whose last sample is at least this much host time (s) after the last one sent, the time series
    with every batch. Under the viewer's 50 ms reader coalesce time
    (``viz.pipeline.VIEWER_READER_COALESCE_S``), with room for the batches' jitter: they go with
    every batch (20 Hz, the rate they may drop to, no added wait) and with about every other batch
    when two ports' readers wake the processing thread in turn, so never more than ~29 Hz: they
    are for the eye. Default 0.035."""
    flush_period_s: float = 0.0
    """Rows are buffered and sent when they span this much host time (s). 0 = send every batch
    (live viewer: lowest latency); about 1 s for files and fast replay, where fewer, larger
    chunks make much smaller .rrd files (each rerun chunk carries about 1 KB of schema). Default 0."""
    viewer_slow_flush_s: float = 1.0
    """Live viewer (flush_period_s 0): the slow rows (calibration parameters, fitted ellipses, field
    vector; every slow_period_s) are buffered and sent as columns once per this much host time (s),
    so each of those entities makes one rerun chunk a second instead of five (every chunk costs
    about 0.1 ms of CPU on the way to a viewer). The health rows are sent as they come. 0 = the
    slow rows too. Default 1.0."""


class _Group:
    """Buffered rows of entities that share one time index (sent as one record batch)."""

    def __init__(self, timelines: tuple[str, ...]) -> None:
        self.timelines = timelines
        self.times: dict[str, list[np.ndarray]] = {t: [] for t in timelines}
        self.cols: dict[tuple[str, object], list[np.ndarray]] = {}

    def add(self, times: dict[str, np.ndarray], cols: list[tuple[str, object, np.ndarray]]) -> None:
        for t in self.timelines:
            self.times[t].append(np.asarray(times[t], dtype=np.float64))
        for ent, kind, v in cols:
            self.cols.setdefault((ent, kind), []).append(np.asarray(v))

    def send(self, rec: rr.RecordingStream) -> None:
        if not self.times[self.timelines[0]]:
            return
        b = ColumnBatch({t: np.concatenate(v) for t, v in self.times.items()})
        for (ent, kind), parts in self.cols.items():
            b.add(ent, kind, np.concatenate(parts))
        b.send(rec)


class _Decimator:
    """Keeps the first sample in each 1/rate_hz bin of a time axis, across batches (deterministic)."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = float(rate_hz)
        self.last_bin = -math.inf

    def mask(self, t_s: np.ndarray) -> np.ndarray:
        if self.rate_hz <= 0 or t_s.shape[0] == 0:
            return np.ones(t_s.shape[0], dtype=bool)
        b = np.floor(t_s * self.rate_hz)
        prev = np.concatenate(([self.last_bin], b[:-1]))
        keep = b > prev
        # out-of-order times (never from the decoder) fall back to keeping the sample
        keep |= b < prev
        self.last_bin = max(self.last_bin, float(b.max()))
        return keep


class _SensorState:
    def __init__(self, settings: SinkSettings) -> None:
        self.points = _Decimator(settings.max_points_hz)
        # with a flush period: per-batch (host, device, M, m, unit, q) arrays, made into columns at
        # the flush (one pass over a second of samples instead of ~35 numpy calls per batch)
        self.pending: list[tuple[np.ndarray, ...]] = []
        self.outlines: tuple | None = None  # (calibration result, its plane outlines)
        self.last_device_s = math.nan
        self.next_slow_s = -math.inf
        # live viewer: (host, device, raw/scale, m, unit, q) of decimated samples not yet sent
        self.live_points: list[tuple[np.ndarray, ...]] = []
        self.next_points_s = -math.inf


class RerunSink:
    """Logs ``fusion.processor.Output`` batches, health snapshots and events to one RecordingStream."""

    def __init__(self, rec: rr.RecordingStream, settings: SinkSettings | None = None,
                 thigh_id: int | None = None, clock_s=None) -> None:
        self.rec = rec
        #: live: the host-time clock (s since the session start); with it, ``points_latency`` holds
        #: each point's latency from its chunk's read to its rr.log (ms)
        self.clock_s = clock_s
        self.points_latency = LatencyStats(periods=False)
        self.settings = settings or SinkSettings()
        self.thigh_id = thigh_id
        self._sensors: dict[int, _SensorState] = {}
        self._knee = _Decimator(self.settings.max_points_hz)
        self._static_done = False
        self._next_health_s = -math.inf
        self.host_time_s = math.nan  # latest host time seen (events and health are stamped with it)
        self.rows_logged = 0
        self._groups: dict[tuple, _Group] = {}
        self._pending_since_s = math.nan
        # built here, before a live session starts: its first conversion takes rerun-sdk 0.41 ~90 ms
        self._plane_classes = rr.AnnotationContext([
            rr.AnnotationInfo(id=E.RAW_CLASS, label="raw", color=RAW_COLOR),
            rr.AnnotationInfo(id=E.CORRECTED_CLASS, label="corrected", color=CORRECTED_COLOR)])
        #: health entity -> its series names, in the order they first appeared (entities.py)
        self._series: dict[str, list[str]] = {E.LATENCY: list(E.LATENCY_SERIES)}

    def _add(self, key: tuple, times: dict[str, np.ndarray], cols: list) -> None:
        g = self._groups.get(key)
        if g is None:
            g = self._groups[key] = _Group(tuple(times))
        g.add(times, cols)
        self._buffered_since(times[E.HOST_TIME])

    def _buffered_since(self, t_host: np.ndarray) -> None:
        """Rows at host times ``t_host`` are now buffered: the flush period counts from the first."""
        if math.isnan(self._pending_since_s) and len(t_host):
            self._pending_since_s = float(np.min(t_host))

    def flush(self, force: bool = False) -> bool:
        """Send the buffered rows if they span flush_period_s (or ``force``); True if anything was sent."""
        if not self._groups and not any(st.pending for st in self._sensors.values()):
            return False
        period = self.settings.flush_period_s if self.settings.flush_period_s > 0 else self.settings.viewer_slow_flush_s
        if (not force and period > 0 and not math.isnan(self._pending_since_s)
                and self.host_time_s - self._pending_since_s < period):
            return False
        self._columns_from_pending()
        for g in self._groups.values():
            g.send(self.rec)
        self._groups = {}
        self._pending_since_s = math.nan
        return True

    # -- static ---------------------------------------------------------------------------
    def log_static(self) -> None:
        """Called once before the first batch: unit circle, unit sphere, knee and health styling."""
        if self._static_done:
            return
        self._static_done = True
        rec = self.rec
        rec.log(E.UNIT_CIRCLE, rr.LineStrips2D([geo.circle()], colors=[UNIT_COLOR], radii=rr.Radius.ui_points(1.0)), static=True)
        rec.log(E.UNIT_SPHERE, rr.LineStrips3D(geo.sphere_wireframe(), colors=[UNIT_COLOR], radii=rr.Radius.ui_points(0.5)), static=True)
        rec.log(E.KNEE, rr.SeriesLines(names=["knee flexion (deg)"], colors=[(200, 60, 200)]), static=True)
        rec.log(E.LATENCY, rr.SeriesLines(names=list(E.LATENCY_SERIES), widths=[1.0, 2.0, 1.0]), static=True)

    def _log_sensor_static(self, sid: int) -> None:
        rec = self.rec
        pts = rr.Radius.ui_points(1.5)
        rec.log(E.plane_classes(sid), self._plane_classes, static=True)
        for p in E.PLANES:
            # the class labels name the points on hover, never drawn beside each point
            rec.log(E.plane(sid, p), rr.Points2D.from_fields(radii=pts, show_labels=False), static=True)
            rec.log(E.fit(sid, p), rr.LineStrips2D.from_fields(colors=[FIT_COLOR], radii=rr.Radius.ui_points(1.5)), static=True)
        sp = E.sphere(sid)
        rec.log(f"{sp}/field", rr.Points3D.from_fields(colors=[CORRECTED_COLOR], radii=rr.Radius.ui_points(2.0)), static=True)
        rec.log(f"{sp}/vector", rr.Arrows3D.from_fields(colors=[FIT_COLOR], radii=0.01), static=True)
        rec.log(f"{sp}/world/axes", rr.Arrows3D(vectors=np.eye(3) * 0.8, colors=AXIS_COLORS, labels=["E", "N", "U"], radii=0.008), static=True)
        rec.log(f"{sp}/body", rr.Boxes3D(half_sizes=[[0.3, 0.2, 0.06]], colors=[(200, 200, 200)], labels=[f"sensor {sid}"]), static=True)
        scale = self.settings.raw_scale_uT
        rec.log(E.norm(sid), rr.SeriesLines(names=[f"|M| raw / {scale:g} uT", "|m| corrected"], colors=[RAW_COLOR, CORRECTED_COLOR]), static=True)
        c = E.calib(sid)
        for q, unit in (("G", "uT"), ("B", "uT")):
            for k, ax in enumerate("xyz"):
                col = AXIS_COLORS[k]
                rec.log(f"{c}/{q}/{ax}", rr.SeriesLines(names=[f"{q}{ax} - 1 sigma", f"{q}{ax} ({unit})", f"{q}{ax} + 1 sigma"],
                                                        colors=[col, col, col], widths=[0.5, 2.0, 0.5]), static=True)
        rec.log(f"{c}/state", rr.SeriesLines(names=["converged", "coverage"], colors=[(60, 200, 60), (200, 200, 60)]), static=True)

    def _sensor(self, sid: int) -> _SensorState:
        st = self._sensors.get(sid)
        if st is None:
            self.log_static()
            st = self._sensors[sid] = _SensorState(self.settings)
            self._log_sensor_static(sid)
        return st

    # -- per batch --------------------------------------------------------------------------
    def log_output(self, out) -> None:
        """Called once per processed batch with the Processor's Output."""
        for sid in sorted(out.sensors):
            self._log_sensor(int(sid), out.sensors[sid])
        knee = getattr(out, "knee", None)
        if knee is not None and len(knee.time_s):
            self._log_knee(knee)
        for ev in getattr(out, "events", None) or []:
            self.log_event(ev)
        self.flush()

    def _stamp(self, t_host: float, sid: int | None = None, t_dev: float | None = None) -> None:
        """Set the stream's time for the rr.log rows that follow (only the processing thread logs)."""
        # rerun's own bindings, with rr.set_time's rounding: its Python layer costs a few times the call
        native = self.rec.to_native()
        reset_time(recording=native)
        set_time_duration_nanos(E.HOST_TIME, round(1e9 * float(t_host)), recording=native)
        if sid is not None:
            set_time_duration_nanos(E.device_time(sid), round(1e9 * float(t_dev)), recording=native)

    def _log_sensor(self, sid: int, so) -> None:
        t_dev = np.asarray(so.device_time_s, dtype=np.float64)
        n = t_dev.shape[0]
        st = self._sensor(sid)
        if n == 0:
            return
        t_host = np.asarray(so.timeline_s, dtype=np.float64)
        self.host_time_s = float(t_host[-1]) if math.isnan(self.host_time_s) else max(self.host_time_s, float(t_host[-1]))
        st.last_device_s = float(t_dev[-1])
        res = getattr(so, "calib", None)
        unit_all = np.asarray(so.mag_unit, dtype=np.float64)
        k = st.points.mask(t_dev)  # decimated here, so only the kept samples are converted
        if self.settings.flush_period_s > 0:
            self._buffered_since(t_host)
        if k.any():
            M = np.asarray(so.mag_raw_uT, dtype=np.float64)[k]
            # corrected with the current calibration
            m = apply_calibration(res, M, normalize=False) if res is not None else unit_all[k]
            kept = (t_host[k], t_dev[k], M, m, unit_all[k], np.asarray(so.q_world_sensor, dtype=np.float64)[k])
            if self.settings.flush_period_s > 0:
                st.pending.append(kept)
            else:
                self._log_samples(sid, st, *kept)
        if t_host[-1] >= st.next_slow_s:
            st.next_slow_s = (math.floor(t_host[-1] / self.settings.slow_period_s) + 1) * self.settings.slow_period_s
            self._log_slow(sid, float(t_host[-1]), float(t_dev[-1]), res, unit_all[-1])

    def _slow_buffered(self) -> bool:
        """True if the slow rows are buffered (with a flush period, or the viewer's own)."""
        return self.settings.flush_period_s > 0 or self.settings.viewer_slow_flush_s > 0

    def _columns_from_pending(self) -> None:
        """Flush time: each sensor's buffered batches become its per-sample columns."""
        for sid in sorted(self._sensors):
            st = self._sensors[sid]
            if st.pending:
                parts, st.pending = st.pending, []
                self._log_samples(sid, st, *(np.concatenate(a) for a in zip(*parts)))

    def _log_samples(self, sid: int, st: _SensorState, t_host, t_dev, M, m, unit, q) -> None:
        """The per-sample entities of one sensor's decimated samples (one point / value / pose
        each), which share one time index: columns of one record batch; live viewer: |M| / |m| as
        one chunk now, the points and the pose with the next points send (``_buffer_points``)."""
        raw_s = M / self.settings.raw_scale_uT
        norm = np.stack((np.linalg.norm(raw_s, axis=1), np.linalg.norm(m, axis=1)), axis=1)
        times = {E.HOST_TIME: t_host, E.device_time(sid): t_dev}
        if self.settings.flush_period_s > 0:
            self._add(("samples", sid), times, [(E.norm(sid), SCALARS, norm)] + self._point_cols(sid, raw_s, m, unit, q))
        else:
            send_chunk(self.rec, E.norm(sid), times, SCALARS, norm)
            self._buffer_points(sid, st, t_host, t_dev, raw_s, m, unit, q)
        self.rows_logged += int(t_dev.shape[0])

    @staticmethod
    def _point_cols(sid: int, raw_s, m, unit, q) -> list:
        """Files: the plane points, sphere points and poses of decimated samples, as (entity, kind,
        values) columns with one row per sample; a plane's row holds the sample's raw and
        corrected points (classes RAW_CLASS, CORRECTED_CLASS)."""
        n = raw_s.shape[0]
        classes = np.broadcast_to(np.array([E.RAW_CLASS, E.CORRECTED_CLASS], np.uint16), (n, 2))
        cols = []
        for p in E.PLANES:
            cols.append((E.plane(sid, p), POINTS2D, np.stack((geo.project(raw_s, p), geo.project(m, p)), axis=1)))
            cols.append((E.plane(sid, p), CLASS_IDS2D, classes))
        cols.append((f"{E.sphere(sid)}/field", POINTS3D, unit))
        cols.append((f"{E.sphere(sid)}/world", QUATERNION, geo.conjugate_xyzw(geo.wxyz_to_xyzw(q))))
        return cols

    def _buffer_points(self, sid: int, st: _SensorState, t_host, t_dev, *arrays) -> None:
        """Live viewer: the points and the pose wait until points_period_s of host time has passed
        since the last send (by the data's host times, so the same input sends the same rows)."""
        st.live_points.append((t_host, t_dev, *arrays))
        if t_host[-1] >= st.next_points_s:
            st.next_points_s = float(t_host[-1]) + self.settings.points_period_s
            self._send_points(sid, st)

    def _send_points(self, sid: int, st: _SensorState) -> None:
        """Live viewer: the buffered points as one ``rr.log`` row per entity (all their points,
        stamped with the last sample) and the latest pose. Each row becomes one rerun chunk on the
        way to a viewer (unless rerun's batcher finds two sends in one tick), so this is 5 chunks
        per sensor per send: a plane's raw and corrected points share one row (first the raw, then the
        corrected, told apart by their class ids); columns would make as many chunks."""
        if not st.live_points:
            return
        parts, st.live_points = st.live_points, []
        t_host = np.concatenate([p[0] for p in parts])
        # every raw point, then every corrected one, as float32 (what rerun stores) before projecting:
        # each plane's row is then one contiguous copy
        both = np.concatenate([p[2] for p in parts] + [p[3] for p in parts]).astype(np.float32)
        unit = np.concatenate([p[4] for p in parts]).astype(np.float32)
        self._stamp(float(t_host[-1]), sid, float(parts[-1][1][-1]))
        classes = np.repeat(np.array([E.RAW_CLASS, E.CORRECTED_CLASS], np.uint16), t_host.shape[0])
        for p in E.PLANES:
            log_row(self.rec, E.plane(sid, p), POINTS2D, geo.project(both, p), (CLASS_IDS2D, classes))
        log_row(self.rec, f"{E.sphere(sid)}/field", POINTS3D, unit)
        q = parts[-1][5][-1:]
        log_row(self.rec, f"{E.sphere(sid)}/world", QUATERNION, geo.conjugate_xyzw(geo.wxyz_to_xyzw(q)))
        if self.clock_s is not None:
            self.points_latency.add((self.clock_s() - t_host) * 1e3)

    def _outlines(self, sid: int, res) -> list[np.ndarray]:
        """The fitted ellipse's (1, fit_points, 2) outline on each plane. Cached per calibration
        result: the Processor hands out a new one at most once a second, the slow rows come at 5 Hz."""
        st = self._sensors[sid]
        if st.outlines is None or st.outlines[0] is not res:
            scale = self.settings.raw_scale_uT
            off = np.asarray(res.offset, dtype=np.float64) / scale
            mat = np.asarray(res.matrix, dtype=np.float64) * scale
            st.outlines = (res, [geo.ellipse_outline(off, mat, p, self.settings.fit_points)[None] for p in E.PLANES])
        return st.outlines[1]

    def _log_slow(self, sid: int, t_host: float, t_dev: float, res, unit_last: np.ndarray) -> None:
        rows = [(f"{E.sphere(sid)}/vector", ARROWS3D, np.asarray(unit_last, dtype=np.float64).reshape(1, 3))]
        if res is not None:
            sg, sb = geo.calib_sigmas(res)
            c = E.calib(sid)
            for k, ax in enumerate("xyz"):
                g, o = float(res.gain[k]), float(res.offset[k])
                rows.append((f"{c}/G/{ax}", SCALARS, np.array([[g - sg[k], g, g + sg[k]]])))
                rows.append((f"{c}/B/{ax}", SCALARS, np.array([[o - sb[k], o, o + sb[k]]])))
            rows.append((f"{c}/state", SCALARS, np.array([[1.0 if res.converged else 0.0, float(res.coverage)]])))
            if res.converged:  # before, the prior's outline (the unit circle) would linger in the views' 10 s
                for p, outline in zip(E.PLANES, self._outlines(sid, res)):
                    rows.append((E.fit(sid, p), STRIPS2D, outline))
        if self._slow_buffered():
            # buffered (files, fast replay, the live viewer's 1 s): these rows go out as columns with the next flush
            times = {E.HOST_TIME: np.array([t_host]), E.device_time(sid): np.array([t_dev])}
            self._add(("slow", sid, res is not None, res is not None and bool(res.converged)), times, rows)
            return
        # live viewer: rows, which rerun's batcher merges into chunks in the background
        self._stamp(t_host, sid, t_dev)
        for ent, kind, v in rows:
            log_row(self.rec, ent, kind, v if kind is ARROWS3D else v[0])

    def _log_knee(self, knee) -> None:
        """The knee at its thigh samples: on the host timeline and the thigh's device clock."""
        t_s = np.asarray(knee.time_s, dtype=np.float64)
        keep = self._knee.mask(t_s)
        if not keep.any():
            return
        times = {E.HOST_TIME: np.asarray(knee.timeline_s, dtype=np.float64)[keep]}
        if self.thigh_id is not None:
            times[E.device_time(self.thigh_id)] = t_s[keep]
        deg = np.asarray(knee.knee_deg, dtype=np.float64)[keep]
        if self.settings.flush_period_s > 0:
            self._add(("knee", tuple(times)), times, [(E.KNEE, SCALARS, deg)])
        else:  # live viewer: one chunk now
            send_chunk(self.rec, E.KNEE, times, SCALARS, deg)

    # -- events and health ------------------------------------------------------------------
    def log_event(self, ev: Event) -> None:
        """One line in /events at the event's host-timeline time (unknown: the latest host time
        seen), and on its sensor's device timeline where it has a device time."""
        t = self.host_time_s if math.isnan(ev.time_s) else ev.time_s
        t = 0.0 if math.isnan(t) else float(t)
        indexes = [rr.TimeColumn(E.HOST_TIME, duration=[t])]
        if ev.sensor_id is not None and not math.isnan(ev.device_time_s):
            indexes.append(rr.TimeColumn(E.device_time(ev.sensor_id), duration=[ev.device_time_s]))
        self.rec.send_columns(E.EVENTS, indexes=indexes, columns=rr.TextLog.columns(text=[ev.text], level=[ev.level]))

    def health_due(self, host_time_s: float) -> bool:
        """True when a health row should be logged at ``host_time_s`` (every slow_period_s)."""
        return host_time_s >= self._next_health_s

    def log_health(self, host_time_s: float, health: dict) -> None:
        """One health row: ``health`` maps entity path -> {series name: value}; each entity's row
        holds its series in the order they first appeared (NaN where a value is missing)."""
        self._next_health_s = (math.floor(host_time_s / self.settings.slow_period_s) + 1) * self.settings.slow_period_s
        rows = [(ent, self._health_row(ent, values)) for ent, values in sorted(health.items()) if values]
        if not rows:
            return
        if self.settings.flush_period_s > 0:  # buffered: columns with the next flush (rows of the same widths share a batch)
            key = ("health",) + tuple((ent, v.shape[0]) for ent, v in rows)
            self._add(key, {E.HOST_TIME: np.array([float(host_time_s)])}, [(ent, SCALARS, v[None]) for ent, v in rows])
            return
        self._stamp(float(host_time_s))
        for ent, v in rows:
            log_row(self.rec, ent, SCALARS, v)

    def _health_row(self, ent: str, values: dict) -> np.ndarray:
        """One entity's values in its series order; a new series is appended and the names re-logged."""
        names = self._series.setdefault(ent, [])
        new = [k for k in values if k not in names]
        if new:
            names += sorted(new)
            self.rec.log(ent, rr.SeriesLines(names=names), static=True)
        return np.array([values.get(k, math.nan) for k in names], dtype=np.float64)

    def close(self) -> None:
        """Called once at the end: send everything buffered and start the recording's flush
        (``recording.close_recording`` waits for it, within a bound)."""
        for sid in sorted(self._sensors):
            self._send_points(sid, self._sensors[sid])
        self.flush(force=True)
        self.rec.flush(timeout_sec=0.0)

"""Stream health rows for /health: sample rate, CRC errors, gaps, reconnects, ring overruns, latency.

Live reads the decoders', readers' and rings' counters (``LiveHealth``). Replay has only the
decoded samples, so ``SampleHealth`` derives the rate and the frames lost (sequence gaps) from
them; CRC errors and reconnects of a replayed log are reported once, from the import counters.
"""
from __future__ import annotations

import math

import numpy as np

from . import entities as E


class LatencyStats:
    """Latency of each logged sample from its chunk's read (host_time_s) to the sink's log call (ms).

    Keeps the values of the current health period (for the /health/latency_ms row) and a
    fixed-size histogram of the whole session (for the summary), so memory stays bounded.
    """

    BIN_MS = 0.25
    N_BINS = 4000  # 0 .. 1000 ms; larger values go to the last bin

    def __init__(self, periods: bool = True) -> None:
        self.periods = periods  # False: only the session histogram (nobody takes the periods)
        self._period: list[np.ndarray] = []
        self.hist = np.zeros(self.N_BINS, dtype=np.int64)
        self.max_ms = 0.0
        self.count = 0

    def add(self, latency_ms: np.ndarray) -> None:
        lat = np.asarray(latency_ms, dtype=np.float64)
        lat = lat[np.isfinite(lat)]
        if lat.size == 0:
            return
        if self.periods:
            self._period.append(lat)
        idx = np.minimum(np.maximum((lat / self.BIN_MS).astype(np.int64), 0), self.N_BINS - 1)
        b = np.bincount(idx)  # a fraction of np.add.at's cost; only up to the largest bin seen
        self.hist[:b.size] += b
        self.max_ms = max(self.max_ms, float(lat.max()))
        self.count += lat.size

    def take_period(self) -> np.ndarray | None:
        """[p50, p99, max] of the values since the previous call (None when there were none)."""
        if not self._period:
            return None
        v = np.concatenate(self._period)
        self._period = []
        return np.array([np.percentile(v, 50), np.percentile(v, 99), v.max()])

    def percentile(self, q: float) -> float:
        """Session percentile ``q`` (0..100) in ms, to the histogram's resolution (upper bin edge)."""
        if self.count == 0:
            return math.nan
        c = np.cumsum(self.hist)
        i = int(np.searchsorted(c, q / 100.0 * self.count))
        return min((i + 1) * self.BIN_MS, self.max_ms)


class LiveHealth:
    """Health of live readers: called by the processing thread every sink health period."""

    def __init__(self, decoders, readers, rings) -> None:
        self.decoders = decoders
        self.readers = readers
        self.rings = rings
        self._prev: dict[int, tuple[float, int]] = {}

    def snapshot(self, host_time_s: float) -> dict[str, dict[str, float]]:
        """{E.RATE: {series: Hz}, E.ERRORS: {series: count}} (series names: entities.rate, ...)."""
        rate: dict[str, float] = {}
        out: dict[str, float] = {}
        totals: dict[int, int] = {}
        gaps: dict[int, int] = {}
        for p, d in enumerate(self.decoders):
            for sid, sc in list(d.sensor_counters.items()):
                totals[sid] = totals.get(sid, 0) + sc.samples
                gaps[sid] = gaps.get(sid, 0) + sc.gaps
            out[E.crc(p)] = float(d.counters.crc_fail)
        for p, r in enumerate(self.readers):
            out[E.reconnects(p)] = float(r.reconnects)
        for sid, n in totals.items():
            t_prev, n_prev = self._prev.get(sid, (math.nan, 0))
            if not math.isnan(t_prev) and host_time_s > t_prev:
                rate[E.rate(sid)] = (n - n_prev) / (host_time_s - t_prev)
            self._prev[sid] = (host_time_s, n)
            out[E.gaps(sid)] = float(gaps[sid])
        for rings in self.rings:
            for sid, n in rings.overruns.items():
                out[E.overruns(sid)] = out.get(E.overruns(sid), 0.0) + float(n)
        return {E.RATE: rate, E.ERRORS: out}


class SampleHealth:
    """Health derived from the samples themselves (replay): rate and frames lost per sensor."""

    def __init__(self) -> None:
        self._count: dict[int, int] = {}
        self._gaps: dict[int, int] = {}
        self._last_seq: dict[int, int] = {}
        self._prev: dict[int, tuple[float, int]] = {}

    def add(self, samples: np.ndarray) -> None:
        """Called with every batch fed to the Processor."""
        sids = samples["sensor_id"]
        for sid in np.unique(sids).tolist():
            seq = samples["seq"][sids == sid]
            self._count[sid] = self._count.get(sid, 0) + seq.shape[0]
            prev = self._last_seq.get(sid)
            s = seq if prev is None else np.concatenate(([prev], seq))
            d = np.diff(s)
            self._gaps[sid] = self._gaps.get(sid, 0) + int(np.clip(d - 1, 0, None).sum())
            self._last_seq[sid] = int(seq[-1])

    def snapshot(self, host_time_s: float) -> dict[str, dict[str, float]]:
        """{E.RATE: {series: Hz}, E.ERRORS: {series: frames lost}}."""
        rate: dict[str, float] = {}
        out: dict[str, float] = {}
        for sid, n in self._count.items():
            t_prev, n_prev = self._prev.get(sid, (math.nan, 0))
            if not math.isnan(t_prev) and host_time_s > t_prev:
                rate[E.rate(sid)] = (n - n_prev) / (host_time_s - t_prev)
            self._prev[sid] = (host_time_s, n)
            out[E.gaps(sid)] = float(self._gaps[sid])
        return {E.RATE: rate, E.ERRORS: out}

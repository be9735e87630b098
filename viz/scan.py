"""What replay needs to know before its first batch, learned in one pass over a streamed input
(acquire/source.py) without holding it: the sensor ids, the sample count, the recording
timeline's span, and each sensor's sample rate (as viz.commands.sample_rates_hz gives it from
the whole table). After the pass, the Source's meta (events, device info, notes) is complete.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from gyromag.fusion.clock import host_timeline_s


class StreamTimeline:
    """``fusion.clock.recording_timeline_s`` a chunk at a time: host receive times, or for a sample
    without one its sensor's device time since that sensor's first sample in the stream (the
    first in the whole table, since a sensor's samples keep their order across chunks)."""

    def __init__(self) -> None:
        self.t0_device_s: dict[int, float] = {}

    def __call__(self, samples: np.ndarray) -> np.ndarray:
        sid = samples["sensor_id"]
        for s in np.unique(sid).tolist():
            if s not in self.t0_device_s:
                self.t0_device_s[s] = float(samples["device_time_s"][int(np.argmax(sid == s))])
        t = samples["host_time_s"].astype(np.float64, copy=True)
        bad = ~np.isfinite(t)
        if bad.any():
            for s in np.unique(sid[bad]).tolist():
                m = sid == s
                t[m] = host_timeline_s(samples["device_time_s"][m], t[m], self.t0_device_s[s])
        return t


@dataclass
class InputScan:
    """One pass over the input: ``add`` each chunk, then read the fields."""

    n_samples: int = 0
    t_first_s: float = np.inf  #: recording timeline (s)
    t_last_s: float = -np.inf
    counts: dict = field(default_factory=dict)  #: sensor id -> samples
    _timeline: StreamTimeline = field(default_factory=StreamTimeline)
    _last_device_s: dict = field(default_factory=dict)
    _steps: dict = field(default_factory=dict)  # sensor id -> {positive device-time step (s): count}

    @property
    def ids(self) -> list[int]:
        return sorted(self.counts)

    @property
    def duration_s(self) -> float:
        return max(0.0, self.t_last_s - self.t_first_s) if self.n_samples else 0.0

    def add(self, samples: np.ndarray) -> None:
        if not len(samples):
            return
        t = self._timeline(samples)
        self.n_samples += len(samples)
        self.t_first_s, self.t_last_s = min(self.t_first_s, float(t.min())), max(self.t_last_s, float(t.max()))
        sid = samples["sensor_id"]
        for s in np.unique(sid).tolist():
            dev = samples["device_time_s"][sid == s]
            self.counts[s] = self.counts.get(s, 0) + len(dev)
            prev = self._last_device_s.get(s)
            d = np.diff(dev if prev is None else np.concatenate(([prev], dev)))
            self._last_device_s[s] = float(dev[-1])
            steps = self._steps.setdefault(s, {})
            for v, n in zip(*np.unique(d[d > 0], return_counts=True)):
                steps[float(v)] = steps.get(float(v), 0) + int(n)

    def rates_hz(self, device_info: dict | None = None) -> dict:
        """Per-sensor sample rate: from the device-info frames when present, else the median
        positive device-time step, exactly as viz.commands.sample_rates_hz on the whole table."""
        out = {}
        info = device_info or {}
        for s in self.ids:
            inf = info.get(s)
            if inf and inf.get("sample_rate_hz"):
                out[int(s)] = float(inf["sample_rate_hz"])
            elif self._steps.get(s):
                out[int(s)] = float(round(1.0 / _median(self._steps[s]), 3))
        return out


def _median(counts: dict) -> float:
    """np.median of the values ``counts`` holds (value -> how many times)."""
    values = np.array(sorted(counts))
    cum = np.cumsum([counts[v] for v in values])
    n = int(cum[-1])
    lo = values[int(np.searchsorted(cum, (n - 1) // 2, side="right"))]
    hi = values[int(np.searchsorted(cum, n // 2, side="right"))]
    return float(np.mean([lo, hi]))


def scan_input(chunks) -> InputScan:
    """An InputScan of an iterable of sample tables (``Source.samples()``, or [one table])."""
    scan = InputScan()
    for s in chunks:
        scan.add(s)
    return scan

"""The one-line live status of ``gyromag record``: rate per sensor, CRC errors, gaps, reconnects."""
from __future__ import annotations

import sys
import time


class StatusLine:
    """Computes rates from the decoders' counters; ``update()`` is called ~2x/s by the main thread.

    decoders: one FrameDecoder per port (their counters are only read here).
    readers: the ReaderThreads (for reconnects / connected state).
    """

    def __init__(self, decoders, readers, stream=None, t0_monotonic_s: float | None = None, extra=None) -> None:
        self.decoders = decoders
        self.extra = extra  # optional callable -> text appended to the line (e.g. the session's phase)
        self.readers = readers
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.monotonic() if t0_monotonic_s is None else t0_monotonic_s
        self._prev: dict[tuple[int, int], tuple[float, int]] = {}
        self.rates_hz: dict[tuple[int, int], float] = {}
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self._width = 0

    def sensor_totals(self) -> dict[tuple[int, int], int]:
        """(port index, sensor id) -> samples decoded so far."""
        out = {}
        for p, d in enumerate(self.decoders):
            for sid, sc in list(d.sensor_counters.items()):
                out[(p, sid)] = sc.samples
        return out

    def text(self) -> str:
        now = time.monotonic()
        parts = []
        for key, n in sorted(self.sensor_totals().items()):
            t_prev, n_prev = self._prev.get(key, (self.t0, 0))
            if now - t_prev >= 0.2:
                self.rates_hz[key] = (n - n_prev) / (now - t_prev)
                self._prev[key] = (now, n)
            label = f"s{key[1]}" if len(self.decoders) == 1 else f"p{key[0]}/s{key[1]}"
            parts.append(f"{label} {self.rates_hz.get(key, 0.0):7.1f} Hz")
        crc = sum(d.counters.crc_fail for d in self.decoders)
        gaps = sum(d.counters.gaps for d in self.decoders)
        rec = sum(r.reconnects for r in self.readers)
        down = [r.url for r in self.readers if not r.connected]
        line = " | ".join(parts) if parts else "waiting for data"
        line += f" | crc {crc} | gaps {gaps} | reconnects {rec} | {now - self.t0:7.1f} s"
        if down:
            line += " | DISCONNECTED " + ",".join(down)
        more = self.extra() if self.extra is not None else ""
        return line + (f" | {more}" if more else "")

    def update(self) -> None:
        """Redraw the status line in place (only on a TTY)."""
        if not self.enabled:
            return
        t = self.text()
        pad = max(0, self._width - len(t))
        self._width = len(t)
        self.stream.write("\r" + t + " " * pad)
        self.stream.flush()

    def clear(self) -> None:
        """Erase the status line before the summary is printed."""
        if self.enabled and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()

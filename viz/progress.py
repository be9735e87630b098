"""A one-line progress bar with ETA for replays; drawn only on a TTY (nothing in logs or pipes)."""
from __future__ import annotations

import sys
import time


class Progress:
    """``update(done)`` is called per batch with the data seconds done; redraws at most 10x/s."""

    def __init__(self, total: float, label: str = "replay", stream=None, width: int = 30) -> None:
        self.total = max(float(total), 1e-9)
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self.t0 = time.monotonic()
        self._last = 0.0

    def text(self, done: float) -> str:
        frac = min(1.0, max(0.0, done / self.total))
        el = time.monotonic() - self.t0
        eta = (el / frac - el) if frac > 0 else float("nan")
        bar = "#" * int(frac * self.width) + "-" * (self.width - int(frac * self.width))
        speed = done / el if el > 0 else 0.0
        return f"{self.label} [{bar}] {100 * frac:5.1f}%  {done:7.1f}/{self.total:.1f} s  {speed:6.1f}x  ETA {eta:5.1f} s"

    def update(self, done: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.1 and done < self.total:
            return
        self._last = now
        self.stream.write("\r" + self.text(done))
        self.stream.flush()

    def done(self) -> None:
        if self.enabled:
            self.stream.write("\r" + self.text(self.total) + "\n")
            self.stream.flush()

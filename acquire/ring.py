"""Fixed-capacity single-producer single-consumer ring buffers of samples.

The reader thread (producer) pushes decoded samples; the viewer/processor (consumer) reads
everything new since its cursor as one array. The producer never blocks and never waits for the
consumer: when the consumer lags by more than the capacity, the oldest unread samples are
overwritten and counted in ``overruns``.

Memory model (why no lock is needed):
- Three counters, each a Python int that only ever grows: ``_written`` (samples whose rows are
  complete, set by the producer after copying), ``_writing`` (set by the producer *before* it
  starts copying: rows up to it may be being overwritten), and ``_cursor`` (set by the consumer
  only). Each counter has exactly one writer, and rebinding an attribute is atomic under the GIL.
- numpy may release the GIL while copying rows, so producer and consumer copies can overlap in
  time. The consumer therefore works seqlock-style: it reads ``_written``, copies the unread
  rows, then re-reads ``_writing``. Any row whose slot the producer may have reused meanwhile
  (absolute index < ``_writing - capacity``) is dropped and counted as an overrun, never returned
  torn. Rows are returned as a fresh copy, so later pushes cannot change an array already read.
"""
from __future__ import annotations

import numpy as np

from .samples import SAMPLE_DTYPE


class RingBuffer:
    """One SPSC ring of ``capacity`` rows of ``dtype``. ``push`` from one thread, ``read`` from one other."""

    def __init__(self, capacity: int, dtype: np.dtype = SAMPLE_DTYPE) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = int(capacity)
        self.dtype = np.dtype(dtype)
        self._buf = np.zeros(self.capacity, dtype=self.dtype)
        self._writing = 0  # producer: rows [.., _writing) may be in the buffer or being copied
        self._written = 0  # producer: rows [.., _written) are complete
        self._cursor = 0  # consumer: rows [.., _cursor) have been read or counted lost
        self._lost = 0  # consumer: rows overwritten before they were read (counted at read time)

    # -- producer side -------------------------------------------------------------------
    def push(self, arr: np.ndarray) -> None:
        """Called by the producer with a batch of rows; never blocks, overwrites the oldest if full."""
        n = int(arr.shape[0])
        if n == 0:
            return
        cap = self.capacity
        w = self._written
        if n > cap:  # only the newest `cap` rows can be kept; the rest count as overrun at read
            arr = arr[n - cap:]
        end = w + n
        self._writing = end  # announce before touching any slot
        m = arr.shape[0]
        first = end - m  # absolute index of arr[0]
        i = first % cap
        k = min(m, cap - i)
        self._buf[i:i + k] = arr[:k]
        if k < m:
            self._buf[: m - k] = arr[k:]
        self._written = end  # publish

    @property
    def total_pushed(self) -> int:
        """Samples ever pushed."""
        return self._written

    # -- consumer side -------------------------------------------------------------------
    def read(self) -> np.ndarray:
        """Called by the consumer: every row pushed since the previous read, oldest first, as one array."""
        cap = self.capacity
        w = self._written
        cur = self._cursor
        start = max(cur, w - cap)
        lost = start - cur
        if w <= start:
            self._cursor = max(cur, w)
            self._lost += lost
            return np.zeros(0, dtype=self.dtype)
        i, j = start % cap, w % cap
        if i < j:
            out = self._buf[i:j].copy()
        else:  # wrapped (or exactly full)
            out = np.concatenate((self._buf[i:], self._buf[:j]))
        # Seqlock check: slots of rows below writing - cap may have been reused during the copy.
        valid_from = self._writing - cap
        if valid_from > start:
            drop = min(valid_from, w) - start
            out = out[drop:]
            lost += drop
        self._lost += lost
        self._cursor = w
        return out

    @property
    def pending(self) -> int:
        """Rows pushed but not yet read (capped at capacity)."""
        return min(self._written - self._cursor, self.capacity)

    @property
    def overruns(self) -> int:
        """Samples lost because the consumer lagged: counted at read time plus those already overwritten."""
        return self._lost + max(0, self._written - self.capacity - self._cursor)


class SensorRings:
    """One ``RingBuffer`` per sensor id, created on first sight of the id (one producer, one consumer).

    Use one ``SensorRings`` per reader thread (port): the single-producer rule is per object.
    """

    def __init__(self, capacity_per_sensor: int = 1 << 16, dtype: np.dtype = SAMPLE_DTYPE) -> None:
        self.capacity_per_sensor = int(capacity_per_sensor)
        self.dtype = np.dtype(dtype)
        self._rings: dict[int, RingBuffer] = {}

    def push(self, samples: np.ndarray) -> None:
        """Called by the producer with decoded samples (any mix of sensors, arrival order)."""
        if samples.shape[0] == 0:
            return
        sid = samples["sensor_id"]
        first = int(sid[0])
        mine = sid == first
        if mine.all():  # one sensor in the chunk: no split
            self._ring(first).push(samples)
            return
        self._ring(first).push(samples[mine])
        self.push(samples[~mine])  # the other sensor(s), in order of first appearance

    def _ring(self, sid: int) -> RingBuffer:
        r = self._rings.get(sid)
        if r is None:
            r = RingBuffer(self.capacity_per_sensor, self.dtype)
            self._rings[sid] = r  # a single dict store: atomic under the GIL
        return r

    def read(self) -> dict[int, np.ndarray]:
        """Called by the consumer: new samples per sensor id since the last read (ids with none omitted)."""
        out = {}
        for sid, ring in list(self._rings.items()):  # list() of a dict is one C call: a safe snapshot
            a = ring.read()
            if a.shape[0]:
                out[sid] = a
        return out

    @property
    def sensor_ids(self) -> list[int]:
        return sorted(self._rings)

    @property
    def overruns(self) -> dict[int, int]:
        """Samples lost per sensor id because the consumer lagged."""
        return {sid: r.overruns for sid, r in list(self._rings.items())}

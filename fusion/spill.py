"""A table too long to hold, kept in a temporary file: rows appended in chunks, read back in
chunks, so ``process`` holds a window of an hour-long recording, never all of it. Read with
``np.fromfile`` rather than ``np.memmap``: a mapped page that was read stays in the process's
resident set, a read one is the page cache's.
"""
from __future__ import annotations

import tempfile

import numpy as np


class Spill:
    """Rows of one numpy dtype in an unnamed temporary file (gone when closed, or on a crash)."""

    def __init__(self, dtype: np.dtype, dir: str | None = None) -> None:
        self.dtype = np.dtype(dtype)
        self._f = tempfile.TemporaryFile(prefix="gyromag-", dir=dir)
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        self._f.seek(self.n * self.dtype.itemsize)
        rows.tofile(self._f)
        self.n += len(rows)

    def read(self, i0: int, i1: int) -> np.ndarray:
        """Rows i0..i1-1 (clipped to the table)."""
        i0, i1 = max(0, int(i0)), min(self.n, int(i1))
        if i1 <= i0:
            return np.zeros(0, self.dtype)
        self._f.seek(i0 * self.dtype.itemsize)
        return np.fromfile(self._f, self.dtype, i1 - i0)

    def chunks(self, rows: int = 1 << 16):
        """(first row index, rows) over the whole table."""
        for i in range(0, self.n, rows):
            yield i, self.read(i, i + rows)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "Spill":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""PROVISIONAL stand-in (replaced by the streaming reader): an input read through importers.load."""
from __future__ import annotations

from .importers import load


class _Loaded:
    def __init__(self, paths):
        self.rec = load(paths)
        self.kind, self.meta, self.counters = self.rec.kind, self.rec.meta, self.rec.counters
        self.n_samples = len(self.rec.samples)

    def samples(self, chunk_rows: int = 1 << 18):
        t = self.rec.samples
        for i in range(0, len(t), chunk_rows):
            yield t[i:i + chunk_rows]

    def print_notes(self, path) -> None:
        self.rec.print_notes(path)


def open_input(paths, column_map=None):
    return _Loaded(paths)

"""Every input file becomes the same sample table: session log, raw .bin frame dump, vendor CSV,
or gyromag's own samples CSV (``export``'s output, ``process``'s samples.csv).

Detection is by content first (session-log magic, the samples CSV's header line, vendor CSV
header, frame sync) and then by the file extension. ``load`` holds the whole table in memory:
it is acquire/source.py's stream of chunks (the one decode path), concatenated and sorted as one
table; commands that must not hold a recording stream it from ``source.open_input`` instead.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .samples import SAMPLE_DTYPE
from .source import KINDS, RecordingMeta, detect_kind, open_input, print_notes  # noqa: F401  (importers' API)


@dataclass
class Recording:
    """An imported input.

    samples: SAMPLE_DTYPE table in arrival order (ports merged by host receive time).
    kind: "session-log", "bin", "vendor-csv" or "samples-csv".
    counters: decoder counters summed over ports (dict), or CSV row counts.
    meta: RecordingMeta.
    chunks: session logs only: the (port, host_time_s, bytes) chunks as received, for replay.
    """

    samples: np.ndarray
    kind: str
    counters: dict
    meta: RecordingMeta = field(default_factory=RecordingMeta)
    chunks: list[tuple[int, float, bytes]] | None = None

    @property
    def notes(self) -> list[str]:
        return list(self.meta.notes)

    def print_notes(self, path) -> None:
        """What the import recovered from (a cut-off tail, CRC failures), as one line on stderr;
        export, process and replay all say it. ``path``: the input, or the list of them."""
        print_notes(self.notes, path)


def load(path, column_map: dict | str | None = None) -> Recording:
    """Import any supported input file, or several (a list: ``load_many``); UserError (one line)
    if one is not importable. Several inputs: see ``load_many``."""
    src = open_input(path, column_map)
    chunks: list | None = [] if src.kinds == ["session-log"] else None
    parts: list[list[tuple[np.ndarray, np.ndarray | None]]] = [[] for _ in src.paths]
    for i, table, ports in src.tagged(on_chunk=None if chunks is None else chunks.append):
        parts[i].append((table, ports))
    tables = [_one_table(p, m) for p, m in zip(parts, src.input_metas)]
    samples = np.concatenate(tables) if len(tables) > 1 else tables[0]
    return Recording(samples, src.kind, src.counters, src.meta, chunks)


def _one_table(parts: list, meta: RecordingMeta) -> np.ndarray:
    """One input's chunks as one table: a session log with more than one port sorted (stably) by
    host receive time, ties by port, so each port's order is kept (host times never decrease
    within a port)."""
    if not parts:
        return np.zeros(0, SAMPLE_DTYPE)
    table = np.concatenate([t for t, _ in parts]) if len(parts) > 1 else parts[0][0]
    if len(meta.port_counters) > 1 and len(parts) > 1:
        order = np.lexsort((np.concatenate([p for _, p in parts]), table["host_time_s"]))
        table = table[order]
    return table


def load_many(paths, column_map: dict | str | None = None) -> Recording:
    """Several inputs as one recording, e.g. one vendor CSV per sensor. Vendor CSVs carry no
    sensor id, so with several of them the i-th vendor CSV in ``paths`` becomes sensor i
    (1, 2, ...); session logs and .bin dumps keep their ids. Two inputs with one sensor id are a
    UserError (never merged). The samples are each input's, one input after the other (every
    consumer works per sensor); no host times are invented."""
    return load(list(paths), column_map)

"""A chunked input: any importable file, or several, read as sample tables of about ``chunk_rows``
rows, so memory is bounded by the chunk and not by the recording (export, replay and process
stream through it). ``importers.load`` is this stream concatenated, then sorted as one table.

    src = open_input(paths, column_map)   # every input's kind detected now; nothing big is read
    for table in src.samples():           # each call reads the input(s) again from the start
        ...
    src.meta, src.counters, src.n_samples # complete once an iteration has finished

An input whose samples take at most ``REREAD_BYTES`` is decoded once: a second iteration (a
replay's scan, then the replay) hands out copies of the first one's tables (the same rows);
longer inputs (by their files' sizes) are read again, their memory bounded by the chunk.

Reading, per kind:

- session log: its records read block by block (acquire.sessionlog.iter_session_log: the same
  resync and notes as the whole-file reader), each port's bytes fed to its own FrameDecoder a
  block of records at a time (``feed_many``) with each record's host receive time;
- .bin: blocks of bytes through one FrameDecoder (no host times: NaN);
- samples CSV: pyarrow's streaming CSV reader (acquire.csvfile.iter_csv), the same exactness;
- vendor CSV: read whole (acquire.vendor_csv: one sensor per file, forward-filled cells; its
  exports are minutes long) and handed out in chunks.

Order. For every sensor id, its samples over the concatenated chunks are exactly
``importers.load(path).samples[samples["sensor_id"] == sid]`` (same rows, same order, bytewise).
A session log with two ports: within a chunk, samples are stably sorted by host_time_s (ties:
the lower port first), as load() sorts the whole table; and each block's samples at or after
the earliest of the ports' last receive times in that block are held back for the next chunk,
so that the concatenated chunks are load()'s table row for row. They can differ from it only if
a record was written to the log a whole block (chunk_rows frames) after records of the other
port with later host times (reader threads stamp and write within milliseconds), or if a port's
host times go backwards (not from ``record``); a port's own samples keep their order either way.
(A sensor id on two ports, two devices with one id, is the one case where a sensor's own order
then differs too.)

Several inputs (``importers.load_many``'s rules): one after the other; with more than one input
the i-th vendor CSV is sensor i (1, 2, ...); a sensor id in two inputs is a UserError, raised
when the first chunk that repeats an earlier input's id is read (so after the earlier inputs'
chunks have been handed out: a consumer writes its outputs atomically).
"""
from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .errors import UserError, read_input
from .samples import SAMPLE_DTYPE

KINDS = ("session-log", "bin", "vendor-csv", "samples-csv")
CHUNK_ROWS = 1 << 16
"""Default rows per chunk (2^16 rows = 7.3 MB; 33 s of 2 sensors at 1 kHz): a few copies of a chunk are
alive at a time in a consumer (decoded, merged, batched), so this sets the memory above the baseline."""
REREAD_BYTES = 64 << 20
"""The samples of a first iteration are kept for the next up to this many bytes, for inputs whose
size says they fit (a frame of SAMPLE_FRAME_BYTES becomes a row of SAMPLE_DTYPE): 64 MiB, a
session log of up to ~18 MB, 30 min of two sensors at 100 Hz (a 10 min one's second decode was
5 % of its replay); a longer one is not kept at all (its peak memory stays as it was)."""


@dataclass
class RecordingMeta:
    """What an import knows besides the samples; a field a kind of input has not stays at its default."""

    file: str = ""
    ports: list = field(default_factory=list)  # the port names (session log) or the file
    device_info: dict = field(default_factory=dict)  # sensor id (int) -> wire.DeviceInfo.to_json()
    sensor_counters: dict = field(default_factory=dict)  # sensor id (int) -> decoder counters
    notes: list = field(default_factory=list)  # what the import recovered from, one str each
    # session logs
    port_counters: list = field(default_factory=list)  # per port: decoder counters
    events: list = field(default_factory=list)  # the reader's events (acquire.events.Event, at host times)
    start_time_utc: str | None = None
    header: dict = field(default_factory=dict)
    complete: bool = False  # the log ends with its end record (closed cleanly)
    end: dict | None = None
    # vendor CSVs
    metadata: dict = field(default_factory=dict)  # the metadata lines before the header
    start_time_local: str | None = None
    fs_hz: float | None = None
    column_map: dict | None = None


def detect_kind(path: str) -> str:
    """"session-log", "bin", "vendor-csv" or "samples-csv" from the content, then the extension; UserError if neither."""
    from .samples_csv import is_samples_csv
    from .sessionlog import MAGIC, is_session_log
    from .vendor_csv import looks_like_vendor_csv

    head = read_input(path, 1 << 16)
    if not head:
        raise UserError(f"{path} is empty: nothing to import")
    if is_session_log(head[: len(MAGIC)]):
        return "session-log"
    if is_samples_csv(head):
        return "samples-csv"
    if looks_like_vendor_csv(head):
        return "vendor-csv"
    if head[:2] == b"\xaa\x55":
        return "bin"
    ext = os.path.splitext(path)[1].lower()
    if ext in (".bin", ".raw", ".dat"):
        return "bin"
    if ext == ".csv":
        return "vendor-csv"
    if ext == ".log":
        raise UserError(f"{path} is not a gyromag session log (wrong magic bytes); record one with `gyromag record`")
    if b"\xaa\x55" in head:  # a frame dump that starts mid-frame
        return "bin"
    raise UserError(f"{path}: not a session log, frame dump (.bin), vendor CSV or gyromag samples CSV; cannot import it")


def open_input(path_or_paths, column_map: dict | str | None = None) -> Source:
    """A Source over one input file or several (a list); every input's kind is detected now (a
    one-line UserError for a missing or unimportable one); nothing big is read."""
    paths = [os.fspath(p) for p in path_or_paths] if isinstance(path_or_paths, (list, tuple)) \
        else [os.fspath(path_or_paths)]
    if not paths:
        raise UserError("no input file given")
    from .outputs import same_file

    for i, p in enumerate(paths):
        for q in paths[:i]:
            if same_file(p, q):
                raise UserError(f"the input {q} is given twice" + (f" (also as {p})" if p != q else "")
                                + ": give each recording once")
    return Source(paths, [detect_kind(p) for p in paths], column_map)


class Source:
    """Inputs read as a stream of sample tables (see the module docstring).

    paths, kind (as Recording.kind: one kind, or "a+b"); meta (RecordingMeta) and counters:
    file and ports (and a session log's header) are known at once, every other field once a
    ``samples()`` iteration has finished; n_samples: None until then.
    """

    def __init__(self, paths: list[str], kinds: list[str], column_map=None) -> None:
        self.paths, self.kinds, self.column_map = list(paths), list(kinds), column_map
        u = sorted(set(kinds))
        self.kind = u[0] if len(u) == 1 else "+".join(u)
        self.n_samples: int | None = None
        self.counters: dict = {}
        self.input_metas: list[RecordingMeta] = []  #: per input, after an iteration
        self.meta = self._merged([_first_look(p, k) for p, k in zip(self.paths, self.kinds)])
        self._kept: tuple | None = None  # (chunk_rows, [(input, table, ports)]) of a finished iteration

    def samples(self, chunk_rows: int | None = None) -> Iterator[np.ndarray]:
        """SAMPLE_DTYPE tables of about ``chunk_rows`` rows (default CHUNK_ROWS; the last may be
        shorter), reading the input(s) from the start; memory O(chunk)."""
        for _, table, _ in self.tagged(chunk_rows):
            yield table

    def chunks(self) -> Iterator[tuple[int, float, bytes]]:
        """Session logs only: the (port, host_time_s, bytes) data records as received, in file order."""
        from .sessionlog import Session, iter_session_log, open_session_log

        if self.kinds != ["session-log"]:
            raise UserError(f"{' + '.join(self.paths)}: raw chunks come only from a session log")
        with open_session_log(self.paths[0]) as (f, size):
            yield from iter_session_log(f, size, self.paths[0], Session(header={}))

    def tagged(self, chunk_rows: int | None = None, on_chunk=None):
        """``samples()`` as (input index, table, port of each row or None); ``on_chunk``: called with
        each session-log data record (port, host_time_s, bytes) as it is read."""
        chunk_rows = CHUNK_ROWS if chunk_rows is None else int(chunk_rows)
        if on_chunk is None and self._kept is not None and self._kept[0] == chunk_rows:
            for i, table, ports in self._kept[1]:  # copies: a consumer may write into its tables
                yield i, table.copy(), None if ports is None else ports.copy()
            return
        keep, kept_bytes = ([] if on_chunk is None and self._may_keep() else None), 0
        multi = len(self.paths) > 1
        metas, counters, owner, n, n_csv = [], [], {}, 0, 0
        for i, (path, kind) in enumerate(zip(self.paths, self.kinds)):
            out: dict = {}
            sid = None
            if kind == "vendor-csv" and multi:
                n_csv += 1
                sid = n_csv
            for table, ports in _READERS[kind](path, out, chunk_rows, self.column_map, on_chunk):
                if sid is not None:
                    table["sensor_id"] = sid
                if multi:
                    _check_owner(owner, table, path)
                n += len(table)
                if keep is not None:
                    kept_bytes += table.nbytes
                    if kept_bytes <= REREAD_BYTES:
                        keep.append((i, table.copy(), None if ports is None else ports.copy()))
                    else:
                        keep = None
                yield i, table, ports
            metas.append(out["meta"])
            counters.append(out["counters"])
        self.input_metas = metas
        self.meta = self._merged(metas)
        self.counters = _sum_counters(counters)
        self.n_samples = n
        if keep is not None:
            self._kept = (chunk_rows, keep)

    def _may_keep(self) -> bool:
        """Whether the inputs' samples fit in REREAD_BYTES, by their files' sizes (a text row is
        longer than a frame: for CSVs this overestimates)."""
        from .wire import SAMPLE_FRAME_BYTES

        try:
            size = sum(os.path.getsize(p) for p in self.paths)
        except OSError:
            return False
        return size * SAMPLE_DTYPE.itemsize / SAMPLE_FRAME_BYTES <= REREAD_BYTES

    def _merged(self, metas: list[RecordingMeta]) -> RecordingMeta:
        """One input's meta, or several merged as importers.load_many does."""
        if len(metas) == 1:
            return metas[0]
        meta = RecordingMeta(file=" + ".join(self.paths))
        for p, m in zip(self.paths, metas):
            meta.ports += list(m.ports) or [p]
            meta.device_info.update(m.device_info)
            meta.sensor_counters.update(m.sensor_counters)
            meta.notes += [f"{p}: {note}" for note in m.notes]
            meta.port_counters += list(m.port_counters)
            meta.events += list(m.events)
        csvs = [p for p, k in zip(self.paths, self.kinds) if k == "vendor-csv"]
        if len(csvs) > 1:
            meta.notes.append("vendor CSVs as sensors " + ", ".join(
                f"{i + 1} ({os.path.basename(p)})" for i, p in enumerate(csvs)))
        return meta

    def notes(self) -> list[str]:
        return list(self.meta.notes)

    def print_notes(self, path=None) -> None:
        """What the import recovered from, as one line on stderr (as Recording.print_notes)."""
        print_notes(self.notes(), self.paths if path is None else path)


def notes_line(notes: list[str], path) -> str | None:
    """``notes`` as one line (without the ``gyromag: note: `` prefix), or None without notes;
    ``path``: the input, or the list of them."""
    if isinstance(path, (list, tuple)):
        path = " + ".join(map(str, path))
    return f"{path}: {'; '.join(notes)}" if notes else None


def print_notes(notes: list[str], path) -> None:
    """``notes`` as one line on stderr (the commands without a closing summary: export)."""
    line = notes_line(notes, path)
    if line:
        sys.stderr.write(f"gyromag: note: {line}\n")


def _check_owner(owner: dict, table: np.ndarray, path: str) -> None:
    """Two inputs with one sensor id are a UserError (never merged)."""
    for sid in np.unique(table["sensor_id"]).tolist():
        first = owner.setdefault(sid, path)
        if first != path:
            raise UserError(f"sensor {sid} is in both {first} and {path}; two inputs must hold "
                            f"different sensors (give a vendor CSV's column map its own sensor_id)")


def _first_look(path: str, kind: str) -> RecordingMeta:
    """What is known of an input before it is read: its file and ports (a session log: its header)."""
    if kind != "session-log":
        return RecordingMeta(file=path, ports=[path])
    from .sessionlog import Session, iter_session_log, open_session_log

    sess = Session(header={})
    with open_session_log(path) as (f, size):
        it = iter_session_log(f, size, path, sess, block=1 << 16)
        next(it, None)  # the header comes before the first data record
        it.close()
    return RecordingMeta(file=path, ports=sess.ports, header=sess.header,
                         start_time_utc=sess.header.get("start_time_utc"))


# --- readers: (path, out, chunk_rows, column map, on_chunk) -> (table, ports or None) ... ----------
def _read_session_log(path: str, out: dict, chunk_rows: int, _cm, on_chunk=None):
    """A session log's samples, a block of records at a time; ``out`` gets meta and counters at the end."""
    from .decoder import FrameDecoder
    from .sessionlog import DataRun, Session, iter_session_log_runs, open_session_log
    from .wire import SAMPLE_FRAME_BYTES

    sess = Session(header={})
    decoders: list[FrameDecoder] = []
    block_bytes = max(1 << 12, chunk_rows * SAMPLE_FRAME_BYTES)
    pending: dict[int, list] = {}  # port -> [(payload bytes, lengths, host times), ...]
    held, carry = 0, _EMPTY
    with open_session_log(path) as (f, size):
        for item in iter_session_log_runs(f, size, path, sess, run_bytes=max(1, block_bytes // 8)):
            held += _take(item, pending, on_chunk, DataRun)
            if held >= block_bytes:
                t_safe = min(float(parts[-1][2][-1]) for parts in pending.values())
                ready, carry = _merge(carry, _decode_block(decoders, pending, final=False),
                                      max(len(sess.ports), len(decoders)) > 1, t_safe)
                pending, held = {}, 0
                if len(ready[0]):
                    yield ready
    while len(decoders) < len(sess.ports):
        decoders.append(FrameDecoder())
    ready, _ = _merge(carry, _decode_block(decoders, pending, final=True), len(decoders) > 1, None)
    if len(ready[0]):
        yield ready
    out["meta"], out["counters"] = _log_meta(path, sess, decoders)


def _take(item, pending: dict, on_chunk, run_type) -> int:
    """One data record or run of them (sessionlog.DataRun) into ``pending``, per port: (the
    payloads one after the other, their lengths, their host times). Returns the payload bytes."""
    if not isinstance(item, run_type):
        port, t, payload = item
        if on_chunk is not None:
            on_chunk(item)
        pending.setdefault(port, []).append((payload, np.array([len(payload)], np.int64), np.array([t])))
        return len(payload)
    if on_chunk is not None:
        for rec in item.records():
            on_chunk(rec)
    from .recwalk import gather

    buf = np.frombuffer(item.buf, np.uint8)
    for port in np.unique(item.ports).tolist():
        m = item.ports == port
        lengths = item.lengths[m]
        pending.setdefault(port, []).append((gather(buf, item.starts[m], lengths), lengths, item.times[m]))
    return int(item.lengths.sum())


_EMPTY = (np.zeros(0, SAMPLE_DTYPE), np.zeros(0, np.uint8))


def _decode_block(decoders: list, pending: dict, final: bool) -> tuple[np.ndarray, np.ndarray]:
    """Each port's pending records through its decoder (``final``: and every decoder finished):
    (the samples of all ports, the port of each)."""
    from .decoder import FrameDecoder

    while len(decoders) < (max(pending) + 1 if pending else 0):
        decoders.append(FrameDecoder())
    tables, ports = [], []
    for p, dec in enumerate(decoders):
        parts = []
        if p in pending:
            pieces = pending[p]
            parts.append(dec.feed_block(b"".join(x[0] for x in pieces), np.concatenate([x[1] for x in pieces]),
                                        np.concatenate([x[2] for x in pieces])))
        if final:
            parts.append(dec.finish())
        for s in parts:
            if len(s):
                tables.append(s)
                ports.append(np.full(len(s), p, np.uint8))
    return (np.concatenate(tables), np.concatenate(ports)) if tables else _EMPTY


def _merge(carry, new, multi_port: bool, t_safe: float | None):
    """(ready, held back): the held-back and new samples, with more than one port stably sorted by
    host time (ties: the lower port), as load() sorts the whole table. Held back: those at or
    after ``t_safe``, the earliest of the ports' last record times in this block (a later record
    of a port is never earlier than its last, so a later block's samples sort after the ready
    ones); None: nothing held (the end of the log)."""
    table, port = (np.concatenate((carry[0], new[0])), np.concatenate((carry[1], new[1]))) if len(carry[0]) else new
    if not multi_port:
        return (table, port), _EMPTY
    order = np.lexsort((port, table["host_time_s"]))
    table, port = table[order], port[order]
    k = len(table) if t_safe is None else int(np.searchsorted(table["host_time_s"], t_safe, side="left"))
    return (table[:k], port[:k]), (table[k:], port[k:])


def _log_meta(path: str, sess, decoders: list) -> tuple[RecordingMeta, dict]:
    port_counters, sensor_counters, info = [], {}, {}
    for dec in decoders:
        port_counters.append(dec.counters.as_dict())
        for sid, sc in dec.sensor_counters.items():
            sensor_counters.setdefault(int(sid), []).append(sc.as_dict())
        for sid, inf in dec.info.items():
            info[int(sid)] = inf.to_json()
    summed = {sid: _sum_counters(v) for sid, v in sensor_counters.items()}
    notes = ([sess.note] if sess.note else []) + stream_notes(summed)
    meta = RecordingMeta(
        file=path, ports=sess.ports, start_time_utc=sess.header.get("start_time_utc"), header=sess.header,
        device_info=info, port_counters=port_counters, sensor_counters=summed, events=sess.events,
        complete=sess.complete, end=sess.end, notes=notes)
    return meta, _sum_counters(port_counters)


def _read_bin(path: str, out: dict, chunk_rows: int, _cm, _on_chunk=None):
    """A raw frame dump in blocks of bytes (no host times: host_time_s is NaN)."""
    from .decoder import FrameDecoder
    from .wire import SAMPLE_FRAME_BYTES

    dec = FrameDecoder()
    block = max(1 << 12, chunk_rows * SAMPLE_FRAME_BYTES)
    read_input(path, 0)  # one-line errors of a missing / unreadable path
    n = 0
    with open(path, "rb") as f:
        while b := f.read(block):
            s = dec.feed(b)
            n += len(s)
            if len(s):
                yield s, None
    s = dec.finish()
    n += len(s)
    if len(s):
        yield s, None
    counters = dec.counters.as_dict()
    if n == 0 and counters["ok"] == 0:
        raise UserError(f"{path}: no valid frames found; it is not a gyromag frame dump")
    notes = []
    if counters["crc_fail"] or counters["bytes_skipped"]:
        notes.append(f"{counters['crc_fail']} CRC failure(s), {counters['bytes_skipped']} byte(s) skipped")
    sc = {int(sid): c.as_dict() for sid, c in dec.sensor_counters.items()}
    notes += stream_notes(sc)
    out["meta"] = RecordingMeta(file=path, ports=[path], device_info={int(sid): inf.to_json() for sid, inf in dec.info.items()},
                                sensor_counters=sc, notes=notes)
    out["counters"] = counters


def _read_samples_csv(path: str, out: dict, chunk_rows: int, _cm, _on_chunk=None):
    """gyromag's own samples CSV, a block of rows at a time (host times where it has them)."""
    from .samples_csv import iter_samples_csv

    n = 0
    held: list[np.ndarray] = []
    for s in iter_samples_csv(path, block_bytes=max(1 << 12, chunk_rows * 64)):
        held.append(s)
        n += len(s)
        if sum(map(len, held)) >= chunk_rows:
            yield np.concatenate(held), None
            held = []
    if held and sum(map(len, held)):
        yield np.concatenate(held), None
    if n == 0:
        raise UserError(f"{path}: the samples CSV has a header but no data rows")
    out["meta"], out["counters"] = RecordingMeta(file=path, ports=[path]), {"rows": n}


def _read_vendor_csv(path: str, out: dict, chunk_rows: int, column_map, _on_chunk=None):
    """A vendor CSV, read whole (one sensor per file, cells forward-filled), handed out in chunks."""
    from .vendor_csv import read_vendor_csv

    samples, counters, meta = read_vendor_csv(path, column_map)
    if samples.shape[0] == 0:
        raise UserError(f"{path}: the vendor CSV has a header but no data rows")
    for i in range(0, samples.shape[0], chunk_rows):
        yield samples[i:i + chunk_rows], None
    out["meta"], out["counters"] = RecordingMeta(**meta), counters


_READERS = {"session-log": _read_session_log, "bin": _read_bin, "samples-csv": _read_samples_csv,
            "vendor-csv": _read_vendor_csv}


def stream_notes(sensor_counters: dict) -> list[str]:
    """One note per sensor whose frames had gaps, duplicates or came out of order (the decoder's
    counters, which live shows in its status line)."""
    out = []
    for sid in sorted(sensor_counters):
        c = sensor_counters[sid]
        parts = [f"{c[k]} {label}" for k, label in (("gaps", "frame(s) lost"), ("duplicates", "duplicate(s) dropped"),
                                                   ("out_of_order", "out of order")) if c.get(k)]
        if c.get("seq_conflicts") or c.get("out_of_order", 0) > 0.05 * max(1, c.get("samples", 0)):
            parts.append("its frames' seq and device times interleave as two devices' would: two devices report "
                         f"sensor id {sid}? (give each its own id; its samples mix both)")
        if parts:
            out.append(f"sensor {sid}: " + ", ".join(parts))
    return out


def _sum_counters(dicts: list[dict]) -> dict:
    out: dict = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out

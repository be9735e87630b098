"""The session log: the raw bytes of every port exactly as received, crash-safe (docs/session-log.md).

Layout: ``MAGIC`` then records, the first a header. Each record is

    [type u8][port u8][length u32][host_time_s f64][payload: length bytes][crc32 u32]

little-endian, ``crc32 = zlib.crc32(type .. payload)``. ``host_time_s`` is host monotonic time in
seconds since the session's ``host_monotonic_t0_s`` (header). Record types: HEADER (JSON), DATA (raw
chunk of one port), EVENT (JSON: connected, disconnected, reconnected, device-info, ...), END
(JSON summary, written on clean close). The writer flushes and fsyncs at least every
``flush_interval_s`` and right after each event; a reader accepts any prefix of a log.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import re
import struct
import threading
import time
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field

from .errors import UserError, read_input
from .events import Event, from_log

MAGIC = b"\x89GYROMAG-LOG\r\n\x1a\n"  # PNG-style: catches text-mode mangling and non-log files
FORMAT_VERSION = 1
HEADER, DATA, EVENT, END = 0x00, 0x01, 0x02, 0x03
KNOWN_TYPES = (HEADER, DATA, EVENT, END)
_REC = struct.Struct("<BBId")  # type, port, length, host_time_s
REC_OVERHEAD = _REC.size + 4  # 14 + crc32
MAX_PAYLOAD = 1 << 20  # the writer splits larger chunks; the reader treats larger lengths as corrupt


def _gyromag_version() -> str:
    try:
        from importlib.metadata import version

        return version("gyromag")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


def encode_record(rtype: int, port: int, host_time_s: float, payload: bytes) -> bytes:
    """One record as bytes (used by the writer; tests use it to build logs by hand)."""
    head = _REC.pack(rtype, port, len(payload), host_time_s)
    crc = zlib.crc32(payload, zlib.crc32(head))
    return head + payload + struct.pack("<I", crc)


class SessionLogWriter:
    """Append-only writer shared by the reader threads of one recording (thread-safe).

    Created by ``gyromag record`` before the readers start; each reader thread calls
    ``write_chunk`` for every chunk it receives and ``maybe_flush`` on every loop iteration.
    ``close`` writes the END record; a log without one was cut (crash, power loss, kill -9).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        ports: list[str],
        t0_monotonic_s: float | None = None,
        flush_interval_s: float = 0.5,
        extra_header: dict | None = None,
        overwrite: bool = False,
    ) -> None:
        self.path = os.fspath(path)
        self.ports = list(ports)
        self.t0_monotonic_s = time.monotonic() if t0_monotonic_s is None else float(t0_monotonic_s)
        self.flush_interval_s = float(flush_interval_s)
        self.header = {
            "format": "gyromag-session-log",
            "format_version": FORMAT_VERSION,
            "ports": self.ports,
            "start_time_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds"),
            "host_monotonic_t0_s": self.t0_monotonic_s,
            "gyromag_version": _gyromag_version(),
            **(extra_header or {}),
        }
        mode = "wb" if overwrite else "xb"
        try:
            self._f = open(self.path, mode)
        except FileExistsError:
            raise UserError(f"{self.path} already exists: choose another --out (a recording is never overwritten)") from None
        except OSError as e:
            raise UserError(f"cannot create {self.path}: {e.strerror}") from None
        self._lock = threading.Lock()  # guards the file object and counters
        self._sync_lock = threading.Lock()  # one fsync at a time; close waits for it
        self._closed = False
        self.error: OSError | None = None  #: the write error that ended the log, if any
        self.bytes_written = 0
        self.chunks = 0
        self.events = 0
        self._last_sync = 0.0
        self._dirty = False
        try:
            self._write_raw(MAGIC + encode_record(HEADER, 0, 0.0, json.dumps(self.header).encode()))
            self.flush()
        except OSError as e:
            self._closed = True
            raise UserError(f"cannot write {self.path}: {e.strerror}") from None

    def now_s(self) -> float:
        """Host monotonic time in seconds since the session t0 (the time base of every record)."""
        return time.monotonic() - self.t0_monotonic_s

    def _write_raw(self, b: bytes) -> None:
        try:
            self._f.write(b)
        except OSError as e:
            self._fail(e)
            raise
        self.bytes_written += len(b)
        self._dirty = True

    def _fail(self, e: OSError) -> None:
        """The first write error (a full disk) ends the log: ``error`` keeps it (naming the file),
        later writes are dropped, and the file is closed as it is: readable up to the failure.
        Called with ``_lock`` held."""
        if e.filename is None:
            e.filename = self.path
        self.error = e
        self._closed = True
        try:
            self._f.close()  # its last flush fails too; the descriptor is closed either way
        except OSError:
            pass

    def write_chunk(self, port: int, host_time_s: float, data: bytes) -> None:
        """Called by a reader thread with each chunk exactly as received."""
        with self._lock:
            if self._closed:
                return
            for i in range(0, len(data), MAX_PAYLOAD):
                self._write_raw(encode_record(DATA, port, host_time_s, bytes(data[i:i + MAX_PAYLOAD])))
            self.chunks += 1

    def write_event(self, port_index: int, host_time_s: float, event: str, **fields) -> None:
        """Called on a status event (connected, disconnected, device-info ...); flushed at once."""
        payload = json.dumps({"event": event, **fields}, default=str).encode()
        with self._lock:
            if self._closed:
                return
            self._write_raw(encode_record(EVENT, port_index, host_time_s, payload))
            self.events += 1
        self.flush()

    def maybe_flush(self) -> None:
        """Called by each reader loop iteration: flush + fsync if the last sync is older than the interval."""
        now = time.monotonic()
        if now - self._last_sync >= self.flush_interval_s and not self._sync_lock.locked():
            self.flush(now)  # (skipped while the other reader thread is syncing: it just did)

    def flush(self, now: float | None = None) -> None:
        """Push buffered records to the OS and fsync them to disk.

        The fsync holds only ``_sync_lock``, so the other reader thread keeps appending meanwhile.
        """
        with self._sync_lock:
            with self._lock:
                if self._closed:
                    return
                self._last_sync = time.monotonic() if now is None else now
                if not self._dirty:
                    return
                try:
                    self._f.flush()
                except OSError as e:
                    self._fail(e)
                    raise
                self._dirty = False
                fd = self._f.fileno()
            try:
                os.fsync(fd)  # close() takes _sync_lock first, so fd stays open here
            except OSError as e:
                with self._lock:
                    self._fail(e)
                raise

    def close(self, summary: dict | None = None) -> None:
        """Called once on clean shutdown: writes the END record, syncs and closes the file."""
        with self._sync_lock, self._lock:
            if self._closed:
                return
            self._write_raw(encode_record(END, 0, self.now_s(), json.dumps(summary or {}, default=str).encode()))
            try:
                self._f.flush()
                os.fsync(self._f.fileno())
            except OSError as e:
                self._fail(e)
                raise
            self._f.close()
            self._closed = True

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "SessionLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class Session:
    """A session log read back. ``chunks`` are (port, host_time_s, bytes) in file order."""

    header: dict
    chunks: list[tuple[int, float, bytes]] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)  # acquire.events.Event, kind = the record's "event"
    complete: bool = False  #: True if the END record was found (clean close)
    note: str | None = None  #: what was cut or skipped, if anything
    bytes_skipped: int = 0  #: bytes of corrupt stretches skipped to reach the next valid record
    end: dict | None = None  #: payload of the END record
    size_bytes: int = 0

    @property
    def ports(self) -> list[str]:
        return list(self.header.get("ports", []))


def is_session_log(head: bytes) -> bool:
    """True if ``head`` (the first bytes of a file) starts like a session log (or is a cut magic)."""
    n = min(len(head), len(MAGIC))
    return n > 0 and head[:n] == MAGIC[:n]


def _parse_at(buf: memoryview, pos: int) -> tuple[int, int, float, bytes] | str | None:
    """Parse the record at pos: (type, port, t, payload) if valid, 'short' if cut by EOF, None if corrupt."""
    L = len(buf)
    if L - pos < _REC.size:
        return "short"
    rtype, port, length, t = _REC.unpack_from(buf, pos)
    if rtype not in KNOWN_TYPES or length > MAX_PAYLOAD:
        return None
    end = pos + _REC.size + length + 4
    if end > L:
        return "short"
    (crc,) = struct.unpack_from("<I", buf, end - 4)
    if zlib.crc32(buf[pos:end - 4]) != crc:
        return None
    return rtype, port, t, bytes(buf[pos + _REC.size:end - 4])


# Where a record can start: a known type, any port, then a length of at most MAX_PAYLOAD (u32 LE:
# top byte 0, next at most 0x10). A C-speed prefilter; _parse_at checks each candidate's CRC.
_CANDIDATE = re.compile(rb"[\x00-\x03].{3}[\x00-\x10]\x00", re.DOTALL)
_CANDIDATE_BYTES = 6  # what _CANDIDATE matches

_NONZERO = re.compile(rb"[^\x00]")

READ_BLOCK_BYTES = 4 << 20
"""The reader reads the file in blocks of this size (memory: about one block plus one record)."""


class _Window:
    """The bytes of a file from absolute offset ``base`` to ``end`` (``mv``: a view of them), read
    in blocks as they are needed (``want``); bytes before the ``drop`` mark are let go at the next
    read. At most ``size`` bytes are read (the file's size when it was opened)."""

    def __init__(self, f, size: int, block: int = READ_BLOCK_BYTES) -> None:
        self.f, self.size, self.block = f, size, block
        self.buf = b""
        self.mv = memoryview(self.buf)
        self.base = self.mark = 0
        self.end = 0

    @property
    def eof(self) -> bool:
        return self.end >= self.size

    def want(self, abs_end: int) -> bool:
        """Read until the window reaches ``abs_end`` (or the end of the file); True if it does."""
        if self.end >= abs_end or self.eof:
            return self.end >= abs_end
        parts = [self.buf[self.mark - self.base:]]
        end = self.end
        while end < abs_end and end < self.size:
            b = self.f.read(min(self.size - end, max(self.block, abs_end - end)))
            if not b:  # the file shrank since it was opened: it ends here
                self.size = end
                break
            parts.append(b)
            end += len(b)
        self.buf, self.base, self.end = b"".join(parts), self.mark, end
        self.mv = memoryview(self.buf)
        return self.end >= abs_end

    def drop(self, abs_pos: int) -> None:
        """Bytes before ``abs_pos`` are no longer needed."""
        self.mark = abs_pos

    def parse_at(self, pos: int):
        """``_parse_at`` at absolute ``pos``, with the whole record its length field names in view."""
        if pos + _MAX_RECORD > self.end and not self.eof:  # (most records: far from the window's end)
            self.want(pos + _REC.size)
            if self.end - pos >= _REC.size:
                length = _REC.unpack_from(self.mv, pos - self.base)[2]
                if length <= MAX_PAYLOAD:
                    self.want(pos + _REC.size + length + 4)
        return _parse_at(self.mv, pos - self.base)


_MAX_RECORD = REC_OVERHEAD + MAX_PAYLOAD


def _resync(w: _Window, pos: int) -> int | None:
    """Next position after pos holding a CRC-valid record (None if none): skips a corrupt stretch."""
    p = pos + 1
    while w.want(p + REC_OVERHEAD):
        w.drop(p)
        m = _CANDIDATE.search(w.mv, p - w.base)
        if m is None:
            if w.eof:
                return None
            p = max(p, w.end - _CANDIDATE_BYTES + 1)  # a candidate may begin in the last bytes
            w.want(w.end + 1)
            continue
        p = m.start() + w.base
        if isinstance(w.parse_at(p), tuple):
            return p
        p = _after_zeros(w, p + 1)
    return None


def _after_zeros(w: _Window, p: int) -> int:
    """The first position at or after p where a record can start, past a run of zero bytes
    (zero-filled blocks after a crash): an all-zero record is never valid (its CRC is not 0)."""
    w.want(p + REC_OVERHEAD)
    if w.mv[p - w.base:p - w.base + REC_OVERHEAD] != bytes(REC_OVERHEAD):
        return p
    q = p
    while True:
        m = _NONZERO.search(w.mv, q - w.base)
        if m is not None:
            return max(p, m.start() + w.base - REC_OVERHEAD + 1)
        if w.eof:
            return w.end
        q = w.end
        w.drop(q)
        w.want(q + 1)


def read_session_log(path: str | os.PathLike) -> Session:
    """Read a session log; any prefix of a valid log (a crash at any byte) reads without error.

    Raises UserError (one line) if the file is missing, empty or not a session log.
    """
    sess = Session(header={})
    with open_session_log(path) as (f, size):
        sess.chunks = list(iter_session_log(f, size, os.fspath(path), sess))
    return sess


def parse_session_log(data: bytes, name: str = "<bytes>") -> Session:
    """``read_session_log`` on bytes already in memory."""
    import io

    sess = Session(header={})
    sess.chunks = list(iter_session_log(io.BytesIO(data), len(data), name, sess))
    return sess


@contextmanager
def open_session_log(path):
    """``with open_session_log(path) as (f, size):`` the open file and its size; a missing or
    unreadable path is a one-line UserError."""
    path = os.fspath(path)
    read_input(path, 0, what="a session log")  # the one-line errors of a missing / unreadable path
    with open(path, "rb") as f:
        yield f, os.fstat(f.fileno()).st_size


def iter_session_log(f, size: int, name: str, sess: Session, block: int = READ_BLOCK_BYTES):
    """The (port, host_time_s, payload) of each data record of the log in ``f`` (``size`` bytes),
    in file order, read block by block; ``sess`` receives the header, events, end and notes as
    they are read (complete once the iteration has finished). Memory: about one block."""
    for item in iter_session_log_runs(f, size, name, sess, block):
        if isinstance(item, DataRun):
            yield from item.records()
        else:
            yield item


@dataclass
class DataRun:
    """Consecutive intact data records, as they lie in ``buf`` (bytes): per record its port, host
    time, and payload start and length in ``buf`` (numpy arrays)."""

    buf: bytes
    ports: object
    times: object
    starts: object
    lengths: object

    def records(self):
        """The records as (port, host_time_s, payload) tuples."""
        for p, t, a, n in zip(self.ports.tolist(), self.times.tolist(), self.starts.tolist(), self.lengths.tolist()):
            yield p, t, self.buf[a:a + n]


def iter_session_log_runs(f, size: int, name: str, sess: Session, block: int = READ_BLOCK_BYTES,
                          run_bytes: int = 1 << 20):
    """``iter_session_log`` with runs of intact data records (up to ``run_bytes`` of payload) as
    DataRun (checked by a compiled loop, acquire/recwalk.py) and every other data record as
    (port, host_time_s, payload)."""
    import numpy as np

    from .recwalk import walk_data_records
    if not size:
        raise UserError(f"{name} is empty: not a session log (nothing was recorded)")
    w = _Window(f, size, block)
    w.want(len(MAGIC))
    if not is_session_log(w.buf[:len(MAGIC)]):
        raise UserError(f"{name} is not a gyromag session log (wrong magic bytes); record one with `gyromag record`")
    sess.size_bytes = size
    if size < len(MAGIC):
        sess.note = f"cut at byte {size}: inside the file magic (no header)"
        return
    notes: list[str] = []
    pos, first = len(MAGIC), True
    while pos < w.size:
        w.drop(pos)
        if not first:  # after the header: intact data records a run at a time
            ports, times, starts, lengths, end = walk_data_records(np.frombuffer(w.buf, np.uint8), pos - w.base,
                                                                   MAX_PAYLOAD, DATA, run_bytes)
            if len(starts):
                yield DataRun(w.buf, ports, times, starts, lengths)
                pos = end + w.base
                continue
        r = w.parse_at(pos)
        if not isinstance(r, tuple):  # corrupt, or cut by the end of the file: is there a valid record after it?
            cut = _cut_note(w, pos, first) if r == "short" else None
            nxt = _resync(w, pos)
            if nxt is None:
                notes.append(cut or f"bytes {pos}..{w.size} are not valid records (corrupt or cut); ignored")
                break
            notes.append(f"bytes {pos}..{nxt} corrupt; skipped ({nxt - pos} bytes skipped)")
            sess.bytes_skipped += nxt - pos
            pos = nxt
            continue
        rtype, port, t, payload = r
        pos += REC_OVERHEAD + len(payload)
        if first:
            first = False
            if rtype != HEADER:
                notes.append("header record missing")
            else:
                sess.header = _header(payload, notes, name)
                continue
        if rtype == DATA:
            yield port, t, payload
        else:
            _take_record(sess, rtype, port, t, payload, notes)
        if sess.complete:
            if pos < w.size:
                notes.append(f"{w.size - pos} bytes after the end record ignored")
            break
    if not sess.complete and not notes:
        notes.append(f"no end record: recording was not closed cleanly (file ends at byte {w.size} on a record boundary)")
    sess.note = "; ".join(notes) if notes else None


def _cut_note(w: _Window, pos: int, first: bool) -> str:
    """The note for a last record cut by the end of the file at ``pos``."""
    L = w.size
    need = f"at least {REC_OVERHEAD}"
    if L - pos >= _REC.size:
        need = str(REC_OVERHEAD + _REC.unpack_from(w.mv, pos - w.base)[2])
    what = "header record" if first else "last record"
    return f"cut at byte {L}: {what} incomplete ({L - pos} of {need} bytes)"


def _header(payload: bytes, notes: list[str], name: str) -> dict:
    """The header record's JSON; a newer format version is a one-line error."""
    header = _json(payload, notes, "header")
    if header.get("format_version", FORMAT_VERSION) > FORMAT_VERSION:
        raise UserError(f"{name}: session log format version {header.get('format_version')} is newer than "
                        f"this gyromag reads ({FORMAT_VERSION}); upgrade gyromag")
    return header


def _take_record(sess: Session, rtype: int, port: int, t: float, payload: bytes, notes: list[str]) -> None:
    """A data, event or end record into the session (other types are skipped)."""
    if rtype == DATA:
        sess.chunks.append((port, t, payload))
    elif rtype == EVENT:
        ev = _json(payload, notes, "event")
        ev.setdefault("port_index", port)
        ev["host_time_s"] = t
        sess.events.append(from_log(ev))
    elif rtype == END:
        sess.end = _json(payload, notes, "end")
        sess.complete = True


def _json(payload: bytes, notes: list[str], what: str) -> dict:
    try:
        v = json.loads(payload.decode("utf-8"))
        return v if isinstance(v, dict) else {"value": v}
    except ValueError:
        notes.append(f"unreadable {what} JSON")
        return {}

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
    body = buf[pos:pos + _REC.size + length]
    (crc,) = struct.unpack_from("<I", buf, end - 4)
    if zlib.crc32(body) != crc:
        return None
    return rtype, port, t, bytes(buf[pos + _REC.size:pos + _REC.size + length])


# Where a record can start: a known type, any port, then a length of at most MAX_PAYLOAD (u32 LE:
# top byte 0, next at most 0x10). A C-speed prefilter; _parse_at checks each candidate's CRC.
_CANDIDATE = re.compile(rb"[\x00-\x03].{3}[\x00-\x10]\x00", re.DOTALL)


_NONZERO = re.compile(rb"[^\x00]")


def _resync(buf: memoryview, pos: int) -> int | None:
    """Next position after pos holding a CRC-valid record (None if none): skips a corrupt stretch."""
    L = len(buf)
    p = pos + 1
    while p + REC_OVERHEAD <= L:
        m = _CANDIDATE.search(buf, p)
        if m is None:
            return None
        p = m.start()
        if isinstance(_parse_at(buf, p), tuple):
            return p
        p = _after_zeros(buf, p + 1)
    return None


def _after_zeros(buf: memoryview, p: int) -> int:
    """The first position at or after p where a record can start, past a run of zero bytes
    (zero-filled blocks after a crash): an all-zero record is never valid (its CRC is not 0)."""
    if buf[p:p + REC_OVERHEAD] != bytes(REC_OVERHEAD):
        return p
    m = _NONZERO.search(buf, p)
    return len(buf) if m is None else max(p, m.start() - REC_OVERHEAD + 1)


def read_session_log(path: str | os.PathLike) -> Session:
    """Read a session log; any prefix of a valid log (a crash at any byte) reads without error.

    Raises UserError (one line) if the file is missing, empty or not a session log.
    """
    path = os.fspath(path)
    return parse_session_log(read_input(path, what="a session log"), name=path)


def parse_session_log(data: bytes, name: str = "<bytes>") -> Session:
    """``read_session_log`` on bytes already in memory."""
    if not data:
        raise UserError(f"{name} is empty: not a session log (nothing was recorded)")
    if not is_session_log(data[:len(MAGIC)]):
        raise UserError(f"{name} is not a gyromag session log (wrong magic bytes); record one with `gyromag record`")
    L = len(data)
    if L < len(MAGIC):
        return Session(header={}, note=f"cut at byte {L}: inside the file magic (no header)", size_bytes=L)
    buf = memoryview(data)
    pos = len(MAGIC)
    sess = Session(header={}, size_bytes=L)
    notes: list[str] = []
    first = True
    while pos < L:
        r = _parse_at(buf, pos)
        if not isinstance(r, tuple):  # corrupt, or cut by the end of the file: is there a valid record after it?
            nxt = _resync(buf, pos)
            if nxt is None:
                notes.append(_cut_note(buf, pos, first) if r == "short" else
                             f"bytes {pos}..{L} are not valid records (corrupt or cut); ignored")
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
        _take_record(sess, rtype, port, t, payload, notes)
        if sess.complete:
            if pos < L:
                notes.append(f"{L - pos} bytes after the end record ignored")
            break
    if not sess.complete and not notes:
        notes.append(f"no end record: recording was not closed cleanly (file ends at byte {L} on a record boundary)")
    sess.note = "; ".join(notes) if notes else None
    return sess


def _cut_note(buf: memoryview, pos: int, first: bool) -> str:
    """The note for a last record cut by the end of the file at ``pos``."""
    L = len(buf)
    need = "at least %d" % REC_OVERHEAD
    if L - pos >= _REC.size:
        need = str(REC_OVERHEAD + _REC.unpack_from(buf, pos)[2])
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

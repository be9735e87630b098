"""The session-log reader as it was before it streamed: the whole file in one buffer. Kept as
the test oracle of acquire/sessionlog.py's block-wise reader (tests/test_source.py compares them
on damaged logs), as tests/decoder_reference.py is the decoder's."""
from __future__ import annotations

import re
import struct
import zlib

from gyromag.acquire.errors import UserError
from gyromag.acquire.sessionlog import (  # the records' meaning is shared; the whole-buffer walk is the oracle's own
    _REC,
    HEADER,
    KNOWN_TYPES,
    MAGIC,
    MAX_PAYLOAD,
    REC_OVERHEAD,
    Session,
    _header,
    _take_record,
    is_session_log,
)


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
    need = f"at least {REC_OVERHEAD}"
    if L - pos >= _REC.size:
        need = str(REC_OVERHEAD + _REC.unpack_from(buf, pos)[2])
    what = "header record" if first else "last record"
    return f"cut at byte {L}: {what} incomplete ({L - pos} of {need} bytes)"

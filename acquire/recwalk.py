"""The session-log reader's fast path: a compiled walk over a run of intact data records.

A log of an hour at 2 x 1 kHz holds about 720 000 records; checked one by one in Python they
cost more than decoding their frames. ``walk_data_records`` checks records in a loop compiled
with numba, exactly as sessionlog._parse_at does (known type, length at most MAX_PAYLOAD, the
whole record present, CRC-32 of type .. payload), and stops at the first record that is not an
intact DATA record (a header, event or end record, a corrupt or cut one): the Python reader
takes that one, with its resync and notes, and the walk goes on after it. The CRC-32 is
zlib's (reflected polynomial 0xEDB88320), written here because numba cannot call zlib.
"""
from __future__ import annotations

import numba
import numpy as np


def _crc32_table() -> np.ndarray:
    t = np.zeros(256, np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        t[i] = c
    return t


CRC32_TABLE = _crc32_table()
_HEAD = 14  # type u8, port u8, length u32, host_time_s f64


@numba.njit(cache=True, nogil=True)
def _walk(buf, pos, max_payload, data_type, table, max_bytes, starts, lengths):  # pragma: no cover - compiled
    """From ``pos``: the intact DATA records one after the other, until ``max_bytes`` of payload;
    (how many, position after them)."""
    L = buf.shape[0]
    n = 0
    p = pos
    total = 0
    while n < starts.shape[0] and L - p >= _HEAD and total < max_bytes:
        rtype = buf[p]
        length = np.int64(buf[p + 2]) | (np.int64(buf[p + 3]) << 8) | (np.int64(buf[p + 4]) << 16) \
            | (np.int64(buf[p + 5]) << 24)
        if rtype != data_type or length > max_payload:
            break
        end = p + _HEAD + length + 4
        if end > L:
            break
        c = np.uint32(0xFFFFFFFF)
        for i in range(p, end - 4):
            c = table[(c ^ buf[i]) & 0xFF] ^ (c >> np.uint32(8))
        c = c ^ np.uint32(0xFFFFFFFF)
        stored = np.uint32(buf[end - 4]) | (np.uint32(buf[end - 3]) << 8) | (np.uint32(buf[end - 2]) << 16) \
            | (np.uint32(buf[end - 1]) << 24)
        if c != stored:
            break
        starts[n] = p
        lengths[n] = length
        total += length
        n += 1
        p = end
    return n, p


def walk_data_records(buf: np.ndarray, pos: int, max_payload: int, data_type: int, max_bytes: int = 1 << 20,
                      max_records: int = 1 << 16):
    """The run of intact DATA records starting at ``pos`` in ``buf`` (uint8), ending once it
    holds ``max_bytes`` of payload: (ports, host times (s), payload starts, payload lengths, the
    position after the run). Empty when the record at ``pos`` is not one."""
    starts = np.empty(max_records, np.int64)
    lengths = np.empty(max_records, np.int64)
    n, end = _walk(buf, pos, max_payload, data_type, CRC32_TABLE, max_bytes, starts, lengths)
    starts, lengths = starts[:n], lengths[:n]
    ports = buf[starts + 1] if n else np.zeros(0, np.uint8)
    times = buf[(starts + 6)[:, None] + np.arange(8)].copy().view("<f8")[:, 0] if n else np.zeros(0)
    return ports, times, starts + _HEAD, lengths, int(end)


@numba.njit(cache=True, nogil=True)
def _gather(buf, starts, lengths, out):  # pragma: no cover - compiled
    k = 0
    for j in range(starts.shape[0]):
        a = starts[j]
        for i in range(lengths[j]):
            out[k + i] = buf[a + i]
        k += lengths[j]


def gather(buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> bytes:
    """The payloads ``buf[starts[j]:starts[j] + lengths[j]]`` one after the other (copied once,
    without an index per byte)."""
    out = np.empty(int(lengths.sum()), np.uint8)
    _gather(buf, starts, lengths, out)
    return out.tobytes()


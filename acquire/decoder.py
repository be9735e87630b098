"""Decoder for gyromag wire format v1 (docs/frame-format.md): bytes in, sample table out.

One compiled core, ``_decode_seq``, serves both paths:
- ``FrameDecoder.feed(chunk, host_time_s)`` is the incremental path: it keeps the few bytes of a
  frame cut by the end of a chunk (at most 68) and the per-sensor unwrap state between calls;
- ``decode_bytes(data, ...)`` is the whole-file path: one call over the whole buffer.
Both give identical samples and counters for any chunking, and both match a second, vectorised
numpy implementation kept as a test oracle (tests/decoder_reference.py; the hypothesis tests in
tests/test_decoder_properties.py compare them).

Resync rule (spec): scan for ``AA 55``; a candidate whose N is out of range [8, 64] or whose CRC
fails is rejected and the search goes on from the byte after its first sync byte. A valid frame
is consumed whole, so sync pairs inside it are never examined. The core is this rule as a loop.

Sequence and clock: per sensor, the u16 seq and u32 device time are unwrapped with the signed
modular difference to the previous sample frame of that sensor (a step of more than half the
range backwards counts as out of order). A frame with the same seq as the previous frame of its
sensor is a duplicate: it is counted and dropped. Gaps count frames lost: sum of (step - 1) over
forward steps. Info frames do not take part in seq unwrapping (their seq may be 0).

A frame of type 0x01 whose N is not 26, or of type 0x02 whose N is not 20, is counted as
``unknown_type`` (it is CRC-valid, so it is skipped whole).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, fields
from typing import Callable

import numba
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .crc import TABLES_FLAT, crc16_one
from .jitcall import entry_point
from .samples import SAMPLE_DTYPE
from .wire import (
    DEFAULT_SCALES,
    INFO_FRAME_BYTES,
    N_MAX,
    N_MIN,
    N_SAMPLE,
    SAMPLE_FRAME_BYTES,
    TYPE_INFO,
    TYPE_SAMPLE,
    DeviceInfo,
    Scales,
)

_SAMPLE_FRAME = np.dtype(
    [("sync", "<u2"), ("n", "u1"), ("type", "u1"), ("id", "u1"), ("seq", "<u2"), ("time", "<u4"),
     ("acc", "<i2", 3), ("gyro", "<i2", 3), ("mag", "<i2", 3), ("crc", "<u2")]
)
_INFO_FRAME = np.dtype(
    [("sync", "<u2"), ("n", "u1"), ("type", "u1"), ("id", "u1"), ("seq", "<u2"), ("time", "<u4"),
     ("rate", "<u2"), ("acc_lsb", "<u2"), ("gyro_lsb10", "<u2"), ("mag_nt", "<u2"), ("fw", "u1", 3),
     ("reserved", "u1"), ("crc", "<u2")]
)
assert _SAMPLE_FRAME.itemsize == SAMPLE_FRAME_BYTES and _INFO_FRAME.itemsize == INFO_FRAME_BYTES



@dataclass
class SensorCounters:
    """Counters of one sensor id on one port."""

    ok: int = 0  #: CRC-valid frames of a known type (samples + info)
    samples: int = 0  #: samples output (duplicates excluded)
    info: int = 0  #: info frames
    unknown_type: int = 0
    gaps: int = 0  #: frames lost, from seq steps (modulo 65536)
    duplicates: int = 0
    out_of_order: int = 0
    seq_conflicts: int = 0  #: frames with the previous frame's seq but another device time (dropped as duplicates): two devices with one sensor id

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class PortCounters(SensorCounters):
    """Counters of one port (a byte stream): the sums over its sensors plus byte-level ones."""

    crc_fail: int = 0  #: candidates with a valid sync and N whose CRC failed
    bytes_skipped: int = 0  #: bytes not part of any CRC-valid frame (includes a truncated tail at finish)
    bytes_in: int = 0


def _info_of(f) -> DeviceInfo:
    """DeviceInfo from one parsed info frame (a zero scale keeps the default, never divides by zero)."""
    d = DEFAULT_SCALES
    return DeviceInfo(
        sample_rate_hz=int(f["rate"]),
        scales=Scales(int(f["acc_lsb"]) or d.acc_lsb_per_g, int(f["gyro_lsb10"]) or d.gyro_lsb_per_dps_x10,
                      int(f["mag_nt"]) or d.mag_nT_per_lsb),
        firmware=tuple(int(v) for v in f["fw"]),
    )


def _rows(buf: np.ndarray, starts: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """The frames starting at ``starts`` as a structured array of ``dtype``."""
    k = dtype.itemsize
    if starts.size == 0:
        return np.zeros(0, dtype)
    return sliding_window_view(buf, k)[starts].copy().view(dtype)[:, 0]


@numba.njit(cache=True, nogil=True)
def _fill_row(buf, p, k0, k1, k2, seq, t_us, host_s, r):  # pragma: no cover - compiled
    """One output row from the sample frame at ``p``, with the scale fields k0, k1, k2 (acc LSB per g,
    gyro LSB per dps x 10, mag nT per LSB). Physical values use wire.Scales' formulas on the exact
    integer fields, so 3 mag counts give 3 * 150 / 1000 = 0.45 uT (counts * 0.15 would give
    0.44999999999999996)."""
    r.sensor_id = buf[p + 4]
    for j in range(7):  # the padding defined, so tables compare bytewise (the output is np.empty)
        r._pad[j] = 0
    r.seq = seq
    r.device_time_us = t_us
    r.device_time_s = t_us / 1e6
    r.host_time_s = host_s
    for j in range(3):
        a = np.int16(np.uint16(buf[p + 11 + 2 * j] | (np.uint16(buf[p + 12 + 2 * j]) << 8)))
        g = np.int16(np.uint16(buf[p + 17 + 2 * j] | (np.uint16(buf[p + 18 + 2 * j]) << 8)))
        m = np.int16(np.uint16(buf[p + 23 + 2 * j] | (np.uint16(buf[p + 24 + 2 * j]) << 8)))
        r.acc_g[j] = a / k0
        r.gyro_dps[j] = (g * 10.0) / k1
        r.mag_uT[j] = (m * k2) / 1000.0


# Columns of the per-sensor state and counter tables of the sequential kernel (FrameDecoder).
_ST_SEQ_RAW, _ST_SEQ, _ST_TIME_RAW, _ST_TIME_US, _ST_SEQ_MAX, _ST_FIRST_US = range(6)  # _ST_SEQ_RAW < 0: no sample yet
_COUNTER_NAMES = tuple(f.name for f in fields(SensorCounters))  # ok, samples, info, unknown_type, gaps, duplicates, out_of_order, seq_conflicts
_C_OK, _C_SAMPLES, _C_INFO, _C_UNKNOWN, _C_GAPS, _C_DUP, _C_OOO, _C_CONFLICT = range(8)
_D_CRC_FAIL, _D_SKIPPED, _D_BYTES_IN = 0, 1, 2  # the port-level counters the state keeps (the rest are sums over sensors)
_DEFAULT_K = np.array([DEFAULT_SCALES.acc_lsb_per_g, DEFAULT_SCALES.gyro_lsb_per_dps_x10, DEFAULT_SCALES.mag_nT_per_lsb], float)


#: A decoder's state, one record (the compiled scans' one argument for it; FrameDecoder views its fields).
_STATE_DTYPE = np.dtype((np.record, [
    ("st", np.int64, (256, 6)),  # per sensor id: _ST_* columns
    ("k", np.float64, (256, 3)),  # per sensor id: current scales
    ("cnt", np.int64, (256, len(_COUNTER_NAMES))),  # per sensor id: cumulative counters
    ("port", np.int64, 3),  # cumulative crc_fail, bytes_skipped, bytes_in
    ("seen", np.int64, 257),  # sensor ids in the order they first sent a frame; their count last
    ("pmeta", np.int64, 3),  # FrameDecoder's pending bytes, the chunks they came from, feed's next output row
]))


#: what the scan finds at a sync candidate (``_candidate``)
_NOT_A_FRAME, _WAIT, _FRAME, _CRC_FAIL = 0, 1, 2, 3


@numba.njit(cache=True, nogil=True, inline="always")  # one loop after compilation
def _candidate(buf, p, final):  # pragma: no cover - compiled
    """What starts at byte ``p`` (buf[p] == 0xAA): (kind, end). _WAIT: a frame may start here that
    the next chunk completes (never at the end of the stream); _NOT_A_FRAME and _CRC_FAIL: move on
    by one byte; _FRAME: a CRC-valid frame up to ``end``."""
    L = buf.shape[0]
    if p + 1 >= L:  # a lone AA at the end may start a frame the next chunk completes
        return (_NOT_A_FRAME if final else _WAIT), p
    if buf[p + 1] != 0x55:
        return _NOT_A_FRAME, p
    if p + 2 >= L:  # sync without N yet
        return (_NOT_A_FRAME if final else _WAIT), p
    n = np.int64(buf[p + 2])
    if n < N_MIN or n > N_MAX:
        return _NOT_A_FRAME, p
    end = p + n + 5
    if end > L:  # incomplete candidate: judged when the rest arrives (or skipped at the end)
        return (_NOT_A_FRAME if final else _WAIT), p
    stored = np.int64(buf[p + n + 3]) | (np.int64(buf[p + n + 4]) << 8)
    if n == N_SAMPLE:  # the sample frame's length as a constant: its 27 lookups unrolled
        crc = crc16_one(buf, p + 2, N_SAMPLE + 1, TABLES_FLAT)  # a global array: a constant of the compiled code
    else:
        crc = crc16_one(buf, p + 2, n + 1, TABLES_FLAT)
    if crc != stored:
        return _CRC_FAIL, p
    return _FRAME, end


@numba.njit(cache=True, nogil=True, inline="always")  # one loop after compilation
def _take_info(buf, p, sid, k, cnt):  # pragma: no cover - compiled
    """An info frame: the sensor's scales from now on (0 keeps the default)."""
    cnt[sid, _C_INFO] += 1
    for j in range(3):  # acc LSB per g, gyro LSB per dps x 10, mag nT per LSB
        v = np.int64(buf[p + 13 + 2 * j]) | (np.int64(buf[p + 14 + 2 * j]) << 8)
        k[sid, j] = v if v != 0 else _DEFAULT_K[j]


@numba.njit(cache=True, nogil=True, inline="always")  # one loop after compilation
def _unwrap(buf, p, sid, st, cnt):  # pragma: no cover - compiled
    """A sample frame's seq and device time, unwrapped against the sensor's previous sample, with the
    gap, out-of-order and duplicate counts. Returns whether the sample is new (not a duplicate).
    Gaps count the frames skipped past the highest seq seen; a late frame (out of order, below
    it) fills one of them, so two swapped frames are one out of order and no loss."""
    seq_raw = np.int64(buf[p + 5]) | (np.int64(buf[p + 6]) << 8)
    t_raw = np.int64(0)
    for j in range(4):
        t_raw |= np.int64(buf[p + 7 + j]) << (8 * j)
    first = st[sid, _ST_SEQ_RAW] < 0
    t_prev = st[sid, _ST_TIME_RAW]
    if first:
        st[sid, _ST_SEQ] = seq_raw
        st[sid, _ST_TIME_US] = t_raw
        st[sid, _ST_FIRST_US] = t_raw
        st[sid, _ST_SEQ_MAX] = seq_raw - 1
        dseq = np.int64(0)
    else:
        dseq = ((seq_raw - st[sid, _ST_SEQ_RAW] + 32768) & 0xFFFF) - 32768  # & is % for a power of two
        st[sid, _ST_SEQ] += dseq
        st[sid, _ST_TIME_US] += ((t_raw - st[sid, _ST_TIME_RAW] + 2147483648) & 0xFFFFFFFF) - 2147483648
    st[sid, _ST_SEQ_RAW] = seq_raw
    st[sid, _ST_TIME_RAW] = t_raw
    if dseq < 0:
        cnt[sid, _C_OOO] += 1
    if dseq == 0 and not first:
        cnt[sid, _C_DUP] += 1
        if t_raw != t_prev:
            cnt[sid, _C_CONFLICT] += 1
        return False
    seq = st[sid, _ST_SEQ]
    if seq > st[sid, _ST_SEQ_MAX]:
        cnt[sid, _C_GAPS] += seq - st[sid, _ST_SEQ_MAX] - 1
        st[sid, _ST_SEQ_MAX] = seq
    elif cnt[sid, _C_GAPS] > 0:
        cnt[sid, _C_GAPS] -= 1  # a late frame: one of the frames counted lost has come
    cnt[sid, _C_SAMPLES] += 1
    return True


@numba.njit(cache=True, nogil=True)
def _decode_seq(buf, final, chunk_ends, chunk_times, state, out, info_at):  # pragma: no cover - compiled
    """The spec's sequential scan, frame by frame: the rules of the module docstring as one compiled
    loop. Written by hand because a live chunk holds ~60 frames, where numpy's per-call costs
    dominate (benchmarks/bench_decode.py compares the two). tests/decoder_reference.py is the
    vectorised oracle.

    State carried across calls, in the one record of ``state`` (_STATE_DTYPE; one argument to unbox
    instead of six), per sensor id (rows of 256): ``st`` (seq_raw, seq, time_raw, time_us, seq_max,
    first time_us), ``k`` (current scales), ``cnt`` (cumulative SensorCounters); ``port`` the
    cumulative crc_fail and bytes_skipped (and bytes_in, kept by its callers); ``seen`` (257: the ids in the order they first sent a
    CRC-valid frame, their count last). Per call: ``out`` receives the samples, ``info_at`` the
    info frame offsets. Returns (n_samples, n_info, consumed).
    """
    S = state[0]
    st, k, cnt, port, seen = S.st, S.k, S.cnt, S.port, S.seen
    L = buf.shape[0]
    p = n_out = n_info = ci = framed = 0
    consumed = L
    while p < L:
        if buf[p] != 0xAA:
            p += 1
            continue
        kind, end = _candidate(buf, p, final)
        if kind == _WAIT:
            consumed = p
            break
        if kind != _FRAME:
            if kind == _CRC_FAIL:
                port[_D_CRC_FAIL] += 1
            p += 1
            continue
        framed += end - p
        ftype = buf[p + 3]
        sid = np.int64(buf[p + 4])
        if cnt[sid, _C_OK] == 0 and cnt[sid, _C_UNKNOWN] == 0:  # a sensor's first frame
            seen[seen[256]] = sid
            seen[256] += 1
        is_sample = ftype == TYPE_SAMPLE and end - p == SAMPLE_FRAME_BYTES
        is_info = ftype == TYPE_INFO and end - p == INFO_FRAME_BYTES
        cnt[sid, _C_OK if (is_sample or is_info) else _C_UNKNOWN] += 1
        if is_info:
            _take_info(buf, p, sid, k, cnt)
            info_at[n_info] = p
            n_info += 1
        elif is_sample and _unwrap(buf, p, sid, st, cnt):
            while chunk_ends[ci] <= end - 1:  # the chunk that completed this frame
                ci += 1
            _fill_row(buf, p, k[sid, 0], k[sid, 1], k[sid, 2], st[sid, _ST_SEQ], st[sid, _ST_TIME_US],
                      chunk_times[ci], out[n_out])
            n_out += 1
        p = end
    port[_D_SKIPPED] += consumed - framed
    return n_out, n_info, consumed


#: the most bytes a call can leave pending: a frame of the longest N but its last byte
_MAX_PENDING = N_MAX + 4


@numba.njit(cache=True, nogil=True, inline="always")  # one loop after compilation
def _put(dst, at, src):  # pragma: no cover - compiled
    """``dst[at:at + len(src)] = src`` for a uint8 array or bytes ``src``: a loop, which LLVM makes
    a block copy (~30 ns for 4 KiB), where numba's slice assignment copies element by element
    (~0.9 us) and takes no bytes."""
    d = dst[at:at + len(src)]  # indices from 0: no negative-index check to keep the loop from vectorising
    for i in range(len(src)):
        d[i] = src[i]


@numba.njit(cache=True, nogil=True, inline="always")  # one function after compilation
def _scan_pending(L, nc, final, pend, pends, ptimes, state, out, info_at, info_out):  # pragma: no cover - compiled
    """The first ``L`` bytes of ``pend`` (from ``nc`` chunks: ``pends``, ``ptimes``) through
    ``_decode_seq``; the info frames' bytes copied to ``info_out``, and what may start a frame
    the next chunk completes moved to the front (``state``'s ``pmeta`` updated). Returns
    (n_samples, n_info, n_pending)."""
    pmeta = state[0].pmeta
    n_out, n_info, consumed = _decode_seq(pend[:L], final, pends[:nc], ptimes[:nc], state, out, info_at)
    for j in range(n_info):
        _put(info_out[j], 0, pend[info_at[j]:info_at[j] + INFO_FRAME_BYTES])
    rem = L - consumed
    for i in range(rem):  # forward: the source is never behind the destination
        pend[i] = pend[consumed + i]
    m = 0
    for c in range(nc):
        if pends[c] > consumed:  # a chunk with bytes still pending
            pends[m] = pends[c] - consumed
            ptimes[m] = ptimes[c]
            m += 1
    pmeta[0], pmeta[1] = rem, m
    return n_out, n_info, rem


@numba.njit(cache=True, nogil=True)
def _feed_seq(data, lengths, times, final, pend, pends, ptimes, state, out, info_at, info_out):  # pragma: no cover - compiled
    """``FrameDecoder``'s pending bytes and the new chunks through ``_decode_seq``: what a Python
    call per 4 KiB chunk would cost in numpy calls (~2 us of ~9) done here. ``data`` holds the new
    chunks, ``lengths``/``times`` their lengths and host times; ``pend`` (capacity) holds the
    pending bytes, ``state``'s ``pmeta`` = (their count, the count of chunks they came from),
    ``pends`` and ``ptimes`` those chunks' end offsets and host times. The new bytes are appended to the pending
    ones, scanned, and what may start a frame the next chunk completes is moved to the front.
    The info frames' bytes are copied to ``info_out``. Returns (n_samples, n_info, n_pending)."""
    pmeta = state[0].pmeta
    npb, nc = pmeta[0], pmeta[1]
    L = npb + data.shape[0]
    _put(pend, npb, data)
    e = npb
    for i in range(lengths.shape[0]):
        if lengths[i] > 0:  # an empty chunk completes nothing
            e += lengths[i]
            pends[nc] = e
            ptimes[nc] = times[i]
            nc += 1
    return _scan_pending(L, nc, final, pend, pends, ptimes, state, out, info_at, info_out)


@numba.njit(cache=True, nogil=True)
def _feed_one(data, host_time_s, out, pend, pends, ptimes, state, info_at, info_out):  # pragma: no cover - compiled
    """``_feed_seq`` of one chunk (a uint8 array or bytes) received at ``host_time_s`` (s), not the
    last: feed's usual call, with scalars for the chunk's length and time, its samples written to
    ``out`` (a block shared by several calls) from row ``pmeta[2]`` on, and the byte count kept
    here. Returns (first row, end row, n_info), or (-1, -1, 0) having done nothing when the chunk
    is empty, or the pending bytes and it would overflow ``pend`` or their samples ``out``."""
    S = state[0]
    pmeta, port = S.pmeta, S.port
    npb, nc, at = pmeta[0], pmeta[1], pmeta[2]
    n = len(data)
    L = npb + n
    if n == 0 or L > pend.shape[0] or at + L // SAMPLE_FRAME_BYTES > out.shape[0]:
        return -1, -1, 0
    port[_D_BYTES_IN] += n
    _put(pend, npb, data)
    pends[nc] = L  # nc < _MAX_PENDING + 1 <= pends' capacity
    ptimes[nc] = host_time_s
    n_out, n_info, _ = _scan_pending(L, nc + 1, False, pend, pends, ptimes, state, out[at:], info_at, info_out)
    pmeta[2] = at + n_out
    return at, at + n_out, n_info


#: rows of feed's output blocks: 9 chunks' samples of 4 KiB, in 128 KiB
_OUT_BLOCK_ROWS = (128 << 10) // SAMPLE_DTYPE.itemsize


class FrameDecoder:
    """Incremental decoder for one port. Call ``feed`` for every chunk as it arrives, ``finish``
    once at the end of the stream (it judges a cut-off tail). Runs the compiled ``_feed_one`` or
    ``_feed_seq``, which keep the pending bytes and the counters in arrays; ``counters`` and
    ``sensor_counters`` read them when asked. ``feed``'s samples are consecutive rows of an output
    block shared by the calls until it is full (a structured array's allocation, ~0.5 us, once per
    block rather than per chunk)."""

    def __init__(self) -> None:
        self.info: dict[int, DeviceInfo] = {}  #: latest device info per sensor id
        self.on_info: Callable[[int, DeviceInfo], None] | None = None  #: called with each info frame
        # pending bytes (that may start a frame the next chunk completes; at most _MAX_PENDING): their
        # count in the state's pmeta, they at the front of _pend (capacity grown to the largest call)
        self._pend = np.zeros(0, np.uint8)
        self._pends = np.zeros(0, np.int64)  # those chunks' end offsets within _pend (grown with _pend)
        self._ptimes = np.zeros(0)  # and their host times
        self._info_at = np.zeros(0, np.int64)
        self._info_out = np.zeros((0, INFO_FRAME_BYTES), np.uint8)
        self._state = np.zeros(1, _STATE_DTYPE)  # what the compiled scans carry from call to call
        rec = self._state[0]
        self._st, self._k, self._cnt, self._port, self._seen, self._pmeta = (  # views of its fields
            rec.st, rec.k, rec.cnt, rec.port, rec.seen, rec.pmeta)
        self._st[:, _ST_SEQ_RAW] = -1
        self._k[:] = _DEFAULT_K
        self._len1, self._time1 = np.zeros(1, np.int64), np.zeros(1)  # feed's one chunk
        self._grow(0, 1)
        self._out = np.empty(0, SAMPLE_DTYPE)  # feed's output block (its next row: pmeta[2])
        self._out_refs = sys.getrefcount(self._out)  # its references when no samples of it are held
        # Decode nothing now: this loads the compiled scans (numba's cache, ~0.4 s once per process),
        # so a reader's first chunk is not held up by it while the port's bytes wait unstamped. The
        # buffers are read-only, as _feed's always are (numba compiles one version per array mutability).
        empty = np.frombuffer(b"", np.uint8)
        self._decode(empty, np.zeros(1, np.int64), np.zeros(1), final=True)
        self._feed(empty, self._len1, self._time1, final=False)
        # feed's two forms of _feed_one, without numba's dispatch: for bytes, and for the 1-d C-contiguous
        # uint8 array np.frombuffer makes of any other buffer (writable or not: the read-only flag only
        # restricts what compiled code may do, it changes no layout)
        self._feed_array, self._feed_bytes = (entry_point(_feed_one, chunk, 0.0, self._out, *self._bufs)
                                              for chunk in (empty, b""))

    @property
    def counters(self) -> PortCounters:
        """The port's counters now (a snapshot): the sums over its sensors and the byte-level ones."""
        return PortCounters(*self._cnt.sum(axis=0).tolist(), crc_fail=int(self._port[_D_CRC_FAIL]),
                            bytes_skipped=int(self._port[_D_SKIPPED]), bytes_in=int(self._port[_D_BYTES_IN]))

    @property
    def sensor_counters(self) -> dict[int, SensorCounters]:
        """Per sensor id, in the order the sensors first sent a frame: its counters now (snapshots)."""
        return {s: SensorCounters(*self._cnt[s].tolist()) for s in self._seen[:self._seen[256]].tolist()}

    def device_span_s(self, sensor_id: int) -> float:
        """Device time from sensor ``sensor_id``'s first sample to its last (s; 0 before two)."""
        row = self._st[int(sensor_id)]
        return 0.0 if row[_ST_SEQ_RAW] < 0 else (int(row[_ST_TIME_US]) - int(row[_ST_FIRST_US])) / 1e6

    @property
    def pending_bytes(self) -> int:
        """Bytes held back because they may start a frame that the next chunk completes."""
        return int(self._pmeta[0])

    def feed(self, chunk: bytes, host_time_s: float = float("nan")) -> np.ndarray:
        """Called with each received chunk (any size); returns the samples it completed."""
        if type(chunk) is bytes:  # a serial port's reads: no array made (~0.2 us)
            at, end, n_info = self._feed_bytes(chunk, host_time_s, self._out, *self._bufs)
        else:
            at, end, n_info = self._feed_array(np.frombuffer(chunk, np.uint8), host_time_s, self._out, *self._bufs)
        if at < 0:
            return self._feed_other(chunk, host_time_s)
        if n_info:
            self._take_info(self._info_out[:n_info].copy().view(_INFO_FRAME)[:, 0])
        return self._out[at:end]

    def _feed_other(self, chunk: bytes, host_time_s: float) -> np.ndarray:
        """``feed`` of the chunks ``_feed_one`` leaves: an empty one, one longer than the pending
        buffer's room (through ``_feed``, which grows it), or one that finds the output block full
        (a new block)."""
        data = np.frombuffer(chunk, np.uint8)
        n = data.shape[0]
        if not n:
            return np.zeros(0, SAMPLE_DTYPE)
        if self._pmeta[0] + n > self._pend.shape[0]:
            self._port[_D_BYTES_IN] += n
            self._len1[0], self._time1[0] = n, host_time_s
            return self._feed(data, self._len1, self._time1, False)
        rows = max(_OUT_BLOCK_ROWS, self._pend.shape[0] // SAMPLE_FRAME_BYTES)
        if sys.getrefcount(self._out) > self._out_refs or self._out.shape[0] < rows:
            self._out = np.empty(rows, SAMPLE_DTYPE)  # its samples are still held (views of the block): a new one
        self._pmeta[2] = 0  # else the block again, still in the cache (fresh memory costs ~3 us a block in page faults)
        return self.feed(chunk, host_time_s)

    def feed_many(self, chunks: list[bytes], host_times_s) -> np.ndarray:
        """``feed`` of each chunk in turn (each with its host time), in one call of the compiled
        scan: the same samples and counters as feeding them one by one. For readers of files
        (acquire/source.py), where a Python call per small chunk would dominate."""
        return self.feed_block(b"".join(chunks), np.array([len(c) for c in chunks], np.int64), host_times_s)

    def feed_block(self, data: bytes, lengths, host_times_s) -> np.ndarray:
        """``feed_many`` of chunks given as one buffer: ``data`` is the chunks one after the
        other, ``lengths`` their lengths."""
        lengths = np.asarray(lengths, dtype=np.int64)
        if not (lengths > 0).any():
            return np.zeros(0, SAMPLE_DTYPE)
        self._port[_D_BYTES_IN] += int(lengths.sum())
        return self._feed(np.frombuffer(data, np.uint8), lengths, np.asarray(host_times_s, dtype=np.float64), False)

    def finish(self) -> np.ndarray:
        """Called once at the end of the stream: frames still pending are judged as they are."""
        if not self._pmeta[0]:
            return np.zeros(0, SAMPLE_DTYPE)
        return self._feed(np.frombuffer(b"", np.uint8), self._len1[:0], self._time1[:0], True)

    def _feed(self, data: np.ndarray, lengths: np.ndarray, times: np.ndarray, final: bool) -> np.ndarray:
        """The pending bytes and ``data`` (chunks of ``lengths``, received at ``times``) through the
        compiled scan; returns the samples completed."""
        if data.flags.writeable:  # a bytearray's: typed read-only like bytes (one compiled version)
            data.flags.writeable = False
        npend = int(self._pmeta[0])
        cap = npend + data.shape[0]
        if cap > self._pend.shape[0] or self._pends.shape[0] < npend + lengths.shape[0]:
            self._grow(cap, lengths.shape[0])
        out = np.empty(cap // SAMPLE_FRAME_BYTES, SAMPLE_DTYPE)  # every field of a row is written, its padding too
        n_out, n_info, _ = _feed_seq(data, lengths, times, final, self._pend, self._pends, self._ptimes,
                                     self._state, out, self._info_at, self._info_out)
        if n_info:
            self._take_info(self._info_out[:n_info].copy().view(_INFO_FRAME)[:, 0])
        return out[:n_out]

    def _grow(self, nbytes: int, nchunks: int) -> None:
        """Room for ``nbytes`` pending and new bytes in ``nchunks`` more chunks (kept for later calls)."""
        size = max(nbytes, 2 * self._pend.shape[0], 1 << 13)
        npend, nc = int(self._pmeta[0]), int(self._pmeta[1])
        pend = np.zeros(size, np.uint8)
        pend[:npend] = self._pend[:npend]
        csize = max(npend + nchunks, 2 * self._pends.shape[0], 128)  # >= _MAX_PENDING + 1: _feed_one needs no check
        pends, ptimes = np.zeros(csize, np.int64), np.zeros(csize)
        pends[:nc], ptimes[:nc] = self._pends[:nc], self._ptimes[:nc]
        self._pend, self._pends, self._ptimes = pend, pends, ptimes
        self._info_at = np.zeros(size // INFO_FRAME_BYTES + 1, np.int64)
        self._info_out = np.zeros((size // INFO_FRAME_BYTES + 1, INFO_FRAME_BYTES), np.uint8)
        self._bufs = (self._pend, self._pends, self._ptimes, self._state, self._info_at, self._info_out)  # _feed_one's last arguments

    def _take_info(self, frames: np.ndarray) -> None:
        """The info frames found (parsed _INFO_FRAME rows): the latest per sensor, and on_info."""
        for f in frames:
            s = int(f["id"])
            self.info[s] = info = _info_of(f)
            if self.on_info is not None:
                self.on_info(s, info)

    def _decode(self, buf: np.ndarray, chunk_ends: np.ndarray, chunk_times: np.ndarray, final: bool):
        """Decode the frames in the whole buffer ``buf`` at once (chunk_ends: cumulative end offsets;
        chunk_times: their host times; the pending bytes are not used); returns (samples, bytes
        consumed)."""
        L = buf.shape[0]
        out = np.empty(L // SAMPLE_FRAME_BYTES, SAMPLE_DTYPE)  # every field of a row is written, its padding too
        info_at = np.empty(L // INFO_FRAME_BYTES, np.int64)
        n_out, n_info, consumed = _decode_seq(buf, final, chunk_ends, chunk_times, self._state, out, info_at)
        if n_info:
            self._take_info(_rows(buf, info_at[:n_info], _INFO_FRAME))
        return out[:n_out], consumed


def decode_bytes(
    data: bytes | np.ndarray,
    chunk_ends: np.ndarray | None = None,
    chunk_host_times_s: np.ndarray | None = None,
) -> tuple[np.ndarray, FrameDecoder]:
    """Decode a whole byte stream at once: one call of the compiled scan over the whole buffer.

    ``chunk_ends`` (cumulative end offsets of the chunks as received) and ``chunk_host_times_s``
    give each sample the receive time of the chunk that completed its frame; without them
    host_time_s is NaN. Returns the samples and the decoder, whose counters/info describe the stream.
    """
    dec = FrameDecoder()
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.astype(np.uint8, copy=False)
    if buf.flags.writeable:  # typed read-only, as feed's buffers (one compiled version)
        buf = buf.view()
        buf.flags.writeable = False
    dec._port[_D_BYTES_IN] = buf.shape[0]
    if chunk_ends is None:
        chunk_ends = np.array([buf.shape[0]], dtype=np.int64)
        chunk_host_times_s = np.array([np.nan])
    out, _ = dec._decode(buf, np.asarray(chunk_ends, dtype=np.int64), np.asarray(chunk_host_times_s, dtype=np.float64), final=True)
    return out, dec

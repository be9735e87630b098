"""The decoder written a second way, as a test oracle: numpy over the whole buffer at once.

acquire/decoder.py decodes frame by frame (the spec's sequential scan, compiled). This module
finds the same frames without a sequential loop: every ``AA 55`` candidate is checked at once,
then the greedy chain of non-overlapping valid candidates is the set the sequential scan accepts
(``_greedy_chain``); seq and time are unwrapped with cumulative sums of signed modular steps.
The two share only the frame layouts and ``_info_of``, so the property tests that compare them
(tests/test_decoder_properties.py) check the rules, not one implementation against itself.
This was the product's whole-file decoder until the compiled scan proved faster on every input size.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gyromag.acquire.crc import crc16
from gyromag.acquire.decoder import (
    _INFO_FRAME,
    _SAMPLE_FRAME,
    PortCounters,
    SensorCounters,
    _info_of,
    _rows,
)
from gyromag.acquire.samples import SAMPLE_DTYPE
from gyromag.acquire.wire import (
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
from numpy.lib.stride_tricks import sliding_window_view


@dataclass
class _SensorState:
    """Unwrap state of one sensor, carried across chunks."""

    seq_raw: int = -1  # -1: no sample yet
    seq: int = 0
    seq_max: int = 0  # the highest unwrapped seq seen
    time_raw: int = 0
    time_us: int = 0
    scales: Scales = DEFAULT_SCALES


def _gaps(seq_new: np.ndarray, st: _SensorState, sc) -> int:
    """The change of the gap count over these new (non-duplicate) unwrapped seqs: frames skipped
    past the highest seq seen, less one for each late frame while any are counted lost."""
    m = np.maximum.accumulate(np.concatenate(([st.seq_max], seq_new)))
    ahead = seq_new > m[:-1]
    add = np.where(ahead, seq_new - m[:-1] - 1, 0)
    if len(m) > 1:
        st.seq_max = int(m[-1])
    if ahead.all():
        return int(add.sum())
    g = g0 = sc.gaps  # late frames: the clamp at zero makes it sequential
    for a, x in zip(ahead.tolist(), add.tolist()):
        g = g + x if a else max(g - 1, 0)
    return g - g0


def _signed_step(d: np.ndarray, modulus: int) -> np.ndarray:
    half = modulus // 2
    return (d + half) % modulus - half


def _sync_positions(buf: np.ndarray) -> np.ndarray:
    """Offsets p with buf[p:p+2] == AA 55, ascending (compared as u16 words at even and odd offsets)."""
    L = buf.shape[0]
    even = buf[: L - L % 2].view("<u2")
    odd = buf[1: 1 + (L - 1) - (L - 1) % 2].view("<u2") if L > 1 else even[:0]
    p = np.concatenate([np.flatnonzero(even == 0x55AA) * 2, np.flatnonzero(odd == 0x55AA) * 2 + 1])
    p.sort()
    return p.astype(np.int64)


def _greedy_chain(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Mask of the candidates the sequential scan accepts: each valid candidate that does not start
    inside an earlier accepted one. Fixed-point iteration; overlaps are rare, so it ends in 1-3 passes."""
    n = starts.shape[0]
    if n < 2 or np.all(starts[1:] >= ends[:-1]):
        return np.ones(n, dtype=bool)
    acc = np.ones(n, dtype=bool)
    while True:
        reach = np.maximum.accumulate(np.where(acc, ends, 0))
        prev_reach = np.concatenate(([0], reach[:-1]))
        new = starts >= prev_reach
        if np.array_equal(new, acc):
            return acc
        acc = new


def _id_counts(ids: np.ndarray) -> list[tuple[int, int]]:
    """(sensor id, count) pairs in id order."""
    cnt = np.bincount(ids, minlength=256)
    return [(int(i), int(cnt[i])) for i in np.flatnonzero(cnt)]




def _crc_ok(buf: np.ndarray, cand: np.ndarray, nlen: np.ndarray) -> np.ndarray:
    """CRC check of complete candidates: CRC over bytes 2 .. 2+N against the stored little-endian CRC."""
    if cand.size == 0:
        return np.zeros(0, dtype=bool)
    ok = np.zeros(cand.shape[0], dtype=bool)
    common = nlen == N_SAMPLE  # nearly every candidate: one group without a per-N pass
    groups = [(N_SAMPLE, np.flatnonzero(common))]
    rest = np.flatnonzero(~common)
    if rest.size:
        order = rest[np.argsort(nlen[rest], kind="stable")]
        vals, first = np.unique(nlen[order], return_index=True)
        groups += list(zip(vals.tolist(), np.split(order, first[1:])))
    for n, sel in groups:
        if sel.size:
            crcs = np.array([crc16(r.tobytes()) for r in sliding_window_view(buf, n + 1)[cand[sel] + 2]], dtype=np.int64)
            ok[sel] = crcs == _u_le(buf, cand[sel] + n + 3, 2)
    return ok


def _scan(buf: np.ndarray, final: bool):
    """Find the frames in ``buf``.

    Returns (starts, lens, consumed, crc_fail): accepted frame starts and lengths, the number of
    bytes consumed (the rest must be kept for the next chunk), and the CRC failures examined.
    """
    L = buf.shape[0]
    if L < 2:
        keep = L == 1 and buf[0] == 0xAA and not final
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0 if keep else L, 0
    cand = _sync_positions(buf)
    incomplete = []  # candidates that need more bytes to be judged
    if not final and buf[-1] == 0xAA:
        incomplete.append(L - 1)
    has_n = cand + 2 < L
    if not final and not has_n.all():
        incomplete.extend(cand[~has_n].tolist())
    cand = cand[has_n]
    nlen = buf[cand + 2].astype(np.int64)
    in_range = (nlen >= N_MIN) & (nlen <= N_MAX)
    cand, nlen = cand[in_range], nlen[in_range]
    ends = cand + nlen + 5
    complete = ends <= L
    if not final:
        incomplete.extend(cand[~complete].tolist())
    cand, nlen, ends = cand[complete], nlen[complete], ends[complete]
    ok = _crc_ok(buf, cand, nlen)
    starts, fends = cand[ok], ends[ok]
    chain = _greedy_chain(starts, fends)
    starts, fends = starts[chain], fends[chain]

    consumed = L
    if incomplete:
        for q in sorted(incomplete):
            i = np.searchsorted(starts, q, side="right") - 1
            if i < 0 or fends[i] <= q:  # not inside an accepted frame: the scan stops here
                consumed = q
                break
        keep = starts < consumed
        starts, fends = starts[keep], fends[keep]

    bad = cand[~ok]
    bad = bad[bad < consumed]
    if bad.size and starts.size:
        i = np.searchsorted(starts, bad, side="right") - 1
        covered = (i >= 0) & (fends[np.maximum(i, 0)] > bad)
        bad = bad[~covered]
    return starts, fends - starts, consumed, int(bad.size)


def _u_le(buf: np.ndarray, at: np.ndarray, nbytes: int) -> np.ndarray:
    """Unsigned little-endian integers of ``nbytes`` at offsets ``at``, as int64."""
    v = np.zeros(at.shape[0], dtype=np.int64)
    for j in range(nbytes):
        v |= buf[at + j].astype(np.int64) << (8 * j)
    return v


# Physical values from the exact integer scale fields, so 3 mag counts give 3 * 150 / 1000 = 0.45 uT
# (counts * 0.15 would give 0.44999999999999996): acc = counts / LSB_per_g, gyro = counts * 10 / LSB_x10,
# mag = counts * nT / 1000 (the formulas of wire.Scales).
def fill_samples_numpy(buf, starts, k, seq, t_us, host_s, out) -> None:
    """Fill ``out`` (SAMPLE_DTYPE) from the sample frames at ``starts`` with per-row scales ``k``
    (n, 3): acc LSB per g, gyro LSB per dps x 10, mag nT per LSB. The reference for the compiled form."""
    sf = _rows(buf, starts, _SAMPLE_FRAME)
    out["sensor_id"] = sf["id"]
    out["seq"] = seq
    out["device_time_us"] = t_us
    out["device_time_s"] = t_us / 1e6
    out["host_time_s"] = host_s
    np.divide(sf["acc"], k[:, 0:1], out=out["acc_g"])
    np.divide(np.multiply(sf["gyro"], 10.0), k[:, 1:2], out=out["gyro_dps"])
    np.divide(np.multiply(sf["mag"], k[:, 2:3]), 1000.0, out=out["mag_uT"])




class VectorDecoder:
    """The whole-buffer reference decoder: numpy over all frames at once (same attributes as FrameDecoder)."""

    def __init__(self) -> None:
        self.counters = PortCounters()
        self.sensor_counters: dict[int, SensorCounters] = {}
        self.info: dict[int, DeviceInfo] = {}
        self._state: dict[int, _SensorState] = {}

    def _sc(self, s: int) -> SensorCounters:
        return self.sensor_counters.setdefault(s, SensorCounters())

    def _new_info(self, s: int, frame) -> DeviceInfo:
        self.info[s] = info = _info_of(frame)
        return info

    def _decode(self, buf: np.ndarray, chunk_ends: np.ndarray, chunk_times: np.ndarray, final: bool):
        """Decode the frames in buf; returns (samples, consumed)."""
        starts, lens, consumed, crc_fail = _scan(buf, final)
        c = self.counters
        c.crc_fail += crc_fail
        c.bytes_skipped += consumed - int(lens.sum())
        if starts.size == 0:
            return np.zeros(0, SAMPLE_DTYPE), consumed
        ftype = buf[starts + 3]
        sid = buf[starts + 4]
        is_sample = (ftype == TYPE_SAMPLE) & (lens == SAMPLE_FRAME_BYTES)
        is_info = (ftype == TYPE_INFO) & (lens == INFO_FRAME_BYTES)
        unknown = ~(is_sample | is_info)
        host = chunk_times[np.searchsorted(chunk_ends, starts + lens - 1, side="right")]

        if unknown.any():
            for i, k in _id_counts(sid[unknown]):
                self._sc(i).unknown_type += k
                c.unknown_type += k
        for i, k in _id_counts(sid[is_sample | is_info]):
            self._sc(i).ok += k
            c.ok += k

        s_starts = starts[is_sample]
        inf = _rows(buf, starts[is_info], _INFO_FRAME)
        s_pos, i_pos = np.flatnonzero(is_sample), np.flatnonzero(is_info)
        ids = sid[is_sample]
        n = ids.shape[0]
        seq_all = _u_le(buf, s_starts + 5, 2)
        t_all = _u_le(buf, s_starts + 7, 4)
        seq = np.empty(n, np.int64)
        t_us = np.empty(n, np.int64)
        k = np.empty((n, 3))  # per-sample scale fields: acc LSB per g, gyro LSB per (dps) x 10, mag nT per LSB
        keep = np.ones(n, dtype=bool)
        sensors = [i for i, _ in _id_counts(sid[is_sample | is_info])]
        for s in sensors:
            st, sc = self._st(s), self._sc(s)
            rows = np.flatnonzero(ids == s) if len(sensors) > 1 else np.arange(n)
            irows = np.flatnonzero(inf["id"] == s)
            # Scales: each sample uses the latest info frame of its sensor before it.
            scale_tab = [st.scales]
            for r in irows.tolist():
                scale_tab.append(self._new_info(s, inf[r]).scales)
            sc.info += irows.size
            c.info += irows.size
            st.scales = scale_tab[-1]
            if rows.size == 0:
                continue
            tab = np.array([[x.acc_lsb_per_g, x.gyro_lsb_per_dps_x10, x.mag_nT_per_lsb] for x in scale_tab], dtype=float)
            if (tab == tab[0]).all():  # the usual case: info frames repeat the same scales
                k[rows] = tab[0]
            else:
                k[rows] = tab[np.searchsorted(i_pos[irows], s_pos[rows], side="right")]
            # Unwrap seq and time against the previous sample frame of this sensor.
            seq_raw, t_raw = seq_all[rows], t_all[rows]
            first_is_new = st.seq_raw < 0
            if first_is_new:
                st.seq_raw, st.seq, st.time_raw, st.time_us = int(seq_raw[0]), int(seq_raw[0]), int(t_raw[0]), int(t_raw[0])
                st.seq_max = int(seq_raw[0]) - 1
            dseq = _signed_step(np.diff(seq_raw, prepend=st.seq_raw), 1 << 16)
            dt = _signed_step(np.diff(t_raw, prepend=st.time_raw), 1 << 32)
            dup = dseq == 0
            if first_is_new:
                dup[0] = False
            conflicts = int((dup & (np.diff(t_raw, prepend=st.time_raw) != 0)).sum())
            seq_s = st.seq + np.cumsum(dseq)
            t_s = st.time_us + np.cumsum(dt)
            seq[rows], t_us[rows] = seq_s, t_s
            n_dup = int(dup.sum())
            if n_dup:
                keep[rows[dup]] = False
            ooo = int((dseq < 0).sum())
            gaps = _gaps(seq_s[~dup], st, sc)
            st.seq_raw, st.time_raw, st.seq, st.time_us = int(seq_raw[-1]), int(t_raw[-1]), int(seq_s[-1]), int(t_s[-1])
            for cc in (sc, c):
                cc.duplicates += n_dup
                cc.gaps += gaps
                cc.out_of_order += ooo
                cc.seq_conflicts += conflicts
                cc.samples += rows.size - n_dup
        host_s = host[is_sample]
        if not keep.all():
            s_starts, k, seq, t_us, host_s = s_starts[keep], k[keep], seq[keep], t_us[keep], host_s[keep]
        out = np.zeros(s_starts.shape[0], SAMPLE_DTYPE)  # zeros: padding bytes defined, so tables compare bytewise
        fill_samples_numpy(buf, s_starts, k, seq, t_us, host_s, out)
        return out, consumed

    def _st(self, s: int) -> _SensorState:
        return self._state.setdefault(s, _SensorState())


def decode_bytes_reference(data: bytes, chunk_ends=None, chunk_host_times_s=None) -> tuple[np.ndarray, VectorDecoder]:
    """What acquire.decoder.decode_bytes returns, computed the vectorised way."""
    dec = VectorDecoder()
    buf = np.frombuffer(data, dtype=np.uint8)
    dec.counters.bytes_in = int(buf.shape[0])
    if chunk_ends is None:
        chunk_ends, chunk_host_times_s = np.array([buf.shape[0]]), np.array([np.nan])
    out, _ = dec._decode(buf, np.asarray(chunk_ends, dtype=np.int64), np.asarray(chunk_host_times_s, dtype=np.float64), final=True)
    return out, dec

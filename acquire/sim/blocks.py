"""A scenario generated and encoded a block of true time at a time, for ``simulate --out`` and
benchmarks that write long recordings: memory is bounded by the block, not the trial.

The samples, their order and the bytes are those of ``scenarios.generate`` and
``stream.build_stream`` (faults off) for the same arguments, byte for byte: every per-sample
quantity is computed element-wise from the sample's time, the travel positions are integrated
in the same order (trajectory._TravelTable), and each sensor's noise comes from three copies of
its generator set to where the whole-trial draw of its accelerometer, gyro and magnetometer
noise begins (numpy's draws in sequence equal one big draw). Faults are not supported here
(their patterns are drawn for the whole trial at once): ``simulate --faults`` builds the whole
stream as before.
"""
from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..wire import (
    DEFAULT_SCALES,
    SAMPLE_FRAME_BYTES,
    DeviceInfo,
    encode_info,
    encode_samples,
)
from . import imu, scenarios
from .stream import DEFAULT_FIRMWARE

BLOCK_S = 20.0
"""True time per block (s): 20 s of 2 sensors at 1 kHz is 40 000 samples."""


@dataclass
class Block:
    """One block of the trial: its samples in emission order and their true emission times."""

    samples: np.ndarray
    t_s: np.ndarray
    truth: dict  #: sensor id -> scenarios.SensorTruth of this block's samples


def _positioned_rngs(p: scenarios.Plan, sid: int) -> tuple:
    """Three generators where the whole trial's accelerometer, gyro and magnetometer noise of
    sensor ``sid`` begin (imu.measure draws the three (n,3) arrays one after the other)."""
    g = scenarios.noise_rng(p, sid)
    out = [copy.deepcopy(g)]
    for _ in range(2):
        left = 3 * p.n[sid]
        while left:
            k = min(left, 1 << 20)
            g.standard_normal(k)  # consumes exactly what normal(0, s, k) does
            left -= k
        out.append(copy.deepcopy(g))
    return tuple(out)


def _first_at_or_after(p: scenarios.Plan, sid: int, t0: float) -> int:
    """The number of sensor ``sid``'s samples whose true time is before ``t0``."""
    spec, n, fs = p.specs[sid], p.n[sid], p.fs_hz
    guess = min(max(int(t0 * fs), 0), n)
    half = 64
    while True:
        lo, hi = max(0, guess - half), min(n, guess + half)
        _, t = imu.sample_times_at(spec, fs, np.arange(lo, hi, dtype=np.int64))
        i = int(np.searchsorted(t, t0, side="left"))
        if (0 < i < len(t)) or (i == 0 and lo == 0) or (i == len(t) and hi == n):
            return lo + i
        half *= 4


def iter_blocks(p: scenarios.Plan, block_s: float = BLOCK_S) -> Iterator[Block]:
    """The trial's samples a block of ``block_s`` true time at a time (emission order)."""
    rngs = {sid: _positioned_rngs(p, sid) for sid in p.sensor_ids}
    start = {sid: 0 for sid in p.sensor_ids}
    k = 0
    while any(start[sid] < p.n[sid] for sid in p.sensor_ids):
        k += 1
        t1 = k * block_s
        tables, truth = [], {}
        for sid in p.sensor_ids:
            end = _first_at_or_after(p, sid, t1)
            idx = np.arange(start[sid], end, dtype=np.int64)
            start[sid] = end
            if len(idx):
                t, tab, truth[sid] = scenarios.sensor_part(p, sid, idx, rngs[sid])
                tables.append((t, tab))
        if tables:
            samples, t = scenarios.emission_order(tables)
            yield Block(samples, t, truth)


def last_emission_s(p: scenarios.Plan) -> float:
    """The true time of the trial's last sample."""
    return max(float(imu.sample_times_at(p.specs[sid], p.fs_hz, np.array([p.n[sid] - 1]))[1][0])
               for sid in p.sensor_ids if p.n[sid])


class StreamEncoder:
    """``stream.build_stream`` (faults off) a block at a time: ``encode(block)`` returns that
    block's bytes (its sample frames, each info frame just before the first sample at or after
    its time), ``item_end`` / ``item_t_s`` those of build_stream's Stream for the block's samples."""

    def __init__(self, p: scenarios.Plan, info_period_s: float = 5.0, scales=DEFAULT_SCALES,
                 firmware: tuple = DEFAULT_FIRMWARE) -> None:
        self.p, self.scales = p, scales
        self.info = DeviceInfo(sample_rate_hz=round(p.fs_hz), scales=scales, firmware=tuple(firmware))
        t_end = last_emission_s(p) if any(p.n.values()) else 0.0
        self.info_times = list(np.arange(0.0, t_end + 1e-9, info_period_s)) if info_period_s > 0 else [0.0]
        self.info_times.sort()
        self.t_prev = -np.inf  # the previous block's last emission time
        self.done = {sid: 0 for sid in p.sensor_ids}  # samples of each sensor before this block
        self.bytes_out = 0
        self.samples = 0
        self.info_frames = 0

    def _inserts(self, block: Block) -> list[tuple[int, bytes]]:
        """(index in the block, info frame) in build_stream's order."""
        out = []
        t = block.t_s
        for ti in self.info_times:
            if not (self.t_prev < ti <= t[-1]):
                continue
            i = int(np.searchsorted(t, ti, side="left"))
            for sid in self.p.sensor_ids:
                tr = block.truth.get(sid)
                j = self.done[sid] + (int(np.searchsorted(tr.t_s, ti, side="left")) if tr is not None else 0)
                if j >= self.p.n[sid]:
                    continue
                spec = self.p.specs[sid]
                dev_us = int(round((spec.clock_offset_s + (1 + spec.clock_drift_ppm * 1e-6) * ti) * 1e6))
                seq0 = int(scenarios._per_sensor(self.p.overrides.get("seq_start"), sid) or 0)
                out.append((i, encode_info(sid, seq0 + j, dev_us, self.info)))
        return out

    def encode(self, block: Block) -> tuple[bytes, np.ndarray]:
        """The block's bytes and, per sample, the byte offset just after its frame (from the
        start of the stream)."""
        s, n = block.samples, block.samples.shape[0]
        frames = encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                                s["mag_uT"], self.scales)
        inserts = self._inserts(block)
        info_len = np.zeros(n, dtype=np.int64)
        for i, b in inserts:
            info_len[i] += len(b)
        ends = np.cumsum(info_len + SAMPLE_FRAME_BYTES)
        buf = np.zeros(int(ends[-1]), dtype=np.uint8)
        fpos = (ends - SAMPLE_FRAME_BYTES)[:, None] + np.arange(SAMPLE_FRAME_BYTES)
        buf[fpos.ravel()] = frames.ravel()
        fill = ends - SAMPLE_FRAME_BYTES - info_len
        for i, b in inserts:
            buf[fill[i]:fill[i] + len(b)] = np.frombuffer(b, dtype=np.uint8)
            fill[i] += len(b)
        item_end = ends + self.bytes_out
        self.bytes_out += int(ends[-1])
        self.samples += n
        self.info_frames += len(inserts)
        self.t_prev = float(block.t_s[-1])
        for sid, tr in block.truth.items():
            self.done[sid] += tr.t_s.shape[0]
        return buf.tobytes(), item_end


def write_bin(p: scenarios.Plan, f, block_s: float = BLOCK_S) -> StreamEncoder:
    """The trial's byte stream written to the binary file ``f`` block by block; returns the
    encoder (its byte, sample and info-frame counts)."""
    enc = StreamEncoder(p)
    for block in iter_blocks(p, block_s):
        data, _ = enc.encode(block)
        f.write(data)
    return enc


def write_session_log(p: scenarios.Plan, path, chunk_s: float = 0.005, link_delay_s: float = 0.001,
                      port: str = "sim://device", overwrite: bool = False, block_s: float = BLOCK_S) -> float:
    """stream.write_session_log(build_stream(generate(...))) block by block: the same records."""
    from ..sessionlog import SessionLogWriter

    enc = StreamEncoder(p)
    w = SessionLogWriter(path, [port], t0_monotonic_s=0.0, overwrite=overwrite)
    held, held_chunk = b"", None  # bytes of the chunk still open at the end of the previous block
    t_first = t_last = None
    for block in iter_blocks(p, block_s):
        data, item_end = enc.encode(block)
        t = np.asarray(block.t_s, dtype=np.float64) + link_delay_s
        t_first = float(t[0]) if t_first is None else t_first
        t_last = float(t[-1])
        chunk = np.floor(t / chunk_s).astype(np.int64)
        base = enc.bytes_out - len(data)  # the block's first byte in the stream
        last = np.r_[np.flatnonzero(np.diff(chunk)), len(t) - 1]
        start = 0
        for i in last.tolist():
            end = int(item_end[i]) - base
            piece = data[start:end]
            start = end
            if held_chunk is not None and held_chunk != int(chunk[i]):
                w.write_chunk(0, float((held_chunk + 1) * chunk_s), held)
                held, held_chunk = b"", None
            held, held_chunk = held + piece, int(chunk[i])
    if held_chunk is not None:
        w.write_chunk(0, float((held_chunk + 1) * chunk_s), held)
    w.close()
    return float(t_last - t_first) if t_first is not None else 0.0

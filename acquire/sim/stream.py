"""The exact byte stream the synthetic device sends: sample frames, info frames and faults.

Pure and deterministic: ``build_stream(sim, faults)`` lays out every byte and the true time it is
emitted. The pty device (device.py) paces these same bytes in real time, and ``--speed max --out``
writes them to a file, so both carry identical bytes (a disconnect is a gap in both).

Frame order: samples in sim.samples order (true time, both sensors interleaved). Info frames
(one per sensor) are sent when the stream starts, every ``info_period_s`` of true time, and
after a reconnect; each is placed just before the first sample at or after its time. Its seq is
the sensor's next sample seq, its time the sensor's device clock at that moment (docs/frame-format.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..wire import (
    DEFAULT_SCALES,
    SAMPLE_FRAME_BYTES,
    DeviceInfo,
    Scales,
    encode_info,
    encode_samples,
)
from .faults import FaultReport, FaultSpec, apply_faults

DEFAULT_FIRMWARE = (1, 4, 2)  #: firmware version the synthetic device reports


@dataclass
class Stream:
    """Bytes to send, with the pacing and disconnect information the device needs."""

    data: bytes
    item_end: np.ndarray  #: (n,) byte offset just after sample i's block (its info/garbage prefix + frame)
    item_t_s: np.ndarray  #: (n,) true time at which sample i's block is emitted, s (non-decreasing)
    disconnects: list = field(default_factory=list)  #: [(at_s, duration_s, byte offset where the link drops)]
    report: FaultReport = field(default_factory=FaultReport)
    info_frames: int = 0  #: info frames in ``data``
    fs_hz: float = 100.0


def emission_times(sim) -> np.ndarray:
    """True time of each row of sim.samples (from the per-sensor truth, which is row-aligned)."""
    t = np.empty(sim.samples.shape[0])
    for sid, tr in sim.truth.items():
        t[sim.samples["sensor_id"] == sid] = tr.t_s
    return t


def build_stream(sim, faults: FaultSpec | None = None, info_period_s: float = 5.0,
                 scales: Scales = DEFAULT_SCALES, firmware: tuple = DEFAULT_FIRMWARE) -> Stream:
    """Lay out the device's whole byte stream for a SimResult."""
    faults = faults or FaultSpec()
    s = sim.samples
    n = s.shape[0]
    t = emission_times(sim)
    frames = encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                            s["mag_uT"], scales)
    plan = apply_faults(frames, t, s["sensor_id"], s["seq"], faults)
    rep = plan.report

    # info frames: (insert-before index, bytes)
    info = DeviceInfo(sample_rate_hz=int(round(sim.fs_hz)), scales=scales, firmware=tuple(firmware))
    t_end = float(t[-1]) if n else 0.0
    times = list(np.arange(0.0, t_end + 1e-9, info_period_s)) if info_period_s > 0 else [0.0]
    down_at, down_s = faults.disconnect_at_s, faults.disconnect_s
    if down_at is not None:
        times.append(down_at + down_s)
    inserts: list[tuple[int, bytes]] = []
    seqs = {sid: s["seq"][s["sensor_id"] == sid] for sid in sim.truth}
    for ti in sorted(times):
        if down_at is not None and down_at <= ti < down_at + down_s:
            rep.disconnect_lost_info += len(sim.truth)
            continue
        i = int(np.searchsorted(t, ti, side="left"))
        for sid, tr in sim.truth.items():
            j = int(np.searchsorted(tr.t_s, ti, side="left"))
            if j >= tr.t_s.shape[0] or i >= n:
                continue
            dev_us = int(round((tr.clock_offset_s + (1 + tr.clock_drift_ppm * 1e-6) * ti) * 1e6))
            seq = int(seqs[sid][j])
            inserts.append((i, encode_info(sid, seq, dev_us, info)))

    info_len = np.zeros(n + 1, dtype=np.int64)
    for i, b in inserts:
        info_len[i] += len(b)
    block = info_len[:n] + plan.garbage_len + SAMPLE_FRAME_BYTES * plan.keep
    ends = np.cumsum(block)
    total = int(ends[-1]) if n else 0
    buf = np.zeros(total, dtype=np.uint8)
    starts = ends - block
    # frames sit at the end of their block
    kept = np.flatnonzero(plan.keep)
    fpos = (ends[kept] - SAMPLE_FRAME_BYTES)[:, None] + np.arange(SAMPLE_FRAME_BYTES)
    buf[fpos.ravel()] = plan.frames[kept].ravel()
    # garbage just before the frame
    g = np.flatnonzero(plan.garbage_len)
    if g.size:
        gl = plan.garbage_len[g]
        gstart = ends[g] - SAMPLE_FRAME_BYTES - gl
        idx = np.repeat(gstart - np.concatenate(([0], np.cumsum(gl)[:-1])), gl) + np.arange(int(gl.sum()))
        buf[idx] = plan.garbage
    # info frames at the start of their block
    fill = starts.copy()
    for i, b in inserts:
        if i < n:
            buf[fill[i]:fill[i] + len(b)] = np.frombuffer(b, dtype=np.uint8)
            fill[i] += len(b)

    disconnects = []
    if down_at is not None:
        k = int(np.searchsorted(t, down_at, side="left"))
        disconnects.append((float(down_at), float(down_s), int(ends[k - 1]) if k > 0 else 0))
    return Stream(buf.tobytes(), ends, t, disconnects, rep, len(inserts), sim.fs_hz)


def stream_bytes(sim, faults: FaultSpec | None = None, **kw) -> bytes:
    """The whole byte stream (what ``gyromag simulate --speed max --out file.bin`` writes)."""
    return build_stream(sim, faults, **kw).data


def write_session_log(stream: Stream, path, chunk_s: float = 0.005, link_delay_s: float = 0.001,
                      port: str = "sim://device", overwrite: bool = False) -> float:
    """Write ``stream`` as a live recording would have logged it, without a pty: the bytes in
    chunks of ``chunk_s`` of emission time, each stamped with its chunk's end (emission time plus
    ``link_delay_s``) as the host receive time. Disconnects are not modelled. For tests and
    benchmarks; returns the stream's duration (s)."""
    from ..sessionlog import SessionLogWriter

    t = np.asarray(stream.item_t_s, dtype=np.float64) + link_delay_s
    chunk = np.floor(t / chunk_s).astype(np.int64)
    last = np.r_[np.flatnonzero(np.diff(chunk)), len(t) - 1] if len(t) else np.zeros(0, np.int64)
    w = SessionLogWriter(path, [port], t0_monotonic_s=0.0, overwrite=overwrite)
    start = 0
    for i in last.tolist():  # the last item of each chunk
        end = int(stream.item_end[i])
        w.write_chunk(0, float((chunk[i] + 1) * chunk_s), stream.data[start:end])
        start = end
    w.close()
    return float(t[-1] - t[0]) if len(t) else 0.0

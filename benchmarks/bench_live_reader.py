"""Live reader load test: 2 sensors at 1 kHz each through a real pty for N seconds.

A separate writer process plays the device (frames paced in real time, info frames every 5 s);
this process runs the real ReaderThread + DecodingProtocol + SensorRings + SessionLogWriter, and a
consumer that drains the rings at 50 Hz like the viewer. Prints frames lost, ring overruns and the
reader thread's CPU use (time.thread_time of that thread) as % of one core.

Targets (issue 2): 0 frames lost, 0 ring overruns, reader CPU < 10 % of one core.

    .venv/bin/python benchmarks/bench_live_reader.py [--seconds 60] [--coalesce-ms 10]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import tempfile
import time
import tty

import numpy as np
from gyromag.acquire.decoder import FrameDecoder, decode_bytes
from gyromag.acquire.reader import DecodingProtocol, ReaderSettings, ReaderThread
from gyromag.acquire.ring import SensorRings
from gyromag.acquire.sessionlog import SessionLogWriter, read_session_log
from gyromag.acquire.wire import DeviceInfo, encode_info, encode_samples


def _device(master_fd: int, seconds: float, fs_hz: float, tick_s: float, ready, go) -> None:
    """Writer process: interleaved frames of sensors 1 and 2 at fs_hz each, written every tick_s."""
    n = int(seconds * fs_hz)
    rng = np.random.default_rng(0)
    k = np.repeat(np.arange(n), 2)
    sid = np.tile([1, 2], n)
    frames = encode_samples(sid, k, k * int(1e6 / fs_hz), rng.normal(size=(2 * n, 3)), rng.normal(size=(2 * n, 3)) * 100,
                            rng.normal(size=(2 * n, 3)) * 40)
    ready.set()
    go.wait()
    t0 = time.monotonic()
    sent = 0
    next_info = 0.0
    while sent < 2 * n:
        now = time.monotonic() - t0
        if now >= next_info:
            os.write(master_fd, encode_info(1, 0, 0, DeviceInfo(int(fs_hz))) + encode_info(2, 0, 0, DeviceInfo(int(fs_hz))))
            next_info += 5.0
        due = min(2 * n, int(now * fs_hz) * 2)
        if due > sent:
            buf = memoryview(frames[sent:due].tobytes())
            while buf:
                w = os.write(master_fd, buf)
                buf = buf[w:]
            sent = due
        time.sleep(tick_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="duration (s, default 60)")
    ap.add_argument("--fs", type=float, default=1000.0, help="rate per sensor (Hz, default 1000)")
    ap.add_argument("--coalesce-ms", type=float, default=None, help="ReaderThread coalesce_s in ms (default: its default)")
    ap.add_argument("--device-tick-ms", type=float, default=1.0, help="device write period (ms, default 1: like USB frames)")
    args = ap.parse_args()

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    ctx = mp.get_context("fork")
    ready, go = ctx.Event(), ctx.Event()
    dev = ctx.Process(target=_device, args=(master, args.seconds, args.fs, args.device_tick_ms / 1000, ready, go))
    dev.start()
    ready.wait()

    tmp = tempfile.mkdtemp(prefix="gyromag-bench-")
    log_path = os.path.join(tmp, "live.log")
    log = SessionLogWriter(log_path, [path])
    rings = SensorRings(capacity_per_sensor=1 << 14)
    dec = FrameDecoder()
    kw = {} if args.coalesce_ms is None else {"coalesce_s": args.coalesce_ms / 1000}
    reader = ReaderThread(path, DecodingProtocol(dec, rings, log), ReaderSettings(**kw), t0_monotonic_s=log.t0_monotonic_s)
    reader.start()
    while not reader.connected:
        time.sleep(0.01)
    go.set()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    t_start = time.monotonic()
    got = {1: 0, 2: 0}
    last_seq = {1: -1, 2: -1}
    consumer_gaps = 0
    expected = int(args.seconds * args.fs)
    while True:
        for sid, a in rings.read().items():
            got[sid] += a.shape[0]
            s = a["seq"]
            consumer_gaps += int(s[0] != last_seq[sid] + 1) + int(np.count_nonzero(np.diff(s) != 1))
            last_seq[sid] = int(s[-1])
        if not dev.is_alive() and all(v >= expected for v in got.values()):
            break
        if time.monotonic() - t_start > args.seconds + 10:
            break
        time.sleep(0.02)
    wall = time.monotonic() - t_start
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    reader.stop()
    log.close()
    dev.join()
    os.close(master)
    os.close(slave)

    sent = 2 * expected
    received = got[1] + got[2]
    lost = sent - received
    cpu = reader.thread_cpu_s
    proc_cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    sess = read_session_log(log_path)
    log_bytes = sum(len(c[2]) for c in sess.chunks)
    replay, _ = decode_bytes(b"".join(c[2] for c in sess.chunks))
    print(f"live reader: 2 sensors x {args.fs:.0f} Hz for {wall:.1f} s through {path} "
          f"(coalesce {reader.coalesce_s * 1000:.0f} ms, device writes every {args.device_tick_ms:g} ms)")
    print(f"  frames sent {sent}, received via rings {received}, lost {lost}, decoder gaps {dec.counters.gaps}, "
          f"crc errors {dec.counters.crc_fail}, consumer seq breaks {consumer_gaps}")
    print(f"  ring overruns {sum(rings.overruns.values())} (per sensor {rings.overruns})")
    print(f"  reader thread CPU {cpu:.2f} s = {100 * cpu / wall:.1f} % of one core "
          f"({reader.chunks} chunks, {reader.chunks / wall:.0f} chunks/s); whole process {100 * proc_cpu / wall:.1f} %")
    print(f"  session log: {log_bytes} bytes of {reader.bytes_read} read, {len(sess.chunks)} chunks, "
          f"replay decodes {replay.shape[0]} samples, complete={sess.complete}")
    print(f"  targets: lost 0 -> {'OK' if lost == 0 else 'FAIL'}, overruns 0 -> "
          f"{'OK' if sum(rings.overruns.values()) == 0 else 'FAIL'}, CPU < 10 % -> {'OK' if cpu / wall < 0.10 else 'FAIL'}")
    os.remove(log_path)
    os.rmdir(tmp)


if __name__ == "__main__":
    main()

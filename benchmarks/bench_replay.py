"""Replay speed: a 10-minute, 2-sensor, 100 Hz session log replayed at --speed max to an .rrd.

Builds the log from the synthetic walk (the bytes the device sends, chunked every 5 ms with
host receive times, as a live recording would be), then runs ``gyromag replay --speed max``'s
code path (viz.commands.run_replay) and prints the speed factor against real time.
Target: >= 100x.

    .venv/bin/python benchmarks/bench_replay.py [--minutes 10] [--fs 100] [--keep DIR]
"""
from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def build_log(path: str, minutes: float, fs_hz: float, chunk_s: float = 0.005) -> float:
    """Write a session log of the simulated walk; returns its duration (s)."""
    from acquire.sessionlog import SessionLogWriter
    from acquire.sim import scenarios
    from acquire.wire import encode_samples

    sim = scenarios.generate("walk", seed=0, fs_hz=fs_hz, duration_s=minutes * 60.0)
    s = sim.samples
    frames = encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"], s["mag_uT"])
    # emission time of each frame: its sensor's device time minus that sensor's first (plus 1 ms link delay)
    t = s["device_time_s"].astype(np.float64)
    for sid in np.unique(s["sensor_id"]):
        m = s["sensor_id"] == sid
        t[m] -= t[m][0]
    order = np.argsort(t, kind="stable")
    frames, t = frames[order], t[order] + 0.001
    chunk = np.floor(t / chunk_s).astype(np.int64)
    cuts = np.flatnonzero(np.diff(chunk)) + 1
    w = SessionLogWriter(path, ["sim://walk"], t0_monotonic_s=0.0, overwrite=True)
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(t)]):
        w.write_chunk(0, float((chunk[a] + 1) * chunk_s), frames[a:b].tobytes())
    w.close()
    return float(t[-1] - t[0])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fs", type=float, default=100.0)
    ap.add_argument("--keep", default=None, help="directory to keep session.log and replay.rrd in")
    args = ap.parse_args()

    from viz.commands import run_replay
    from viz.recording import SinkChoice

    d = args.keep or tempfile.mkdtemp(prefix="gyromag-bench-replay-")
    os.makedirs(d, exist_ok=True)
    log = os.path.join(d, "session.log")
    rrd = os.path.join(d, "replay.rrd")
    t = time.perf_counter()
    dur = build_log(log, args.minutes, args.fs)
    print(f"built {log}: {dur:.0f} s of 2 sensors at {args.fs:g} Hz ({os.path.getsize(log) / 1e6:.1f} MB) in {time.perf_counter() - t:.1f} s")
    # warm the numba caches (a first-ever run compiles; that is not replay speed)
    warm = os.path.join(d, "warm.log")
    build_log(warm, 0.1, args.fs)
    run_replay(warm, SinkChoice("save", os.path.join(d, "warm.rrd")), None, out=io.StringIO(), progress=False)

    cpu0, t0 = time.process_time(), time.perf_counter()
    s = run_replay(log, SinkChoice("save", rrd), None, out=io.StringIO(), progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    print(f"replay --speed max: {s.samples} samples, {s.data_duration_s:.0f} s of data in {wall:.2f} s wall "
          f"({cpu:.2f} s CPU): {s.data_duration_s / wall:.0f}x real time (target >= 100x)")
    print(f"  .rrd: {rrd} ({os.path.getsize(rrd) / 1e6:.1f} MB), {s.batches} batches")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

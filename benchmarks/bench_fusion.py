"""Speed of the orientation filter (us per sample, one core) and of `gyromag process` on a
10-minute, 2-sensor, 100 Hz recording. Run: .venv/bin/python benchmarks/bench_fusion.py"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from gyromag.fusion import orientation


def bench_filter(n: int = 200_000, repeats: int = 5) -> float:
    rng = np.random.default_rng(0)
    acc = np.tile([0.0, 0.0, 1.0], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    gyro = rng.normal(0, 50, (n, 3))
    mag = np.tile([0.0, 0.4, -0.9], (n, 1)) + rng.normal(0, 0.02, (n, 3))
    orientation.run(acc[:10], gyro[:10], mag[:10], 0.01)  # compile / load cache
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        orientation.run(acc, gyro, mag, 0.01)
        best = min(best, time.perf_counter() - t)
    return best / n * 1e6


def bench_process() -> tuple[float, float]:
    from gyromag.acquire.sim import scenarios
    from gyromag.acquire.wire import encode_samples

    sim = scenarios.generate("walk-park", seed=0, duration_s=600.0)
    s = sim.samples
    fr = encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"], s["mag_uT"])
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "walk10.bin")
        with open(p, "wb") as f:
            f.write(fr.tobytes())
        exe = os.path.join(os.path.dirname(sys.executable), "gyromag")
        subprocess.run([exe, "process", p, "--out", os.path.join(d, "warm")], check=True, capture_output=True)
        t = time.perf_counter()
        subprocess.run([exe, "process", p, "--out", os.path.join(d, "o")], check=True, capture_output=True)
        wall = time.perf_counter() - t
        # the pipeline alone, without interpreter start-up and CSV writing
        from gyromag.acquire.importers import load
        from gyromag.fusion.commands import process_recording

        rec = load(p)
        t = time.perf_counter()
        process_recording(rec.samples)
        core = time.perf_counter() - t
    return wall, core


if __name__ == "__main__":
    print(f"orientation filter: {bench_filter():.2f} us/sample (target <= 10)")
    wall, core = bench_process()
    print(f"gyromag process, 10 min x 2 sensors x 100 Hz: {wall:.2f} s wall incl. start-up and CSV "
          f"(target < 3); pipeline alone {core:.2f} s")

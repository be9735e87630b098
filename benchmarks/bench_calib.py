"""Updates per second of the calibrators on one core (prints figures; not a test).

Usage: .venv/bin/python benchmarks/bench_calib.py [seconds_of_data]
"""
from __future__ import annotations

import sys
import time

from gyromag.calib import CalibratorSettings, jigsim, make_calibrator


def bench(method, sim, settings=None, batch=None, repeat=3):
    best = 0.0
    for _ in range(repeat):
        cal = make_calibrator(method, sim.fs_hz, settings=settings)
        cal.update(sim.t_s[:5], sim.gyro_dps[:5], sim.mag_uT[:5])  # JIT warm-up (cached on disk)
        cal = make_calibrator(method, sim.fs_hz, settings=settings)
        n = len(sim.t_s)
        step = batch or n
        t0 = time.perf_counter()
        for a in range(0, n, step):
            cal.update(sim.t_s[a:a + step], sim.gyro_dps[a:a + step], sim.mag_uT[a:a + step])
        best = max(best, n / (time.perf_counter() - t0))
    return best


def main():
    secs = float(sys.argv[1]) if len(sys.argv) > 1 else 48.0
    fs = 1000.0
    sim = jigsim.simulate(jigsim.jig_rotations(fs, seg_s=secs / 3), fs)
    print(f"{len(sim.t_s)} samples of jig data at {fs:.0f} Hz")
    print(f"production ekf (diag), whole batch : {bench('ekf', sim):>12,.0f} updates/s")
    print(f"production ekf (diag), 10-sample   : {bench('ekf', sim, batch=10):>12,.0f} updates/s")
    print(f"production ekf (full 3x3)          : {bench('ekf', sim, CalibratorSettings(model='full')):>12,.0f} updates/s")
    short = jigsim.simulate(jigsim.jig_rotations(100.0, seg_s=4.0), 100.0)
    print(f"seed ekf (pure numpy, faithful)    : {bench('ekf-seed', short, repeat=1):>12,.0f} updates/s")


if __name__ == "__main__":
    main()

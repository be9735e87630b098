"""BROAD validation: the `gyromag process` pipeline (Processor, online calibration) on the three
BROAD trials in /work/shared/data/broad (or BROAD_DIR), scored with BROAD's metric, next to VQF.

Metric (README there): q_err = q_est * conj(q_true) (both sensor-to-ENU, scalar-first w,x,y,z);
total = 2 acos(|w_err|); heading = 2 atan(|z_err / w_err|); RMS over the `movement` samples (deg).
Run: .venv/bin/python benchmarks/broad.py
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from acquire.importers import load
from fusion import quat
from fusion.processor import Processor

DIR = os.environ.get("BROAD_DIR", "/work/shared/data/broad")
TRIALS = {
    "02_undisturbed_slow_rotation_B": 1.37,
    "07_undisturbed_fast_rotation_B": 1.77,
    "30_disturbed_stationary_magnet_C": 2.56,
}
FS_HZ = 285.714


def score(q_est: np.ndarray, q_true: np.ndarray, movement: np.ndarray) -> tuple[float, float]:
    ok = movement & np.isfinite(q_true).all(1)
    e = quat.mul(q_est[ok], quat.conj(q_true[ok]))
    total = np.degrees(2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1)))
    heading = np.degrees(2 * np.arctan(np.abs(e[:, 3] / e[:, 0])))
    return float(np.sqrt(np.mean(total**2))), float(np.sqrt(np.mean(heading**2)))


def run_trial(name: str, batch: int = 4096):
    rec = load(os.path.join(DIR, name + ".bin"))
    truth = np.load(os.path.join(DIR, name + "_truth.npz"))
    proc = Processor(fs_hz=FS_HZ)
    t0 = time.perf_counter()
    qs, events = [], []
    s = rec.samples
    for i in range(0, len(s), batch):  # batches like a live stream; any split gives the same output
        o = proc.update(s[i:i + batch])
        qs.append(o.sensors[1].q_world_sensor)
        events += o.events
    events += proc.finish().events
    dt = time.perf_counter() - t0
    q = np.concatenate(qs)
    assert np.allclose(rec.samples["device_time_s"], truth["device_time_s"])
    return score(q, truth["opt_quat_enu"], truth["movement"]), dt, events, proc.calibrations()[1]


def main() -> int:
    rows, tot = [], []
    print("| trial | total RMSE (deg) | heading RMSE (deg) | VQF online total (deg) | calibration converged at (s) | run time (s) |")
    print("|---|---|---|---|---|---|")
    for name, vqf in TRIALS.items():
        (t, h), dt, events, cal = run_trial(name)
        tot.append(t)
        print(f"| {name} | {t:.2f} | {h:.2f} | {vqf:.2f} | {cal.converged_at_s} | {dt:.2f} |", flush=True)
    print(f"| mean | {np.mean(tot):.2f} | | {np.mean(list(TRIALS.values())):.2f} | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

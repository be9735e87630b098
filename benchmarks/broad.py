"""BROAD validation: the `gyromag process` pipeline (Processor, online calibration) on the three
BROAD trials in ../shared/data/broad beside the repository (or $BROAD_DIR), scored with BROAD's metric, next to VQF.

Metric (README there): q_err = q_est * conj(q_true) (both sensor-to-ENU, scalar-first w,x,y,z);
total = 2 acos(|w_err|); heading = 2 atan(|z_err / w_err|); RMS over the `movement` samples (deg).
Run: .venv/bin/python benchmarks/broad.py

Two tables:
- `gyromag process` with the default profile.
- `gyromag process --sensor-profile myon-aktos-t` (fusion/profiles.py): the same pipeline told the
  one sensor property it cannot know, the myon aktos-t magnetometer's latency behind its gyro,
  10.5 ms (3 samples), measured
  on all three trials: the world-frame field R_true m[k + lag] has the smallest spread at lag 4
  samples behind the optical truth, and the gyro matches the truth's rate at lag 1, so the field is
  3 samples behind the gyro (at 450 deg/s that is 4.7 deg of apparent field rotation). The profile
  (1) feeds the online calibrator the gyro delayed by those 3 samples (ProcessorSettings.mag_latency_s,
  causal), so its gyro-propagated field model pairs matching samples;
  (2) sets the filter's mag_delay_s; (3) with the latency removed, the rate inflation of R_m is no
  longer needed to hide it (mag_rate_gain_s_sqrt_s 1 -> 0.01, what is left is timing jitter of the
  held field samples) and mag_noise_sqrt_s = 0.03 stands for the slowly varying, not white,
  residual of the calibration. The same three values for all trials.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from acquire.importers import load
from fusion import quat
from fusion.commands import process_recording
from fusion.profiles import settings_for

DIR = os.environ.get("BROAD_DIR", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "broad"))
TRIALS = {
    "02_undisturbed_slow_rotation_B": 1.37,
    "07_undisturbed_fast_rotation_B": 1.77,
    "30_disturbed_stationary_magnet_C": 2.56,
}


def score(q_est: np.ndarray, q_true: np.ndarray, movement: np.ndarray) -> tuple[float, float]:
    ok = movement & np.isfinite(q_true).all(1)
    e = quat.mul(q_est[ok], quat.conj(q_true[ok]))
    total = np.degrees(2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1)))
    heading = np.degrees(2 * np.arctan(np.abs(e[:, 3] / e[:, 0])))
    return float(np.sqrt(np.mean(total**2))), float(np.sqrt(np.mean(heading**2)))


def run_trial(name: str, profile: str = "default"):
    """One trial through `gyromag process`'s own code path (fusion.commands.process_recording)."""
    rec = load(os.path.join(DIR, name + ".bin"))
    truth = np.load(os.path.join(DIR, name + "_truth.npz"))
    t0 = time.perf_counter()
    orient, _, cals, events = process_recording(rec.samples, settings=settings_for(profile))
    dt = time.perf_counter() - t0
    t, q = orient[1]
    assert np.allclose(t, truth["device_time_s"])
    return score(q, truth["opt_quat_enu"], truth["movement"]), dt, events, cals[1]


def table(profile: str) -> None:
    tot = []
    print("| trial | total RMSE (deg) | heading RMSE (deg) | VQF online total (deg) | calibration converged at (s) | run time (s) |")
    print("|---|---|---|---|---|---|")
    for name, vqf in TRIALS.items():
        (t, h), dt, events, cal = run_trial(name, profile=profile)
        tot.append(t)
        print(f"| {name} | {t:.2f} | {h:.2f} | {vqf:.2f} | {cal.converged_at_s} | {dt:.2f} |", flush=True)
    print(f"| mean | {np.mean(tot):.2f} | | {np.mean(list(TRIALS.values())):.2f} | | |")


def main() -> int:
    print("`gyromag process` (default profile):")
    table("default")
    print("\n`gyromag process --sensor-profile myon-aktos-t` (the BROAD IMU; magnetometer latency 10.5 ms):")
    table("myon-aktos-t")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""BROAD validation: the `gyromag process` pipeline (Processor, online calibration) on the three
BROAD trials in /work/shared/data/broad (or BROAD_DIR), scored with BROAD's metric, next to VQF.

Metric (README there): q_err = q_est * conj(q_true) (both sensor-to-ENU, scalar-first w,x,y,z);
total = 2 acos(|w_err|); heading = 2 atan(|z_err / w_err|); RMS over the `movement` samples (deg).
Run: .venv/bin/python benchmarks/broad.py

Two tables:
- "process defaults": exactly the `gyromag process` pipeline (Processor defaults).
- "BROAD sensor profile": the same pipeline told the one sensor property it cannot know, the
  myon aktos-t magnetometer's latency behind its gyro, MAG_DELAY_S = 10.5 ms (3 samples), measured
  on all three trials: the world-frame field R_true m[k + lag] has the smallest spread at lag 4
  samples behind the optical truth, and the gyro matches the truth's rate at lag 1, so the field is
  3 samples behind the gyro (at 450 deg/s that is 4.7 deg of apparent field rotation). The profile
  (1) feeds the online calibrator the gyro delayed by those 3 samples (through the Processor's
  calibrator_factory hook, causal), so its gyro-propagated field model pairs matching samples;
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
from fusion.orientation import Settings
from fusion.processor import Processor, ProcessorSettings

DIR = os.environ.get("BROAD_DIR", "/work/shared/data/broad")
TRIALS = {
    "02_undisturbed_slow_rotation_B": 1.37,
    "07_undisturbed_fast_rotation_B": 1.77,
    "30_disturbed_stationary_magnet_C": 2.56,
}
FS_HZ = 285.714
MAG_DELAY_S = 3 / FS_HZ  # the magnetometer's latency behind the gyro (see above)


class DelayedGyroCalibrator:
    """calib's production calibrator fed the gyro `n` samples late, so that each field sample meets
    the gyro sample it was measured with (the field is `n` samples behind the gyro)."""

    def __init__(self, fs_hz: float, n: int):
        from calib import make_calibrator

        self.cal = make_calibrator("ekf", fs_hz=fs_hz, prior=None)
        self.n = n
        self.prev = None

    def update(self, t_s, gyro_dps, mag_uT):
        g = np.asarray(gyro_dps, dtype=np.float64)
        if self.prev is None:
            self.prev = np.repeat(g[:1], self.n, 0)
        gg = np.concatenate([self.prev, g])
        self.prev = gg[len(gg) - self.n:]
        return self.cal.update(t_s, gg[:len(g)], mag_uT)

    def result(self):
        return self.cal.result()


def profile_processor() -> Processor:
    """The pipeline with the BROAD sensor's magnetometer latency known (see the module docstring)."""
    st = Settings(mag_delay_s=MAG_DELAY_S, mag_rate_gain_s_sqrt_s=0.01, mag_noise_sqrt_s=0.03)
    n = int(round(MAG_DELAY_S * FS_HZ))
    return Processor(fs_hz=FS_HZ, settings=ProcessorSettings(orientation=st),
                     calibrator_factory=lambda sid, fs: DelayedGyroCalibrator(fs, n))


def score(q_est: np.ndarray, q_true: np.ndarray, movement: np.ndarray) -> tuple[float, float]:
    ok = movement & np.isfinite(q_true).all(1)
    e = quat.mul(q_est[ok], quat.conj(q_true[ok]))
    total = np.degrees(2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1)))
    heading = np.degrees(2 * np.arctan(np.abs(e[:, 3] / e[:, 0])))
    return float(np.sqrt(np.mean(total**2))), float(np.sqrt(np.mean(heading**2)))


def run_trial(name: str, batch: int = 4096, profile: bool = False):
    rec = load(os.path.join(DIR, name + ".bin"))
    truth = np.load(os.path.join(DIR, name + "_truth.npz"))
    proc = profile_processor() if profile else Processor(fs_hz=FS_HZ)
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


def table(profile: bool) -> None:
    tot = []
    print("| trial | total RMSE (deg) | heading RMSE (deg) | VQF online total (deg) | calibration converged at (s) | run time (s) |")
    print("|---|---|---|---|---|---|")
    for name, vqf in TRIALS.items():
        (t, h), dt, events, cal = run_trial(name, profile=profile)
        tot.append(t)
        print(f"| {name} | {t:.2f} | {h:.2f} | {vqf:.2f} | {cal.converged_at_s} | {dt:.2f} |", flush=True)
    print(f"| mean | {np.mean(tot):.2f} | | {np.mean(list(TRIALS.values())):.2f} | | |")


def main() -> int:
    print("process defaults (`gyromag process`):")
    table(False)
    print(f"\nBROAD sensor profile (magnetometer latency {MAG_DELAY_S * 1e3:.1f} ms known):")
    table(True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

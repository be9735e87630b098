"""The sensor model: one 9-axis MEMS IMU with its distortions, noise and clock.

Measurement equations (sensor frame, R = R(q) sensor-to-ENU):
    gyro_dps = deg(omega_body) + gyro_bias_dps + n_g
    acc_g    = R^T (a_world + g z_up) / g + n_a          (+1 g on the up axis at rest)
    mag_uT   = A R^T f_world(t, p) + offset_uT(t) + n_m   (A = soft_iron, diag(A) = gain)
    offset_uT(t) = offset_uT + offset_drift_uT * S((t - t0) / T)   (S: quintic smoothstep over the trial)
Clock: device_time_s = clock_offset_s + (1 + clock_drift_ppm 1e-6) t; the device samples on its own
clock, at device_time = clock_offset_s + k / fs_hz (rounded to whole microseconds).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .rotations import qrot_inv, smoothstep5

G_MPS2 = 9.80665  #: standard gravity, m/s^2


@dataclass
class SensorSpec:
    """Everything that makes one sensor unit different from an ideal one."""

    sensor_id: int = 1
    gain: np.ndarray = field(default_factory=lambda: np.array([1.12, 0.88, 1.05]))  #: diag mag gain, unitless
    soft_iron: np.ndarray | None = None  #: full (3,3) A (diag = gain); None = diag(gain)
    offset_uT: np.ndarray = field(default_factory=lambda: np.array([25.0, -18.0, 40.0]))  #: hard iron at t=0, uT
    offset_drift_uT: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: hard-iron change over the trial, uT
    gyro_bias_dps: np.ndarray = field(default_factory=lambda: np.array([0.6, -0.8, 0.5]))  #: deg/s
    acc_noise_g: float = 0.002  #: white noise rms per axis, g
    gyro_noise_dps: float = 0.05  #: white noise rms per axis, deg/s
    mag_noise_uT: float = 0.3  #: white noise rms per axis, uT
    clock_offset_s: float = 0.0  #: device clock at true t = 0, s
    clock_drift_ppm: float = 0.0  #: device clock rate error, ppm

    @property
    def A(self) -> np.ndarray:
        return np.diag(self.gain) if self.soft_iron is None else np.asarray(self.soft_iron, float)


#: Default per-sensor distortions (a fixed "random-looking" set per unit).
DEFAULT_SPECS = {
    1: dict(gain=(1.12, 0.88, 1.05), offset_uT=(25.0, -18.0, 40.0), gyro_bias_dps=(0.6, -0.8, 0.5),
            clock_offset_s=0.0, clock_drift_ppm=0.0),
    2: dict(gain=(0.93, 1.18, 0.84), offset_uT=(-32.0, 22.0, -15.0), gyro_bias_dps=(-0.7, 0.5, 0.9),
            clock_offset_s=0.37, clock_drift_ppm=40.0),
}


def default_soft_iron(gain: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A full soft-iron matrix diag(gain) (I + S), S symmetric with zero diagonal, |S_ij| in 0.04-0.10."""
    S = np.zeros((3, 3))
    iu = np.triu_indices(3, 1)
    S[iu] = rng.uniform(0.04, 0.10, 3) * rng.choice([-1.0, 1.0], 3)
    S = S + S.T
    return np.diag(gain) @ (np.eye(3) + S)


def sample_times(spec: SensorSpec, fs_hz: float, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(device_time_us (n,) int64, true t_s (n,)) of a sensor's samples over [0, duration_s)."""
    return sample_times_at(spec, fs_hz, np.arange(n_samples(fs_hz, duration_s), dtype=np.int64))


def n_samples(fs_hz: float, duration_s: float) -> int:
    """How many samples a sensor takes over [0, duration_s)."""
    return int(round(duration_s * fs_hz))


def sample_times_at(spec: SensorSpec, fs_hz: float, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sample_times`` of the samples numbered ``k`` (int64) only."""
    dev_us = np.rint(spec.clock_offset_s * 1e6 + k * (1e6 / fs_hz)).astype(np.int64)
    t = (dev_us * 1e-6 - spec.clock_offset_s) / (1.0 + spec.clock_drift_ppm * 1e-6)
    return dev_us, t


def offset_at(spec: SensorSpec, t_s: np.ndarray, duration_s: float) -> np.ndarray:
    """Hard-iron offset at true times t_s (slow smooth drift over the trial), uT."""
    s = smoothstep5(np.asarray(t_s) / max(duration_s, 1e-9))[0]
    return np.asarray(spec.offset_uT, float) + s[:, None] * np.asarray(spec.offset_drift_uT, float)


def measure(spec: SensorSpec, motion, field_world_uT: np.ndarray, offset_uT: np.ndarray,
            rng, noise_scale: float = 1.0):
    """(acc_g, gyro_dps, mag_uT) physical readings, each (n,3). ``rng``: one Generator (the
    accelerometer's noise drawn first, then the gyro's, then the magnetometer's), or three, one
    per sensor kind (a block of a longer trial: acquire/sim/blocks.py positions each)."""
    rng_acc, rng_gyro, rng_mag = rng if isinstance(rng, tuple) else (rng, rng, rng)
    n = field_world_uT.shape[0]
    up = np.array([0.0, 0.0, G_MPS2])
    acc = qrot_inv(motion.q, motion.acc_world_mps2 + up) / G_MPS2
    gyro = np.degrees(motion.omega_body_rps) + np.asarray(spec.gyro_bias_dps, float)
    mag = qrot_inv(motion.q, field_world_uT) @ spec.A.T + offset_uT
    acc += rng_acc.normal(0.0, spec.acc_noise_g * noise_scale, (n, 3))
    gyro += rng_gyro.normal(0.0, spec.gyro_noise_dps * noise_scale, (n, 3))
    mag += rng_mag.normal(0.0, spec.mag_noise_uT * noise_scale, (n, 3))
    return acc, gyro, mag

"""A small self-contained motion + magnetometer simulator for calib's tests (and a fallback for exp1).

It is deliberately independent of ``acquire.sim`` (the project's simulator) so calib's tests can
build exactly the motions they need: jig circles, walking with turns, static, one-axis rotation,
a magnet passing by. World frame ENU, quaternions/rotations sensor-to-world, like acquire.sim.

Sensor model: M_uT = A (R' f_world_uT) + B_uT + noise, quantised to 0.15 uT; gyro = true body
rate + bias + noise, quantised to 1/16.4 deg/s. Sample i's gyro is the mean rate over (t_{i-1}, t_i].
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

MAG_LSB_UT = 0.15
GYRO_LSB_DPS = 1.0 / 16.4


@dataclass
class Sim:
    """One simulated sensor run (all arrays row-aligned)."""

    fs_hz: float
    t_s: np.ndarray
    gyro_dps: np.ndarray
    mag_uT: np.ndarray
    rot: Rotation  # sensor-to-world
    m_true: np.ndarray  # unit Earth field in sensor frame
    A: np.ndarray  # unitless distortion (M = A f + B)
    B_uT: np.ndarray
    field_world_uT: np.ndarray  # Earth field (3,)
    gyro_bias_dps: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def G_uT(self) -> np.ndarray:
        """The paper's G: diag(A) x |F|."""
        return np.diag(self.A) * np.linalg.norm(self.field_world_uT)


def earth_field(norm_uT=48.0, inclination_deg=60.0, declination_deg=0.0) -> np.ndarray:
    """ENU field vector; positive inclination points down (northern hemisphere)."""
    inc, dec = np.deg2rad(inclination_deg), np.deg2rad(declination_deg)
    h = norm_uT * np.cos(inc)
    return np.array([h * np.sin(dec), h * np.cos(dec), -norm_uT * np.sin(inc)])


def _body_rates(rot: Rotation, fs_hz: float) -> np.ndarray:
    d = (rot[:-1].inv() * rot[1:]).as_rotvec() * fs_hz
    return np.rad2deg(np.vstack([d[:1], d]))


def jig_rotations(fs_hz: float, seg_s: float = 16.0, rate_dps: float = 90.0, static_s: float = 0.0,
                  tilt_deg=(10.0, -20.0, 35.0)) -> Rotation:
    """Rotation about sensor z, then x, then y, each ``seg_s`` at ``rate_dps`` (the jig's circles)."""
    n_seg = int(round(seg_s * fs_hz))
    rots = []
    cur = Rotation.from_euler("xyz", tilt_deg, degrees=True)
    if static_s > 0:
        rots.append(Rotation.concatenate([cur] * int(round(static_s * fs_hz))))
    for axis in (2, 0, 1):
        ang = np.deg2rad(rate_dps) * np.arange(1, n_seg + 1) / fs_hz
        rv = np.zeros((n_seg, 3))
        rv[:, axis] = ang
        seg = cur * Rotation.from_rotvec(rv)
        rots.append(seg)
        cur = seg[-1]
    return Rotation.concatenate(rots)


def walking_rotations(fs_hz: float, duration_s: float = 60.0, leg_period_s: float = 1.1, swing_deg: float = 35.0,
                      turn_every_s: float = 8.0, turn_deg: float = 150.0, turn_s: float = 2.5) -> Rotation:
    """Thigh-like motion: heading with periodic turns, pitch swing about the lateral axis, slight roll."""
    t = np.arange(int(round(duration_s * fs_hz))) / fs_hz
    yaw = np.zeros_like(t)
    k = 0
    for t0 in np.arange(turn_every_s, duration_s, turn_every_s):
        sgn = 1 if k % 3 != 2 else -1
        yaw += sgn * np.deg2rad(turn_deg) * np.clip((t - t0) / turn_s, 0, 1)
        k += 1
    pitch = np.deg2rad(swing_deg) * np.sin(2 * np.pi * t / leg_period_s)
    roll = np.deg2rad(5.0) * np.sin(2 * np.pi * t / leg_period_s + 1.0)
    # sensor on the thigh: x forward, y left, z up when standing
    return Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))


def static_rotations(fs_hz: float, duration_s: float, tilt_deg=(10.0, -20.0, 35.0)) -> Rotation:
    """The sensor lying still."""
    return Rotation.concatenate([Rotation.from_euler("xyz", tilt_deg, degrees=True)] * int(round(duration_s * fs_hz)))


def one_axis_rotations(fs_hz: float, duration_s: float, rate_dps: float = 60.0, axis: int = 2) -> Rotation:
    """Rotation about one sensor axis only (e.g. a turntable)."""
    n = int(round(duration_s * fs_hz))
    rv = np.zeros((n, 3))
    rv[:, axis] = np.deg2rad(rate_dps) * np.arange(n) / fs_hz
    return Rotation.from_euler("xyz", (10.0, -20.0, 35.0), degrees=True) * Rotation.from_rotvec(rv)


def simulate(rot: Rotation, fs_hz: float, *, seed: int = 0, gains=(1.08, 0.93, 1.02), soft_offdiag=0.0,
             offset_uT=(12.0, -25.0, 30.0), field_uT=None, mag_noise_uT: float = 0.3,
             gyro_bias_dps=(0.4, -0.3, 0.25), gyro_noise_dps: float = 0.07, quantise: bool = True,
             disturbance_uT: np.ndarray | None = None) -> Sim:
    """Sensor readings for orientations ``rot`` (sensor-to-world) at ``fs_hz``.

    ``disturbance_uT`` (n,3), if given, is added to the sensor-frame field (a magnet, a steel door).
    """
    rng = np.random.default_rng(seed)
    n = len(rot)
    F = earth_field() if field_uT is None else np.asarray(field_uT, float)
    A = np.diag(gains).astype(float)
    if soft_offdiag:
        S = rng.uniform(-1, 1, (3, 3)) * soft_offdiag
        A = A + (S + S.T) / 2 - np.diag(np.diag(S))
    f_s = rot.inv().apply(F)
    if disturbance_uT is not None:
        f_s = f_s + disturbance_uT
    M = f_s @ A.T + np.asarray(offset_uT, float) + rng.normal(0, mag_noise_uT, (n, 3))
    w = _body_rates(rot, fs_hz)
    g = w + np.asarray(gyro_bias_dps, float) + rng.normal(0, gyro_noise_dps, (n, 3))
    if quantise:
        M = np.rint(M / MAG_LSB_UT) * MAG_LSB_UT
        g = np.rint(g / GYRO_LSB_DPS) * GYRO_LSB_DPS
    t = np.arange(n) / fs_hz
    m_true = rot.inv().apply(F / np.linalg.norm(F))
    return Sim(fs_hz, t, g, M, rot, m_true, A, np.asarray(offset_uT, float), F, np.asarray(gyro_bias_dps, float))


def magnet_pass(n: int, fs_hz: float, t0_s: float, dur_s: float = 2.0, peak_uT: float = 80.0,
                direction=(0.6, -0.5, 0.62)) -> np.ndarray:
    """A magnet moved past the sensor: a smooth bump of ``peak_uT`` lasting ``dur_s`` starting at ``t0_s``."""
    t = np.arange(n) / fs_hz
    x = np.clip((t - t0_s) / dur_s, 0, 1)
    bump = np.sin(np.pi * x) ** 2
    d = np.asarray(direction, float)
    return bump[:, None] * peak_uT * d / np.linalg.norm(d)


#: Development stand-ins for the three jig sites of acquire.sim (used only when acquire.sim is absent).
SITES = {
    "jig-park": dict(field_uT=earth_field(48.0, 62.0, 3.0), gains=(1.05, 0.96, 1.01), offset_uT=(8.0, -14.0, 22.0),
                     soft_offdiag=0.02, mag_noise_uT=0.3),
    "jig-basement": dict(field_uT=earth_field(41.0, 55.0, -12.0), gains=(1.12, 0.90, 0.98), offset_uT=(35.0, 20.0, -40.0),
                         soft_offdiag=0.04, mag_noise_uT=0.5, gyro_bias_dps=(1.2, -0.8, 0.5)),
    "jig-floor28": dict(field_uT=earth_field(30.0, 70.0, 25.0), gains=(0.88, 1.15, 1.05), offset_uT=(-60.0, 45.0, 15.0),
                        soft_offdiag=0.06, mag_noise_uT=0.6, gyro_bias_dps=(-0.6, 1.5, -1.0)),
}


def jig_site(name: str, fs_hz: float = 100.0, seed: int = 0, seg_s: float = 16.0) -> Sim:
    """A jig run at one of the stand-in sites."""
    return simulate(jig_rotations(fs_hz, seg_s=seg_s), fs_hz, seed=seed, **SITES[name])

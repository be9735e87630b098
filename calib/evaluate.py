"""Error figures against simulator truth (experiment 1). Definitions (also in docs/calibration.md):

- field-direction error: angle between the corrected unit field m and the true unit Earth
  field direction in the sensor frame (deg);
- heading error: rotate both into the world frame with the TRUE orientation, take the heading
  of their horizontal projections, atan2(east, north), and difference them (deg, wrapped);
- |m| RMS: RMS of (|matrix (M - offset)| - 1) (unitless).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .result import CalibrationResult, apply_calibration


def direction_error_deg(m: np.ndarray, m_true: np.ndarray) -> np.ndarray:
    """Angle between row vectors (deg)."""
    c = np.sum(m * m_true, axis=1) / (np.linalg.norm(m, axis=1) * np.linalg.norm(m_true, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def heading_error_deg(m: np.ndarray, m_true: np.ndarray, q_world_sensor_wxyz: np.ndarray) -> np.ndarray:
    """Heading of R m minus heading of R m_true, R the true sensor-to-ENU rotation (deg in [-180, 180))."""
    q = np.asarray(q_world_sensor_wxyz, dtype=np.float64)
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    a, b = R.apply(m), R.apply(m_true)
    d = np.arctan2(a[:, 0], a[:, 1]) - np.arctan2(b[:, 0], b[:, 1])
    return (np.degrees(d) + 180.0) % 360.0 - 180.0


def rms(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(np.mean(x * x)))


def scores(res: CalibrationResult, mag_uT, m_true, q_world_sensor_wxyz) -> dict:
    """The exp1 figures of a final calibration applied over the whole run."""
    mc = apply_calibration(res, mag_uT, normalize=False)
    return {
        "heading_rms_deg": rms(heading_error_deg(mc, m_true, q_world_sensor_wxyz)),
        "direction_rms_deg": rms(direction_error_deg(mc, m_true)),
        "norm_rms": rms(np.linalg.norm(mc, axis=1) - 1.0),
    }

"""The one sample table every stage passes around.

Frames and units (stated once, here):
- Sensor axes are the axes printed on the case, right-handed.
- ``acc_g``: specific force in g; a sensor at rest reads +1 g on the axis pointing up.
- ``gyro_dps``: angular rate in deg/s, right-hand rule about each sensor axis.
- ``mag_uT``: raw magnetic field in uT (hard and soft iron NOT removed).
- ``device_time_s``: the sensor's own clock, unwrapped to a monotonic 64-bit count, in seconds
  (exactly ``device_time_us / 1e6``, correctly rounded, so its shortest decimal is the
  microsecond count: 0.300001, never 0.30000099999999997).
- ``host_time_s``: host monotonic receive time of the chunk that completed the frame, in
  seconds since the session start; NaN where the input has no host times (.bin, vendor CSV).
- ``seq``: the per-sensor u16 frame counter, unwrapped to int64.
"""
from __future__ import annotations

import numpy as np

SAMPLE_DTYPE = np.dtype(
    [
        ("sensor_id", np.uint8),
        ("_pad", np.uint8, (7,)),  # explicit padding: 8-byte aligned floats, and copies keep it defined
        ("seq", np.int64),
        ("device_time_us", np.int64),
        ("device_time_s", np.float64),
        ("host_time_s", np.float64),
        ("acc_g", np.float64, (3,)),
        ("gyro_dps", np.float64, (3,)),
        ("mag_uT", np.float64, (3,)),
    ]
)
assert SAMPLE_DTYPE.itemsize == 112 and SAMPLE_DTYPE.isalignedstruct is False

#: Column order of ``gyromag export`` and ``DIR/samples.csv``.
CSV_COLUMNS = (
    "sensor_id,seq,device_time_s,host_time_s,"
    "ax_g,ay_g,az_g,gx_dps,gy_dps,gz_dps,mx_uT,my_uT,mz_uT"
).split(",")


def empty(n: int = 0) -> np.ndarray:
    """A zero-filled sample table of length ``n`` (host_time_s NaN)."""
    s = np.zeros(n, dtype=SAMPLE_DTYPE)
    s["host_time_s"] = np.nan
    return s


def by_sensor(samples: np.ndarray) -> dict[int, np.ndarray]:
    """Split a table into per-sensor tables (arrival order kept), keyed by sensor id."""
    ids = np.unique(samples["sensor_id"])
    return {int(i): samples[samples["sensor_id"] == i] for i in ids}


DEFAULT_FS_HZ = 100.0
"""The rate assumed when it cannot be told from the data (Hz): the sensors' factory setting."""


def estimate_fs_hz(t_s: np.ndarray, default_hz: float = DEFAULT_FS_HZ) -> float:
    """Sample rate from the median time step of one sensor's times ``t_s`` (s) (Hz); ``default_hz``
    when no step is positive (one sample, a clock that stands still)."""
    d = np.diff(np.asarray(t_s, dtype=np.float64))
    d = d[np.isfinite(d) & (d > 0)]
    return float(1.0 / np.median(d)) if len(d) else float(default_hz)

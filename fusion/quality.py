"""Per-sample quality of an orientation: the columns after ``device_time_s,qw,qx,qy,qz`` in
``process``'s orientation_<id>.csv (0 or 1 each).

- ``mag_calibrated``: the field the filter got had a converged calibration applied (``process``
  applies one calibration to the whole recording, so this is the sensor's, on every row);
- ``mag_used``: the heading update accepted this sample's field (orientation.FLAG_MAG); 0 where
  the field was rejected as disturbed (FLAG_MAG_DISTURBED) or there was none;
- ``heading_settled``: ``mag_calibrated``, and the accepted field has corrected the heading for at
  least ``settle_s`` (ProcessorSettings.heading_settle_s) of samples since the start and since
  the filter last took the field as it was after ``recovery_s`` (orientation.Settings
  .mag_recovery_s) of continuous rejection (its heading can jump there). A rejection shorter than
  that leaves the heading settled: it runs on the gyro meanwhile.
"""
from __future__ import annotations

import numpy as np

from .orientation import FLAG_MAG, FLAG_MAG_DISTURBED

COLUMNS = ("mag_calibrated", "mag_used", "heading_settled")
_EPS_S = 1e-9  # sums of dt: 30 x 0.01 s counts as 0.3 s


def _dt(t_s: np.ndarray) -> np.ndarray:
    d = np.diff(t_s, prepend=t_s[:1])
    pos = d[d > 0]
    d[0] = np.median(pos) if len(pos) else 0.0
    return np.clip(d, 0.0, None)


def orientation_quality(t_s, flags, calibrated: bool, settle_s: float, recovery_s: float) -> dict[str, np.ndarray]:
    """The three COLUMNS (uint8 0/1) for one sensor's device times and filter flags."""
    t_s = np.asarray(t_s, dtype=np.float64)
    flags = np.asarray(flags)
    n = len(t_s)
    if n == 0:
        return {c: np.zeros(0, np.uint8) for c in COLUMNS}
    dt = _dt(t_s)
    used = (flags & FLAG_MAG) > 0
    rejected = (flags & FLAG_MAG_DISTURBED) > 0
    rej_t = np.cumsum(np.where(rejected, dt, 0.0))
    run_t = rej_t - np.maximum.accumulate(np.where(rejected, 0.0, rej_t))  # time of the current rejection run
    reset = rejected & (run_t >= recovery_s - _EPS_S) & (run_t - dt < recovery_s - _EPS_S)  # the run reaches recovery_s
    acc_t = np.cumsum(np.where(used, dt, 0.0))
    since = acc_t - np.maximum.accumulate(np.where(reset, acc_t, 0.0))
    settled = bool(calibrated) & (since >= settle_s - _EPS_S)
    return {"mag_calibrated": np.full(n, int(bool(calibrated)), np.uint8), "mag_used": used.astype(np.uint8),
            "heading_settled": settled.astype(np.uint8)}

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

from dataclasses import dataclass

import numpy as np

from .orientation import FLAG_MAG, FLAG_MAG_DISTURBED

COLUMNS = ("mag_calibrated", "mag_used", "heading_settled")
_EPS_S = 1e-9  # sums of dt: 30 x 0.01 s counts as 0.3 s


@dataclass
class QualityState:
    """What ``orientation_quality`` carries from one chunk of a sensor's rows to the next."""

    t_last_s: float = float("nan")  # the last row's device time (NaN: no row yet)
    rejected_s: float = 0.0  # time of rejected rows so far
    run_base_s: float = 0.0  # rejected_s at the start of the current rejection run
    used_s: float = 0.0  # time of used rows so far
    reset_at_s: float = 0.0  # used_s at the last reset (a rejection run that reached recovery_s)


def _dt(t_s: np.ndarray, t_last_s: float) -> np.ndarray:
    """Each row's step; the very first row's is the median positive step of its chunk."""
    if t_last_s == t_last_s:
        return np.clip(np.diff(t_s, prepend=t_last_s), 0.0, None)
    d = np.diff(t_s, prepend=t_s[:1])
    pos = d[d > 0]
    d[0] = np.median(pos) if len(pos) else 0.0
    return np.clip(d, 0.0, None)


def orientation_quality(t_s, flags, calibrated: bool, settle_s: float, recovery_s: float,
                        state: QualityState | None = None) -> dict[str, np.ndarray]:
    """The three COLUMNS (uint8 0/1) for one sensor's device times and filter flags; with
    ``state``, the rows are the next chunk of a longer series (the state is updated)."""
    st = state if state is not None else QualityState()
    t_s = np.asarray(t_s, dtype=np.float64)
    flags = np.asarray(flags)
    n = len(t_s)
    if n == 0:
        return {c: np.zeros(0, np.uint8) for c in COLUMNS}
    dt = _dt(t_s, st.t_last_s)
    used = (flags & FLAG_MAG) > 0
    rejected = (flags & FLAG_MAG_DISTURBED) > 0
    rej_t = st.rejected_s + np.cumsum(np.where(rejected, dt, 0.0))
    run_base = np.maximum(st.run_base_s, np.maximum.accumulate(np.where(rejected, 0.0, rej_t)))
    run_t = rej_t - run_base  # time of the current rejection run
    reset = rejected & (run_t >= recovery_s - _EPS_S) & (run_t - dt < recovery_s - _EPS_S)  # the run reaches recovery_s
    acc_t = st.used_s + np.cumsum(np.where(used, dt, 0.0))
    reset_at = np.maximum(st.reset_at_s, np.maximum.accumulate(np.where(reset, acc_t, 0.0)))
    since = acc_t - reset_at
    settled = bool(calibrated) & (since >= settle_s - _EPS_S)
    st.t_last_s, st.rejected_s, st.run_base_s = float(t_s[-1]), float(rej_t[-1]), float(run_base[-1])
    st.used_s, st.reset_at_s = float(acc_t[-1]), float(reset_at[-1])
    return {"mag_calibrated": np.full(n, int(bool(calibrated)), np.uint8), "mag_used": used.astype(np.uint8),
            "heading_settled": settled.astype(np.uint8)}

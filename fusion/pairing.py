"""The shank on the thigh's samples, chunk by chunk (``gyromag process``'s one time base for the
knee and the OpenSim export): each sensor's samples are put on the common time axis by its clock
fit (fusion/clock.py: host times, or their stand-ins aligned from the motion), and each thigh
sample gets the shank slerped to it (its gyro and accelerometer interpolated), with ``inside``
saying whether the shank's data really covers it (knee.unpaired).

The shank is read alongside the thigh, holding only the rows that bracket the thigh chunk in
hand, so memory is one chunk of each; the values are those of the whole-table computation as
long as the common times run forwards (a step back of up to ``_KEEP_S`` is still bracketed).
"""
from __future__ import annotations

import numpy as np

from . import knee
from .spill import Spill

#: One sensor's rows in pass 2 of ``process`` (fusion/offline.py).
ORIENT_DTYPE = np.dtype([("t_s", np.float64), ("host_s", np.float64), ("q", np.float64, (4,)),
                         ("gyro_dps", np.float64, (3,)), ("acc_g", np.float64, (3,))])
#: A thigh sample with the shank paired to it: t_s the thigh's device time, common_s its common time.
PAIR_DTYPE = np.dtype([("t_s", np.float64), ("common_s", np.float64), ("q1", np.float64, (4,)),
                       ("q2", np.float64, (4,)), ("g1_dps", np.float64, (3,)), ("g2_dps", np.float64, (3,)),
                       ("a1_g", np.float64, (3,)), ("a2_g", np.float64, (3,)), ("inside", np.bool_)])
_KEEP_S = 5.0


def orient_rows(samples: np.ndarray, q: np.ndarray) -> np.ndarray:
    """ORIENT_DTYPE rows of one sensor's samples (SAMPLE_DTYPE) and their orientations (n, 4)."""
    rows = np.zeros(len(samples), ORIENT_DTYPE)
    rows["t_s"], rows["host_s"], rows["q"] = samples["device_time_s"], samples["host_time_s"], q
    rows["gyro_dps"], rows["acc_g"] = samples["gyro_dps"], samples["acc_g"]
    return rows


class _ShankCursor:
    """The shank's rows read forwards; ``window(ct)`` holds the rows that bracket common times ct."""

    def __init__(self, spill: Spill, fit, rows: int) -> None:
        self.spill, self.fit, self.rows = spill, fit, rows
        self.next = 0
        self.buf = np.zeros(0, ORIENT_DTYPE)
        self.cs = np.zeros(0)

    def window(self, ct_last: float):
        while self.next < self.spill.n and (not len(self.cs) or self.cs[-1] <= ct_last):
            more = self.spill.read(self.next, self.next + self.rows)
            self.next += len(more)
            self.buf = np.concatenate([self.buf, more])
            self.cs = np.concatenate([self.cs, self.fit.to_common(more["t_s"])])
        return self.buf, self.cs

    def trim(self, ct_last: float) -> None:
        j = max(0, int(np.searchsorted(self.cs, ct_last - _KEEP_S, side="right")) - 1)
        self.buf, self.cs = self.buf[j:], self.cs[j:]


def pair(thigh: Spill, shank: Spill, fit_thigh, fit_shank, max_gap_s: float, rows: int = 1 << 16):
    """Yield PAIR_DTYPE chunks: every thigh row with the shank paired to it (module docstring)."""
    cur = _ShankCursor(shank, fit_shank, rows)
    for _, th in thigh.chunks(rows):
        ct = fit_thigh.to_common(th["t_s"])
        sb, sc = cur.window(float(ct.max()))
        out = np.zeros(len(th), PAIR_DTYPE)
        out["t_s"], out["common_s"], out["q1"] = th["t_s"], ct, th["q"]
        out["g1_dps"], out["a1_g"] = th["gyro_dps"], th["acc_g"]
        if len(sb):
            out["q2"] = knee.interp_compiled(sc, sb["q"], ct)
            for name, col in (("g2_dps", "gyro_dps"), ("a2_g", "acc_g")):
                out[name] = np.stack([np.interp(ct, sc, sb[col][:, i]) for i in range(3)], 1)
            out["inside"] = ~knee.unpaired(sc, sb["t_s"], ct, max_gap_s)
        yield out
        cur.trim(float(ct.max()))

"""The seed paper's EKF, implemented faithfully (methods 2 and 3); pure numpy, one sample at a time.

State x = [m(3), G(3), B(3)]: m the unit geomagnetic vector in the sensor frame, G = diag gain (uT),
B hard-iron offset (uT). Equation numbers refer to the seed paper's EKF section:

- process (eq. 8-9): m_t = m_{t-1} - Ts [w_{t-1} x] m_{t-1} (gyro w in rad/s); G, B constant,
  so F = blockdiag(I - Ts [w x], I, I);
- observation (eq. 11-12): z = [Mx, My, Mz, 1],
  h(x) = [Gx mx + Bx, Gy my + By, Gz mz + Bz, |m|^2].
  The paper prints the first row as ``Gx mx + Gx my + ...``; that is a typo (it would mix axes
  under a *diagonal* G). We use the per-axis form, which is what M = G m + B with G diagonal means;
- the standard EKF predict/update (eq. 13-17): P = F P F' + Q; y = z - h(x); S = H P H' + R;
  K = P H' S^-1; x = x + K y; P = (I - K H) P.

The paper gives no numbers for Q, R, P0; ours are in ``SeedSettings`` (documented, with units).
This module is the reference the production calibrator is compared against: do not "fix" it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gyromag.acquire.errors import UserError

from .result import CalibrationResult, from_diag


@dataclass
class SeedSettings:
    """Tuning of the faithful seed filter (the paper leaves these open)."""

    #: m process noise 1-sigma per step (unitless, per axis). Default 0.002.
    q_m: float = 2e-3
    #: magnetometer measurement noise 1-sigma (uT, per axis). Default 0.5 uT.
    r_mag_uT: float = 0.5
    #: 1-sigma of the |m|^2 = 1 pseudo-measurement (unitless). Default 0.01.
    r_norm: float = 0.01
    #: method 3 arbitrary init: data-independent constants. m0 = [1, 0, 0] (unitless),
    #: G0 = 50 uT per axis (a typical |F|), B0 = 0 uT. Defaults as listed.
    m0: tuple = (1.0, 0.0, 0.0)
    g0_uT: float = 50.0
    b0_uT: float = 0.0
    #: method 3 initial 1-sigma: m 1.0 (unitless), G 30 uT, B 50 uT. Defaults as listed.
    p0_m: float = 1.0
    p0_g_uT: float = 30.0
    p0_b_uT: float = 50.0
    #: method 2 initial 1-sigma around the prior: m 0.05, G 1 uT, B 1 uT. Defaults as listed.
    prior_p0_m: float = 0.05
    prior_p0_g_uT: float = 1.0
    prior_p0_b_uT: float = 1.0
    #: converged means what it means for the production calibrator (calib.settings): every gain
    #: 1-sigma/gain below conv_gain_frac, every offset 1-sigma below conv_offset_uT, and the recent
    #: |m| residual RMS (time constant residual_tau_s) below conv_residual. Defaults 0.02, 1.0 uT,
    #: 0.03, 2 s.
    conv_gain_frac: float = 0.02
    conv_offset_uT: float = 1.0
    conv_residual: float = 0.03
    residual_tau_s: float = 2.0


def skew(w: np.ndarray) -> np.ndarray:
    """[w x], the cross-product matrix: skew(w) @ v == cross(w, v)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


class SeedEKF:
    """The paper's EKF: ``predict(w_rad_s, Ts)`` once per gyro sample, then ``update(M_uT)``."""

    def __init__(self, x0: np.ndarray, P0: np.ndarray, settings: SeedSettings):
        self.x = np.asarray(x0, dtype=np.float64).copy()
        self.P = np.asarray(P0, dtype=np.float64).copy()
        s = settings
        self.Q = np.diag([s.q_m**2] * 3 + [0.0] * 6)
        self.R = np.diag([s.r_mag_uT**2] * 3 + [s.r_norm**2])

    def predict(self, w_rad_s: np.ndarray, Ts: float) -> None:
        """Eq. 8-9 and 13: m_t = (I - Ts [w x]) m_{t-1}; P = F P F' + Q."""
        F = np.eye(9)
        F[:3, :3] -= Ts * skew(w_rad_s)
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + self.Q

    @staticmethod
    def h(x: np.ndarray) -> np.ndarray:
        """Eq. 12 (typo fixed: per-axis G): [G m + B, |m|^2]."""
        m, G, B = x[:3], x[3:6], x[6:9]
        return np.concatenate([G * m + B, [m @ m]])

    @staticmethod
    def H_jac(x: np.ndarray) -> np.ndarray:
        """dh/dx at x (4 x 9)."""
        m, G = x[:3], x[3:6]
        H = np.zeros((4, 9))
        H[:3, :3] = np.diag(G)
        H[:3, 3:6] = np.diag(m)
        H[:3, 6:9] = np.eye(3)
        H[3, :3] = 2 * m
        return H

    def update(self, M_uT: np.ndarray) -> None:
        """Eq. 14-17 with z = [M, 1]."""
        z = np.concatenate([M_uT, [1.0]])
        H = self.H_jac(self.x)
        y = z - self.h(self.x)
        S = H @ self.P @ H.T + self.R
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ y
        self.P = (np.eye(9) - K @ H) @ self.P


class SeedCalibrator:
    """Online wrapper: method 3 (``prior=None``, arbitrary constants) or method 2 (prior G, B).

    Method 2 takes m from the first measurement, G and B from the prior (a saved calibration).
    """

    def __init__(self, fs_hz: float, prior: CalibrationResult | None = None, settings: SeedSettings | None = None):
        self.fs_hz = float(fs_hz)
        self.settings = s = settings or SeedSettings()
        self.prior = prior
        self.method = "ekf-prior" if prior is not None else "ekf-seed"
        self.ekf: SeedEKF | None = None
        self._t_prev = None
        self._w_prev = np.zeros(3)
        self._n = 0
        self._r2_sum = 0.0
        self._ema_r2 = 0.0  # recent |m| residual (residual_tau_s)
        self.converged_at_s: float | None = None  # the first sample at which the convergence tests passed
        if prior is None:
            x0 = np.concatenate([np.asarray(s.m0, float), np.full(3, s.g0_uT), np.full(3, s.b0_uT)])
            P0 = np.diag([s.p0_m**2] * 3 + [s.p0_g_uT**2] * 3 + [s.p0_b_uT**2] * 3)
            self.ekf = SeedEKF(x0, P0, s)

    def _init_from_prior(self, M: np.ndarray) -> None:
        s, p = self.settings, self.prior
        if p.model != "diag":
            raise UserError("the seed filter (ekf-prior) needs a diagonal-model prior; recalibrate with --method ellipsoid")
        m0 = (M - p.offset) / p.gain
        m0 /= np.linalg.norm(m0)
        x0 = np.concatenate([m0, p.gain, p.offset])
        P0 = np.diag([s.prior_p0_m**2] * 3 + [s.prior_p0_g_uT**2] * 3 + [s.prior_p0_b_uT**2] * 3)
        self.ekf = SeedEKF(x0, P0, s)

    def update(self, t_s, gyro_dps, mag_uT) -> np.ndarray:
        """Feed n samples of one sensor (online); returns the (n,3) unit m after each sample's update."""
        t_s = np.asarray(t_s, dtype=np.float64).reshape(-1)
        g = np.deg2rad(np.asarray(gyro_dps, dtype=np.float64).reshape(-1, 3))
        M = np.asarray(mag_uT, dtype=np.float64).reshape(-1, 3)
        out = np.empty((len(t_s), 3))
        s_ = self.settings
        for i in range(len(t_s)):
            if self.ekf is None:
                self._init_from_prior(M[i])
            elif self._t_prev is not None:
                Ts = t_s[i] - self._t_prev
                if not (0.0 < Ts < 1.0):
                    Ts = 1.0 / self.fs_hz
                self.ekf.predict(self._w_prev, Ts)  # eq. 8 uses w_{t-1}
            self.ekf.update(M[i])
            x = self.ekf.x
            mc = (M[i] - x[6:9]) / x[3:6]
            r2 = (np.linalg.norm(mc) - 1.0) ** 2
            self._r2_sum += r2
            dt = t_s[i] - self._t_prev if self._t_prev is not None else 0.0
            alpha = dt / (s_.residual_tau_s + dt) if self._n and dt > 0 else 1.0
            self._ema_r2 += alpha * (r2 - self._ema_r2)
            self._n += 1
            if self.converged_at_s is None and self._tests_pass():
                self.converged_at_s = float(t_s[i])
            self._t_prev = t_s[i]
            self._w_prev = g[i]
            out[i] = x[:3] / max(np.linalg.norm(x[:3]), 1e-12)
        return out

    def _tests_pass(self) -> bool:
        """The production calibrator's convergence tests on this filter's state."""
        s, x, P = self.settings, self.ekf.x, self.ekf.P
        if not np.all(np.isfinite(x)) or np.any(np.abs(x[3:6]) < 1e-9):
            return False
        sg = np.sqrt(np.clip(np.diag(P)[3:9], 0.0, None))
        return bool(np.all(sg[:3] <= s.conv_gain_frac * np.abs(x[3:6])) and np.all(sg[3:] <= s.conv_offset_uT)
                    and np.sqrt(self._ema_r2) <= s.conv_residual)

    def result(self) -> CalibrationResult:
        """The calibration now (G, B of the state; cov = P's [G, B] block)."""
        if self.ekf is None:
            p = self.prior
            return from_diag(p.gain, p.offset, method=self.method, reason="no samples yet")
        x, P = self.ekf.x, self.ekf.P
        G = x[3:6]
        bad = not np.all(np.isfinite(x)) or np.any(np.abs(G) < 1e-9)
        res = from_diag(np.where(bad, np.nan, G) if bad else G, x[6:9], cov=P[3:9, 3:9].copy(), method=self.method)
        res.t_s = float(self._t_prev) if self._t_prev is not None else float("nan")
        res.n_samples = self._n
        res.residual_norm_rms = float(np.sqrt(self._r2_sum / max(self._n, 1)))
        res.converged = not bad and self.converged_at_s is not None
        res.converged_at_s = self.converged_at_s if res.converged else None
        res.reason = ("filter state not finite" if bad else None if res.converged else
                      "parameter uncertainty or |m| residual still above the convergence limits")
        return res

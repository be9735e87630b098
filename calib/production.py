"""The production calibrator: the paper's model (diag G, online) made robust.

Two stages, one online per-sample loop (``production_core.run``):
1. *coarse*: from the arbitrary constants in the settings, the calibrator collects raw samples
   that moved by ``novelty_uT`` into the normal matrix of an algebraic ellipsoid fit (7x7 diag,
   10x10 full; O(1) memory). When the points are not coplanar (``planarity_min``) and the fit is
   a valid ellipsoid with small residual, its G, B seed the EKF. Why: the model G*m is
   bilinear, and an EKF linearised at arbitrary constants (method 3) converges to wrong minima
   (5-70 deg heading off on the jig); the algebraic fit is linear and has no such minima.
2. *EKF*: state [m, G (or A), B, gyro bias], gyro propagation, chi-square gated magnetometer
   update (disturbances rejected and counted), |m|^2 = 1 pseudo-measurement, Joseph-form
   covariance, bounded states; each sphere cell may update G, B for ``cell_cap_s`` seconds only
   (excitation awareness), after which the update is a Schmidt "consider" update of m and bias.
"""
from __future__ import annotations

import math

import numpy as np

from acquire.errors import UserError

from . import production_core as core
from .latency import LatencyEstimator
from .result import CalibrationResult, from_diag, from_matrix
from .settings import CalibratorSettings

_DIAG_IDX = (np.array([0, 1, 2]), np.array([0, 1, 2]))
_FULL_IDX = (np.repeat(np.arange(3), 3), np.tile(np.arange(3), 3))


def settings_to_cfg(s: CalibratorSettings, fs_hz: float, matrix_form: bool = False) -> np.ndarray:
    """Derive the covariances (documented in CalibratorSettings) into the core's float vector."""
    d2r = math.pi / 180.0
    cfg = np.zeros(core.CFG_SIZE)
    cfg[core.C_FS] = fs_hz
    # the model error is correlated in time: above param_rate_hz more samples carry no more
    # information about it, so its variance is scaled by the oversampling factor
    over = max(1.0, fs_hz / s.param_rate_hz)
    cfg[core.C_R_MAG] = s.mag_noise_uT**2 + s.mag_lsb_uT**2 / 12.0 + s.model_error_uT**2 * over  # uT^2
    cfg[core.C_Q_DENS] = (s.gyro_noise_density_dps_rthz * d2r) ** 2  # rad^2/s
    cfg[core.C_Q_QUANT] = s.gyro_lsb_dps * d2r / math.sqrt(12.0)  # rad/s
    cfg[core.C_SF] = s.gyro_scale_error
    cfg[core.C_Q_BIAS] = (s.gyro_bias_rw_dps_rts * d2r) ** 2  # (rad/s)^2/s
    cfg[core.C_R_NORM] = s.norm_sigma**2
    cfg[core.C_GATE] = s.gate_chi2
    cfg[core.C_RECOV] = s.recovery_s
    cfg[core.C_GMIN], cfg[core.C_GMAX], cfg[core.C_BMAX] = s.gain_min_uT, s.gain_max_uT, s.offset_max_uT
    cfg[core.C_BIASMAX] = s.gyro_bias_max_dps * d2r
    cfg[core.C_NOVELTY], cfg[core.C_MINPTS], cfg[core.C_EVERY] = s.novelty_uT, s.coarse_min_points, s.coarse_every
    cfg[core.C_PLANAR], cfg[core.C_FITRES] = s.planarity_min, s.coarse_residual_max
    cfg[core.C_SIG_G], cfg[core.C_SIG_B], cfg[core.C_SIG_M] = s.handover_sigma_gain, s.handover_sigma_offset_uT, s.handover_sigma_m
    cfg[core.C_CELLCAP], cfg[core.C_NBANDS], cfg[core.C_NSECT] = s.cell_cap_s, s.cells_bands, s.cells_sectors
    cfg[core.C_CONV_G], cfg[core.C_CONV_B] = s.conv_gain_frac, s.conv_offset_uT
    cfg[core.C_CONV_RES], cfg[core.C_CONV_COV], cfg[core.C_TAU] = s.conv_residual, s.conv_coverage, s.residual_tau_s
    cfg[core.C_MAXGAP], cfg[core.C_G0], cfg[core.C_B0] = s.max_gap_s, s.init_gain_uT, s.init_offset_uT
    cfg[core.C_MATRIX] = 1.0 if matrix_form else 0.0
    cfg[core.C_CSIG_G], cfg[core.C_CSIG_B] = s.coarse_sigma_gain, s.coarse_sigma_offset_uT
    cfg[core.C_EIGGAP] = s.coarse_eigengap_min
    cfg[core.C_Q_OFF] = s.offset_rw_uT_rts**2  # uT^2/s
    cfg[core.C_PARAM_DT] = 1.0 / s.param_rate_hz  # s
    cfg[core.C_SPHERE_N], cfg[core.C_SPHERE_SG], cfg[core.C_SPHERE_SB] = s.sphere_after_points, s.sphere_sigma_gain, s.sphere_sigma_offset_uT
    cfg[core.C_SPHERE_GAP] = s.sphere_eigengap_min
    cfg[core.C_NOVELTY_RAD] = math.radians(s.novelty_deg)
    cfg[core.C_GRATIO] = s.gain_ratio_max
    cfg[core.C_FMIN], cfg[core.C_FMAX] = s.field_min_uT, s.field_max_uT
    return cfg


class ProductionCalibrator:
    """Online robust calibrator of one sensor. ``update`` per batch; ``result`` any time."""

    def __init__(self, fs_hz: float, prior: CalibrationResult | None = None,
                 settings: CalibratorSettings | None = None, matrix_form: bool = False,
                 default_lag_samples: int = 0):
        """default_lag_samples: the magnetometer's lag behind the gyro (samples) assumed until the
        data show it (``calib.latency``); a device profile may know it, the default is 0."""
        self.settings = s = settings or CalibratorSettings()
        if s.model not in ("diag", "full"):
            raise UserError(f"unknown calibration model {s.model!r}; use 'diag' or 'full'")
        if not (fs_hz > 0):
            raise UserError(f"sample rate must be positive, got {fs_hz}")
        self.fs_hz = float(fs_hz)
        self.full = s.model == "full"
        self.pi, self.pj = (_FULL_IDX if self.full else _DIAG_IDX)
        self.pi, self.pj = self.pi.astype(np.int64), self.pj.astype(np.int64)
        k = len(self.pi)
        self.n = n = 9 + k
        self.ia, self.iB, self.ib = 3, 3 + k, 6 + k
        self.cfg = settings_to_cfg(s, fs_hz, matrix_form)
        self.method = "ekf"
        # arbitrary, data-independent initial state (documented in CalibratorSettings)
        self.x = np.zeros(n)
        self.x[0] = 1.0
        for q in range(k):
            self.x[self.ia + q] = s.init_gain_uT if self.pi[q] == self.pj[q] else 0.0
        self.x[self.iB:self.iB + 3] = s.init_offset_uT
        self.P = np.zeros((n, n))
        bias_var = (s.gyro_bias_sigma_dps * math.pi / 180.0) ** 2
        for r in range(3):
            self.P[self.ib + r, self.ib + r] = bias_var
        self.st = np.zeros(core.ST_SIZE)
        nb = 10 if self.full else 7
        self.bn = np.zeros((nb, nb))
        self.sx = np.zeros(3)
        self.sxx = np.zeros((3, 3))
        ncell = s.cells_bands * s.cells_sectors
        self.cell_t = np.zeros(ncell)
        self.seen = np.zeros(ncell)
        # the magnetometer's latency behind the gyro, learnt online; the EKF pairs each field
        # sample with the gyro sample it was measured with (a delay line of max_lag samples)
        self.latency = LatencyEstimator()
        self.default_lag = int(default_lag_samples)
        if not 0 <= self.default_lag <= self.latency.settings.max_lag:
            raise UserError(f"magnetometer lag must be 0..{self.latency.settings.max_lag} samples, got {self.default_lag}")
        self._gyro_hist = None
        if prior is not None:
            self._start_from(prior)

    def _start_from(self, prior: CalibrationResult) -> None:
        """Skip the coarse stage: G (or A), B and their covariance from a saved calibration."""
        A = prior.A
        if not self.full and prior.model == "full":
            A = np.diag(np.diag(A))
        for q in range(len(self.pi)):
            self.x[self.ia + q] = A[self.pi[q], self.pj[q]]
        self.x[self.iB:self.iB + 3] = prior.offset
        k = len(self.pi)
        cov = prior.cov
        s = self.settings
        if cov is not None and cov.shape == (k + 3, k + 3) and np.all(np.isfinite(cov)):
            self.P[self.ia:self.ib, self.ia:self.ib] = cov
        else:
            for q in range(k):
                self.P[self.ia + q, self.ia + q] = (s.handover_sigma_gain * prior.field_norm_uT) ** 2
            for r in range(3):
                self.P[self.iB + r, self.iB + r] = s.handover_sigma_offset_uT**2
        self.st[core.STAGE] = core.S_EKF_WAIT_M

    def update(self, t_s, gyro_dps, mag_uT, lag_samples=None) -> np.ndarray:
        """Feed n samples of one sensor in time order; returns (n,3) unit m after each sample.
        lag_samples: (n,) the magnetometer lag in force at each sample (-1: not known), when the
        caller estimates it (the Processor shares one estimate with its orientation filter);
        default: this calibrator's own ``latency`` estimator."""
        t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
        g = np.ascontiguousarray(gyro_dps, dtype=np.float64).reshape(-1, 3)
        M = np.ascontiguousarray(mag_uT, dtype=np.float64).reshape(-1, 3)
        if not (len(t) == len(g) == len(M)):
            raise ValueError("t_s, gyro_dps and mag_uT must have the same length")
        out = np.empty((len(t), 3))
        if len(t):
            lag = self.latency.update(t, g, M) if lag_samples is None else np.asarray(lag_samples, dtype=np.int64)
            g = self._delayed_gyro(g, lag)
            core.run(t, g, M, out, self.x, self.P, self.st, self.cfg, self.pi, self.pj, self.bn, self.sx,
                     self.sxx, self.cell_t, self.seen, self.full)
        return out

    def _delayed_gyro(self, g: np.ndarray, lag: np.ndarray) -> np.ndarray:
        """Sample k's gyro delayed by its lag (the estimate in force there, else the default);
        the first sample stands in before the start. Batch-split invariant."""
        h = self.latency.settings.max_lag
        if self._gyro_hist is None:
            self._gyro_hist = np.repeat(g[:1], h, axis=0)
        gg = np.concatenate([self._gyro_hist, g])
        self._gyro_hist = gg[len(gg) - h:]
        lag = np.where(lag >= 0, lag, self.default_lag)
        return np.ascontiguousarray(gg[h + np.arange(len(g)) - lag])

    @property
    def lag_samples(self) -> int:
        """The magnetometer lag in use now (samples): learnt once seen, else the default."""
        return int(round(self.latency.lag_samples)) if self.latency.seen else self.default_lag

    # ---- quality figures ---------------------------------------------------------------------
    @property
    def stage(self) -> str:
        """'coarse' (collecting points for the first fit) or 'ekf'."""
        return "coarse" if self.st[core.STAGE] == core.S_COARSE else "ekf"

    def coverage(self) -> float:
        """Fraction of sphere cells the field direction visited."""
        return float(self.seen.mean())

    def _reason(self) -> str | None:
        st, s = self.st, self.settings
        if st[core.CONVERGED]:
            return None
        if st[core.N_SAMPLES] == 0:
            return "no samples yet"
        if self.stage == "coarse":
            lmax = 0.0
            if st[core.NB_ACC] >= 3:
                pl, lmax = core.planarity.py_func(self.sx, self.sxx, st[core.NB_ACC])
            else:
                pl = 0.0
            if st[core.ROT_ANGLE] < math.radians(30) or lmax < (3 * s.novelty_uT) ** 2:
                return "sensor has barely moved; rotate it slowly through many orientations"
            if st[core.NB_ACC] < s.coarse_min_points:
                return f"collecting distinct field directions ({int(st[core.NB_ACC])}/{s.coarse_min_points}); keep rotating"
            if pl < s.planarity_min:
                return "rotated about one axis only; rotate about another"
            res = st[core.LAST_COARSE_RES]
            if math.isfinite(res) and res > s.coarse_residual_max:
                hint = "try the full soft-iron model (--model full) or " if not self.full else ""
                return (f"field samples fit the {s.model} model poorly (|m| residual {100 * res:.1f}%); "
                        f"{hint}move away from metal")
            return "field samples do not fit a unique ellipsoid yet; keep rotating through new orientations"
        sg = self.param_sigma()
        k = len(self.pi)
        gfrac = float(np.max(sg[:k][self.pi == self.pj] / np.abs(self.x[self.ia:self.iB][self.pi == self.pj])))
        bsig = float(np.max(sg[k:]))
        if self.coverage() < s.conv_coverage:
            return f"direction coverage {100 * self.coverage():.0f}% < {100 * s.conv_coverage:.0f}%; rotate through more orientations"
        if math.sqrt(st[core.EMA_R2]) > s.conv_residual:
            return f"|m| residual {math.sqrt(st[core.EMA_R2]):.3f} too high (magnetic disturbance?); move away from metal"
        return (f"parameter uncertainty still high (gain 1-sigma {100 * gfrac:.1f}%, offset 1-sigma {bsig:.2f} uT); "
                "keep rotating through new orientations")

    def param_sigma(self) -> np.ndarray:
        """1-sigma of [a, B] (uT)."""
        return np.sqrt(np.clip(np.diag(self.P)[self.ia:self.ib], 0, None))

    def result(self) -> CalibrationResult:
        """The calibration now; ``cov`` is P's [a, B] block."""
        st = self.st
        k = len(self.pi)
        a = self.x[self.ia:self.iB]
        B = self.x[self.iB:self.ib].copy()
        cov = self.P[self.ia:self.ib, self.ia:self.ib].copy()
        if self.full:
            res = from_matrix(a.reshape(3, 3), B, cov=cov)
        else:
            res = from_diag(a, B, cov=cov)
        res.method = self.method
        res.converged = bool(st[core.CONVERGED])
        res.converged_at_s = float(st[core.CONV_AT]) if res.converged else None
        res.residual_norm_rms = float(math.sqrt(st[core.R2_SUM] / st[core.R2_N])) if st[core.R2_N] else float("nan")
        res.coverage = self.coverage()
        res.reason = self._reason()
        res.t_s = float(st[core.T_PREV]) if st[core.HAVE_T] else float("nan")
        res.n_samples = int(st[core.N_SAMPLES])
        res.n_rejected = int(st[core.N_REJ])
        res.gyro_bias_dps = np.rad2deg(self.x[self.ib:self.ib + 3])
        res.extra = {
            "stage": self.stage,
            "rejection_episodes": int(st[core.N_EPISODES]),
            "recoveries": int(st[core.N_RECOV]),
            "frozen_updates": int(st[core.N_FROZEN]),
            "numeric_restores": int(st[core.N_NUMERIC]),
            "coarse_points": int(st[core.NB_ACC]),
            "coarse_handovers": int(st[core.N_HANDOVERS]),
            "sphere_handovers": int(st[core.N_SPHERE]),
            "restarts": int(st[core.N_RESTARTS]),
            "mag_latency_samples": self.latency.lag_samples if self.latency.seen else None,
            "mag_latency_seen": self.latency.seen,
            "recent_residual_rms": float(math.sqrt(st[core.EMA_R2])),
        }
        return res

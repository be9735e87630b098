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

import numba
import numpy as np
from gyromag.acquire.errors import UserError
from gyromag.acquire.jitcall import entry_point
from gyromag.acquire.jitmath import as_record

from . import production_core as core
from .coarse import planarity
from .latency import LatencyEstimator
from .result import CalibrationResult, from_diag, from_matrix
from .settings import CalibratorSettings

# compiled: plain structured arrays (numba types a recarray argument ~3x slower per call);
# NUMBA_DISABLE_JIT (the reference run): recarrays, whose records have attribute access
_arg = (lambda a: a) if numba.config.DISABLE_JIT else (lambda a: a.view(np.ndarray))
_DIAG_IDX = (np.array([0, 1, 2]), np.array([0, 1, 2]))
_FULL_IDX = (np.repeat(np.arange(3), 3), np.tile(np.arange(3), 3))


def saturated(mag_uT: np.ndarray, limit_uT: float) -> np.ndarray:
    """(n,) True where a field sample has an axis at or beyond the sensor's full scale: a clipped
    sample has no direction (CalibratorSettings.mag_saturation_uT)."""
    return np.abs(mag_uT).max(axis=1) >= limit_uT


def may_be_saturated(mag_uT: np.ndarray, limit_uT: float) -> bool:
    """False when no sample is ``saturated`` (no axis at the limit at all): the quick test for the
    usual batch (core.any_at_least, which the calibrator calls for its own)."""
    return bool(core.any_at_least(np.ascontiguousarray(mag_uT, dtype=np.float64), float(limit_uT)))


def pair_gyro_numpy(g: np.ndarray, lag: np.ndarray, default_lag: int, lag_in_force: int, hist: np.ndarray):
    """core.pair_gyro's numpy twin (the tests check them against each other): (the gyro delayed by
    each sample's lag, the samples where the lag changes, the lag in force after, the new hist)."""
    h = len(hist)
    lag = np.where(lag >= 0, lag, default_lag)
    cuts = np.flatnonzero(lag != np.concatenate([[lag_in_force], lag[:-1]]))
    gg = np.concatenate([hist, g])
    return gg[h + np.arange(len(g)) - lag], cuts, int(lag[-1]) if len(lag) else lag_in_force, gg[len(gg) - h:]


def coefficients(s: CalibratorSettings, fs_hz: float, matrix_form: bool = False) -> core.Coefficients:
    """Derive the covariances (documented in CalibratorSettings) and the loop's units, once."""
    d2r = math.pi / 180.0
    # the model error is correlated in time: above param_rate_hz more samples carry no more
    # information about it, so its variance is scaled by the oversampling factor
    over = max(1.0, fs_hz / s.param_rate_hz)
    return core.Coefficients(
        r_mag=s.mag_noise_uT**2 + s.mag_lsb_uT**2 / 12.0 + s.model_error_uT**2 * over,  # uT^2
        q_dens=(s.gyro_noise_density_dps_rthz * d2r) ** 2, q_quant=s.gyro_lsb_dps * d2r / math.sqrt(12.0),
        gyro_scale_error=s.gyro_scale_error, q_bias=(s.gyro_bias_rw_dps_rts * d2r) ** 2,
        q_offset=s.offset_rw_uT_rts**2, r_norm=s.norm_sigma**2, gate_chi2=s.gate_chi2, recovery_s=s.recovery_s,
        max_gap_s=s.max_gap_s, gain_min_uT=s.gain_min_uT, gain_max_uT=s.gain_max_uT, offset_max_uT=s.offset_max_uT,
        gyro_bias_max_rad_s=s.gyro_bias_max_dps * d2r, gain_ratio_max=s.gain_ratio_max,
        field_min_uT=s.field_min_uT, field_max_uT=s.field_max_uT, init_gain_uT=s.init_gain_uT,
        init_offset_uT=s.init_offset_uT, novelty_uT=s.novelty_uT, novelty_rad=math.radians(s.novelty_deg),
        coarse_min_points=int(s.coarse_min_points), coarse_every=int(s.coarse_every), planarity_min=s.planarity_min,
        coarse_residual_max=s.coarse_residual_max, coarse_sigma_gain=s.coarse_sigma_gain,
        coarse_sigma_offset_uT=s.coarse_sigma_offset_uT, coarse_eigengap_min=s.coarse_eigengap_min,
        sphere_after_points=int(s.sphere_after_points), sphere_sigma_gain=s.sphere_sigma_gain,
        sphere_sigma_offset_uT=s.sphere_sigma_offset_uT, sphere_eigengap_min=s.sphere_eigengap_min,
        handover_sigma_gain=s.handover_sigma_gain, handover_sigma_offset_uT=s.handover_sigma_offset_uT,
        handover_sigma_m=s.handover_sigma_m, param_dt_s=1.0 / s.param_rate_hz, n_bands=int(s.cells_bands),
        n_sectors=int(s.cells_sectors), cell_cap_s=s.cell_cap_s, conv_gain_frac=s.conv_gain_frac,
        conv_offset_uT=s.conv_offset_uT, conv_residual=s.conv_residual, conv_coverage=s.conv_coverage,
        residual_tau_s=s.residual_tau_s, state_norm_min=s.state_norm_min, state_norm_max=s.state_norm_max,
        matrix_form=bool(matrix_form))


class ProductionCalibrator:
    """Online robust calibrator of one sensor. ``update`` per batch; ``result`` any time; ``state``
    is the loop's record (``state.x``, ``state.P``, ``state.n_points``, ...) and ``m``,
    ``gain_uT``, ``A_uT``, ``offset_uT``, ``gyro_bias_rad_s`` name the parts of x."""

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
        pi, pj = (_FULL_IDX if self.full else _DIAG_IDX)
        k = len(pi)
        self.layout = core.Layout(self.full, k, 3, 3 + k, 6 + k, pi.astype(np.int64), pj.astype(np.int64))
        self._layout_arg = _arg(core.layout_record(self.layout).view(np.recarray))  # what the compiled loop takes
        self.coefficients = coefficients(s, fs_hz, matrix_form)
        self._coef = as_record(self.coefficients).view(np.recarray)
        self._coef_arg = _arg(self._coef)
        self.method = "ekf"
        n = 9 + k
        self._state = np.zeros(1, core.state_dtype(n, 10 if self.full else 7, s.cells_bands * s.cells_sectors))
        self._state = self._state.view(np.recarray)
        self._state_arg = _arg(self._state)  # the compiled loop's view, made once (the same memory)
        self._work_arg = _arg(np.zeros(1, core.work_dtype(n)).view(np.recarray))  # its scratch, made once
        st, lay = self.state, self.layout
        # arbitrary, data-independent initial state (documented in CalibratorSettings)
        st.x[0] = 1.0
        for q in range(k):
            st.x[lay.ia + q] = s.init_gain_uT if pi[q] == pj[q] else 0.0
        st.x[lay.iB:lay.iB + 3] = s.init_offset_uT
        for r in range(3):
            st.P[lay.ib + r, lay.ib + r] = (s.gyro_bias_sigma_dps * math.pi / 180.0) ** 2
        # the magnetometer's latency behind the gyro, learnt online; the EKF pairs each field
        # sample with the gyro sample it was measured with (a delay line of max_lag samples)
        self.latency = LatencyEstimator()
        self.default_lag = int(default_lag_samples)
        if not 0 <= self.default_lag <= self.latency.settings.max_lag:
            raise UserError(f"magnetometer lag must be 0..{self.latency.settings.max_lag} samples, got {self.default_lag}")
        self._gyro_hist = None
        self._lag_in_force = self.default_lag
        self.n_saturated = 0  # field samples at the sensor's full scale (not used)
        # update's kernels without numba's dispatch (~5 us of a 10-sample call: jitcall), picked for
        # the arrays update makes (float64 (n,) and (n, 3), int64 (n,) lags, all C-contiguous) at
        # its first call: picking compiles them, and made here it would compile the whole loop in
        # every process that only makes a calibrator (gyromag compile's stages make one for its
        # types, and compile its steps one per process to bound the memory)
        self._update = self._any_at_least = None
        if prior is not None:
            self._start_from(prior)

    @property
    def state(self) -> np.record:
        """The loop's state record now (a view: writing a field changes the calibrator)."""
        return self._state[0]

    @property
    def _record(self):
        """The state record for reading by field name (``st["x"]``): a recarray record's attribute
        lookup costs microseconds a field, and ``result`` reads ~40 (once a chunk, live)."""
        return self._state_arg[0]

    m = property(lambda self: self._record["x"][0:3].copy(), doc="unit field direction in the sensor frame")
    gain_uT = property(lambda self: self.A_uT.diagonal().copy(), doc="G: the diagonal of A (uT)")
    offset_uT = property(lambda self: self._record["x"][self.layout.iB:self.layout.ib].copy(), doc="B (uT)")
    gyro_bias_rad_s = property(lambda self: self._record["x"][self.layout.ib:].copy(), doc="b (rad/s)")

    @property
    def A_uT(self) -> np.ndarray:
        """The distortion matrix A (uT): diag(G) for the paper's model."""
        lay = self.layout
        A = np.zeros((3, 3))
        A[lay.pi, lay.pj] = self._record["x"][lay.ia:lay.iB]
        return A

    def _start_from(self, prior: CalibrationResult) -> None:
        """Skip the coarse stage: G (or A), B and their covariance from a saved calibration."""
        st, lay, s = self.state, self.layout, self.settings
        A = prior.A
        if not self.full and prior.model == "full":
            A = np.diag(np.diag(A))
        st.x[lay.ia:lay.iB] = A[lay.pi, lay.pj]
        st.x[lay.iB:lay.ib] = prior.offset
        cov = prior.cov
        if cov is not None and cov.shape == (lay.k + 3, lay.k + 3) and np.all(np.isfinite(cov)):
            st.P[lay.ia:lay.ib, lay.ia:lay.ib] = cov
        else:
            for q in range(lay.k):
                st.P[lay.ia + q, lay.ia + q] = (s.handover_sigma_gain * prior.field_norm_uT) ** 2
            for r in range(3):
                st.P[lay.iB + r, lay.iB + r] = s.handover_sigma_offset_uT**2
        st.stage = core.S_EKF_WAIT_M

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
        n = len(t)
        out = np.empty((n, 3))
        if n:
            if self._update is None:
                self._pick_kernels()
            M = self._unsaturated(M)
            if lag_samples is None:
                lag = self.latency.update_arrays(t, g, M)
            else:
                lag = np.ascontiguousarray(lag_samples, dtype=np.int64).reshape(-1)
                if len(lag) != n:
                    raise ValueError("lag_samples must have one lag per sample")
            # each field sample meets the gyro sample it was measured with (a delay line); where
            # the lag in force changes, what was learnt with the old pairing is re-examined
            if self._gyro_hist is None:  # the first sample stands in before the start
                self._gyro_hist = np.repeat(g[:1], self.latency.settings.max_lag, axis=0)
            self._lag_in_force = self._update(t, g, M, lag, self.default_lag, self._lag_in_force, self._gyro_hist, out,
                                              self._state_arg, self._coef_arg, self._layout_arg, self._work_arg)
        return out

    def _pair(self, g: np.ndarray, lag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each field sample's gyro sample (the one it was measured with: delayed by the lag in force
        there, -1 the default; the first sample stands in before the start), and the samples where
        the lag in force changes (core.pair_gyro; its numpy twin ``pair_gyro_numpy``). Batch-split
        invariant."""
        if self._gyro_hist is None:
            self._gyro_hist = np.repeat(g[:1], self.latency.settings.max_lag, axis=0)
        n = len(g)
        gd, cuts = np.empty((n, 3)), np.empty(n, np.int64)
        ncut, self._lag_in_force = core.pair_gyro(g, lag, self.default_lag, self._lag_in_force, self._gyro_hist,
                                                  gd, cuts)
        return gd, cuts[:ncut]

    def _delayed_gyro(self, g, lag) -> np.ndarray:
        """Sample k's gyro delayed by lag[k] samples (an int: every sample's), as ``update`` pairs them."""
        lag = np.ascontiguousarray(np.broadcast_to(np.asarray(lag, dtype=np.int64), (len(g),)))
        return self._pair(np.ascontiguousarray(g, dtype=np.float64), lag)[0]

    def _pick_kernels(self) -> None:
        e, e3, hist = np.empty(0), np.empty((0, 3)), np.empty((self.latency.settings.max_lag, 3))
        self._update = entry_point(core.update, e, e3, e3, np.empty(0, np.int64), self.default_lag, self.default_lag,
                                   hist, e3, self._state_arg, self._coef_arg, self._layout_arg, self._work_arg)
        self._any_at_least = entry_point(core.any_at_least, e3, float(self.settings.mag_saturation_uT))

    def _unsaturated(self, M: np.ndarray) -> np.ndarray:
        """The field with its samples at full scale NaN (skipped like a missing sample), counted."""
        limit = self.settings.mag_saturation_uT
        if not self._any_at_least(M, limit):
            return M
        clipped = saturated(M, limit)
        if clipped.any():
            self.n_saturated += int(clipped.sum())
            M = M.copy()
            M[clipped] = np.nan
        return M

    # ---- quality figures ---------------------------------------------------------------------
    @property
    def stage(self) -> str:
        """'coarse' (collecting points for the first fit) or 'ekf'."""
        return "coarse" if self._record["stage"] == core.S_COARSE else "ekf"

    def coverage(self) -> float:
        """Fraction of sphere cells the raw field's direction about the centre visited."""
        return float(self._record["seen"].mean())

    def _reason(self) -> str | None:
        st, s = self._record, self.settings
        if st["converged"]:
            return None
        if st["n_samples"] == 0:
            return "no samples yet"
        if self.stage == "coarse":
            return self._coarse_reason()
        sg = self.param_sigma()
        k = self.layout.k
        diag = self.layout.pi == self.layout.pj
        gfrac = float(np.max(sg[:k][diag] / np.abs(st["x"][self.layout.ia:self.layout.iB][diag])))
        bsig = float(np.max(sg[k:]))
        cover = self.coverage()
        if cover < s.conv_coverage:
            return f"direction coverage {100 * cover:.0f}% < {100 * s.conv_coverage:.0f}%; rotate through more orientations"
        if math.sqrt(st["ema_r2"]) > s.conv_residual:
            return f"|m| residual {math.sqrt(st['ema_r2']):.3f} too high (magnetic disturbance?); move away from metal"
        return (f"parameter uncertainty still high (gain 1-sigma {100 * gfrac:.1f}%, offset 1-sigma {bsig:.2f} uT); "
                "keep rotating through new orientations")

    def _coarse_reason(self) -> str:
        st, s = self._record, self.settings
        lmax = 0.0
        if st["n_points"] >= 3:
            pl, lmax = planarity.py_func(st["sum_x"], st["sum_xx"], st["n_points"])
        else:
            pl = 0.0
        if st["rotation_rad"] < math.radians(30) or lmax < (3 * s.novelty_uT) ** 2:
            return "sensor has barely moved; rotate it slowly through many orientations"
        if st["n_points"] < s.coarse_min_points:
            return f"collecting distinct field directions ({int(st['n_points'])}/{s.coarse_min_points}); keep rotating"
        if pl < s.planarity_min:
            return "rotated about one axis only; rotate about another"
        res = st["last_coarse_residual"]
        if math.isfinite(res) and res > s.coarse_residual_max:
            hint = "try the full soft-iron model (--model full) or " if not self.full else ""
            return (f"field samples fit the {s.model} model poorly (|m| residual {100 * res:.1f}%); "
                    f"{hint}move away from metal")
        return "field samples do not fit a unique ellipsoid yet; keep rotating through new orientations"

    def param_sigma(self) -> np.ndarray:
        """1-sigma of [a, B] (uT)."""
        return np.sqrt(np.clip(np.diag(self._record["P"])[self.layout.ia:self.layout.ib], 0, None))

    def result(self) -> CalibrationResult:
        """The calibration now; ``cov`` is P's [a, B] block."""
        st, lay = self._record, self.layout
        B = self.offset_uT
        cov = st["P"][lay.ia:lay.ib, lay.ia:lay.ib].copy()
        res = from_matrix(self.A_uT, B, cov=cov) if self.full else from_diag(self.gain_uT, B, cov=cov)
        res.method = self.method
        res.converged = bool(st["converged"])
        res.converged_at_s = float(st["converged_at_s"]) if res.converged else None
        res.residual_norm_rms = float(math.sqrt(st["r2_sum"] / st["r2_n"])) if st["r2_n"] else float("nan")
        res.coverage = self.coverage()
        res.reason = self._reason()
        res.t_s = float(st["t_prev_s"]) if st["have_t"] else float("nan")
        res.n_samples = int(st["n_samples"])
        res.n_rejected = int(st["n_rejected"])
        res.gyro_bias_dps = np.rad2deg(self.gyro_bias_rad_s)
        res.extra = {
            "stage": self.stage,
            "rejection_episodes": int(st["n_episodes"]),
            "recoveries": int(st["n_recoveries"]),
            "frozen_updates": int(st["n_frozen"]),
            "numeric_restores": int(st["n_numeric"]),
            "coarse_points": int(st["n_points"]),
            "coarse_handovers": int(st["n_handovers"]),
            "sphere_handovers": int(st["n_sphere"]),
            "restarts": int(st["n_restarts"]),
            "recent_residual_rms": float(math.sqrt(st["ema_r2"])),
            "mag_latency_samples": self.latency.lag_samples if self.latency.seen else None,
            "mag_latency_seen": self.latency.seen,
            "saturated_samples": self.n_saturated,
        }
        warn = self._field_warning(res)
        if warn:
            res.extra["warning"] = warn
            if res.reason:
                res.reason += f"; {warn}"
        return res

    def _field_warning(self, res: CalibrationResult) -> str | None:
        """A very strong magnet: samples at full scale, or a field no affine map fits."""
        s = self.settings
        if self.n_saturated:
            return (f"{self.n_saturated} field samples at the sensor's full scale ({s.mag_saturation_uT:.0f} uT) were "
                    "not used: a magnet too close to the sensor")
        if res.converged and res.residual_norm_rms > s.affine_fit_residual_max:
            return (f"the field fits an affine calibration poorly (|m| residual {100 * res.residual_norm_rms:.0f}%): "
                    "a strong magnet or iron near the sensor bends it")
        return None

"""The real BROAD dev recordings beside the repository (../shared/data/broad), with the defaults:
the calibration never harms, an attached magnet is calibrated, the lag is learnt, and the
orientation beats VQF's mean and stays within 0.3 deg of it in every category. Skipped where the data are absent."""
from __future__ import annotations

import os

import numpy as np
import pytest

DIR = os.environ.get("BROAD_DIR", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "broad"))
pytestmark = pytest.mark.skipif(not os.path.isdir(DIR), reason="BROAD dev trials not found")

def _bench():
    import importlib.util

    spec = importlib.util.spec_from_file_location("broad_bench", os.path.join(os.path.dirname(__file__), "..", "benchmarks", "broad.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def trials():
    from gyromag.acquire.importers import load

    return {n: (load(os.path.join(DIR, n + ".bin")).samples, np.load(os.path.join(DIR, n + "_truth.npz")))
            for n in _bench().TRIALS}


def test_calibrate_never_harms_and_calibrates_the_attached_magnet(trials):
    from gyromag.calib import apply_calibration
    from gyromag.calib.commands import calibrate_sensor
    from gyromag.calib.result import safe_to_apply

    b = _bench()
    for name, (s, tr) in trials.items():
        M = s["mag_uT"].astype(np.float64)
        res = safe_to_apply(calibrate_sensor("ekf", s["device_time_s"], s["gyro_dps"], M), M)
        raw = b.field_spread_deg(M, tr["opt_quat_enu"], tr["movement"])
        ours = b.field_spread_deg(apply_calibration(res, M), tr["opt_quat_enu"], tr["movement"])
        assert np.all(np.abs(res.gain - res.gain.mean()) < 0.5 * res.gain.mean()), (name, res.gain)
        if "attached" in name:
            assert res.converged and ours < 0.8 * raw, (name, raw, ours)  # raw 11.6, affine limit 7.0
        else:
            assert ours <= raw + 0.5, (name, raw, ours, res.reason)
        if not res.converged:
            assert np.allclose(res.offset, 0) and np.allclose(res.gain, res.gain[0])  # no correction
            assert "unconverged_estimate" in res.extra and res.reason


def test_magnetometer_lag_is_learnt_where_the_motion_shows_it(trials):
    from gyromag.calib.latency import LatencyEstimator

    for name, (s, _) in trials.items():
        e = LatencyEstimator()
        e.update(s["device_time_s"], s["gyro_dps"], s["mag_uT"])
        if "translation" in name:
            assert not e.seen, name  # too little rotation: said so, the default kept
        else:
            assert e.seen and abs(e.lag_samples - 3) <= 1, (name, e.lag_samples)


def test_orientation_with_defaults_beats_vqf_and_holds_every_category(trials):
    from gyromag.fusion.commands import process_recording

    b = _bench()
    ours, vqf = {}, {}
    for name, (s, tr) in trials.items():
        orient, *_ = process_recording(s)
        cat, _aff, v = b.TRIALS[name]
        ours.setdefault(cat, []).append(b.score(orient[1][1], tr["opt_quat_enu"], tr["movement"])[0])
        vqf.setdefault(cat, []).append(v)
    for cat in ours:
        assert np.mean(ours[cat]) <= np.mean(vqf[cat]) + 0.3, (cat, ours[cat], vqf[cat])  # the bound
    assert np.mean(sum(ours.values(), [])) < np.mean(sum(vqf.values(), []))


def test_strong_hard_and_soft_iron_on_real_motion_is_calibrated(trials):
    """Trial 02's real motion with a strong magnet added (hard iron of 150-640 uT, up to 30 % soft
    iron): the calibrator converges from arbitrary constants and the field is right again."""
    from gyromag.calib import apply_calibration
    from gyromag.calib.commands import calibrate_sensor

    b = _bench()
    s, tr = trials["02_undisturbed_slow_rotation_B"]
    rng = np.random.default_rng(0)
    for B, soft in (((150, -80, 200), 0.1), ((400, 300, -500), 0.15), ((60, 40, -30), 0.3)):
        S = np.eye(3) + soft * rng.uniform(-1, 1, (3, 3)) * np.array([[1, .3, .3], [.3, 1, .3], [.3, .3, 1]])
        M = s["mag_uT"].astype(np.float64) @ S.T + np.array(B, dtype=np.float64)
        for model, bound in (("diag", 5.0), ("full", 2.5)):  # raw: 42-62 deg; the undistorted raw field 1.98
            res = calibrate_sensor("ekf", s["device_time_s"], s["gyro_dps"], M, model=model)
            assert res.converged, (B, model, res.reason)
            assert b.field_spread_deg(apply_calibration(res, M), tr["opt_quat_enu"], tr["movement"]) < bound, (B, model)

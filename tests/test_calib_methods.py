"""Method 1 batch fits and the faithful seed EKF (methods 2 and 3)."""
from __future__ import annotations

import numpy as np
import pytest
from gyromag.acquire.errors import UserError
from gyromag.calib import batch_fit, jigsim, make_calibrator
from gyromag.calib.seed_ekf import SeedEKF


@pytest.fixture(scope="module")
def jig():
    return jigsim.jig_site("jig-park")


def test_batch_fits_recover_truth(jig):
    e = batch_fit.fit_ellipsoid_aligned(jig.mag_uT)
    assert np.allclose(e.gain, jig.G_uT, rtol=0.01) and np.allclose(e.offset, jig.B_uT, atol=0.5)
    c = batch_fit.fit_circles(jig.mag_uT, jig.gyro_dps)
    assert np.allclose(c.gain, jig.G_uT, rtol=0.03) and np.allclose(c.offset, jig.B_uT, atol=1.0)
    f = batch_fit.fit_ellipsoid_full(jig.mag_uT)
    AAt = f.A @ f.A.T
    A_true = jig.A * np.linalg.norm(jig.field_world_uT)
    assert np.allclose(AAt, A_true @ A_true.T, rtol=0.03, atol=20.0)


def test_seed_observation_is_per_axis():
    x = np.array([0.6, 0.0, 0.8, 40.0, 50.0, 60.0, 1.0, 2.0, 3.0])
    assert np.allclose(SeedEKF.h(x), [0.6 * 40 + 1, 2.0, 0.8 * 60 + 3, 1.0])  # not Gx mx + Gx my (eq. 12 typo)


def test_seed_method2_keeps_good_prior_and_method3_runs(jig):
    prior = batch_fit.fit_ellipsoid_aligned(jig.mag_uT)
    c2 = make_calibrator("ekf-prior", 100.0, prior=prior)
    m = c2.update(jig.t_s, jig.gyro_dps, jig.mag_uT)
    assert np.all(np.isfinite(m)) and np.allclose(c2.result().gain, jig.G_uT, rtol=0.03)
    c3 = make_calibrator("ekf-seed", 100.0)
    c3.update(jig.t_s, jig.gyro_dps, jig.mag_uT)
    assert c3.result().method == "ekf-seed"
    with pytest.raises(UserError):
        make_calibrator("ekf-prior", 100.0)

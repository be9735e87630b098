"""calib.latency: the magnetometer's lag behind the gyro, learnt online from the motion."""
from __future__ import annotations

import numpy as np
import pytest
from gyromag.acquire.samples import by_sensor
from gyromag.acquire.sim import scenarios
from gyromag.calib import jigsim
from gyromag.calib.latency import LatencyEstimator


@pytest.fixture(scope="module")
def walk():
    sim = scenarios.generate("walk-park", seed=0, duration_s=60.0)
    return by_sensor(sim.samples)[2]


def _delayed(M, lag):
    return np.vstack([np.repeat(M[:1], lag, 0), M[:len(M) - lag]]) if lag else M


@pytest.mark.parametrize("lag", [0, 2, 5])
def test_finds_the_lag_of_a_walking_sensor(walk, lag):
    e = LatencyEstimator()
    out = e.update(walk["device_time_s"], walk["gyro_dps"], _delayed(walk["mag_uT"].astype(float), lag))
    assert e.seen
    assert abs(e.lag_samples - lag) < 0.3
    assert out[-1] == lag and out[0] == -1  # not known before the motion has shown it


def test_any_batch_split_gives_the_same_lags(walk):
    M = _delayed(walk["mag_uT"].astype(float), 3)
    whole = LatencyEstimator().update(walk["device_time_s"], walk["gyro_dps"], M)
    e = LatencyEstimator()
    rng = np.random.default_rng(2)
    cuts = np.sort(rng.choice(len(M), 40, replace=False))
    parts = [e.update(walk["device_time_s"][a:b], walk["gyro_dps"][a:b], M[a:b])
             for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(M)])]
    np.testing.assert_array_equal(np.concatenate(parts), whole)


def test_jig_lag_found_and_constant_rate_turns_and_rest_show_none():
    """calib.jigsim's jig speeds up and slows down: its lag is found. The device's own jig scenario
    turns at constant rates, which pair every lag equally well: no lag is claimed there, nor at rest."""
    jig = jigsim.jig_site("jig-park")
    for lag in (0, 3):
        e = LatencyEstimator()
        e.update(jig.t_s, jig.gyro_dps, _delayed(jig.mag_uT, lag))
        assert e.seen and abs(e.lag_samples - lag) < 0.5
    rows = by_sensor(scenarios.generate("jig-park", seed=0).samples)[1]
    e = LatencyEstimator()
    e.update(rows["device_time_s"], rows["gyro_dps"], _delayed(rows["mag_uT"].astype(float), 3))
    assert not e.seen and np.isnan(e.lag_samples)
    n = 3000
    rest = LatencyEstimator()
    rest.update(np.arange(n) / 100.0, np.random.default_rng(0).normal(0, 0.1, (n, 3)),
                np.full((n, 3), 20.0) + np.random.default_rng(1).normal(0, 0.3, (n, 3)))
    assert not rest.seen

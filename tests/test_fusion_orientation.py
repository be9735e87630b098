"""Orientation filter (fusion/orientation.py): accuracy on a simulated trajectory, compiled vs
reference agreement, batch-split invariance, 6-axis mode, heading-only magnetometer update.
Quaternions are scalar-first (w, x, y, z), sensor-to-ENU."""
import os

import numpy as np
import pytest
from gyromag.fusion import orientation as o
from gyromag.fusion import quat

FS = 100.0


def trajectory(n=4000, seed=0, bias=(0.5, -0.3, 0.2)):
    """A tumbling sensor: true q, gravity, field (dip -60 deg) and a biased noisy gyro."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    w = np.stack([60 * np.sin(2 * np.pi * 0.3 * t), 40 * np.sin(2 * np.pi * 0.17 * t + 1),
                  80 * np.sin(2 * np.pi * 0.11 * t)], 1)
    w[:300] = 0.0
    q = np.zeros((n, 4))
    q[0] = quat.from_axis_angle([1, 2, 3], 0.7)
    for i in range(1, n):
        q[i] = quat.normalise(quat.mul(q[i - 1], quat.from_rotvec(np.radians(w[i]) / FS)))
    R = quat.to_matrix(q)
    dip = np.radians(-60)
    f_world = np.array([0, np.cos(dip), np.sin(dip)])
    acc = np.einsum("nji,j->ni", R, [0, 0, 1]) + rng.normal(0, 0.005, (n, 3))
    mag = np.einsum("nji,j->ni", R, f_world) + rng.normal(0, 0.01, (n, 3))
    gyro = w + np.asarray(bias) + rng.normal(0, 0.1, (n, 3))
    return q, acc, gyro, mag


def err_deg(qe, qt):
    return np.degrees(quat.angle_rad(quat.mul(qe, quat.conj(qt))))


def tilt_err_deg(qe, qt):
    ue = quat.rotate(quat.conj(qe), [0, 0, 1])
    ut = quat.rotate(quat.conj(qt), [0, 0, 1])
    return np.degrees(np.arccos(np.clip(np.sum(ue * ut, 1), -1, 1)))


def test_orientation_error_below_bound_and_bias_found():
    q, acc, gyro, mag = trajectory()
    qe, bias, flags = o.run(acc, gyro, mag, 1 / FS)
    e = err_deg(qe, q)
    assert np.sqrt(np.mean(e ** 2)) < 1.0
    assert e[500:].max() < 3.0
    np.testing.assert_allclose(bias[-1], [0.5, -0.3, 0.2], atol=0.1)
    assert (flags & o.FLAG_REST).any() and (flags & o.FLAG_MAG).any()


def test_compiled_and_reference_agree():
    q, acc, gyro, mag = trajectory(n=700)
    a = o.run(acc, gyro, mag, 1 / FS)
    b = o.run_reference(acc, gyro, mag, 1 / FS)
    np.testing.assert_allclose(a[0], b[0], atol=1e-10)
    np.testing.assert_allclose(a[1], b[1], atol=1e-10)
    np.testing.assert_array_equal(a[2], b[2])


@pytest.mark.parametrize("cuts", [[1], [7, 350, 351], [100, 200, 1999]])
def test_any_batch_split_gives_identical_output(cuts):
    q, acc, gyro, mag = trajectory(n=2000)
    whole = o.run(acc, gyro, mag, 1 / FS)[0]
    f = o.OrientationFilter()
    parts = [f.update(acc[a:b], gyro[a:b], mag[a:b], 1 / FS)[0] for a, b in zip([0] + cuts, cuts + [2000])]
    np.testing.assert_array_equal(np.concatenate(parts), whole)


def test_six_axis_mode_keeps_tilt():
    q, acc, gyro, mag = trajectory()
    qe, _, flags = o.run(acc, gyro, None, 1 / FS)
    assert tilt_err_deg(qe, q).max() < 1.5
    assert not (flags & o.FLAG_MAG).any()


def test_a_field_too_near_vertical_gives_no_heading():
    """mag_horizontal_min: the field of trajectory() has a dip of -60 deg (a horizontal part of
    0.5); with the bar above that it never sets or corrects the heading, and the tilt is kept."""
    q, acc, gyro, mag = trajectory(n=1500)
    used = o.run(acc, gyro, mag, 1 / FS, o.Settings(mag_horizontal_min=0.45))[2]
    assert (used & o.FLAG_MAG).any()
    qe, _, flags = o.run(acc, gyro, mag, 1 / FS, o.Settings(mag_horizontal_min=0.55))
    assert not (flags & o.FLAG_MAG).any()
    assert tilt_err_deg(qe, q).max() < 1.5


def test_disturbed_field_cannot_tilt_roll_pitch():
    """A field rotated 40 deg off (a magnet) may pull the heading, never roll/pitch. The heading
    recovers once the field is clean, with the time constant Settings.mag_noise_sqrt_s's
    docstring gives ("about 9 s": here 7 s to 1/e of the error), and is back within 35 s."""
    q, acc, gyro, mag = trajectory(n=6000)
    bad = mag.copy()
    bad[1000:2500] = quat.rotate(quat.from_axis_angle([1, 0, 0], np.radians(40)), mag[1000:2500])
    qe, _, _ = o.run(acc, gyro, bad, 1 / FS)
    qc, _, _ = o.run(acc, gyro, mag, 1 / FS)
    assert tilt_err_deg(qe, q).max() < tilt_err_deg(qc, q).max() + 0.5
    assert err_deg(qe, q)[-300:].max() < 2.0  # and the heading recovers once the field is clean
    e = err_deg(qe, q)[2500:]  # from the field's return
    tau_s = np.argmax(e < e[0] / np.e) / FS
    assert "the heading's time constant, about 9 s" in open(o.__file__).read()  # the value this checks
    assert 5.0 < tau_s < 13.0, tau_s  # "about 9 s"



BROAD_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "broad")  # ../shared beside the repo


@pytest.mark.parametrize("trial", ["02_undisturbed_slow_rotation_B", "07_undisturbed_fast_rotation_B"])
def test_broad_tilt_with_inertial_acc_lowpass(trial):
    """Real data (BROAD, see benchmarks/broad.py): with the accelerometer low-passed in an inertial
    frame (acc_lp_tau_s) the tilt error in motion stays small; on the raw samples with the old rate
    inflation (acc_lp_tau_s=0, acc_rate_gain_s_sqrt_s=0.3) it was 1.5-1.7 deg RMS."""
    import os

    path = os.path.join(BROAD_DIR, trial)
    if not os.path.exists(path + ".bin"):
        pytest.skip("BROAD sample trials not available")
    from gyromag.acquire.importers import load

    s = load(path + ".bin").samples
    tr = np.load(path + "_truth.npz")
    dt = np.r_[1 / 285.714, np.diff(s["device_time_s"])]
    ok = tr["movement"] & np.isfinite(tr["opt_quat_enu"]).all(1)

    def tilt_rms(settings):
        qe, _, _ = o.run(s["acc_g"], s["gyro_dps"], s["mag_uT"], dt, settings)
        return np.sqrt(np.mean(tilt_err_deg(qe[ok], tr["opt_quat_enu"][ok]) ** 2))

    assert tilt_rms(o.Settings()) < 1.2
    assert tilt_rms(o.Settings(acc_lp_tau_s=0.0, acc_rate_gain_s_sqrt_s=0.3)) > 1.4


def test_magnetometer_latency_compensation():
    """A field sample that arrives 3 samples (30 ms) late points the heading wrong by the rotation in
    between; mag_delay_s carries it forward with the gyro and removes most of that error."""
    q, acc, gyro, mag = trajectory(seed=2)
    late = np.r_[mag[:1].repeat(3, 0), mag[:-3]]
    trust = dict(mag_rate_gain_s_sqrt_s=0.0, mag_gate_chi2=1e9)
    qd, _, _ = o.run(acc, gyro, late, 1 / FS, o.Settings(**trust))
    qc, _, _ = o.run(acc, gyro, late, 1 / FS, o.Settings(mag_delay_s=0.03, **trust))
    rms = lambda qe: np.sqrt(np.mean(err_deg(qe, q)[500:] ** 2))
    assert rms(qc) < 0.6 * rms(qd)


def test_from_matrix_inverts_to_matrix_with_w_nonnegative():
    rng = np.random.default_rng(4)
    q = quat.normalise(rng.normal(size=(500, 4)))
    q[:3] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, -1]]  # identity and 180-degree turns (w = 0)
    back = quat.from_matrix(quat.to_matrix(q))
    assert (back[:, 0] >= 0).all()
    sign = np.where(q[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(np.abs(back), np.abs(q * sign), atol=1e-12)
    np.testing.assert_allclose(quat.to_matrix(back), quat.to_matrix(q), atol=1e-12)
    assert quat.from_matrix(np.eye(3)).shape == (4,)

"""Knee angle on the synthetic walk (8-deg mounting errors), hinge-axis fit, Processor
batch-split invariance. Quaternions are scalar-first (w, x, y, z)."""
import numpy as np
import pytest
from gyromag.acquire.sim import scenarios
from gyromag.calib.result import from_matrix
from gyromag.fusion import quat, segment
from gyromag.fusion.processor import Processor


def _walk(duration_s=60.0, **ov):
    sim = scenarios.generate("walk-park", seed=0, duration_s=duration_s, **ov)
    s = sim.samples.copy()
    rng = np.random.default_rng(1)
    for sid in sim.sensor_ids:  # host receive times: true time + latency (a live recording has them)
        m = s["sensor_id"] == sid
        s["host_time_s"][m] = sim.truth[sid].t_s + 0.001 + rng.exponential(0.004, m.sum())
    return sim, s


def _true_cal(sim):
    return {sid: from_matrix(sim.truth[sid].soft_iron / sim.truth[sid].field_norm_uT, sim.truth[sid].offset_uT[0])
            for sid in sim.sensor_ids}


def _run(proc, s, batch):
    outs = [proc.update(s[i:i + batch]) for i in range(0, len(s), batch)] + [proc.finish()]
    kt = np.concatenate([o.knee.time_s for o in outs if o.knee is not None])
    kd = np.concatenate([o.knee.knee_deg for o in outs if o.knee is not None])
    qs = {sid: np.concatenate([o.sensors[sid].q_world_sensor for o in outs if sid in o.sensors]) for sid in (1, 2)}
    return kt, kd, qs


@pytest.mark.parametrize("mount_deg", [8.0, 15.0])
def test_knee_rmse_on_simulated_walk_with_mounting_errors(mount_deg):
    sim, s = _walk(60.0, mounting_error_deg=mount_deg)
    kt, kd, qs = _run(Processor(calibration=_true_cal(sim), fs_hz=sim.fs_hz), s, 500)
    truth = np.interp(kt, sim.knee["t_s"], sim.knee["knee_deg"])
    assert len(kt) == len(sim.knee["t_s"])
    ok = np.isfinite(kd)
    # an estimate once the axis is known, up to where the shank's data ends (its clock is ahead of the thigh's)
    assert ok[(kt > 20.0) & (kt < kt[-1] - 0.5)].all() and not ok[kt < 3.0].any()
    rmse = np.sqrt(np.mean((kd - truth)[ok] ** 2))
    assert rmse < 2.0, rmse
    # each sensor's own orientation is right too (the knee is not right by accident)
    for sid in (1, 2):
        e = np.degrees(quat.angle_rad(quat.mul(qs[sid], quat.conj(sim.truth[sid].q_world_sensor))))
        assert np.sqrt(np.mean(e ** 2)) < 2.5


def test_hinge_axis_fit_recovers_known_axes():
    rng = np.random.default_rng(0)
    n = 3000
    t = np.arange(n) / 100.0
    j1 = quat.normalise(np.array([0.2, 0.9, -0.3, 0.1]))[1:]
    j1 /= np.linalg.norm(j1)
    R12 = quat.to_matrix(quat.from_axis_angle([0.3, -0.5, 1.0], 0.9))  # shank frame in thigh frame (const part)
    w1 = np.stack([30 * np.sin(t), 20 * np.cos(1.3 * t), 10 * np.sin(0.7 * t)], 1)
    flex = 200 * np.sin(2 * np.pi * t)
    w2 = (w1 + flex[:, None] * j1) @ R12  # shank rate in shank axes (R12^T applied row-wise)
    r = segment.fit_hinge_axes(w1 + rng.normal(0, 0.5, w1.shape), w2 + rng.normal(0, 0.5, w2.shape))
    assert r is not None
    a1, a2, _ = r
    assert abs(abs(a1 @ j1) - 1) < 1e-3
    assert abs(abs(a2 @ (R12.T @ j1)) - 1) < 1e-3


def test_hinge_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    w1, w2 = rng.normal(0, 2, (300, 3)), rng.normal(0, 2, (300, 3))
    p = np.array([0.3, -1.2, 0.7, 2.0])
    eps = 1e-6
    num = np.stack([(segment.hinge_residual(p + eps * e, w1, w2) - segment.hinge_residual(p - eps * e, w1, w2))
                    / (2 * eps) for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(segment.hinge_jacobian(p, w1, w2), num, atol=1e-7)


def test_processor_output_independent_of_batch_split_and_threads():
    sim, s = _walk(40.0)
    a = _run(Processor(fs_hz=sim.fs_hz), s, 10_000)  # online calibration (calib's production calibrator)
    b = _run(Processor(fs_hz=sim.fs_hz), s, 137)
    c = _run(Processor(fs_hz=sim.fs_hz, threads=2), s, 1000)  # the two sensors in two threads
    for other in (b, c):
        np.testing.assert_array_equal(a[0], other[0])
        np.testing.assert_array_equal(a[1], other[1])
        for sid in (1, 2):
            np.testing.assert_array_equal(a[2][sid], other[2][sid])


def test_magnetometer_latency_profile_is_batch_independent_and_delays_the_calibrator_gyro():
    from gyromag.acquire.errors import UserError
    from gyromag.fusion.profiles import settings_for

    ps = settings_for("myon-aktos-t")
    assert ps.mag_latency_s > 0
    sim, s = _walk(20.0)
    a = _run(Processor(fs_hz=sim.fs_hz, settings=ps), s, 10_000)
    b = _run(Processor(fs_hz=sim.fs_hz, settings=ps), s, 137)
    for sid in (1, 2):
        np.testing.assert_array_equal(a[2][sid], b[2][sid])
    # the delay line: the calibrator sees gyro sample i - n at sample i, whatever the batches
    # (n the profile's lag until the data show one, then the learnt one, sample by sample)
    p = Processor(fs_hz=100.0, settings=ps)
    cal = p._sensor(1).cal
    n = cal.default_lag
    assert n == 1  # 10.5 ms at 100 Hz
    g = np.arange(30.0)[:, None] * np.ones(3)
    unknown = np.full(30, n)  # the profile's lag is in force until the data show one
    d = np.concatenate([cal._delayed_gyro(g[:7], unknown[:7]), cal._delayed_gyro(g[7:], unknown[7:])])
    np.testing.assert_array_equal(d[n:], g[:-n])
    np.testing.assert_array_equal(d[:n], np.repeat(g[:1], n, 0))
    lag = np.r_[np.full(10, n), np.full(20, 3)]
    cal2 = Processor(fs_hz=100.0, settings=ps)._sensor(1).cal
    d = np.concatenate([cal2._delayed_gyro(g[:12], lag[:12]), cal2._delayed_gyro(g[12:], lag[12:])])
    np.testing.assert_array_equal(d[13:], g[10:27])
    with pytest.raises(UserError):
        settings_for("nope")


def test_pair_window_keeps_every_stride_th_pair_whatever_the_batches():
    from gyromag.fusion.knee_schedule import _PairWindow

    rng = np.random.default_rng(5)
    rows = rng.normal(size=(5000, 14))
    t = np.arange(5000) * 0.01
    expect = rows[::3][-400:]
    for sizes in ([5000], [1] * 50 + [4950], list(rng.integers(1, 900, 30))):
        w = _PairWindow(400, 3)
        i = 0
        for n in sizes:
            n = min(n, 5000 - i)
            r = rows[i:i + n]
            w.add(r[:, 0:3], r[:, 3:6], r[:, 6:10], r[:, 10:14], t[i:i + n])
            i += n
        w.add(*(rows[i:, a:b] for a, b in ((0, 3), (3, 6), (6, 10), (10, 14))), t[i:])
        got = np.hstack(w.last())
        np.testing.assert_array_equal(got, expect)
        np.testing.assert_array_equal(np.hstack(w.last(7)), expect[-7:])
        # none from before a given time (a heading re-open): the kept rows at or after it
        since = np.hstack(w.last(100, since_s=t[::3][-400:][-30]))
        np.testing.assert_array_equal(since, expect[-30:])
        # copies, whether the rows wrap round the ring or not: what a caller holds (a zero taken
        # from gait is one of these rows) does not change when later pairs overwrite the ring
        for count in (None, 7):
            held = w.last(count)
            before = np.hstack(held).copy()
            w.add(*(rows[:400, a:b] * 0 + 9.0 for a, b in ((0, 3), (3, 6), (6, 10), (10, 14))), t[:400])
            np.testing.assert_array_equal(np.hstack(held), before)


@pytest.mark.parametrize("seed", range(6))
def test_compiled_knee_series_matches_the_numpy_composition(seed):
    """knee.interp_compiled + flexion_compiled = quat.interp + relative_pair + flexion_deg (and
    unpaired_compiled = unpaired), on random orientations, shank times around and beyond the
    thigh's, and rows without an axis."""
    from gyromag.fusion import knee

    rng = np.random.default_rng(seed)
    m, n = int(rng.integers(1, 40)), int(rng.integers(1, 60))
    sc = np.sort(rng.uniform(0, 1, m))
    if seed == 1 and m > 2:
        sc[1] = sc[0]  # a repeated shank time (dt = 0)
    sq = quat.normalise(rng.normal(size=(m, 4)))
    if m > 1:
        sq[1] = sq[0] * (1 + 1e-9)  # nearly equal neighbours: the small-angle branch of slerp
    c = np.sort(rng.uniform(-0.2, 1.2, n))
    q1 = quat.normalise(rng.normal(size=(n, 4)))
    z1 = np.repeat(quat.normalise(rng.normal(size=(1, 4))), n, 0)
    z2 = np.repeat(quat.normalise(rng.normal(size=(1, 4))), n, 0)
    delta, delta0 = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    axes = np.repeat(quat.normalise(rng.normal(size=(1, 3))), n, 0)
    axes[rng.uniform(size=n) < 0.3] = np.nan
    q2 = knee.interp_compiled(sc, sq, c)
    got = knee.flexion_compiled(q1, q2, z1, z2, delta, delta0, axes)
    want_q2 = quat.interp(sc, sq, c)
    np.testing.assert_allclose(q2, want_q2, rtol=0, atol=1e-12)
    known = np.isfinite(axes[:, 0])
    q_rel, q_rel0 = knee.relative_pair(q1, want_q2, z1, z2, delta, delta0)
    want = np.full(n, np.nan)
    if known.any():
        want[known] = knee.flexion_deg(q_rel[known], q_rel0[known], axes[known])
    assert np.array_equal(np.isnan(got), ~known)
    np.testing.assert_allclose(got[known], want[known], rtol=0, atol=1e-9)
    # the state as the schedule gives it, constant between events (the kernel reuses what has not
    # changed): the zero, the relative headings and the axis in a few stretches
    cut = np.sort(rng.integers(0, n, 3))
    pieces = np.searchsorted(cut, np.arange(n), side="right")
    zq1, zq2 = quat.normalise(rng.normal(size=(4, 4))), quat.normalise(rng.normal(size=(4, 4)))
    d, d0 = rng.uniform(-np.pi, np.pi, 4), rng.uniform(-np.pi, np.pi, 4)
    z1, z2, delta, delta0 = zq1[pieces], zq2[pieces], d[pieces], d0[pieces]
    delta0[pieces == 2] = d0[1]  # a heading refit that leaves the zero's heading
    got = knee.flexion_compiled(q1, q2, z1, z2, delta, delta0, axes)
    q_rel, q_rel0 = knee.relative_pair(q1, want_q2, z1, z2, delta, delta0)
    if known.any():
        want[known] = knee.flexion_deg(q_rel[known], q_rel0[known], axes[known])
    np.testing.assert_allclose(got[known], want[known], rtol=0, atol=1e-9)
    # unpaired_compiled = unpaired, exactly: shank device times with gaps either side of the limit
    sd = np.cumsum(rng.choice([0.01, 0.05, 0.3], m))
    for max_gap_s in (0.04, 0.1, 1.0):
        np.testing.assert_array_equal(knee.unpaired_compiled(sc, sd, c, max_gap_s), knee.unpaired(sc, sd, c, max_gap_s))
    np.testing.assert_array_equal(knee.unpaired_compiled(sc[:0], sd[:0], c, 0.1), np.ones(n, bool))


def test_a_sensor_without_a_given_rate_is_scheduled_at_the_rate_of_its_first_batch():
    """Live from a port whose device-info frame was missed (a late open): the Processor takes each
    sensor's rate from its first batch, so a 1 kHz stream is scheduled as one whose rate is given
    (it was scheduled at 100 Hz: knee fits and heading refits ten times too often)."""
    sim, s = _walk(20.0, fs_hz=1000.0)
    told = Processor(fs_hz=1000.0)
    guessed = Processor()
    first = guessed.update(s[:2])  # a first drain that caught one sample of each: too few to tell, held
    assert first.sensors == {} and guessed.sensors == {}
    a, b = _run(told, s, 60), _run(guessed, s[2:], 60)  # 30 ms live batches of the two sensors
    assert {sid: sen.fs for sid, sen in guessed.sensors.items()} == {1: 1000.0, 2: 1000.0}
    assert np.isfinite(a[1]).any()  # the knee is there, not only NaN
    for x, y in zip(a[:2], b[:2]):
        np.testing.assert_array_equal(x, y)
    for sid in (1, 2):
        np.testing.assert_array_equal(a[2][sid], b[2][sid])  # the held samples too: nothing lost


def test_a_sensor_that_never_tells_its_rate_is_processed_at_the_default_by_finish():
    sim, s = _walk(5.0)
    one = s[s["sensor_id"] == 1][:2]
    p = Processor()
    assert p.update(one).sensors == {}
    out = p.finish()
    assert p.sensors[1].fs == p.settings.fs_hz
    np.testing.assert_array_equal(out.sensors[1].device_time_s, one["device_time_s"])


def test_the_compiled_relative_heading_sum_is_numpys_to_rounding():
    from gyromag.fusion import knee

    rng = np.random.default_rng(8)
    for n in (1, 7, 3000):
        q1, q2 = quat.normalise(rng.normal(size=(n, 4))), quat.normalise(rng.normal(size=(n, 4)))
        j1, j2 = rng.normal(size=3), rng.normal(size=3)
        ref = knee.hangle_reference(q1, q2, j1, j2)
        assert abs(knee._hangle(q1, q2, j1, j2) - ref) <= 1e-13 * max(1.0, abs(ref)) * np.sqrt(n)

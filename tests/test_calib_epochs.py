"""Calibration epochs (calib/epochs.py) on calib.jigsim data: a magnet attached mid-recording is a new
epoch, calibrated offline and causally, and its removal a return to the old field; an already
calibrated field keeps no correction; a sensor at rest cannot calibrate a new field, so it is rejected."""
from __future__ import annotations

import math

import numpy as np
import pytest
from gyromag.calib import epochs as E
from gyromag.calib import jigsim
from gyromag.calib.result import from_diag
from gyromag.calib.settings import EpochSettings

FS = 100.0
MAGNET_UT = np.array([9.0, -8.0, 6.0])  # 13.4 uT, a magnet a few cm from the sensor


def _walk(duration_s=120.0, magnet=(40.0, 80.0), offset=(0.0, 0.0, 0.0), rot=None):
    rot = rot if rot is not None else jigsim.walking_rotations(FS, duration_s)
    n = len(rot)
    t = np.arange(n) / FS
    dist = np.zeros((n, 3))
    if magnet is not None:
        dist[(t >= magnet[0]) & (t < magnet[1])] = MAGNET_UT
    sim = jigsim.simulate(rot, FS, gains=(1, 1, 1), offset_uT=offset, gyro_bias_dps=(0, 0, 0), disturbance_uT=dist)
    acc = rot.inv().apply(np.tile([0.0, 0.0, 1.0], (n, 1)))  # gravity only: the accelerometer's "up"
    return sim, acc


def _windows(sim, acc, split=None):
    w = E.WindowAccumulator()
    if split is None:
        parts = [w.update(sim.t_s, sim.gyro_dps, sim.mag_uT, acc)]
    else:
        parts = [w.update(sim.t_s[a:a + split], sim.gyro_dps[a:a + split], sim.mag_uT[a:a + split], acc[a:a + split])
                 for a in range(0, len(sim.t_s), split)]
    return np.concatenate(parts + [w.finish()])


def test_windows_do_not_depend_on_the_batches():
    sim, acc = _walk(30.0, None)
    a, b = _windows(sim, acc), _windows(sim, acc, split=37)
    assert len(a) == len(b) == 15
    for name in E.WINDOW_DTYPE.names:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-12, atol=1e-9, err_msg=name)


def test_an_attached_magnet_is_an_epoch_calibrated_offline_and_its_removal_a_return():
    sim, acc = _walk()
    W, eps = E.find_epochs_raw(_windows(sim, acc))
    kinds = [e.kind for e in eps]
    assert kinds == [E.BASE, E.CALIBRATED, E.BASE], [e.describe() for e in eps]
    mag = eps[1]
    assert abs(mag.start_s - 40.0) <= 2.0 and abs(mag.end_s - 80.0) <= 2.0
    assert np.linalg.norm(mag.change_uT - MAGNET_UT) < 1.0  # of 13.4 uT
    # the field with the epochs applied is consistent again: the magnet's stretch back on the unit sphere
    m = E.apply_epochs(sim.t_s, sim.mag_uT, W, np.zeros(3), eps)
    inside = (sim.t_s > 42) & (sim.t_s < 78)
    raw = np.linalg.norm(sim.mag_uT[inside] @ W.T, axis=1)
    assert np.std(np.linalg.norm(m[inside], axis=1)) < 0.3 * np.std(raw)


def test_a_consistent_field_has_one_epoch_and_weak_persistent_offsets_are_changes():
    sim, acc = _walk(magnet=None)
    assert [e.kind for e in E.find_epochs_raw(_windows(sim, acc))[1]] == [E.BASE]
    for b_uT in (3.0, 60.0):  # a weak offset that persists is a change, not noise; so is a strong one
        rot = jigsim.walking_rotations(FS, 120.0)
        n = len(rot)
        t = np.arange(n) / FS
        dist = np.zeros((n, 3))
        dist[(t >= 40) & (t < 80)] = b_uT * MAGNET_UT / np.linalg.norm(MAGNET_UT)
        s2 = jigsim.simulate(rot, FS, gains=(1, 1, 1), offset_uT=(0, 0, 0), gyro_bias_dps=(0, 0, 0), disturbance_uT=dist)
        eps = E.find_epochs_raw(_windows(s2, acc))[1]
        why = (b_uT, [e.describe() for e in eps])
        cal = [e for e in eps if e.kind == E.CALIBRATED]
        assert cal and all(abs(np.linalg.norm(e.change_uT) - b_uT) < max(0.5, 0.05 * b_uT) for e in cal), why
        assert sum(min(e.end_s, 80) - max(e.start_s, 40) for e in cal) > 0.6 * 40, why  # most of it calibrated
        assert all(e.kind == E.BASE for e in eps if e.end_s <= 40 or e.start_s >= 80), why  # the rest untouched
        assert all(e.end_s - e.start_s <= 10 for e in eps if e.kind == E.REJECTED), why  # the edges only


def test_a_magnet_on_a_sensor_at_rest_is_rejected_not_calibrated():
    rot = jigsim.static_rotations(FS, 60.0)
    n = len(rot)
    t = np.arange(n) / FS
    dist = np.zeros((n, 3))
    dist[(t >= 20) & (t < 40)] = [20.0, 0.0, -10.0]
    sim = jigsim.simulate(rot, FS, gains=(1, 1, 1), offset_uT=(0, 0, 0), gyro_bias_dps=(0, 0, 0), disturbance_uT=dist)
    acc = rot.inv().apply(np.tile([0.0, 0.0, 1.0], (n, 1)))
    eps = E.find_epochs_raw(_windows(sim, acc))[1]
    rejected = [e for e in eps if e.kind == E.REJECTED]
    assert rejected and "rotation" in rejected[0].reason
    assert not any(e.kind == E.CALIBRATED for e in eps)


def test_the_causal_tracker_finds_the_magnet_calibrates_it_and_recognises_the_return():
    sim, acc = _walk()
    win = _windows(sim, acc)
    tr = E.EpochTracker()
    W = np.eye(3) / E.raw_field_norm_uT(win)
    tr.set_base(W, np.zeros(3), -1.0)
    seen = []
    for k in range(len(win)):  # window by window, as live closes them
        seen += [(t, e.kind, e.change_uT) for t, e in tr.add(win[k:k + 1])]
    kinds = [k for _, k, _ in seen]
    assert kinds == [E.REJECTED, E.CALIBRATED, E.BASE], seen
    t_rej, t_cal, t_back = (t for t, _, _ in seen)
    assert 40.0 <= t_rej <= 46.0 and t_cal - t_rej <= 8.0 and 80.0 <= t_back <= 86.0
    assert np.linalg.norm(seen[1][2] - MAGNET_UT) < 1.5
    assert tr.epochs[-1].same_as == 0  # the base again, recognised


def test_the_trackers_cached_evidence_gives_the_same_bits_as_working_it_all_out():
    sim, acc = _walk()
    win = _windows(sim, acc)
    W = np.eye(3) / E.raw_field_norm_uT(win)
    cached, plain = E.EpochTracker(), E.EpochTracker()
    plain._evidence = lambda ch: E.evidence(plain._win, plain.matrix, plain.offset + ch, plain.dip_ref_rad, plain.s)
    seen = {}
    for tr in (cached, plain):
        tr.set_base(W, np.zeros(3), -1.0)
        seen[tr] = [(t, e.kind, e.change_uT.tobytes()) for k in range(len(win)) for t, e in tr.add(win[k:k + 1])]
    assert len(seen[cached]) == 3 and seen[cached] == seen[plain]
    tw = E.tracked_windows(win, EpochSettings())
    a, b = E.evidence(win, W, np.zeros(3), 0.4, EpochSettings()), E.evidence(tw[5:], W, np.zeros(3), 0.4, EpochSettings())
    assert all(np.array_equal(getattr(a, f)[5:], getattr(b, f)) for f in ("J", "b", "c", "residual"))
    E.evidence(tw[:1], W, np.zeros(3), 0.4, EpochSettings())  # one window: contiguous fields
    # one compiled version for any windows (a second layout would compile at a replay's first new window)
    assert len(E._information.signatures) == 1, E._information.signatures


def _information_numpy(win, matrix, offset, dip_ref_rad, s):
    """calib.epochs._information as numpy array expressions (its form before it was compiled)."""
    K = len(win)
    n, SRu, Su, Suu = E._field_sums(win, matrix, offset)
    # a window that turned less than min_turn_deg is taken as still (R_i = I: f + d is its mean
    # field, and only the norm and the dip tell d)
    turned = win["turn_rad"] >= math.radians(s.min_turn_deg)
    SRu = np.where(turned[:, None], SRu, Su)
    N6 = E._normal_matrix(win, s)
    r6 = np.concatenate([SRu, Su], axis=1)
    N6_pinv = win["N6_pinv"] if "N6_pinv" in win.dtype.names else np.linalg.pinv(N6, rcond=1e-9)
    x = np.einsum("wij,wj->wi", N6_pinv, r6)  # [eq. E1]
    rss = np.maximum(Suu - np.einsum("wi,wi->w", x, r6), 0.0)
    sigma2 = np.maximum(rss / np.maximum(3 * n - 6, 1.0), s.residual_min ** 2)
    dur = np.maximum(win["t1_s"] - win["t0_s"], 1e-3)
    scale = np.maximum(1.0, s.effective_rate_hz * dur) / n / sigma2  # correlated samples: fewer independent ones
    I6 = N6 * scale[:, None, None]
    r6 = r6 * scale[:, None]
    # eq. E2: |f| = 1 and dip(f) = dip_ref, linearised at f0 = the window's mean field (d = 0)
    f0 = SRu / n[:, None]
    fn = np.linalg.norm(f0, axis=1)
    g = win["SRa"]
    gn = np.linalg.norm(g, axis=1)
    ok = (fn > 0.2) & (gn > 0)
    fh = f0 / np.where(fn > 0, fn, 1.0)[:, None]
    up = g / np.where(gn > 0, gn, 1.0)[:, None]
    fu = np.einsum("wi,wi->w", fh, up)
    gam = np.arcsin(np.clip(-fu, -1.0, 1.0))
    Hd = -(up - fu[:, None] * fh) / (np.where(fn > 0, fn, 1.0) * np.maximum(np.cos(gam), 1e-3))[:, None]
    zd = dip_ref_rad - gam + np.einsum("wi,wi->w", Hd, f0)
    if not math.isfinite(dip_ref_rad):
        ok_dip = np.zeros(K, bool)
    else:
        ok_dip = ok
    # a window whose field is not one constant vector plus a hard iron (a magnet being attached
    # within it, a disturbance passing) has no one norm and dip: their 1-sigma grows with its residual
    resid = np.sqrt(sigma2)
    sn2 = np.maximum(s.sigma_norm, resid) ** 2
    sd2 = np.maximum(math.radians(s.sigma_dip_deg), resid) ** 2
    I6[:, :3, :3] += (np.where(ok, 1.0, 0.0) / sn2)[:, None, None] * np.einsum("wi,wj->wij", fh, fh)
    r6[:, :3] += (np.where(ok, 1.0, 0.0) / sn2)[:, None] * fh  # z = 1 (the norm)
    I6[:, :3, :3] += (np.where(ok_dip, 1.0, 0.0) / sd2)[:, None, None] * np.einsum("wi,wj->wij", Hd, Hd)
    r6[:, :3] += (np.where(ok_dip, zd, 0.0) / sd2)[:, None] * Hd
    return I6, r6, sigma2


def test_the_compiled_information_is_its_numpy_form():
    sim, acc = _walk()
    win = _windows(sim, acc)
    F = E.raw_field_norm_uT(win)
    s = EpochSettings()
    for W, B, dip in ((np.eye(3) / F, np.zeros(3), 0.5), (np.diag([1.0, 1.1, 0.9]) / F, np.array([3.0, -2.0, 1.0]), math.nan)):
        want = _information_numpy(win, W, B, dip, s)
        f = [np.array(win[k], order="C") for k in ("n", "turn_rad", "SR", "S", "SM", "SMM", "SRa", "t0_s", "t1_s")]
        got = E._information(*f, np.linalg.pinv(E._normal_matrix(win, s), rcond=1e-9), W, np.tile(B, (len(win), 1)),
                             dip, math.radians(s.min_turn_deg), s.residual_min, s.effective_rate_hz, s.sigma_norm,
                             math.radians(s.sigma_dip_deg))
        for a, b in zip(want, got):
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12 * np.abs(a).max())


def test_the_processor_gives_the_tracker_each_window_once():
    from gyromag.acquire.samples import SAMPLE_DTYPE
    from gyromag.fusion.processor import Processor

    sim, acc = _walk(60.0, None)
    s = np.zeros(len(sim.t_s), SAMPLE_DTYPE)
    s["sensor_id"], s["device_time_s"], s["gyro_dps"], s["mag_uT"], s["acc_g"] = 6, sim.t_s, sim.gyro_dps, sim.mag_uT, acc
    s["host_time_s"] = np.nan
    p = Processor(fs_hz=FS)
    for a in range(0, len(s), 250):
        p.update(s[a:a + 250])
    raw = p.sensors[6].tracker._raw["t1_s"]
    assert len(raw) >= 20 and len(np.unique(raw)) == len(raw)


def test_an_already_calibrated_field_keeps_no_correction():
    """choose_base: a vendor-calibrated field (here exact) keeps the raw field; one with a hard iron
    of 10-30 uT takes the calibration."""
    sim, acc = _walk(magnet=None)
    good = from_diag(np.full(3, 48.0), np.zeros(3), converged=True)
    assert E.choose_base(_windows(sim, acc), good) == (E.RAW_BASE, True)
    assert E.choose_base(_windows(sim, acc), None) == (E.RAW_BASE, True)  # calibrated already, fit or not
    biased, acc2 = _walk(magnet=None, offset=(12.0, -25.0, 30.0))
    fit = from_diag(np.full(3, 48.0), np.array([12.0, -25.0, 30.0]), converged=True)
    assert E.choose_base(_windows(biased, acc2), fit) == (E.CALIBRATION_BASE, True)
    assert E.choose_base(_windows(biased, acc2), None) == (E.RAW_BASE, False)  # nothing to trust: no epochs on it
    # at rest one orientation fits any hard iron: the biased field does not pass for calibrated
    still = jigsim.simulate(jigsim.static_rotations(FS, 60.0), FS, gains=(1, 1, 1), offset_uT=(12.0, -25.0, 30.0))
    acc3 = jigsim.static_rotations(FS, 60.0).inv().apply(np.tile([0.0, 0.0, 1.0], (len(still.t_s), 1)))
    assert not E.raw_is_calibrated(_windows(still, acc3), EpochSettings())


@pytest.mark.parametrize("kind", [E.BASE, E.CALIBRATED, E.REJECTED])
def test_an_epoch_reads_back_from_json(kind):
    e = E.Epoch(-np.inf, 12.5, kind, np.array([1.0, 2.0, 3.0]), 0.4, None, "why")
    d = e.to_json()
    assert d["start_s"] is None and d["end_s"] == 12.5  # JSON has no infinity
    back = E.Epoch.from_json(d)
    assert back.kind == kind and back.start_s == -np.inf and np.allclose(back.change_uT, [1, 2, 3])


def test_settings_document_every_threshold():
    import dataclasses
    import inspect

    src = inspect.getsource(EpochSettings)
    for f in dataclasses.fields(EpochSettings):
        i = src.index(f"    {f.name}:")
        assert "Default" in src[max(0, src.rfind("#:", 0, i) - 400):i], f.name


def test_the_quantile_written_out_is_numpys_bit_for_bit():
    rng = np.random.default_rng(6)
    for k in range(3000):
        x = rng.normal(size=int(rng.integers(1, 40))) * 10.0 ** rng.normal()
        if k % 5 == 0:
            x = np.round(x, 1)  # ties
        for q in (0.0, 0.1, 0.25, 0.5, 0.9, 1.0, float(rng.random())):
            assert E._quantile(x, q) == float(np.quantile(x, q))
    assert np.isnan(E._quantile(np.array([1.0, np.nan, 2.0]), 0.25))


def test_the_compiled_suffix_sums_are_numpys_axis0_sums_bit_for_bit():
    rng = np.random.default_rng(4)
    for K in (2, 5, 30):
        x3 = rng.normal(size=(K, 3, 3)) * 10.0 ** rng.normal(size=(K, 1, 1))
        x2 = rng.normal(size=(K, 3)) * 1e3
        for x in (x3, x2):
            ref = np.stack([x[a:].sum(axis=0) for a in range(0, K - 1)])
            assert E._suffix_sums(x, 0, K - 1).tobytes() == ref.tobytes()


def test_the_compiled_elimination_and_floor_are_the_numpy_forms():
    rng = np.random.default_rng(5)
    for K in (1, 4, 30):
        M = rng.normal(size=(K, 6, 6))
        I6 = M @ np.swapaxes(M, 1, 2)
        I6[: K // 2, 3:, 3:] *= 1e-5  # windows that see d in fewer directions
        r6 = rng.normal(size=(K, 6))
        for got, ref in zip(E._eliminate_floored(I6, r6, 0.7), E.floored(*E.eliminate(I6, r6), 0.7)):
            np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-12 * np.abs(ref).max())


def test_the_compiled_window_dips_are_the_numpy_forms():
    sim, acc = _walk(60.0)
    win = _windows(sim, acc)
    win["SRa"][3] = 0.0  # a window without gravity: NaN
    W, B = np.diag([0.02, 0.025, 0.018]), np.array([5.0, -3.0, 8.0])
    got, ref = E.window_dips_rad(win, W, B), E.window_dips_reference(win, W, B)
    assert np.isnan(got[3]) and np.array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)


def test_the_raw_checks_cached_evidence_gives_the_same_answers_as_working_it_all_out():
    """EpochTracker.raw_consistent after every window, with the evidence cache and without."""
    sim, acc = _walk(90.0, magnet=None)
    win = E.tracked_windows(_windows(sim, acc), EpochSettings())
    s = EpochSettings()
    cached = E.EvidenceCache()
    for k in range(1, len(win) + 1):
        run = win[max(0, k - s.raw_windows):k]
        a = E.median_window_chi2(run, np.eye(3) / 50.0, np.zeros(3), s, cached)
        b = E.median_window_chi2(run, np.eye(3) / 50.0, np.zeros(3), s)
        assert a == b or (np.isnan(a) and np.isnan(b))
    assert cached._ev is not None and len(cached._ev.c) > 5

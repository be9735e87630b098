"""`gyromag process` as an offline job: the knee from the first sample to the last, in three
degrees of freedom, clocks aligned from the motion when there are no host times, and no knee
(with the reason) when there is no standing pose, no gait or no alignment."""
from __future__ import annotations

import csv
import re

import numpy as np
import pytest
from gyromag.acquire.samples import by_sensor
from gyromag.acquire.sim import scenarios
from gyromag.acquire.sim.stream import build_stream, write_session_log
from gyromag.acquire.wire import encode_samples
from gyromag.fusion.motion_align import align_from_motion
from gyromag.viz.cli import main


def _knee_csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["time_s", "knee_flexion_deg", "knee_adduction_deg", "knee_rotation_deg"]
    return np.array([[float(c) if c else np.nan for c in r] for r in rows[1:]])


def _bin(path, s):
    path.write_bytes(encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                                    s["mag_uT"]).tobytes())
    return path


@pytest.fixture(scope="module")
def walk3d(tmp_path_factory):
    """The walk3d scenario (knee not a pure hinge, heel-strike transients, mounting errors, turns,
    uncalibrated magnetometers) as a session log (host times) and as a .bin (none; the shank's
    clock 0.37 s ahead of the thigh's)."""
    d = tmp_path_factory.mktemp("walk3d")
    sim = scenarios.generate("walk3d-park", seed=4, duration_s=45.0)
    log = d / "walk.log"
    write_session_log(build_stream(sim), str(log), chunk_s=0.005, port="sim://walk3d")
    return sim, log, _bin(d / "walk.bin", sim.samples)


def _score(sim, k, key_cols=(("knee_deg", 1), ("knee_adduction_deg", 2), ("knee_rotation_deg", 3))):
    """RMSE per angle from 5 s after walking starts, and the share of those rows with a value."""
    walking = k[:, 0] >= sim.truth[1].device_time_s[0] + 4.0 + 5.0
    out = {}
    for key, col in key_cols:
        truth = np.interp(k[walking, 0], sim.knee["t_s"], sim.knee[key])
        e = k[walking, col] - truth
        out[key] = float(np.sqrt(np.nanmean(e ** 2)))
    out["coverage"] = float(np.isfinite(k[walking, 1]).mean())
    return out


def test_whole_recording_knee_in_three_degrees_of_freedom(walk3d, tmp_path):
    sim, log, bin_path = walk3d
    assert main(["process", str(log), "--out", str(tmp_path / "log")]) == 0
    k = _knee_csv(tmp_path / "log" / "knee.csv")
    sc = _score(sim, k)
    assert sc["coverage"] >= 0.99  # the thigh's last samples after the shank's last are empty
    assert sc["knee_deg"] <= 2.0
    # the soft tissue (the sensor wobbling about the segment's long axis) is in these two
    assert sc["knee_adduction_deg"] <= 4.0 and sc["knee_rotation_deg"] <= 4.0
    # a left leg: the same flexion, ab/adduction and rotation with their signs turned
    assert main(["process", str(log), "--out", str(tmp_path / "left"), "--side", "left"]) == 0
    kl = _knee_csv(tmp_path / "left" / "knee.csv")
    np.testing.assert_allclose(kl[:, 1], k[:, 1])
    np.testing.assert_allclose(kl[:, 2:], -k[:, 2:], atol=1e-9)


def test_a_bin_without_host_times_gets_its_clocks_from_the_frames_order(walk3d, tmp_path, capsys):
    sim, log, bin_path = walk3d
    assert main(["process", str(log), "--out", str(tmp_path / "log")]) == 0
    assert main(["process", str(bin_path), "--out", str(tmp_path / "bin")]) == 0
    err = capsys.readouterr().err
    off = float(re.search(r"aligned to sensor 1's from the frames' order in the stream .*: offset ([-+0-9.]+) s",
                          err).group(1))
    assert abs(off - (0.37 + 40e-6 * 22.5)) < 0.006  # within half a frame period (100 Hz), at the middle (40 ppm)
    a = _score(sim, _knee_csv(tmp_path / "log" / "knee.csv"))
    b = _score(sim, _knee_csv(tmp_path / "bin" / "knee.csv"))
    # the .bin's knee is no worse than the session log's by more than 0.5 deg
    assert b["coverage"] >= 0.99 and b["knee_deg"] <= a["knee_deg"] + 0.5, (a, b)


def test_one_file_per_sensor_gets_its_clocks_from_the_motion(walk3d, tmp_path, capsys):
    """Two .bin dumps, one per sensor: no frame order between them, so the motion pairs them."""
    sim, log, _ = walk3d
    per = by_sensor(sim.samples)
    files = [str(_bin(tmp_path / f"s{sid}.bin", per[sid])) for sid in (1, 2)]
    assert main(["process", *files, "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    off = float(re.search(r"aligned to sensor 1's from the motion: offset ([-+0-9.]+) s \(jerk correlation", err).group(1))
    assert abs(off - (0.37 + 40e-6 * 22.5)) < 0.006  # the heel strikes' transients pair them within a sample
    b = _score(sim, _knee_csv(tmp_path / "o" / "knee.csv"))
    assert b["coverage"] >= 0.99 and b["knee_deg"] <= 2.0, b


def _series(samples, sid):
    """(device time, gyro, jerk) of one sensor as process's scan keeps them for the motion."""
    from gyromag.fusion.offline import TableSource
    from gyromag.fusion.scan import scan

    return scan(TableSource(samples[samples["sensor_id"] == sid]).samples()).sensors[sid].alignment_series()


def test_motion_alignment_finds_a_known_offset_and_refuses_unrelated_motion():
    sim = scenarios.generate("walk-park", seed=2, duration_s=40.0)
    (t1, g1, j1), (t2, g2, j2) = _series(sim.samples, 1), _series(sim.samples, 2)
    true = float(np.interp(20.0, sim.truth[2].t_s, sim.truth[2].device_time_s)
                 - np.interp(20.0, sim.truth[1].t_s, sim.truth[1].device_time_s))
    for extra_s in (0.0, -1.9, 12.5):  # any offset, beyond a stride too
        a = align_from_motion(t1, g1, t2 + extra_s, g2, None, j1, j2)
        assert a.found and a.signal.startswith("jerk") and abs(a.offset_s - (true + extra_s)) < 0.006, a
        assert a.drift_ppm == 0.0 and "less than the 600 s a drift is fitted from" in a.drift_reason  # too short for one
    rng = np.random.default_rng(0)
    blocks = np.array_split(np.arange(len(g2)), 40)
    shuffled = np.concatenate([blocks[i] for i in rng.permutation(len(blocks))])
    a = align_from_motion(t1, g1, t2, g2[shuffled], None, j1, j2[shuffled])
    assert not a.found and a.reason


def test_motion_alignment_without_transients_falls_back_on_the_hinge():
    """Accelerations without heel-strike transients (and no soft tissue): the jerk does not tell,
    the |w| candidates and the hinge do, within a few ms; without the jerk at all, the same."""
    from gyromag.acquire.sim.trajectory import WalkSettings

    sim = scenarios.generate("walk-park", seed=2, duration_s=40.0, walk=WalkSettings(heel_strike_g=0.0, soft_tissue=0.0))
    (t1, g1, j1), (t2, g2, j2) = _series(sim.samples, 1), _series(sim.samples, 2)
    true = float(np.interp(20.0, sim.truth[2].t_s, sim.truth[2].device_time_s)
                 - np.interp(20.0, sim.truth[1].t_s, sim.truth[1].device_time_s))
    for jerk in ((j1, j2), (None, None)):
        a = align_from_motion(t1, g1, t2, g2, None, *jerk)
        assert a.found and "hinge" in a.signal and abs(a.offset_s - true) < 0.005, a


def test_motion_alignment_of_a_1khz_walk_decimated_to_200hz_float32():
    """As `process` feeds it: the gyros at most 200 Hz (every 5th sample of 1 kHz, the jerk the
    mean over the 5) and float32."""
    sim = scenarios.generate("walk-park", seed=2, fs_hz=1000.0, duration_s=40.0)
    true = float(np.interp(20.0, sim.truth[2].t_s, sim.truth[2].device_time_s)
                 - np.interp(20.0, sim.truth[1].t_s, sim.truth[1].device_time_s))
    (t1, g1, j1), (t2, g2, j2) = _series(sim.samples, 1), _series(sim.samples, 2)
    assert g1.dtype == j2.dtype == np.float32 and np.median(np.diff(t1)) > 0.0049
    a = align_from_motion(t1, g1, t2, g2, None, j1, j2)
    assert a.found and abs(a.offset_s - true) < 0.005, a


def _by_sensor_order(samples):
    """The table one sensor after the other (as two files are): no frame order to pair them by."""
    return samples[np.argsort(samples["sensor_id"], kind="stable")]


def _late_knee_rmse(sim, aligned, last_s: float = 300.0) -> float:
    """Flexion RMSE over the last ``last_s`` of the whole-recording knee from the true
    orientations, paired through ``aligned``'s clocks: only the clock alignment is in the error."""
    from gyromag.fusion.offline import knee_in_memory

    orient = {sid: (tr.device_time_s, tr.q_world_sensor, None) for sid, tr in sim.truth.items()}
    k = knee_in_memory(aligned, orient, 1, 2)
    late = k.time_s >= k.time_s[-1] - last_s
    e = k.knee_flexion_deg[late] - np.interp(k.time_s[late], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.isfinite(e).mean() > 0.99
    return float(np.sqrt(np.nanmean(e ** 2)))


def test_clock_drift_is_found_on_a_long_walk_and_keeps_its_late_knee():
    """20 min of walk3d without host times or frame order, the shank's clock 80 ppm fast (96 ms over the walk):
    the drift is found, and late in the walk the knee stays where a drift-free walk's is, while
    the best single offset (at the middle) is ~48 ms off at the ends and the knee with it."""
    from gyromag.fusion.motion_align import MotionAlignmentSettings
    from gyromag.fusion.clocks import align_clocks, alignment_event

    sim = scenarios.generate("walk3d-park", seed=4, duration_s=1200.0, clock_drift_ppm={2: 80.0})
    aligned, a = align_clocks(_by_sensor_order(sim.samples), 1, 2)
    assert a.found and not a.drift_reason and abs(a.drift_ppm - 80.0) < 10.0 and 0 < a.drift_sigma_ppm < 5.0, a
    assert abs(a.drift_ppm - 80.0) < 3 * a.drift_sigma_ppm + 0.5  # the uncertainty is honest
    said = re.search(r"; drift ([-+0-9.]+) \+/- ([0-9.]+) ppm over", alignment_event(a, 1, 2).text)
    assert said and abs(float(said.group(1)) - 80.0) < 10.0 and float(said.group(2)) == round(a.drift_sigma_ppm, 1)
    per = by_sensor(aligned)
    for t in (30.0, 600.0, 1170.0):  # the stand-ins pair the two at one true instant, start to end
        i2 = np.searchsorted(sim.truth[2].t_s, t)
        drift_free = np.interp(sim.truth[2].t_s[i2], sim.truth[1].t_s, per[1]["host_time_s"])
        assert abs(per[2]["host_time_s"][i2] - drift_free) < 0.006  # the jerk pairs them within ~5 ms
    line = _late_knee_rmse(sim, aligned)
    single = _late_knee_rmse(sim, align_clocks(_by_sensor_order(sim.samples), 1, 2,
                                               MotionAlignmentSettings(min_drift_span_s=np.inf))[0])

    sim0 = scenarios.generate("walk3d-park", seed=4, duration_s=700.0, clock_drift_ppm={2: 0.0})
    aligned0, a0 = align_clocks(_by_sensor_order(sim0.samples), 1, 2)
    assert a0.found and a0.drift_ppm == 0.0 and "within 3 standard errors" in a0.drift_reason, a0
    assert "no drift: a drift of" in alignment_event(a0, 1, 2).text
    no_drift = _late_knee_rmse(sim0, aligned0)
    print(f"late knee RMSE: drift modelled {line:.2f} deg, single offset {single:.2f}, no drift {no_drift:.2f}")
    assert line <= no_drift + 0.2 and single >= line + 2.0, (line, single, no_drift)


def _unrelated_shank(sim):
    """The walk with the shank's samples shuffled in 1 s blocks: its motion no longer matches the thigh's."""
    s = sim.samples.copy()
    sh = np.flatnonzero(s["sensor_id"] == 2)
    rng = np.random.default_rng(1)
    blocks = np.array_split(sh, 30)
    src = np.concatenate([blocks[i] for i in rng.permutation(len(blocks))])
    for f in ("acc_g", "gyro_dps", "mag_uT"):
        s[f][sh] = s[f][src]
    return s


def test_unalignable_clocks_leave_the_knee_out(tmp_path, capsys):
    """One file per sensor (no frame order) whose motions do not match: no clock, no knee."""
    sim = scenarios.generate("walk-park", seed=2, duration_s=30.0)
    per = by_sensor(_unrelated_shank(sim))
    files = [str(_bin(tmp_path / f"s{sid}.bin", per[sid])) for sid in (1, 2)]
    assert main(["process", *files, "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "could not be aligned (not from the frames' order" in err and "nor from the motion" in err
    assert "no knee" in err and "--clock-offset" in err
    assert not (tmp_path / "o" / "knee.csv").exists()


def test_a_shank_that_moves_unlike_the_thigh_gives_no_knee(tmp_path, capsys):
    """The frames' order pairs the clocks, but the shank's motion is unrelated: the knee is refused."""
    sim = scenarios.generate("walk-park", seed=2, duration_s=30.0)
    assert main(["process", str(_bin(tmp_path / "x.bin", _unrelated_shank(sim))), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "from the frames' order" in err and "no knee's" in err and "no knee" in err
    assert not (tmp_path / "o" / "knee.csv").exists()


def test_no_gait_gives_no_knee_and_says_why(tmp_path, capsys):
    sim = scenarios.generate("walk-park", seed=3, duration_s=2.5)  # the standing start only
    assert main(["process", str(_bin(tmp_path / "x.bin", sim.samples)), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "s of gait" in err
    assert not (tmp_path / "o" / "knee.csv").exists()


def test_a_recording_that_starts_mid_walk_takes_its_zero_from_the_gait(tmp_path, capsys):
    """No standing pose: the zero is the knee's extension through gait, and a warning says so;
    after removing its mean offset the flexion is as good as with the standing zero."""
    sim = scenarios.generate("walk-park", seed=3, duration_s=40.0)
    s = sim.samples[sim.samples["device_time_s"] >= 12.0]  # recording began 9 s into the walk
    assert main(["process", str(_bin(tmp_path / "x.bin", s)), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "warning: knee: no standing pose" in err and "the zero is the knee's most extended posture" in err
    k = _knee_csv(tmp_path / "o" / "knee.csv")
    late = k[:, 0] >= 25.0  # the filters' tilt takes ~13 s to settle in a recording that starts walking
    e = k[late, 1] - np.interp(k[late, 0], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.isfinite(e).mean() > 0.99 and abs(np.nanmean(e)) < 6.0 and np.nanstd(e) < 3.0, (np.nanmean(e), np.nanstd(e))


@pytest.mark.parametrize("t0", [12.0, 12.3, 12.6, 12.7, 12.8])
def test_without_a_standing_pose_the_sign_does_not_depend_on_where_the_recording_began(t0, tmp_path):
    """The provisional zero is the first gait row's posture (10 s after the start). The rule for
    a standing zero (99th percentile against minus the 1st) turned the knee over where that row
    is well into a swing (here the cuts at 12.6-12.8 s: correlation -0.996 with the truth; 5 of
    14 HuGaDB leg-walks, which start walking); the long tail's rule does not care."""
    sim = scenarios.generate("walk-park", seed=3, duration_s=40.0)
    s = sim.samples[sim.samples["device_time_s"] >= t0]
    assert main(["process", str(_bin(tmp_path / "x.bin", s)), "--out", str(tmp_path / "o")]) == 0
    k = _knee_csv(tmp_path / "o" / "knee.csv")
    late = (k[:, 0] >= 25.0) & np.isfinite(k[:, 1])
    ref = np.interp(k[late, 0], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.corrcoef(k[late, 1], ref)[0, 1] > 0.95 and np.std(k[late, 1] - ref) < 3.0


def test_a_thigh_that_turns_about_its_long_axis_keeps_the_knees_axis_across_it(tmp_path):
    """Twice the default soft tissue: the thigh's rate is then mostly about its own long axis
    (its main rotation axis 11 deg from it, as on 10 of one Marpino walker's trials) and Seel's
    fit alone pulled j1 toward it (10.4 deg RMSE here). The prior that the knee's axis lies
    across each segment's long axis (segment.fit_hinge_axes' up1/up2) keeps it."""
    import dataclasses

    from gyromag.acquire.sim.trajectory import WalkSettings

    sim = scenarios.generate("walk-park", seed=2, duration_s=60.0,
                             walk=dataclasses.replace(WalkSettings(), soft_tissue=2.0))
    assert main(["process", str(_bin(tmp_path / "x.bin", sim.samples)), "--out", str(tmp_path / "o")]) == 0
    k = _knee_csv(tmp_path / "o" / "knee.csv")
    m = (k[:, 0] > 8.0) & np.isfinite(k[:, 1])
    e = k[m, 1] - np.interp(k[m, 0], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.sqrt(np.mean(e ** 2)) < 3.0, np.sqrt(np.mean(e ** 2))


def _vendor_csv(path, s):
    """One sensor's samples as the vendor software writes them (docs/vendor-csv.md: Shift-JIS,
    metadata lines, seq at 100 Hz, acc with the vendor's sign)."""
    head = ["シーケンス番号", "加速度X", "加速度Y", "加速度Z", "角速度X", "角速度Y", "角速度Z", "地磁気X", "地磁気Y", "地磁気Z"]
    lines = ["機種,WS1792", "計測開始時刻,2026/12/16,10:00", "サンプリング周波数,100", "", ",".join(head)]
    for i, r in enumerate(s):
        lines.append(",".join([str(i)] + [repr(float(v)) for v in (-r["acc_g"])] +
                              [repr(float(v)) for v in r["gyro_dps"]] + [repr(float(v)) for v in r["mag_uT"]]))
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode("cp932"))
    return path


def test_two_vendor_csvs_one_per_sensor_give_the_knee(tmp_path, capsys):
    """Vendor CSVs come one sensor per file, each with its own clock from its first row: the
    shank's recording here began 0.42 s after the thigh's."""
    sim = scenarios.generate("walk-park", seed=6, duration_s=40.0)
    per = by_sensor(sim.samples)
    thigh = _vendor_csv(tmp_path / "thigh.csv", per[1])
    shank = _vendor_csv(tmp_path / "shank.csv", per[2][42:])
    assert main(["process", str(thigh), str(shank), "--thigh", "1", "--shank", "2", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "vendor CSVs as sensors 1 (thigh.csv), 2 (shank.csv)" in err
    off = float(re.search(r"from the motion: offset ([-+0-9.]+) s", err).group(1))
    assert abs(off + 0.42) < 0.005  # the shank's clock reads 0.42 s less at the same instant
    k = _knee_csv(tmp_path / "o" / "knee.csv")
    walking = k[:, 0] >= 8.0
    e = k[walking, 1] - np.interp(k[walking, 0], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.isfinite(e).mean() > 0.95 and np.sqrt(np.nanmean(e ** 2)) < 2.0


def test_two_inputs_with_one_sensor_id_are_refused(tmp_path, capsys):
    sim = scenarios.generate("walk-park", seed=6, duration_s=5.0)
    a = _bin(tmp_path / "a.bin", sim.samples)
    b = _bin(tmp_path / "b.bin", sim.samples)
    assert main(["process", str(a), str(b), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sensor 1 is in both" in err[0]

"""The knee on walks that look like real ones (issue 24): the simulator shows what real thigh/shank
recordings show, the flexion is the difference of the two segments' rotations (not their sum),
6-axis sensors get a knee from the joint, the causal knee starts within a few strides of a short
lab walk, and no warning fires on an ordinary walk."""
from __future__ import annotations

import os
import re

import numpy as np
import pytest
from gyromag.acquire.samples import by_sensor
from gyromag.acquire.sim import scenarios
from gyromag.acquire.sim.trajectory import WalkSettings
from gyromag.acquire.wire import encode_samples
from gyromag.viz.cli import main


def _bin(path, s):
    path.write_bytes(encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                                    s["mag_uT"]).tobytes())
    return path


def _with_true_host_times(sim):
    s = sim.samples.copy()
    for sid, tr in sim.truth.items():
        s["host_time_s"][s["sensor_id"] == sid] = tr.t_s + 0.002
    return s


def _flexion_fit(sim, k, after_s):
    """(RMSE, slope of ours against the truth) of an OfflineKnee after ``after_s`` of the thigh's clock."""
    t, f = k.time_s, k.knee_flexion_deg
    ref = np.interp(t, sim.knee["t_s"], sim.knee["knee_deg"])
    ok = np.isfinite(f) & (t > after_s)
    return float(np.sqrt(np.mean((f[ok] - ref[ok]) ** 2))), float(np.polyfit(ref[ok], f[ok], 1)[0])


def test_the_simulated_walk_looks_like_real_ones():
    """The facts measured on real walks (HuGaDB, Marpino's walking dataset; docs/scenarios.md):
    thigh and shank |w| correlate weakly at the true pairing and peak 0.1-0.25 s away, the hinge
    leaves 20-90 deg/s (0.3-0.7 of the motion), and the heel strikes shake both within ms."""
    from gyromag.fusion import segment

    sim = scenarios.generate("walk-park", seed=1, duration_s=60.0, clock_offset_s=0.0, clock_drift_ppm=0.0)
    per = by_sensor(sim.samples)
    g1, g2 = per[1]["gyro_dps"].astype(float), per[2]["gyro_dps"].astype(float)
    w1, w2 = np.linalg.norm(g1, axis=1), np.linalg.norm(g2, axis=1)
    gait = np.maximum(w1, w2) > 30

    def corr(lag):  # in samples of 10 ms, shank later
        a, b = (w1[:len(w1) - lag], w2[lag:]) if lag >= 0 else (w1[-lag:], w2[:lag])
        m = gait[:len(a)] if lag >= 0 else gait[-lag:]
        return np.corrcoef(a[m], b[m])[0, 1]

    lags = np.arange(-40, 41)
    c = np.array([corr(int(k)) for k in lags])
    assert c[40] < 0.5 and 0.1 <= abs(lags[np.argmax(c)]) * 0.01 <= 0.25, (c[40], lags[np.argmax(c)])
    j1, j2, resid = segment.fit_hinge_axes(g1[gait], g2[gait])
    ratio = segment.relative_hinge_residual(g1, g2, j1, j2)
    assert 20.0 <= resid <= 90.0 and 0.3 <= ratio <= 0.7, (resid, ratio)


def test_a_planar_walk_gives_the_difference_of_the_rotations_not_their_sum():
    """No hip ab/adduction, hip rotation or pelvis yaw: the two relative headings 180 deg apart
    then leave the same non-hinge rotation, and the branch taken by it alone gave 2 x the truth
    - 22 deg; the flexion's span decides (knee.decide_branch)."""
    import gyromag

    sim = scenarios.generate("walk-park", seed=0, duration_s=60.0,
                             walk=WalkSettings(hip_adduction_deg=0.0, hip_rotation_deg=0.0, pelvis_yaw_deg=0.0))
    res = gyromag.process(_with_true_host_times(sim))
    rmse, slope = _flexion_fit(sim, res.knee, 8.0)
    assert rmse < 2.0 and 0.95 < slope < 1.05 and not res.knee.warnings, (rmse, slope, res.knee.warnings)


def test_six_axis_sensors_get_a_knee_from_the_joint_and_one_line_each(tmp_path, capsys):
    """A short lab walk (10 s standing, one turn) from 6-axis sensors, their field all zeros."""
    sim = scenarios.generate("walklab-park", seed=2, magnetometer=False)
    assert not sim.samples["mag_uT"].any()
    assert main(["process", str(_bin(tmp_path / "lab.bin", sim.samples)), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    for sid in (1, 2):
        assert len(re.findall(rf"sensor {sid}: no magnetometer data \(the field reads 0\): heading from the gyro "
                              r"alone \(6-axis\)", err)) == 1, err
    assert "RuntimeWarning" not in err
    k = np.genfromtxt(tmp_path / "o" / "knee.csv", delimiter=",", skip_header=1)
    walking = (k[:, 0] > 11.5) & (k[:, 0] < 21.5)  # from the first steps to the last
    e = k[walking, 1] - np.interp(k[walking, 0], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.isfinite(e).mean() > 0.99 and np.sqrt(np.nanmean(e ** 2)) < 2.5


@pytest.mark.parametrize("name", ["walk-basement", "walk3d-park", "walklab-floor28"])
def test_no_knee_warning_on_an_ordinary_walk(name, tmp_path, capsys):
    sim = scenarios.generate(name, seed=3)
    assert main(["process", str(_bin(tmp_path / "w.bin", sim.samples)), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert not re.search(r"^gyromag: warning: knee", err, re.M), err
    assert re.search(r"^gyromag: knee \(thigh 1, shank 2\): written from", err, re.M), err


def test_strides_are_the_shanks_swings_not_its_rises_over_a_threshold():
    """The heel strikes and the stance's roll-over take the shank's |w| over 100 deg/s again, as
    on real walks: 14 rises at least 0.6 s apart in the lab walk's 10 strides. The count is the
    truth's knee peaks, on the whole walk and on its first seconds."""
    from gyromag.fusion import segment

    sim = scenarios.generate("walklab-park", seed=0)
    sh = by_sensor(sim.samples)[2]
    t, g = sh["device_time_s"], sh["gyro_dps"].astype(float)
    w = np.linalg.norm(g, axis=1)
    rises = t[np.flatnonzero((w[1:] > 100) & (w[:-1] <= 100)) + 1]
    kt, kd = sim.knee["t_s"], sim.knee["knee_deg"]
    top = np.flatnonzero((kd[1:-1] > 40) & (kd[1:-1] >= kd[:-2]) & (kd[1:-1] > kd[2:])) + 1
    for until in (t[-1], t[0] + 14.5):
        peaks = int(np.sum(kt[top] <= until))
        n_rises, last = 0, -np.inf
        for r in rises[rises <= until]:  # the old count: rises at least 0.6 s after the last one counted
            if r - last >= 0.6:
                n_rises, last = n_rises + 1, r
        n = segment.count_strides(g[t <= until], 100.0)
        assert abs(n - peaks) <= 1 and n_rises > n + 1, (n, peaks, n_rises)


def test_the_causal_knee_starts_within_four_strides_of_a_lab_walk():
    """Live and replay: 10 s standing, then 8.5 s of walking (0.95 strides/s, one turn); the
    first value comes within 4 strides of the first step, and the rest follows the truth."""
    from gyromag.fusion.commands import process_recording

    sim = scenarios.generate("walklab-park", seed=1)
    _, (t, flex), _, events = process_recording(_with_true_host_times(sim))
    ok = np.isfinite(flex)
    walk_from = sim.truth[1].device_time_s[0] + 10.0
    strides = (t[ok][0] - walk_from) * 0.95
    assert strides < 4.0, (strides, [e.text for e in events if e.kind.startswith("knee")])
    ref = np.interp(t[ok], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.sqrt(np.mean((flex[ok] - ref) ** 2)) < 3.0
    assert not [e for e in events if e.kind in ("knee-uncertain", "knee-axis-rejected")]


def test_waiting_for_a_third_stride_is_no_warning():
    """A slower walker (0.8 strides/s) has 2 strides at the first fit's 3 s of gait: that fit
    waits for more gait, an INFO event, and the knee follows with no warning (on real walks the
    first try found too few strides on 93 of 154 legs, and each printed a warning)."""
    import dataclasses

    from gyromag.acquire.sim import trajectory
    from gyromag.fusion.commands import process_recording

    sim = scenarios.generate("walklab-park", seed=1, walk=dataclasses.replace(trajectory.WALKLAB, cadence_hz=0.8))
    _, (t, flex), _, events = process_recording(_with_true_host_times(sim))
    rejected = [e for e in events if e.kind == "knee-axis-rejected"]
    assert len(rejected) == 1 and "2 strides, 3 needed" in rejected[0].text and rejected[0].level == "INFO", rejected
    assert np.isfinite(flex).any()
    assert not [e for e in events if e.kind.startswith("knee") and e.level == "WARN"]


def test_the_knee_checks_say_what_is_implausible():
    """knee.check_solution's warnings, each against its KneeGates threshold (set on real walks)."""
    from gyromag.fusion.knee import KneeGates, check_solution, decide_branch

    g = KneeGates()
    assert check_solution(g, 0.5, 62.0, -2.0) == {}
    w = check_solution(g, 0.85, 131.0, -19.0)
    assert set(w) == {"hinge", "peak", "zero"} and "131 deg" in w["peak"] and "-19 deg" in w["zero"]
    assert "never comes within 36 deg" in check_solution(g, 0.5, 100.0, 36.0)["zero"]
    assert decide_branch([62.0, 101.0], [0.3, 0.2]) == (0, "")  # the smaller span, whatever the rotation
    assert decide_branch([80.0, 61.0], [0.1, 0.3]) == (1, "")
    b, why = decide_branch([12.0, 14.0], [0.10, 0.105])
    assert b == 0 and "fit about equally" in why


def test_calibrate_gives_the_common_clocks_times_with_a_clock_offset(tmp_path, capsys):
    sim = scenarios.generate("walk-park", seed=5, duration_s=40.0)
    path = _bin(tmp_path / "w.bin", sim.samples)
    assert main(["calibrate", str(path), "--clock-offset", "2=0.37"]) == 0
    err = capsys.readouterr().err
    m = re.search(r"sensor 2 \[ekf\]: converged at ([\d.]+) s \(sensor clock; ([\d.]+) s on the common clock\)", err)
    assert m and abs(float(m.group(1)) - float(m.group(2)) - 0.37) < 0.051, err


def test_a_simulator_played_fast_pairs_its_sensors_live_and_on_replay(tmp_path):
    """live --simulate walk --sim-speed 4: the device clocks run 4 x the host's; the clock fits
    start from that rate and refit at the same host instants for both sensors, so the knee of
    the live session and of its replay follow the walk (both sensors' fits were refreshed at
    their own sample counts, 0.37 s of device time apart: the common time jumped by seconds
    between them, and the replay's knee had peaks of 159 deg)."""
    from gyromag.viz import entities as E
    from gyromag.viz.commands import run_live, run_replay
    from gyromag.viz.readback import read_rrd
    from gyromag.viz.recording import SinkChoice

    rrd, log = tmp_path / "live.rrd", tmp_path / "live.log"
    run_live(None, "walk", str(log), SinkChoice("save", str(rrd)), 8.0, sim_speed=4.0, out=open(os.devnull, "w"),
             err=open(os.devnull, "w"))
    run_replay([str(log)], SinkChoice("save", str(tmp_path / "replay.rrd")), None, progress=False,
               out=open(os.devnull, "w"))
    sim = scenarios.generate("walk-park", seed=0, duration_s=40.0)
    for path in (rrd, tmp_path / "replay.rrd"):
        k = read_rrd(str(path))[E.KNEE]["Scalars:scalars"]
        v, t = k.flat(), k.time(E.device_time(1))
        ok = np.isfinite(v)
        assert ok.mean() > 0.7, (path, ok.mean())
        e = v[ok] - np.interp(t[ok], sim.knee["t_s"], sim.knee["knee_deg"])
        assert np.sqrt(np.mean(e ** 2)) < 3.0, (path, np.sqrt(np.mean(e ** 2)))

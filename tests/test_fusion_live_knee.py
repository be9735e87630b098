"""The causal (live and replay) knee: published only when its solution can be trusted, never far
from the truth, with a zero from gait (and a warning) where no standing pose was seen."""
from __future__ import annotations

import numpy as np
import pytest
from gyromag.acquire.sim import scenarios
from gyromag.fusion.commands import process_recording
from gyromag.fusion.exp2 import _with_host_times


@pytest.mark.parametrize("name,seed", [("walk-park", 1), ("walk-basement", 2), ("walk3d-park", 0), ("walk3d-basement", 1)])
def test_no_published_knee_is_far_from_the_truth(name, seed):
    """Walks with mounting errors, turns, uncalibrated magnetometers whose calibration converges
    mid-walk (each hand-over re-opens a heading), and (walk3d) a knee that is not a pure hinge
    with heel-strike transients."""
    sim = scenarios.generate(name, seed=seed, duration_s=60.0)
    _, (t, knee_deg), _, events = process_recording(_with_host_times(sim))
    truth = np.interp(t, sim.knee["t_s"], sim.knee["knee_deg"])
    ok = np.isfinite(knee_deg)
    assert ok.sum() > 0.8 * (t > 15).sum()
    assert np.max(np.abs(knee_deg[ok] - truth[ok])) < 10.0
    assert np.sqrt(np.mean((knee_deg[ok] - truth[ok]) ** 2)) < 2.0
    assert any(e.kind == "knee-axis" and "strides" in e.text for e in events)


@pytest.mark.parametrize("t0", [12.0, 12.7])
def test_a_recording_that_starts_mid_walk_takes_its_zero_from_gait_and_says_so(t0):
    """No standing pose: the zero is the knee's extension through gait, as process takes it, with
    a warning; the flexion's sign comes from its long tail (the swing), whatever gait posture the
    provisional zero was. (A real walk that starts mid-gait, biomechZoo's with Vicon: 3.7-4.1 deg
    RMSE after removing the mean offset; here 3.2.)"""
    sim = scenarios.generate("walk-park", seed=3, duration_s=40.0)
    s = _with_host_times(sim)
    s = s[s["device_time_s"] >= t0]  # the recording began 9 s into the walk: no standing pose
    _, (t, knee_deg), _, events = process_recording(s)
    ok = np.isfinite(knee_deg)
    assert ok[t > 20.0].mean() > 0.95
    e = knee_deg[ok] - np.interp(t[ok], sim.knee["t_s"], sim.knee["knee_deg"])
    assert np.std(e) < 4.0 and abs(np.mean(e)) < 5.0, (np.std(e), np.mean(e))
    ev = [e for e in events if e.kind == "knee-no-standing-pose"]
    assert len(ev) == 1 and ev[0].level == "WARN" and "extension through gait" in ev[0].text
    assert not [e for e in events if e.kind == "knee-none"]


def test_a_recording_without_gait_says_so_at_its_end():
    sim = scenarios.generate("walk-park", seed=3, duration_s=5.0)  # 3 s standing, 2 s of walking
    _, (t, knee_deg), _, events = process_recording(_with_host_times(sim))
    assert not np.isfinite(knee_deg).any()
    ev = [e for e in events if e.kind == "knee-none"]
    assert len(ev) == 1 and "s of gait" in ev[0].text and ev[0].level == "WARN"


@pytest.mark.parametrize("fault", ["shank stops", "shank gap", "shank clock stuck"])
def test_no_knee_without_the_shank(fault, tmp_path, capsys):
    """Where the shank's data stops, pauses 3 s or its clock sticks, neither the live knee nor
    process's knee.csv has a value, and an event says so. (Times in the shank's clock, which runs
    0.37 s ahead of the thigh's: its 20 s is the thigh's 19.63 s.)"""
    from gyromag.viz.cli import main

    sim = scenarios.generate("walk-park", seed=1, duration_s=30.0)
    s = _with_host_times(sim)
    sh = s["sensor_id"] == 2
    t = s["device_time_s"].copy()
    if fault == "shank stops":
        s, lo, hi = s[~(sh & (t > 20.0))], 19.8, 30.0
    elif fault == "shank gap":
        s, lo, hi = s[~(sh & (t > 20.0) & (t < 23.0))], 19.8, 22.4
    else:
        stuck = sh & (t > 20.0)
        s["device_time_s"][stuck] = t[sh & (t <= 20.0)][-1]
        s["host_time_s"][stuck] = s["host_time_s"][sh & (t <= 20.0)][-1]
        lo, hi = 19.8, 30.0
    _, (kt, kd), _, events = process_recording(s)
    inside = (kt > lo) & (kt < hi)
    assert inside.sum() > 100 and not np.isfinite(kd[inside]).any()
    assert np.isfinite(kd[(kt > 15) & (kt < 19.3)]).all()
    assert any(e.kind == "knee-no-shank" for e in events)
    # offline, the same
    assert main(["process", str(_as_log(tmp_path, s)), "--out", str(tmp_path / "o")]) == 0
    assert "the shank's data does not cover" in capsys.readouterr().err
    k = np.genfromtxt(tmp_path / "o" / "knee.csv", delimiter=",", skip_header=1)
    inside = (k[:, 0] > lo) & (k[:, 0] < hi)
    assert inside.sum() > 100 and not np.isfinite(k[inside, 1]).any()


def _as_log(tmp_path, s):
    """The sample table as a session log with its host times: one chunk of frames per sample."""
    from gyromag.acquire.sessionlog import SessionLogWriter
    from gyromag.acquire.wire import encode_samples

    path = tmp_path / "x.log"
    w = SessionLogWriter(str(path), ["sim://walk"], t0_monotonic_s=0.0)
    frames = encode_samples(s["sensor_id"], s["seq"], np.round(s["device_time_s"] * 1e6).astype(np.int64),
                            s["acc_g"], s["gyro_dps"], s["mag_uT"])
    order = np.argsort(s["host_time_s"], kind="stable")
    for i in order:
        w.write_chunk(0, float(s["host_time_s"][i]), frames[i].tobytes())
    w.close()
    return path


def test_a_fit_whose_flexion_no_knee_reaches_is_not_published():
    """A solution's flexion outside possible_flexion_deg is refused live as process refuses it:
    here the range is set below the walk's 60 deg peak, so no fit passes; the event says why,
    once, and so does the end."""
    from gyromag.fusion.knee_schedule import CausalKneeSettings
    from gyromag.fusion.processor import ProcessorSettings

    sim = scenarios.generate("walk-park", seed=1, duration_s=25.0)
    st = ProcessorSettings(knee=CausalKneeSettings(possible_flexion_deg=(-60.0, 30.0)))
    _, (t, knee_deg), _, events = process_recording(_with_host_times(sim), settings=st)
    assert len(t) and not np.isfinite(knee_deg).any()
    rej = [e for e in events if e.kind == "knee-axis-rejected"]
    assert len(rej) == 1 and "outside a knee's -60 to 30" in rej[0].text, [e.text for e in rej]
    end = [e for e in events if e.kind == "knee-none"]
    assert len(end) == 1 and "outside a knee's" in end[0].text, [e.text for e in end]
    _, (t, knee_deg), _, _ = process_recording(_with_host_times(sim))
    assert np.isfinite(knee_deg).any()

"""The causal (live and replay) knee: published only when its solution can be trusted, never far
from the truth, never against a standing pose it has not seen."""
from __future__ import annotations

import numpy as np
import pytest

from acquire.sim import scenarios
from fusion.commands import process_recording
from fusion.exp2 import _with_host_times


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


def test_a_recording_that_starts_mid_walk_publishes_no_knee_and_says_why():
    sim = scenarios.generate("walk-park", seed=3, duration_s=40.0)
    s = _with_host_times(sim)
    s = s[s["device_time_s"] >= 12.0]  # the recording began 9 s into the walk: no standing pose
    _, (t, knee_deg), _, events = process_recording(s)
    assert len(t) and not np.isfinite(knee_deg).any()
    assert any(e.kind == "knee-no-standing-pose" for e in events)


def test_a_recording_without_gait_says_so_at_its_end():
    sim = scenarios.generate("walk-park", seed=3, duration_s=8.0)  # 3 s standing, 5 s of walking
    _, (t, knee_deg), _, events = process_recording(_with_host_times(sim))
    assert not np.isfinite(knee_deg).any()
    ev = [e for e in events if e.kind == "knee-none"]
    assert len(ev) == 1 and "s of gait" in ev[0].text and ev[0].level == "WARN"

"""The demo's scenario (acquire/sim/session.py): sensors turned in their planes, strapped on, walking."""
from __future__ import annotations

import numpy as np
from gyromag.acquire.samples import by_sensor
from gyromag.acquire.sim import scenarios
from gyromag.acquire.sim.rotations import qconj, qmul, qrot_inv
from gyromag.acquire.sim.session import SessionSettings, SessionTrajectory


def test_phases_follow_the_seed_session():
    sim = scenarios.generate("session", duration_s=60.0)
    names = [p.name for p in sim.phases]
    assert names == ["still", "planes-xy", "planes-yz", "planes-zx", "strap-on", "standing", "walking"]
    starts = [p.start_s for p in sim.phases]
    assert starts == sorted(starts) and starts[0] == 0.0
    planes = starts[4] - starts[1]
    assert 20.0 <= planes <= 30.0  # the issue: about 20-30 s in the three planes
    # each plane phase turns the sensors about the right body axis (z, x, y): that axis dominates the rate
    for sid in sim.sensor_ids:
        tr = sim.truth[sid]
        for k, axis in enumerate((2, 0, 1)):
            inside = (tr.t_s > starts[1 + k] + 1.0) & (tr.t_s < starts[2 + k] - 1.0)
            w = np.abs(tr.omega_dps[inside]).mean(axis=0)
            assert w.argmax() == axis and w[axis] > 60.0, (sid, k, w)


def test_rotation_rates_and_orientation_agree_across_the_phase_boundaries():
    traj = SessionTrajectory(duration_s=40.0)
    t = np.linspace(0.2, 39.0, 6000)
    t = np.sort(np.concatenate([t, [p.start_s + d for p in traj.phases()[1:] for d in (-0.01, 0.0, 0.01)]]))
    h = 1e-5
    for sid in (1, 2):
        d = qmul(qconj(traj.motion(sid, t - h).q), traj.motion(sid, t + h).q)
        w_fd = 2 * d[:, 1:] * np.sign(d[:, :1]) / (2 * h)
        assert np.abs(w_fd - traj.motion(sid, t).omega_body_rps).max() < 1e-4


def test_held_in_the_hand_the_acc_reads_gravity_and_the_walk_is_the_walk_scenarios():
    sim = scenarios.generate("session", noise=0.0, duration_s=40.0)
    t_walk = SessionSettings().walk_start_s
    for sid, s in by_sensor(sim.samples).items():
        tr = sim.truth[sid]
        held = tr.t_s < t_walk
        np.testing.assert_allclose(s["acc_g"][held], qrot_inv(tr.q_world_sensor[held], [0.0, 0.0, 1.0]), atol=1e-9)
        # tilted: turning in the XY plane is not a steady turn about the vertical
        xy = (tr.t_s > 2.0) & (tr.t_s < 7.0)
        assert np.ptp(s["acc_g"][xy, 0]) > 0.5
    walk = SessionTrajectory(duration_s=40.0).walk
    m = walk.motion(1, np.array([5.0, 9.0]))
    m_session = SessionTrajectory(duration_s=40.0).motion(1, np.array([5.0, 9.0]) + t_walk)
    np.testing.assert_allclose(m_session.q, m.q)
    np.testing.assert_allclose(m_session.pos_m, m.pos_m)


def test_knee_truth_starts_when_strapped_on():
    sim = scenarios.generate("session", duration_s=40.0)
    t_walk = SessionSettings().walk_start_s
    k = sim.knee
    assert np.isnan(k["knee_deg"][k["t_true_s"] < t_walk]).all()
    after = k["knee_deg"][k["t_true_s"] > t_walk + 4.0]
    assert np.isfinite(after).all() and after.max() > 50.0

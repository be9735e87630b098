"""The knee's axis fits by Levenberg-Marquardt on compiled normal equations (fusion/lm.py,
fusion/segment.py): the normal equations against the residuals and Jacobians they are summed
from, the solver against MINPACK (scipy.optimize.least_squares, which the fits used before), and
the fits on walks. Quaternions are scalar-first (w, x, y, z)."""
import numpy as np
import pytest
from gyromag.fusion import quat, segment
from gyromag.fusion.lm import LMSettings, levenberg_marquardt
from scipy.optimize import least_squares


def _normal_of(residual, jacobian):
    """normal(x) -> (1/2 |f|^2, J'J, J'f) from numpy residual and Jacobian functions."""
    def normal(x):
        f, J = residual(x), jacobian(x)
        return 0.5 * float(f @ f), J.T @ J, J.T @ f
    return normal


def test_lm_lands_where_minpack_does_on_a_curve_fit():
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 4.0, 200)
    y = 2.5 * np.exp(-1.3 * t) + 0.4 * np.sin(3.0 * t) + rng.normal(0, 0.02, t.shape)

    def f(x):
        return x[0] * np.exp(x[1] * t) + x[2] * np.sin(x[3] * t) - y

    def J(x):
        return np.stack([np.exp(x[1] * t), x[0] * t * np.exp(x[1] * t), np.sin(x[3] * t), x[2] * t * np.cos(x[3] * t)], 1)

    x0 = np.array([1.0, -0.5, 0.1, 2.8])
    ours, steps = levenberg_marquardt(_normal_of(f, J), x0)
    ref = least_squares(f, x0, jac=J, method="lm")
    assert 0 < steps < LMSettings().max_iter
    np.testing.assert_allclose(ours, ref.x, rtol=1e-6, atol=1e-8)
    assert f(ours) @ f(ours) <= ref.fun @ ref.fun * (1 + 1e-9)


def test_lm_stops_at_max_iter():
    x, steps = levenberg_marquardt(_normal_of(lambda x: np.array([x[0] ** 2 - 2.0, x[0] - 1.0]),
                                              lambda x: np.array([[2 * x[0]], [1.0]])), np.array([50.0]),
                                   LMSettings(max_iter=3))
    assert steps == 3 and x[0] < 50.0


def test_hinge_normal_equations_are_its_residuals_and_jacobian_with_the_prior_rows():
    rng = np.random.default_rng(1)
    w1, w2 = rng.normal(0, 2, (400, 3)), rng.normal(0, 2, (400, 3))
    p, u1, u2, k = rng.normal(size=4), rng.normal(size=3), rng.normal(size=3), 3.0
    A, g = np.empty((4, 4)), np.empty(4)
    F = segment._hinge_normal(w1, w2, u1, u2, k, p, A, g)
    rows = np.zeros((2, 4))
    for r, (u, c) in enumerate(((u1, 0), (u2, 2))):
        dth, dph = segment._unit_partials(p[c], p[c + 1])
        rows[r, c:c + 2] = k * (u @ dth), k * (u @ dph)
    J = np.vstack([segment.hinge_jacobian(p, w1, w2), rows])
    f = np.r_[segment.hinge_residual(p, w1, w2), k * (u1 @ segment._unit(p[0], p[1])), k * (u2 @ segment._unit(p[2], p[3]))]
    np.testing.assert_allclose(F, 0.5 * f @ f, rtol=1e-12)
    np.testing.assert_allclose(A, J.T @ J, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(g, J.T @ f, rtol=1e-11, atol=1e-11)


def test_refine_normal_equations_match_its_residuals_finite_differences():
    rng = np.random.default_rng(2)
    n = 300
    q1, q2 = quat.normalise(rng.normal(size=(n, 4))), quat.normalise(rng.normal(size=(n, 4)))
    R1, R2, d, p = quat.to_matrix(q1), quat.to_matrix(q2), rng.normal(size=n), rng.normal(size=5)

    def residual(p):
        a1 = np.einsum("nij,j->ni", R1, segment._unit(p[0], p[1]))
        a2 = np.einsum("nij,j->ni", R2, segment._unit(p[2], p[3]))
        c, s = np.cos(d + p[4]), np.sin(d + p[4])
        return (a1 - np.stack([c * a2[:, 0] - s * a2[:, 1], s * a2[:, 0] + c * a2[:, 1], a2[:, 2]], 1)).ravel()

    eps = 1e-6
    J = np.stack([(residual(p + eps * e) - residual(p - eps * e)) / (2 * eps) for e in np.eye(5)], 1)
    A, g = np.empty((5, 5)), np.empty(5)
    F = segment._refine_normal(R1, R2, np.cos(d), np.sin(d), p, A, g)
    f = residual(p)
    np.testing.assert_allclose(F, 0.5 * f @ f, rtol=1e-12)
    np.testing.assert_allclose(A, J.T @ J, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(g, J.T @ f, rtol=1e-7, atol=1e-6)


def test_gait_rows_are_numpys_bits():
    rng = np.random.default_rng(3)
    g1, g2 = rng.normal(0, 60, (4000, 3)), rng.normal(0, 60, (4000, 3)).astype(np.float32)
    g1[::97, 1] = np.nan
    g2[::89, 2] = np.inf
    w1, w2 = np.radians(g1), np.radians(np.asarray(g2, np.float64))
    ok = np.isfinite(w1).all(1) & np.isfinite(w2).all(1)
    ok &= np.maximum(np.linalg.norm(w1, axis=1), np.linalg.norm(w2, axis=1)) > np.radians(50.0)
    a1, a2 = segment._gait(g1, g2, 50.0)
    assert 0 < len(a1) < len(g1)
    assert a1.tobytes() == w1[ok].tobytes() and a2.tobytes() == w2[ok].tobytes()


def _walk_pairs(seed: int):
    """Thigh and shank gyro (deg/s) of a simulated walk, and each segment's long axis (its sensor's up)."""
    from gyromag.acquire.sim import scenarios

    sim = scenarios.generate("walk-park", seed=seed, duration_s=30.0)
    s = sim.samples
    g = {sid: s["gyro_dps"][s["sensor_id"] == sid].astype(np.float64) for sid in sim.sensor_ids}
    up = {sid: quat.rotate(quat.conj(sim.truth[sid].q_world_sensor[0]), np.array([0.0, 0.0, 1.0]))
          for sid in sim.sensor_ids}
    n = min(len(g[1]), len(g[2]))
    return g[1][:n], g[2][:n], up[1], up[2]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_hinge_fit_costs_no_more_than_minpacks_on_walks(seed):
    """The fit as it was (MINPACK from the same start, on the same rows): our minimum is at least
    as low, and on these walks the same one (within 0.05 deg: the residual is flat there, and
    the two stop at their step tolerances in different places)."""
    g1, g2, up1, up2 = _walk_pairs(seed)
    j1, j2, rms = segment.fit_hinge_axes(g1, g2, up1=up1, up2=up2)
    w1, w2 = segment._gait(g1, g2, 30.0)
    sel = np.linspace(0, len(w1) - 1, 3000).astype(np.int64) if len(w1) > 3000 else slice(None)
    w1, w2 = w1[sel], w2[sel]
    ups = [u / np.linalg.norm(u) for u in (up1, up2)]
    k = np.radians(30.0) * np.sqrt(len(w1))

    def f(p):
        return np.r_[segment.hinge_residual(p, w1, w2), k * (ups[0] @ segment._unit(p[0], p[1])),
                     k * (ups[1] @ segment._unit(p[2], p[3]))]

    def start(w, u):  # fit_hinge_axes' start: the dominant rotation axis, across the long axis
        v = np.linalg.svd(w, full_matrices=False)[2][0]
        v = v - (v @ u) * u
        return segment._angles(v / np.linalg.norm(v))

    ref = least_squares(f, np.r_[start(w1, ups[0]), start(w2, ups[1])], method="lm", max_nfev=200)
    p = np.r_[segment._angles(j1), segment._angles(j2)]
    assert f(p) @ f(p) <= ref.fun @ ref.fun * (1 + 1e-9)
    for ours, theirs in ((j1, segment._unit(*ref.x[:2])), (j2, segment._unit(*ref.x[2:]))):
        assert np.degrees(np.arccos(min(1.0, abs(ours @ theirs)))) < 0.05
    assert 0 < rms < 200

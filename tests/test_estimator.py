"""Tests of uwb_ibe.onboard.estimator (thesis section 3-1) against independent references.

* the UKF range update (3-5)-(3-9) against a brute-force unscented transform over all 2n sigma
  points of a full Cholesky factor of nP (no shortcut), with and without the bias profile;
* the unscented moments against Monte Carlo on a curved toy case;
* the EKF prediction (3-2) against the exact solution of the ODE, its Jacobian against finite
  differences of the mean propagation in the body-frame error convention, its Q against a Monte
  Carlo of averaged IMU noise;
* the barometer update (3-3) against the linear Kalman formula;
* a static-vehicle consistency run (convergence and NEES).
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from uwb_ibe.onboard.link import profiles_from_update
from uwb_ibe.onboard.estimator import EstimatorConfig, OnlineEstimator, unscented_range_update
from uwb_ibe.protocol.bias import BiasProfiles, PiecewiseLinear
from uwb_ibe.protocol.path import ReferencePath

G = np.array([0.0, 0.0, -9.81])


# ------------------------------------------------------------------ helpers (independent)


def hat(w):
    w = np.asarray(w, dtype=float)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_so3(phi):
    """exp([φ]×) by the matrix exponential (independent of uwb_ibe.protocol.rotation)."""
    return expm(hat(phi))


def log_so3(R):
    return Rotation.from_matrix(R).as_rotvec()


def make_path():
    th = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    wp = np.c_[3.0 * np.cos(th), 2.0 * np.sin(th), 1.5 + 0.3 * np.sin(2.0 * th)]
    return ReferencePath(wp)


@pytest.fixture(scope="module")
def path():
    return make_path()


ANCHORS = np.array([[-5.0, -4.0, 0.2], [5.0, -4.0, 3.0], [5.0, 4.0, 0.2],
                    [-5.0, 4.0, 3.0], [0.0, 0.0, 4.5], [0.0, 6.0, 0.5]])


def random_spd(rng, stds):
    """SPD covariance with the given standard deviations and random (correlated) structure."""
    n = len(stds)
    A = rng.normal(size=(n, n))
    C = A @ A.T + 0.3 * np.eye(n)
    d = np.sqrt(np.diag(C))
    C = C / np.outer(d, d)
    D = np.diag(stds)
    return D @ C @ D


STDS9 = [0.12, 0.08, 0.1, 0.2, 0.15, 0.1, 0.05, 0.04, 0.06]


def brute_force_ukf(x_pos, P, anchor, z, noise_var, bias_fn=None):
    """Unscented update (3-6)-(3-9) written out over all 2n sigma points.

    Sigma points x⁻ ± columns of L, nP = LLᵀ (numpy's Cholesky of the full matrix), weights
    1/(2n); b̄ and σ² evaluated at every sigma point's position. Returns a dict.
    """
    n = P.shape[0]
    L = np.linalg.cholesky(n * P)
    offsets = np.vstack([L.T, -L.T])  # (2n, n): x⁽ⁱ⁾ − x⁻
    pos = x_pos + offsets[:, :3]
    y = np.array([np.linalg.norm(anchor - q) for q in pos])
    var = np.zeros(2 * n)
    if bias_fn is not None:
        b, var = bias_fn(pos)
        y = y + b
    y_bar = y.sum() / (2 * n)                                                   # (3-6)
    P_y = ((y - y_bar) ** 2).sum() / (2 * n) + var.sum() / (2 * n) + noise_var  # (3-7)
    P_xy = (offsets * (y - y_bar)[:, None]).sum(0) / (2 * n)                    # (3-8)
    K = P_xy / P_y                                                              # (3-9)
    dx = K * (z - y_bar)
    P_post = P - np.outer(K, K) * P_y
    return dict(dx=dx, P_post=P_post, innovation=z - y_bar, P_y=P_y, y_bar=y_bar, P_xy=P_xy)


def smooth_bias(pos):
    pos = np.atleast_2d(pos)
    x, y, zz = pos[:, 0], pos[:, 1], pos[:, 2]
    mean = 0.1 * np.sin(1.3 * x) + 0.05 * y * zz + 0.02
    var = 0.004 + 0.003 * np.cos(x + 2.0 * y) ** 2 + 0.001 * zz ** 2
    return mean, var


def pwl_reference(theta, length, eta):
    """Periodic piecewise-linear profile by np.interp (independent of uwb_ibe.protocol.bias)."""
    n = theta.shape[0]
    knots = np.arange(n + 1) * length / n
    return np.interp(np.mod(eta, length), knots, np.append(theta, theta[0]))


# ------------------------------------------------------------------ 1. UKF vs brute force


@pytest.mark.parametrize("n", [3, 6, 9])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("with_bias", [False, True])
@pytest.mark.slow
def test_ukf_matches_brute_force(n, seed, with_bias):
    rng = np.random.default_rng(100 + seed)
    P = random_spd(rng, STDS9[:n])
    x_pos = rng.uniform(-2.0, 2.0, 3) + np.array([0.0, 0.0, 1.5])
    anchor = ANCHORS[seed]
    z = np.linalg.norm(anchor - x_pos) + rng.normal(0.0, 0.1)
    noise_var = 0.05 ** 2
    calls = []

    def bias_at(pts):
        calls.append(np.array(pts, copy=True))
        return smooth_bias(pts)

    fn = bias_at if with_bias else None
    dx, P_post, innov, P_y = unscented_range_update(x_pos, P, anchor, z, noise_var, fn)
    ref = brute_force_ukf(x_pos, P, anchor, z, noise_var, smooth_bias if with_bias else None)
    np.testing.assert_allclose(innov, ref["innovation"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(P_y, ref["P_y"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(dx, ref["dx"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P_post, ref["P_post"], rtol=1e-10, atol=1e-12)
    if with_bias:
        assert len(calls) == 1 and calls[0].ndim == 2 and calls[0].shape[1] == 3
        # the bias really changes the result (the test is sensitive to it)
        plain = brute_force_ukf(x_pos, P, anchor, z, noise_var)
        assert abs(plain["innovation"] - ref["innovation"]) > 1e-3
        assert ref["P_y"] - plain["P_y"] > 1e-3


def _estimator_with_bias(path, rng, use_mean=True):
    eta0 = 0.3 * path.length
    p0 = path.position(eta0)[0] + np.array([0.05, -0.04, 0.03])
    R0 = exp_so3([0.1, -0.2, 0.7])
    est = OnlineEstimator(path, ANCHORS, EstimatorConfig(), position=p0,
                          velocity=np.array([0.5, 0.2, -0.1]), attitude=R0)
    est.P = random_spd(rng, [0.1, 0.08, 0.07, 0.2, 0.15, 0.1, 0.05, 0.04, 0.06])
    nb = 10
    theta_mean = rng.uniform(-0.2, 0.3, (len(ANCHORS), nb))
    theta_var = rng.uniform(0.002, 0.03, (len(ANCHORS), nb))
    # the vehicle applies a variance-only θ (F-3) as the runner does: profiles_from_update zeroes
    # the mean profile of a framework that does not apply it
    body = {"parametrization": "piecewise_linear", "n_basis": nb, "theta_mean": theta_mean, "theta_var": theta_var}
    est.bias = profiles_from_update(body, path.length, ("mean", "variance") if use_mean else ("variance",))
    return est, theta_mean, theta_var


def _reference_bias_fn(path, theta_mean, theta_var, anchor, use_mean):
    def fn(pts):
        eta = path.closest(pts).eta  # global search + exact Newton step on the spline
        mean = pwl_reference(theta_mean[anchor], path.length, eta)
        var = pwl_reference(theta_var[anchor], path.length, eta)
        return (mean if use_mean else np.zeros_like(mean)), var
    return fn


@pytest.mark.parametrize("use_mean", [True, False])
def test_online_update_range_matches_brute_force(path, use_mean):
    """OnlineEstimator.update_range with BiasProfiles vs the brute force (η of every sigma point
    by the path's global closest-point search, profiles by np.interp). Test 7 is the
    use_mean=False case: b̄ ignored, σ² still inflating P_y."""
    rng = np.random.default_rng(7)
    est, tm, tv = _estimator_with_bias(path, rng, use_mean)
    true_p = est.p + np.array([0.03, 0.02, -0.05])
    noise_var = est.config.uwb_std ** 2
    for step in range(2 * len(ANCHORS)):
        a = step % len(ANCHORS)
        z = np.linalg.norm(ANCHORS[a] - true_p) + 0.1 + rng.normal(0.0, 0.05)
        p0, v0, R0, P0 = est.p.copy(), est.v.copy(), est.R.copy(), est.P.copy()
        ref = brute_force_ukf(p0, P0, ANCHORS[a], z, noise_var,
                              _reference_bias_fn(path, tm, tv, a, use_mean))
        innov = est.update_range(a, z)
        # η differs between the estimator's local search and the global one by far below 1 mm
        # (times the profile slope < 0.3 m/m): measured ≲5e-9 m on ȳ and ≲2e-10 on P, so the
        # tolerances are 5e-8 and 1e-9.
        np.testing.assert_allclose(innov, ref["innovation"], rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.p, p0 + ref["dx"][:3], rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.v, v0 + ref["dx"][3:6], rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.R, R0 @ exp_so3(ref["dx"][6:9]), rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.P, ref["P_post"], rtol=0, atol=1e-9)
        if step == 0:
            # sensitivity: both the mean and the variance of the profile matter here
            plain = brute_force_ukf(p0, P0, ANCHORS[a], z, noise_var)
            assert abs(plain["P_y"] - ref["P_y"]) > 1e-3
            if use_mean:
                assert abs(plain["innovation"] - ref["innovation"]) > 1e-2
            else:
                np.testing.assert_allclose(ref["innovation"], plain["innovation"], atol=1e-12)
                # σ² inflates P_y, hence a smaller gain
                assert np.linalg.norm(ref["dx"]) < np.linalg.norm(plain["dx"])


def test_online_update_range_without_bias(path):
    rng = np.random.default_rng(8)
    est, _, _ = _estimator_with_bias(path, rng)
    est.bias = None
    p0, P0 = est.p.copy(), est.P.copy()
    z = np.linalg.norm(ANCHORS[2] - p0) + 0.07
    innov = est.update_range(2, z)
    ref = brute_force_ukf(p0, P0, ANCHORS[2], z, est.config.uwb_std ** 2)
    np.testing.assert_allclose(innov, ref["innovation"], atol=1e-10)
    np.testing.assert_allclose(est.p, p0 + ref["dx"][:3], atol=1e-10)
    np.testing.assert_allclose(est.P, ref["P_post"], atol=1e-12)


# ------------------------------------------------------------------ 2. UKF vs Monte Carlo


def test_unscented_moments_match_monte_carlo():
    """Curved toy case: position std ~0.3 m, anchor 2 m away, velocity correlated with position.

    The range's curvature shifts its mean by tr-terms/(2d) ≈ 36 mm relative to ‖a − p̄‖ (what a
    linearised update would predict). The symmetric 2n-point set reproduces the first two
    moments of the prior exactly, so ȳ is exact to second order; the error comes from 4th-order
    terms, for which the points at √n·σ (√6·0.3 ≈ 0.73 m) over-weight the tails: ȳ within 3 mm,
    P_y within 8 % (it is ~4 % high here), P_xy within 5 % of its largest entry. The Monte
    Carlo itself (400k samples) is good to ~0.5 mm on the mean and ~0.3 % on the covariances.
    """
    rng = np.random.default_rng(2024)
    Ppp = np.array([[0.09, 0.02, 0.0], [0.02, 0.09, 0.01], [0.0, 0.01, 0.06]])
    C = np.array([[0.5, 0.1, 0.0], [0.0, 0.4, 0.0], [0.1, 0.0, 0.3]])
    P = np.zeros((6, 6))
    P[:3, :3] = Ppp
    P[3:, :3] = C @ Ppp
    P[:3, 3:] = Ppp @ C.T
    P[3:, 3:] = C @ Ppp @ C.T + np.diag([0.02, 0.03, 0.02])
    x_pos = np.array([0.0, 0.0, 1.0])
    u = np.array([2.0, 0.3, -0.4])
    anchor = x_pos + 2.0 * u / np.linalg.norm(u)
    noise_var = 0.05 ** 2
    z = 2.1
    dx, _, innov, P_y = unscented_range_update(x_pos, P, anchor, z, noise_var)
    y_bar = z - innov
    P_xy = dx / innov * P_y

    N = 400_000
    X = rng.multivariate_normal(np.r_[x_pos, np.zeros(3)], P, size=N)
    y = np.linalg.norm(anchor - X[:, :3], axis=1)
    y_mc = y.mean()
    Py_mc = y.var() + noise_var
    Pxy_mc = ((X - X.mean(0)) * (y - y_mc)[:, None]).mean(0)

    assert abs(y_bar - 2.0) > 0.03  # the curvature matters on this problem
    assert abs(y_bar - y_mc) < 3e-3
    assert abs(P_y - Py_mc) < 0.08 * Py_mc
    np.testing.assert_allclose(P_xy, Pxy_mc, rtol=0, atol=0.05 * np.abs(Pxy_mc).max())


# ------------------------------------------------------------------ 3. prediction vs exact ODE


def _run_predict(p0, v0, R0, f, w, dt, steps, path):
    est = OnlineEstimator(path, ANCHORS, EstimatorConfig(), position=p0, velocity=v0, attitude=R0)
    for _ in range(steps):
        est.predict(f, w, dt)
    return est


def test_one_gravity_for_the_simulator_the_estimator_and_the_map():
    """A hovering vehicle: the simulator's accelerometer reads +|g| up, the estimator fed that
    reading stays still, and the offboard MAP's IMU model (5-7) explains it with zero residual
    for a trajectory at rest. A different gravity in any one of the three breaks this."""
    import torch

    from uwb_ibe.offboard.map_problem import _imu_residual
    from uwb_ibe.sim.quadcopter import Quadcopter

    quad = Quadcopter(0.001, 0.05, 0.03, 0.0, np.zeros(3))
    forces, rates = quad.step(quad.thrust, np.zeros(3), 5)
    f = np.asarray(forces)[-1]
    np.testing.assert_allclose(f, -G, atol=1e-12)
    np.testing.assert_allclose(quad.v, 0.0, atol=1e-12)
    est = OnlineEstimator(ReferencePath(np.array([[0, 0, 1], [4, 0, 1], [4, 3, 1], [0, 3, 1.0]])), ANCHORS,
                          position=np.zeros(3))
    for _ in range(200):
        est.predict(f, np.zeros(3), 0.005)
    np.testing.assert_allclose(est.v, 0.0, atol=1e-12)
    np.testing.assert_allclose(est.p, 0.0, atol=1e-12)
    w = torch.tensor([1 / 6, 4 / 6, 1 / 6, 0.0], dtype=torch.float64)
    cq = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 4, dtype=torch.float64)
    res = _imu_residual(torch.zeros(4, 3, dtype=torch.float64), cq, w, torch.zeros(4, dtype=torch.float64),
                        torch.zeros(4, dtype=torch.float64), torch.tensor(f), torch.zeros(3, dtype=torch.float64),
                        1.0, 1.0)
    np.testing.assert_allclose(res.numpy(), 0.0, atol=1e-12)


def test_predict_exact_for_zero_rate(path):
    p0 = np.array([1.0, -0.5, 1.2])
    v0 = np.array([0.3, 0.8, -0.2])
    R0 = exp_so3([0.2, -0.4, 1.1])
    f = np.array([0.7, -1.2, 10.3])
    T, steps = 1.0, 200
    est = _run_predict(p0, v0, R0, f, np.zeros(3), T / steps, steps, path)
    a = R0 @ f + G
    np.testing.assert_allclose(est.v, v0 + a * T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.p, p0 + v0 * T + 0.5 * a * T * T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.R, R0, rtol=0, atol=1e-14)


def _exact_solution(p0, v0, R0, f, w, T):
    W = hat(w)

    def rhs(_, s):
        R = s[6:].reshape(3, 3)
        return np.concatenate([s[3:6], R @ f + G, (R @ W).ravel()])

    sol = solve_ivp(rhs, (0.0, T), np.concatenate([p0, v0, R0.ravel()]), method="DOP853",
                    rtol=1e-11, atol=1e-12)
    s = sol.y[:, -1]
    return s[:3], s[3:6], s[6:].reshape(3, 3)


def test_predict_tracks_exact_solution_with_rotation(path):
    """Constant body rate ω and body specific force f: the attitude is exact (exponential map);
    p, v carry the first-order error of holding R at the start of each step: |e_v| ≤
    ½ dt T |ω||f| (≈ 1.6 cm/s here; measured 0.77 cm/s), |e_p| ≤ ½ dt T² |ω||f|; halving dt
    halves them."""
    p0 = np.array([1.0, -0.5, 1.2])
    v0 = np.array([0.3, 0.8, -0.2])
    R0 = exp_so3([0.2, -0.4, 1.1])
    f = np.array([0.7, -1.2, 10.3])
    w = np.array([0.3, -0.2, 0.5])
    T = 1.0
    p_ex, v_ex, R_ex = _exact_solution(p0, v0, R0, f, w, T)
    np.testing.assert_allclose(R_ex, R0 @ exp_so3(w * T), atol=1e-9)  # reference sanity
    bound_v = 0.5 * (T / 200) * T * np.linalg.norm(w) * np.linalg.norm(f)
    errs = []
    for steps in (200, 400):
        est = _run_predict(p0, v0, R0, f, w, T / steps, steps, path)
        np.testing.assert_allclose(est.R, R0 @ exp_so3(w * T), rtol=0, atol=1e-12)
        ep = np.linalg.norm(est.p - p_ex)
        ev = np.linalg.norm(est.v - v_ex)
        errs.append((ep, ev))
    (ep1, ev1), (ep2, ev2) = errs
    assert ev1 <= bound_v and ep1 <= bound_v * T
    assert ev1 > 0.1 * bound_v  # the discretisation error is really there (and measured)
    assert 1.8 < ev1 / ev2 < 2.2 and 1.8 < ep1 / ep2 < 2.2  # first order in dt


# ------------------------------------------------------------------ 4. covariance propagation


def _propagate_mean(path_, state, f, w, dt, err):
    p, v, R = state
    est = OnlineEstimator(path_, ANCHORS, EstimatorConfig(), position=p + err[:3],
                          velocity=v + err[3:6], attitude=R @ exp_so3(err[6:9]), eta=0.0)
    est.predict(f, w, dt)
    return est.p, est.v, est.R


def _fd_jacobian(path_, state, f, w, dt, h=1e-6):
    p_n, v_n, R_n = _propagate_mean(path_, state, f, w, dt, np.zeros(9))
    F = np.zeros((9, 9))
    for j in range(9):
        cols = []
        for s in (+1, -1):
            e = np.zeros(9)
            e[j] = s * h
            p, v, R = _propagate_mean(path_, state, f, w, dt, e)
            cols.append(np.concatenate([p - p_n, v - v_n, log_so3(R_n.T @ R)]))
        F[:, j] = (cols[0] - cols[1]) / (2 * h)
    return F


def _q_reference(cfg, dt):
    qa = cfg.accel_std ** 2 / cfg.imu_samples_per_step
    qg = cfg.gyro_std ** 2 / cfg.imu_samples_per_step
    Gm = np.zeros((9, 6))
    Gm[0:3, 0:3] = 0.5 * dt * dt * np.eye(3)
    Gm[3:6, 0:3] = dt * np.eye(3)
    Gm[6:9, 3:6] = dt * np.eye(3)
    return Gm @ np.diag([qa] * 3 + [qg] * 3) @ Gm.T


def test_covariance_propagation_matches_finite_difference_jacobian(path):
    rng = np.random.default_rng(11)
    cfg = EstimatorConfig()
    est = OnlineEstimator(path, ANCHORS, cfg, position=np.array([1.0, 0.5, 1.4]),
                          velocity=np.array([0.6, -0.3, 0.1]), attitude=exp_so3([0.3, 0.2, -0.8]))
    est.P = random_spd(rng, STDS9)
    # several steps with changing dt / inputs (exercises any caching of F and Q)
    for dt, f, w in [(0.005, [0.8, -0.5, 9.5], [0.3, -0.7, 0.4]),
                     (0.004, [-1.5, 2.0, 8.0], [-1.0, 0.2, 2.0]),
                     (0.005, [0.1, 0.3, 11.0], [0.0, 0.5, -0.3]),
                     (0.005, [2.0, -1.0, 9.0], [1.5, 1.0, 0.1])]:
        f, w = np.array(f), np.array(w)
        state = (est.p.copy(), est.v.copy(), est.R.copy())
        P0 = est.P.copy()
        F = _fd_jacobian(path, state, f, w, dt)
        est.predict(f, w, dt)
        expected = F @ P0 @ F.T + _q_reference(cfg, dt)
        scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
        np.testing.assert_allclose(est.P / scale, expected / scale, rtol=0, atol=1e-6)
        # the state itself equals the nominal propagation
        p_n, v_n, R_n = _propagate_mean(path, state, f, w, dt, np.zeros(9))
        np.testing.assert_allclose(est.p, p_n, atol=1e-14)
        np.testing.assert_allclose(est.R, R_n, atol=1e-14)


def test_the_gyro_bias_state_propagates_as_its_finite_difference_jacobian(path):
    """With a gyro-bias state (n = 12): F of (δp, δv, δ) against central differences of the
    nominal step in (δp, δv, δ, δb_g), b_g entering as gyro − b_g; δ's column of δb_g is −dt I to
    first order (the exact −dt J_r(ω dt) differs by ~½|ω|dt relative); b_g is constant over the
    step; P_out = F P Fᵀ + Q with Q's bias block the walk's dt·σ_w² I."""
    rng = np.random.default_rng(12)
    cfg = EstimatorConfig(gyro_bias_std=0.01, gyro_bias_walk=0.002)
    est = OnlineEstimator(path, ANCHORS, cfg, position=np.array([1.0, 0.5, 1.4]),
                          velocity=np.array([0.6, -0.3, 0.1]), attitude=exp_so3([0.3, 0.2, -0.8]))
    assert est.P.shape == (12, 12) and np.allclose(np.diag(est.P)[9:], 0.01 ** 2)
    est.gyro_bias = np.array([0.02, -0.01, 0.03])
    est.P = random_spd(rng, np.r_[STDS9, [0.01] * 3])
    dt, f, w = 0.005, np.array([0.8, -0.5, 9.5]), np.array([0.3, -0.7, 0.4])
    state = (est.p.copy(), est.v.copy(), est.R.copy(), est.gyro_bias.copy())

    def step(err):
        p, v, R, b = state
        e = OnlineEstimator(path, ANCHORS, cfg, position=p + err[:3], velocity=v + err[3:6],
                            attitude=R @ exp_so3(err[6:9]), eta=0.0)
        e.gyro_bias = b + err[9:12]
        e.predict(f, w, dt)
        return e

    nominal = step(np.zeros(12))
    F_fd = np.zeros((12, 12))
    h = 1e-6
    for j in range(12):
        cols = []
        for sgn in (+1, -1):
            err = np.zeros(12)
            err[j] = sgn * h
            e = step(err)
            cols.append(np.concatenate([e.p - nominal.p, e.v - nominal.v, log_so3(nominal.R.T @ e.R),
                                        e.gyro_bias - nominal.gyro_bias]))
        F_fd[:, j] = (cols[0] - cols[1]) / (2 * h)
    P0 = est.P.copy()
    est.predict(f, w, dt)
    F = est._F
    np.testing.assert_allclose(F[:9, :9], F_fd[:9, :9], atol=1e-7)
    np.testing.assert_allclose(F[6:9, 9:12], F_fd[6:9, 9:12], atol=np.linalg.norm(w - state[3]) * dt * dt)
    np.testing.assert_allclose(F_fd[6:9, 9:12], -dt * np.eye(3), atol=0.01 * dt)
    np.testing.assert_allclose(F_fd[:6, 9:12], 0.0, atol=1e-9)   # p and v use the attitude before the step
    np.testing.assert_allclose(F[9:12], F_fd[9:12], atol=1e-12)  # b_g is constant over the step
    Q = np.zeros((12, 12))
    Q[:9, :9] = _q_reference(cfg, dt)
    Q[9:, 9:] = dt * 0.002 ** 2 * np.eye(3)
    np.testing.assert_allclose(est.P, F @ P0 @ F.T + Q, rtol=0, atol=1e-15)
    np.testing.assert_allclose(est.R, nominal.R, atol=1e-15)


def test_a_range_update_corrects_the_gyro_bias_through_its_correlation(path):
    """The unscented update with n = 12 moves b_g by K[9:12] · innovation, K = P_xy / P_y: a
    bias correlated with the position gets its share, as the linear Kalman gain says (the range
    model depends on the position only, so brute force over the 24 sigma points is the UKF's)."""
    rng = np.random.default_rng(4)
    cfg = EstimatorConfig(gyro_bias_std=0.01)
    est = OnlineEstimator(path, ANCHORS, cfg, position=np.array([1.0, 0.5, 1.4]))
    est.P = random_spd(rng, np.r_[STDS9, [0.01] * 3])
    P0, p0, b0 = est.P.copy(), est.p.copy(), est.gyro_bias.copy()
    z = np.linalg.norm(ANCHORS[2] - p0) + 0.07
    innovation = est.update_range(2, z)
    n = 12
    L = np.linalg.cholesky(n * P0)
    pts = np.concatenate([L.T, -L.T])   # (2n, n) offsets
    y = np.linalg.norm(ANCHORS[2] - (p0 + pts[:, :3]), axis=1)
    y_bar = y.mean()
    P_y = ((y - y_bar) ** 2).mean() + cfg.uwb_std ** 2
    P_xy = (pts * (y - y_bar)[:, None]).mean(0)
    K = P_xy / P_y
    np.testing.assert_allclose(innovation, z - y_bar, atol=1e-12)
    np.testing.assert_allclose(est.gyro_bias, b0 + K[9:12] * (z - y_bar), atol=1e-14)
    np.testing.assert_allclose(est.P, P0 - np.outer(K, K) * P_y, atol=1e-14)


@pytest.mark.slow
def test_process_noise_matches_monte_carlo_of_averaged_imu_noise(path):
    """Q of one step against Monte Carlo: 5 iid IMU samples N(0, σ²) per axis averaged, pushed
    through the step; the resulting error-state covariance (e.g. var δv = σ²/5 · dt²)."""
    rng = np.random.default_rng(5)
    cfg = EstimatorConfig()
    dt = 0.005
    p, v, R = np.array([1.0, 0.5, 1.4]), np.array([0.6, -0.3, 0.1]), exp_so3([0.3, 0.2, -0.8])
    f, w = np.array([0.8, -0.5, 9.5]), np.array([0.3, -0.7, 0.4])
    est = OnlineEstimator(path, ANCHORS, cfg, position=p, velocity=v, attitude=R)
    est.P = np.zeros((9, 9))
    est.predict(f, w, dt)
    Q_code = est.P.copy()
    p_n, v_n, R_n = est.p.copy(), est.v.copy(), est.R.copy()

    N, m = 20000, cfg.imu_samples_per_step
    acc_noise = rng.normal(0.0, cfg.accel_std, (N, m, 3)).mean(1)
    gyr_noise = rng.normal(0.0, cfg.gyro_std, (N, m, 3)).mean(1)
    errs = np.empty((N, 9))
    for i in range(N):
        est.p, est.v, est.R = p, v, R
        est.predict(f + acc_noise[i], w + gyr_noise[i], dt)
        errs[i, :3] = est.p - p_n
        errs[i, 3:6] = est.v - v_n
        errs[i, 6:] = log_so3(R_n.T @ est.R)
    C = errs.T @ errs / N
    d = np.diag(Q_code)
    se = np.sqrt((np.outer(d, d) + Q_code ** 2) / N)
    assert np.all(np.abs(C - Q_code) <= 5 * se)
    # the closed form (appendix C values per sample, averaged over 5 samples)
    np.testing.assert_allclose(Q_code, _q_reference(cfg, dt), rtol=1e-12, atol=0)
    np.testing.assert_allclose(Q_code[3, 3], cfg.accel_std ** 2 / 5 * dt ** 2, rtol=1e-12)


# ------------------------------------------------------------------ 5. barometer


def test_baro_update_matches_linear_kalman(path):
    rng = np.random.default_rng(3)
    cfg = EstimatorConfig()
    p0, v0, R0 = np.array([1.0, 0.5, 1.4]), np.array([0.6, -0.3, 0.1]), exp_so3([0.3, 0.2, -0.8])
    est = OnlineEstimator(path, ANCHORS, cfg, position=p0, velocity=v0, attitude=R0)
    P0 = random_spd(rng, STDS9)
    est.P = P0.copy()
    est.baro_offset = 0.37
    altitude = 1.9
    est.update_baro(altitude)
    H = np.zeros((1, 9))
    H[0, 2] = 1.0
    S = (H @ P0 @ H.T)[0, 0] + cfg.baro_std ** 2
    K = (P0 @ H.T)[:, 0] / S
    dx = K * (altitude - 0.37 - p0[2])
    P_post = (np.eye(9) - np.outer(K, H[0])) @ P0
    np.testing.assert_allclose(est.p, p0 + dx[:3], atol=1e-14)
    np.testing.assert_allclose(est.v, v0 + dx[3:6], atol=1e-14)
    np.testing.assert_allclose(est.R, R0 @ exp_so3(dx[6:9]), atol=1e-13)
    np.testing.assert_allclose(est.P, P_post, atol=1e-14)
    # Joseph form agrees for the optimal gain (symmetric, SPD result)
    IKH = np.eye(9) - np.outer(K, H[0])
    joseph = IKH @ P0 @ IKH.T + np.outer(K, K) * cfg.baro_std ** 2
    np.testing.assert_allclose(est.P, joseph, atol=1e-13)


# ------------------------------------------------------------------ 6. consistency


def test_static_vehicle_converges_and_is_consistent(path):
    """Static vehicle at a fixed point, level (R = I): the IMU reads (0, 0, 9.81) and 0 plus the
    noise the filter assumes (σ per sample, 5 samples averaged; the truth must follow the
    filter's model for NEES to be meaningful), 6 anchors in turn with σ = 5 cm range noise.
    After 2000 steps the position is within 3 cm and the mean position NEES of the last 1000
    steps lies within [0.3, 3] × 3."""
    rng = np.random.default_rng(1)
    cfg = EstimatorConfig(accel_std=0.3, gyro_std=0.02)
    p_true = np.array([1.0, 0.5, 1.4])
    est = OnlineEstimator(path, ANCHORS, cfg,
                          position=p_true + rng.normal(0.0, cfg.initial_position_std, 3))
    sa = cfg.accel_std / np.sqrt(cfg.imu_samples_per_step)
    sg = cfg.gyro_std / np.sqrt(cfg.imu_samples_per_step)
    dt, steps = 0.005, 2000
    nees = np.empty(steps)
    for k in range(steps):
        est.predict(np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, sa, 3), rng.normal(0.0, sg, 3), dt)
        a = k % len(ANCHORS)
        est.update_range(a, np.linalg.norm(ANCHORS[a] - p_true) + rng.normal(0.0, cfg.uwb_std))
        e = est.p - p_true
        nees[k] = e @ np.linalg.solve(est.P[:3, :3], e)
    assert np.linalg.norm(est.p - p_true) < 0.03
    assert 0.9 <= nees[-1000:].mean() <= 9.0
    assert np.all(np.linalg.eigvalsh(est.P) > 0)


@pytest.mark.parametrize("diag", [[-1e-4, 1e-2, 1e-2], [1e-2, 0.0, 1e-2], [1e-2, 1e-2, np.nan]])
def test_range_update_refuses_a_covariance_that_is_not_positive_definite(diag):
    """The hand-written 3×3 Cholesky raises a clear LinAlgError (a negative pivot would otherwise
    turn the update complex), and agrees with numpy's Cholesky on when to refuse."""
    P = np.diag(diag + [1e-2] * 6)
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        unscented_range_update(np.zeros(3), P, np.array([3.0, 0.0, 1.0]), 3.2, 0.05 ** 2)
    if np.all(np.isfinite(diag)):  # numpy's Cholesky refuses the same blocks (NaN it passes through)
        with pytest.raises(np.linalg.LinAlgError):
            np.linalg.cholesky(9 * P[:3, :3])
    # a correlated but positive definite block is accepted
    A = np.array([[1.0, 0.99, 0.0], [0.99, 1.0, 0.0], [0.0, 0.0, 1.0]]) * 1e-2
    P_ok = np.eye(9) * 1e-2
    P_ok[:3, :3] = A
    dx, *_ = unscented_range_update(np.zeros(3), P_ok, np.array([3.0, 0.0, 1.0]), 3.2, 0.05 ** 2)
    assert np.all(np.isfinite(dx))

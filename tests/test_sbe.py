"""Tests of uwb_ibe.onboard.sbe, the Sequential Bias Estimator of chapter 4 (4-1)–(4-5).

References are independent of the module: the range update against brute-force unscented
updates of the FULL augmented state written here from filterpy's SimplexSigmaPoints (all n + 1
points, and a product set whose s-marginal is the marginal simplex), with the bias by an explicit
Fourier formula; the prediction against F̃ P̃ F̃ᵀ + Q̃ with F built from its formula (scipy's expm)
and OnlineEstimator; the barometer update against the linear Kalman formula; hover runs against
the true bias; the profiles against uwb_ibe.protocol.bias.Fourier and the explicit series.
"""

import math

import numpy as np
import pytest
from filterpy.kalman import SimplexSigmaPoints
from scipy.linalg import expm

from uwb_ibe.onboard.estimator import EstimatorConfig, OnlineEstimator
from uwb_ibe.onboard.sbe import SBE_FRAMEWORKS, SequentialBiasEstimator, make_sbe, simplex_marginal_set
from uwb_ibe.protocol.bias import BiasProfiles, Fourier
from uwb_ibe.protocol.path import ReferencePath

ANCHORS = np.array([[-5.0, -4.0, 0.2], [5.0, -4.0, 3.0], [5.0, 4.0, 0.2], [-5.0, 4.0, 3.0],
                    [0.0, 0.0, 4.5], [0.0, 6.0, 0.5], [0.0, -6.0, 2.0]])


@pytest.fixture(scope="module")
def path():
    th = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    return ReferencePath(np.c_[3.0 * np.cos(th), 2.0 * np.sin(th), 1.5 + 0.3 * np.sin(2.0 * th)])


def hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def fourier_reference(theta, length, eta):
    """b̄(η) = θ₀ + Σ_c θ_{2c−1} sin(2πcη/L) + θ_{2c} cos(2πcη/L) (2-12), written out.
    theta (..., N_b), eta (M,) → (..., M)."""
    theta = np.asarray(theta, dtype=float)
    eta = np.asarray(eta, dtype=float)
    out = theta[..., :1] * np.ones_like(eta)
    for c in range(1, (theta.shape[-1] - 1) // 2 + 1):
        ph = 2.0 * np.pi * c * eta / length
        out = out + theta[..., 2 * c - 1: 2 * c] * np.sin(ph) + theta[..., 2 * c: 2 * c + 1] * np.cos(ph)
    return out


def random_spd(rng, stds):
    n = len(stds)
    A = rng.normal(size=(n, n))
    C = A @ A.T + 0.5 * np.eye(n)
    d = np.sqrt(np.diag(C))
    return (C / np.outer(d, d)) * np.outer(stds, stds)


def upper_sqrt(M):
    """Upper-triangular S with S Sᵀ = M (J chol(J M J) J, J the reversal), checked."""
    S = np.linalg.cholesky(M[::-1, ::-1])[::-1, ::-1]
    assert np.allclose(np.tril(S, -1), 0.0) and np.allclose(S @ S.T, M, rtol=1e-12, atol=1e-15)
    return S


def random_sbe(path, rng, nb, mode="augmented", n_anchors=7):
    anchors = ANCHORS[:n_anchors]
    est = SequentialBiasEstimator(path, anchors, n_basis=nb, sigma_points=mode)
    n = est.n_states
    eta0 = rng.uniform(0.0, path.length)
    est.p = path.position(eta0)[0] + rng.normal(0.0, 0.05, 3)
    est.v = rng.normal(0.0, 0.5, 3)
    est.eta = float(path.closest(est.p).eta[0])
    est.theta[:] = rng.normal(0.0, 0.1, n - 9)
    est.P = random_spd(rng, np.r_[[0.06, 0.05, 0.04], [0.1] * 3, [0.03] * 3, rng.uniform(0.01, 0.05, n - 9)])
    return est


def measurement(est, path, a, xs):
    """h of full augmented states xs (m, n): ‖p_a − p‖ + b̄(η(p), θ_a), η by the path's closest
    point (the estimator's window ±1 m around its η), b̄ by the explicit series."""
    nb = est.n_basis
    pos = xs[:, :3]
    th = xs[:, 9 + a * nb: 9 + (a + 1) * nb]
    eta = path.closest(pos, eta_guess=est.eta, window=1.0).eta
    L = path.length
    b = np.array([fourier_reference(th[i], L, eta[i:i + 1])[0] for i in range(len(eta))])
    return np.linalg.norm(est.anchors[a] - pos, axis=1) + b


def ukf_from_points(x_mean, X, w, y, P, z, noise_var):
    """(4-3)–(4-5) and (3-9) over explicit full-state sigma points X (m, n), weights w (m,)."""
    y_bar = w @ y
    P_y = w @ (y - y_bar) ** 2 + noise_var
    P_xy = ((X - x_mean) * (w * (y - y_bar))[:, None]).sum(0)
    K = P_xy / P_y
    return dict(dx=K * (z - y_bar), P_post=P - np.outer(K, K) * P_y, innovation=z - y_bar, P_y=P_y, P_xy=P_xy)


def s_permutation(est, a):
    n, nb = est.n_states, est.n_basis
    s = np.r_[0:3, 9 + a * nb: 9 + (a + 1) * nb]
    r = np.setdiff1d(np.arange(n), s)
    return np.r_[r, s], len(s)


def brute_force_augmented(est, path, a, z):
    """The thesis's n + 1 simplex on the FULL augmented state (filterpy SimplexSigmaPoints, all
    n + 1 points), square root: the upper-triangular factor of P̃ with the state ordered (r, s)."""
    n = est.n_states
    x = np.r_[est.p, est.v, np.zeros(3), est.theta]
    perm, _ = s_permutation(est, a)
    sp = SimplexSigmaPoints(n, sqrt_method=lambda M: upper_sqrt(M).T)  # filterpy: x + Uᵀ I
    Xp = sp.sigma_points(x[perm], est.P[np.ix_(perm, perm)])
    X = np.empty_like(Xp)
    X[:, perm] = Xp
    assert X.shape == (n + 1, n) and np.allclose(sp.Wm, 1.0 / (n + 1))
    return ukf_from_points(x, X, sp.Wm, measurement(est, path, a, X), est.P, z, est.uwb_noise ** 2)


def brute_force_marginal(est, path, a, z):
    """Full-state unscented update over the product set x̄ + S [±√(n−k) e_i ; ζ_j] (S upper
    factor of P̃ ordered (r, s), ζ_j the k + 1 unit simplex points of filterpy), weights
    1/(2(n−k)(k+1)): a sigma set of N(x̄, P̃) whose s-parts are the marginal simplex points."""
    n = est.n_states
    x = np.r_[est.p, est.v, np.zeros(3), est.theta]
    perm, k = s_permutation(est, a)
    S = upper_sqrt(est.P[np.ix_(perm, perm)])
    zeta = SimplexSigmaPoints(k).sigma_points(np.zeros(k), np.eye(k))  # (k + 1, k)
    zs = []
    for j in range(k + 1):
        for i in range(n - k):
            for sgn in (1.0, -1.0):
                zr = np.zeros(n - k)
                zr[i] = sgn * math.sqrt(n - k)
                zs.append(np.r_[zr, zeta[j]])
    Zf = np.array(zs)
    w = np.full(len(zs), 1.0 / len(zs))
    assert np.allclose(w @ Zf, 0.0, atol=1e-12) and np.allclose((Zf * w[:, None]).T @ Zf, np.eye(n), atol=1e-10)
    Xp = x[perm] + Zf @ S.T
    X = np.empty_like(Xp)
    X[:, perm] = Xp
    return ukf_from_points(x, X, w, measurement(est, path, a, X), est.P, z, est.uwb_noise ** 2)


def run_update(est, a, z):
    """est.update_range with the applied correction dx captured; returns (innovation, dx, prior)."""
    prior = dict(p=est.p.copy(), v=est.v.copy(), R=est.R.copy(), theta=est.theta.copy(), P=est.P.copy())
    captured = []
    orig = est._apply
    est._apply = lambda dx: (captured.append(np.array(dx, copy=True)), orig(dx))
    try:
        innov = est.update_range(a, z)
    finally:
        del est._apply
    return innov, (captured[0] if captured else None), prior


# ------------------------------------------------------------------ 1. range update vs brute force


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("mode,brute", [("augmented", brute_force_augmented), ("marginal", brute_force_marginal)])
@pytest.mark.parametrize("nb,seed", [(1, 0), (3, 1), (11, 2), (11, 3)])
@pytest.mark.slow
def test_range_update_equals_full_state_brute_force(path, mode, brute, nb, seed, compiled, monkeypatch):
    """The compiled update and the numpy reference, each against the brute force."""
    monkeypatch.setattr(SequentialBiasEstimator, "compiled", compiled)
    rng = np.random.default_rng(10 + seed)
    est = random_sbe(path, rng, nb, mode)
    a = int(rng.integers(0, len(ANCHORS)))
    z = float(np.linalg.norm(ANCHORS[a] - est.p)) + est.theta[a * nb] + rng.normal(0.0, 0.1)
    ref = brute(est, path, a, z)
    innov, dx, prior = run_update(est, a, z)
    assert dx is not None and dx.shape == (est.n_states,)
    np.testing.assert_allclose(innov, ref["innovation"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(est.last_innovation_var, ref["P_y"], rtol=1e-10)
    np.testing.assert_allclose(dx, ref["dx"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(est.P, ref["P_post"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.p, prior["p"] + ref["dx"][:3], atol=1e-10)
    np.testing.assert_allclose(est.theta, prior["theta"] + ref["dx"][9:], atol=1e-10)
    np.testing.assert_allclose(est.R, prior["R"] @ expm(hat(ref["dx"][6:9])), atol=1e-10)
    # the update touches every component (v, δ and the other anchors' θ through P̃_rs)
    assert np.all(np.abs(ref["P_xy"][3:9]) > 0) and np.abs(ref["dx"][9:]).max() > 1e-5


def test_sigma_set_choice_matters(path):
    """Sensitivity of the brute-force comparison: the other sigma set, and the n + 1 simplex with
    filterpy's default (lower) square root in the natural state order, give different updates."""
    rng = np.random.default_rng(5)
    est = random_sbe(path, rng, 11)
    a = 3
    z = float(np.linalg.norm(ANCHORS[a] - est.p)) + 0.2
    aug = brute_force_augmented(est, path, a, z)
    mar = brute_force_marginal(est, path, a, z)
    n = est.n_states
    x = np.r_[est.p, est.v, np.zeros(3), est.theta]
    sp = SimplexSigmaPoints(n)
    X = sp.sigma_points(x, est.P)
    default = ukf_from_points(x, X, sp.Wm, measurement(est, path, a, X), est.P, z, est.uwb_noise ** 2)
    scale = np.abs(aug["dx"]).max()
    assert np.abs(aug["dx"] - mar["dx"]).max() > 1e-4 * scale
    assert np.abs(aug["dx"] - default["dx"]).max() > 1e-3 * scale


@pytest.mark.parametrize("mode", ["augmented", "marginal"])
def test_simplex_marginal_set_moments(mode):
    for n, k in [(16, 4), (30, 6), (86, 14)]:
        Z, w = simplex_marginal_set(n, k, mode)
        assert Z.shape == (k, k + 1) and w.shape == (k + 1,)
        np.testing.assert_allclose(w.sum(), 1.0, atol=1e-14)
        np.testing.assert_allclose(Z @ w, 0.0, atol=1e-12)
        np.testing.assert_allclose((Z * w) @ Z.T, np.eye(k), atol=1e-10)
    with pytest.raises(ValueError):
        simplex_marginal_set(10, 3, "cubature")


# ------------------------------------------------------------------ 2. prediction (3-2), (4-1)


def test_prediction_augmented_block_structure(path):
    rng = np.random.default_rng(21)
    est = random_sbe(path, rng, 11)
    est.R = expm(hat([0.2, -0.1, 0.6]))
    est.bias_process_std = 3e-4
    base = OnlineEstimator(path, ANCHORS, est.config, position=est.p, velocity=est.v, attitude=est.R)
    base.P = est.P[:9, :9].copy()
    P0, th0, R0 = est.P.copy(), est.theta.copy(), est.R.copy()
    acc, gyro, dt = np.array([0.4, -0.3, 9.6]), np.array([0.3, -0.2, 0.5]), 0.005
    est.predict(acc, gyro, dt)
    base.predict(acc, gyro, dt)
    np.testing.assert_array_equal(est.theta, th0)  # θ̇ = ν: mean unchanged
    np.testing.assert_allclose(est.P[:9, :9], base.P, rtol=0, atol=1e-15)
    np.testing.assert_allclose(est.p, base.p, atol=1e-15)
    np.testing.assert_allclose(est.v, base.v, atol=1e-15)
    np.testing.assert_allclose(est.R, base.R, atol=1e-15)
    # full F̃ P̃ F̃ᵀ + Q̃ with F from its formula (body-frame attitude error)
    F = np.eye(9)
    F[0:3, 3:6] = dt * np.eye(3)
    F[0:3, 6:9] = -0.5 * dt * dt * R0 @ hat(acc)
    F[3:6, 6:9] = -dt * R0 @ hat(acc)
    F[6:9, 6:9] = expm(-hat(gyro * dt))
    q = OnlineEstimator(path, ANCHORS, est.config, position=est.p)
    q.P = np.zeros((9, 9))
    q.predict(acc, gyro, dt)  # Q alone
    n = est.n_states
    Ft = np.eye(n)
    Ft[:9, :9] = F
    Qt = np.zeros((n, n))
    Qt[:9, :9] = q.P
    Qt[9:, 9:] = np.eye(n - 9) * 3e-4 ** 2
    np.testing.assert_allclose(est.P, Ft @ P0 @ Ft.T + Qt, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.diag(est.P)[9:] - np.diag(P0)[9:], 3e-4 ** 2, rtol=1e-9)
    np.testing.assert_allclose(est.P[9:, 9:] - np.diag(np.diag(est.P)[9:]),
                               P0[9:, 9:] - np.diag(np.diag(P0)[9:]), atol=0)
    assert np.abs(est.P[:9, 9:] - P0[:9, 9:]).max() > 1e-6  # the cross block did change


def test_barometer_update_on_augmented_state(path):
    rng = np.random.default_rng(22)
    est = random_sbe(path, rng, 3)
    P0, p0, th0 = est.P.copy(), est.p.copy(), est.theta.copy()
    est.baro_offset = 0.2
    alt = p0[2] + 0.2 + 0.3
    est.update_baro(alt)
    H = np.zeros(est.n_states)
    H[2] = 1.0
    S = H @ P0 @ H + est.config.baro_std ** 2
    K = P0 @ H / S
    dx = K * (alt - 0.2 - p0[2])
    np.testing.assert_allclose(est.p, p0 + dx[:3], atol=1e-14)
    np.testing.assert_allclose(est.theta, th0 + dx[9:], atol=1e-14)
    np.testing.assert_allclose(est.P, P0 - np.outer(K, H @ P0), atol=1e-15)
    assert np.abs(dx[9:]).max() > 1e-5


# ------------------------------------------------------------------ 3. static hover


def _hover(path, est, p_true, bias, steps, rng):
    acc, gyro = np.array([0.0, 0.0, 9.81]), np.zeros(3)
    A = est.anchors.shape[0]
    for i in range(steps):
        est.predict(acc, gyro, 0.005)
        a = i % A
        est.update_range(a, float(np.linalg.norm(est.anchors[a] - p_true)) + bias[a] + rng.normal(0.0, 0.05))


@pytest.mark.parametrize("mode", ["augmented", "marginal"])
def test_hover_learns_constant_bias_of_one_anchor(path, mode):
    """N_b = 1, six anchors, anchor 2 biased by +0.3 m, ranges with noise 0.05 m, 3000 updates.

    From one hover point the biases are not observable together with the position (six ranges,
    nine unknowns), so the position must be known: an ideal IMU (σ_acc 1e-3) and P0(p) = 1 cm²
    pin it. θ0 = 0 with P̃0 = 0.5² (the thesis's 0.001² would keep θ within ~2 cm of 0 over
    3000 updates) and Σbias = 0. Each anchor gets 500 ranges: noise alone gives ≈ 2 mm; the
    position prior leaks ≈ 1 cm into θ; the tolerance is 3 posterior standard deviations of the
    filter itself, and that σ must be below 1.5 cm (so the test asserts something).
    """
    anchors = ANCHORS[:6]
    p_true = path.position(2.0)[0]
    bias = np.zeros(6)
    bias[2] = 0.3
    cfg = EstimatorConfig(accel_std=1e-3, gyro_std=1e-4, initial_position_std=0.01,
                          initial_velocity_std=1e-3, initial_attitude_std=0.01)
    est = SequentialBiasEstimator(path, anchors, cfg, position=p_true, n_basis=1, initial_bias_std=0.5,
                                  bias_process_std=0.0, sigma_points=mode)
    _hover(path, est, p_true, bias, 3000, np.random.default_rng(3))
    sd = np.sqrt(np.diag(est.P)[9:])
    assert np.all(sd < 0.015)
    assert abs(est.theta_mean[2, 0] - 0.3) < 3.0 * sd[2]
    others = np.delete(est.theta, 2)
    assert np.all(np.abs(others) < 3.0 * np.delete(sd, 2))
    assert np.linalg.norm(est.p - p_true) < 0.02


def test_hover_free_position_explains_ranges(path):
    """With the default IMU noise the split between position and biases is set by the priors
    (unobservable from one point), but the observable combinations — every anchor's predicted
    range ‖p_a − p̂‖ + θ̂_a — must match the truth ‖p_a − p‖ + b_a (noise over 500 ranges per
    anchor ≈ 2 mm; 1 cm tolerance)."""
    anchors = ANCHORS[:6]
    p_true = path.position(2.0)[0]
    bias = np.zeros(6)
    bias[2] = 0.3
    est = SequentialBiasEstimator(path, anchors, position=p_true + np.array([0.05, -0.05, 0.02]), n_basis=1,
                                  initial_bias_std=0.5, bias_process_std=0.0)
    _hover(path, est, p_true, bias, 3000, np.random.default_rng(4))
    pred = np.linalg.norm(anchors - est.p, axis=1) + est.theta
    truth = np.linalg.norm(anchors - p_true, axis=1) + bias
    np.testing.assert_allclose(pred, truth, atol=0.01)
    assert est.theta[2] > 0.15  # most of the bias is attributed to the right anchor


# ------------------------------------------------------------------ 4. Mahalanobis gate (F-4, [18])


def test_mahalanobis_gate_rejects_outlier_accepts_normal(path):
    p_true = path.position(5.0)[0]
    est = make_sbe("sbe-const-md", path, ANCHORS, EstimatorConfig(), p_true)
    assert est.mahalanobis_gate == 3.0 and est.n_basis == 1
    _hover(path, est, p_true, np.zeros(len(ANCHORS)), 700, np.random.default_rng(6))
    assert est.n_rejected <= 3  # 3σ gate on LOS ranges: rare rejections only
    a = 4
    r_true = float(np.linalg.norm(ANCHORS[a] - p_true))
    n_rej = est.n_rejected
    innov, dx, prior = run_update(est, a, r_true + 1.0)
    assert math.isnan(innov) and dx is None and est.last_rejected
    assert est.n_rejected == n_rej + 1
    assert abs(est.last_innovation - 1.0) < 0.1
    assert est.last_innovation ** 2 > 9.0 * est.last_innovation_var
    np.testing.assert_array_equal(est.p, prior["p"])
    np.testing.assert_array_equal(est.theta, prior["theta"])
    np.testing.assert_array_equal(est.P, prior["P"])
    # the rejected call left the state alone and reported ȳ and P̃_y: probe the gate's edge
    y_bar = r_true + 1.0 - est.last_innovation
    sd = math.sqrt(est.last_innovation_var)
    innov, dx, _ = run_update(est, a, y_bar + 3.05 * sd)
    assert math.isnan(innov) and dx is None
    np.testing.assert_allclose(est.last_innovation, 3.05 * sd, rtol=1e-9)
    innov, dx, prior = run_update(est, a, y_bar + 2.95 * sd)
    assert math.isfinite(innov) and not est.last_rejected and dx is not None
    np.testing.assert_allclose(innov, 2.95 * sd, rtol=1e-9)
    assert np.abs(est.p - prior["p"]).max() > 1e-5
    innov, dx, prior = run_update(est, a, r_true + 0.05)
    assert math.isfinite(innov) and not est.last_rejected and dx is not None
    # without the gate the same outlier is fused
    plain = make_sbe("sbe-const", path, ANCHORS, EstimatorConfig(), p_true)
    assert plain.mahalanobis_gate is None
    assert math.isfinite(plain.update_range(a, r_true + 1.0)) and not plain.last_rejected


# ------------------------------------------------------------------ 5. readout and factory


def test_profiles_and_theta_view(path):
    rng = np.random.default_rng(8)
    est = SequentialBiasEstimator(path, ANCHORS, n_basis=11)
    assert est.theta_mean.shape == (7, 11) and est.P.shape == (86, 86)
    est.theta[:] = rng.normal(0.0, 0.1, 77)
    est.theta_mean[3, 0] = 0.25  # a view of the state
    assert est.theta[3 * 11] == 0.25
    prof = est.profiles()
    assert isinstance(prof, BiasProfiles) and prof.n_anchors == 7
    assert prof.parametrization == Fourier(11, path.length)
    eta = rng.uniform(0.0, path.length, 50)
    for a in range(7):
        np.testing.assert_allclose(prof.mean(a, eta), Fourier(11, path.length).evaluate(eta, est.theta_mean[a]),
                                   atol=1e-14)
        np.testing.assert_allclose(prof.mean(a, eta), fourier_reference(est.theta_mean[a], path.length, eta),
                                   atol=1e-12)
        np.testing.assert_array_equal(prof.variance(a, eta), 0.0)
    snapshot = prof.theta_mean.copy()
    est.theta += 1.0
    np.testing.assert_array_equal(prof.theta_mean, snapshot)  # a copy, not a view


def test_make_sbe_frameworks(path):
    p0 = path.position(1.0)[0]
    expect = {"sbe": (11, None), "sbe-3": (3, None), "sbe-const": (1, None), "sbe-const-md": (1, 3.0)}
    assert set(SBE_FRAMEWORKS) == set(expect)
    for name, (nb, gate) in expect.items():
        est = make_sbe(name, path, ANCHORS, EstimatorConfig(), p0)
        assert est.n_basis == nb and est.mahalanobis_gate == gate
        assert est.P.shape == (9 + 7 * nb,) * 2
        np.testing.assert_allclose(np.diag(est.P)[9:], 0.001 ** 2)
        assert est.uwb_noise == 0.08 and est.bias_process_std == 4e-6
        np.testing.assert_array_equal(est.p, p0)
        np.testing.assert_array_equal(est.theta, 0.0)
    assert make_sbe("sbe", path, ANCHORS, None, p0, initial_bias_std=0.01).initial_bias_std == 0.01
    with pytest.raises(ValueError):
        make_sbe("ribe", path, ANCHORS, None, p0)
    with pytest.raises(ValueError):
        SequentialBiasEstimator(path, ANCHORS, n_basis=4)  # Fourier needs an odd N_b


@pytest.mark.parametrize("mode", ["augmented", "marginal"])
@pytest.mark.parametrize("nb, gate", [(1, None), (1, 3.0), (3, None), (11, None), (11, 2.0)])
@pytest.mark.slow
def test_compiled_steps_follow_the_numpy_reference(path, mode, nb, gate):
    """200 steps of predict, barometer and range updates (some gated) from the same random state,
    compiled and numpy (``compiled = False``): the same states to rounding, the same rejections."""
    rng = np.random.default_rng(40 + nb)
    ests = []
    for compiled in (True, False):
        est = random_sbe(path, np.random.default_rng(7), nb, mode)
        est.mahalanobis_gate = gate
        est.compiled = compiled
        ests.append(est)
    rejected = 0
    for step in range(200):
        acc, gyro = rng.normal(0.0, 1.0, 3) + [0.0, 0.0, 9.81], rng.normal(0.0, 0.2, 3)
        a = int(rng.integers(0, len(ANCHORS)))
        z = float(np.linalg.norm(ANCHORS[a] - ests[0].p)) + rng.normal(0.0, 0.3) * (4.0 if step % 17 == 0 else 1.0)
        altitude = float(ests[0].p[2]) + rng.normal(0.0, 0.1)
        out = []
        for est in ests:
            est.predict(acc, gyro, 0.005)
            if step % 4 == 0:
                est.update_baro(altitude)
            out.append(est.update_range(a, z))
            est.eta = float(path.track(est.p, est.eta)[0])
        c, r = ests
        assert (math.isnan(out[0]) and math.isnan(out[1])) or abs(out[0] - out[1]) < 1e-9
        rejected += int(c.last_rejected)
        assert c.last_rejected == r.last_rejected and c.n_range_updates == r.n_range_updates
        for key in ("p", "v", "R", "theta", "P"):
            np.testing.assert_allclose(getattr(c, key), getattr(r, key), rtol=1e-9, atol=1e-12, err_msg=key)
    assert (rejected > 0) == (gate is not None)

"""The onboard update of a TDOA range difference z = ‖p − p_B‖ − ‖p − p_A‖ + b_B(η) − b_A(η) + ν.

Checked against a UKF written out over all 2n sigma points (brute force), its predicted mean
and variance against Monte Carlo over the state and the bias model, its cross-covariance
against the finite-difference gradient of the measurement model, the compiled period against
the Python update, and the invariance of the vehicle's estimate to a bias profile common to
every anchor (TDOA's gauge).
"""
from __future__ import annotations

import numpy as np
import pytest

from tests.test_estimator import (ANCHORS, _estimator_with_bias, exp_so3, make_path, pwl_reference, random_spd)
from uwb_ibe.onboard.estimator import OnlineEstimator, EstimatorConfig, online_difference_update, unscented_range_update
from uwb_ibe.onboard.link import profiles_from_update
from uwb_ibe.protocol.ranging import model_distance, model_gradient, zero_mean_gauge


@pytest.fixture(scope="module")
def path():
    return make_path()


def brute_force_difference_ukf(x_pos, P, anchor_b, anchor_a, z, noise_var, bias_fn=None):
    """(3-6)–(3-9) over all 2n sigma points (numpy's Cholesky of n P), with the measurement
    ‖p_B − x⁽ⁱ⁾‖ − ‖p_A − x⁽ⁱ⁾‖ (+ the difference's b̄ and σ² of ``bias_fn`` at each point)."""
    n = P.shape[0]
    L = np.linalg.cholesky(n * P)
    offsets = np.vstack([L.T, -L.T])
    pos = x_pos + offsets[:, :3]
    y = np.linalg.norm(anchor_b - pos, axis=1) - np.linalg.norm(anchor_a - pos, axis=1)
    var = np.zeros(2 * n)
    if bias_fn is not None:
        b, var = bias_fn(pos)
        y = y + b
    y_bar = y.mean()
    P_y = ((y - y_bar) ** 2).mean() + var.mean() + noise_var
    P_xy = (offsets * (y - y_bar)[:, None]).mean(0)
    K = P_xy / P_y
    return dict(dx=K * (z - y_bar), P_post=P - np.outer(K, K) * P_y, innovation=z - y_bar, P_y=P_y, P_xy=P_xy)


def _difference_bias_fn(path, theta_mean, theta_var, b, a):
    def fn(pts):
        eta = path.closest(pts).eta  # the global closest-point search, not the estimator's local one
        mean = pwl_reference(theta_mean[b], path.length, eta) - pwl_reference(theta_mean[a], path.length, eta)
        var = pwl_reference(theta_var[b], path.length, eta) + pwl_reference(theta_var[a], path.length, eta)
        return mean, var
    return fn


def test_difference_update_matches_the_brute_force_ukf(path):
    rng = np.random.default_rng(28)
    est, tm, tv = _estimator_with_bias(path, rng)
    true_p = est.p + np.array([0.04, -0.03, 0.05])
    noise_var = est.config.uwb_std ** 2
    pairs = [(1, 0), (2, 1), (0, 3), (5, 2), (4, 1), (3, 5)]
    for b, a in pairs:
        z = float(model_distance(ANCHORS, [b], [a], true_p[None])[0]) + 0.08 + rng.normal(0.0, 0.05)
        p0, v0, R0, P0 = est.p.copy(), est.v.copy(), est.R.copy(), est.P.copy()
        ref = brute_force_difference_ukf(p0, P0, ANCHORS[b], ANCHORS[a], z, noise_var,
                                         _difference_bias_fn(path, tm, tv, b, a))
        innov = est.update_range(b, z, a)
        np.testing.assert_allclose(innov, ref["innovation"], rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.p, p0 + ref["dx"][:3], rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.v, v0 + ref["dx"][3:6], rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.R, R0 @ exp_so3(ref["dx"][6:9]), rtol=0, atol=5e-8)
        np.testing.assert_allclose(est.P, ref["P_post"], rtol=0, atol=1e-9)
    # sensitivity: the reference anchor's bias and distance matter (a TWR update of B differs)
    twr = brute_force_difference_ukf(p0, P0, ANCHORS[b], ANCHORS[a] * 0 + 1e6, z, noise_var)
    assert abs(twr["innovation"] - ref["innovation"]) > 0.1


def test_difference_update_without_bias_matches_the_brute_force(path):
    rng = np.random.default_rng(3)
    est, _, _ = _estimator_with_bias(path, rng)
    est.bias = None
    p0, P0 = est.p.copy(), est.P.copy()
    z = float(model_distance(ANCHORS, [4], [2], p0[None] + 0.05)[0])
    innov = est.update_range(4, z, 2)
    ref = brute_force_difference_ukf(p0, P0, ANCHORS[4], ANCHORS[2], z, est.config.uwb_std ** 2)
    np.testing.assert_allclose(innov, ref["innovation"], atol=1e-10)
    np.testing.assert_allclose(est.p, p0 + ref["dx"][:3], atol=1e-10)
    np.testing.assert_allclose(est.P, ref["P_post"], atol=1e-12)


def test_predicted_moments_match_monte_carlo_over_the_state_and_the_bias_model():
    """ȳ and P_y of the update against Monte Carlo of z = h(p) + b_B + b_A-part + ν, p ~ N(x, P),
    the anchors' biases independent normals whose mean and variance vary with the position.
    Position std ~0.1 m: the unscented moments are then exact to far below the Monte Carlo's own
    error (400k samples: ~0.3 mm on the mean, ~0.5 % on the variance)."""
    rng = np.random.default_rng(2026)
    P = random_spd(rng, [0.1, 0.08, 0.09, 0.2, 0.1, 0.1])
    x_pos = np.array([0.5, -0.3, 1.4])
    b, a = 1, 2
    noise_var = 0.04 ** 2

    def moments(pos):  # per anchor: b̄ and σ² smooth in the position
        mb = 0.15 + 0.1 * np.sin(pos[:, 0])
        ma = -0.05 + 0.08 * pos[:, 1]
        vb = 0.01 + 0.005 * np.cos(pos[:, 2]) ** 2
        va = 0.004 + 0.002 * pos[:, 0] ** 2
        return mb, ma, vb, va

    def bias_at(pts):
        mb, ma, vb, va = moments(pts)
        return mb - ma, vb + va

    z = 0.3
    dx, _, innov, P_y = unscented_range_update(x_pos, P, ANCHORS[b], z, noise_var, bias_at, ANCHORS[a])
    y_bar = z - innov
    X = rng.multivariate_normal(np.r_[x_pos, np.zeros(3)], P, size=400_000)
    pos = X[:, :3]
    mb, ma, vb, va = moments(pos)
    y = (np.linalg.norm(pos - ANCHORS[b], axis=1) - np.linalg.norm(pos - ANCHORS[a], axis=1)
         + rng.normal(mb, np.sqrt(vb)) - rng.normal(ma, np.sqrt(va)) + rng.normal(0.0, np.sqrt(noise_var), len(pos)))
    assert abs(y_bar - y.mean()) < 1.5e-3
    assert abs(P_y - y.var()) < 0.02 * y.var()
    # the bias model matters at this size: without it the moments are off by far more
    plain = unscented_range_update(x_pos, P, ANCHORS[b], z, noise_var, None, ANCHORS[a])
    assert abs((z - plain[2]) - y.mean()) > 0.1 and abs(plain[3] - y.var()) > 0.2 * y.var()


def test_cross_covariance_is_the_finite_difference_gradient_for_a_small_covariance():
    """For a small P the unscented P_xy = K P_y tends to P[:, :3] ∇h with h the measurement model
    (distance difference + b̄_B − b̄_A); ∇h by central finite differences of h, and, without the
    bias, the analytic ``model_gradient``."""
    rng = np.random.default_rng(5)
    P = random_spd(rng, [1e-3] * 3 + [2e-3] * 3)
    x_pos = np.array([0.3, 0.7, 1.2])
    b, a = 3, 0

    def mean_at(pts):
        pts = np.atleast_2d(pts)
        return 0.2 * np.sin(2.0 * pts[:, 0]) * np.cos(pts[:, 1]) - 0.1 * pts[:, 2] ** 2

    def h(p):
        return float(model_distance(ANCHORS, [b], [a], p[None])[0] + mean_at(p)[0])

    grad = np.array([(h(x_pos + e) - h(x_pos - e)) / 2e-6 for e in np.eye(3) * 1e-6])
    dx, _, innov, P_y = unscented_range_update(x_pos, P, ANCHORS[b], 1.0, 1e-4,
                                               lambda pts: (mean_at(pts), np.zeros(len(pts))), ANCHORS[a])
    P_xy = dx / innov * P_y
    np.testing.assert_allclose(P_xy, P[:, :3] @ grad, rtol=1e-3, atol=1e-9)
    dx0, _, innov0, P_y0 = unscented_range_update(x_pos, P, ANCHORS[b], 1.0, 1e-4, None, ANCHORS[a])
    np.testing.assert_allclose(dx0 / innov0 * P_y0, P[:, :3] @ model_gradient(ANCHORS, [b], [a], x_pos[None])[0],
                               rtol=1e-3, atol=1e-9)


def _compiled_step(est, b, a, z, path):
    arrays = est.compiled_arrays(0.005, path.compiled_tables())
    ok, innovation = online_difference_update(arrays, b, a, z)
    assert ok
    return arrays, innovation


def test_the_compiled_difference_update_equals_the_python_one(path):
    rng = np.random.default_rng(11)
    for with_bias in (True, False):
        est, _, _ = _estimator_with_bias(path, rng)
        if not with_bias:
            est.bias = None
        z = float(model_distance(ANCHORS, [2], [5], est.p[None] + 0.03)[0]) + 0.05
        arrays, innovation = _compiled_step(est, 2, 5, z, path)
        want = est.update_range(2, z, 5)
        np.testing.assert_allclose(innovation, want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(arrays.p, est.p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(arrays.R, est.R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(arrays.P, est.P, rtol=0, atol=1e-14)


def test_the_estimate_is_invariant_to_a_bias_profile_common_to_every_anchor(path):
    """θ and θ + 1cᵀ (any common profile c) give the same update of a difference: the gauge
    ``zero_mean_gauge`` fixes is invisible to the vehicle. A two-way range does see c."""
    rng = np.random.default_rng(12)
    nb = 10
    theta_mean = rng.uniform(-0.2, 0.3, (len(ANCHORS), nb))
    theta_var = rng.uniform(0.002, 0.03, (len(ANCHORS), nb))
    common = rng.uniform(-0.5, 0.5, nb)
    results = []
    for tm in (theta_mean, theta_mean + common, zero_mean_gauge(theta_mean)):
        est = OnlineEstimator(path, ANCHORS, EstimatorConfig(), position=path.position(2.0)[0] + 0.02)
        est.P = random_spd(np.random.default_rng(1), [0.1, 0.08, 0.07, 0.2, 0.15, 0.1, 0.05, 0.04, 0.06])
        est.bias = profiles_from_update({"parametrization": "piecewise_linear", "n_basis": nb, "theta_mean": tm,
                                         "theta_var": theta_var}, path.length, ("mean", "variance"))
        innovations = [est.update_range(b, 0.4, a) for b, a in ((1, 0), (3, 2), (5, 4))]
        twr = OnlineEstimator(path, ANCHORS, EstimatorConfig(), position=est.p.copy())
        twr.bias = est.bias
        results.append((np.array(innovations), est.p.copy(), est.P.copy(), twr.update_range(1, 3.0)))
    for innovations, p, P, _ in results[1:]:
        np.testing.assert_allclose(innovations, results[0][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(p, results[0][1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(P, results[0][2], rtol=0, atol=1e-14)
    assert abs(results[1][3] - results[0][3]) > 1e-3  # the common part is in a two-way range


def test_the_robust_update_of_a_difference_weighs_an_outlier_down(path):
    """The Geman–McClure update of a difference: an innovation within its std is taken almost as
    the plain UKF takes it, an outlier of 2 m nearly ignored (the plain update moves p by far more)."""
    from uwb_ibe.onboard.robust import RobustEstimator

    rng = np.random.default_rng(13)
    est, _, _ = _estimator_with_bias(path, rng)
    p0 = est.p.copy()
    plain = OnlineEstimator(path, ANCHORS, EstimatorConfig(), position=p0, attitude=est.R.copy())
    plain.P, plain.bias = est.P.copy(), est.bias
    robust = RobustEstimator(path, ANCHORS, EstimatorConfig(), position=p0, attitude=est.R.copy(), recovery_window=None)
    robust.P, robust.bias = est.P.copy(), est.bias
    z = float(model_distance(ANCHORS, [1], [0], p0[None])[0])
    for outlier in (0.0, 2.0):
        for e in (plain, robust):
            e.p, e.P = p0.copy(), est.P.copy()
        plain.update_range(1, z + outlier, 0)
        robust.update_range(1, z + outlier, 0)
        moved_plain, moved_robust = np.linalg.norm(plain.p - p0), np.linalg.norm(robust.p - p0)
        if outlier == 0.0:
            assert robust.last_weight > 0.8 and abs(moved_robust - moved_plain) < 0.3 * moved_plain + 1e-6
        else:
            assert robust.last_weight < 0.05 and moved_robust < 0.1 * moved_plain

"""Tests of uwb_ibe.onboard.robust: the Geman–McClure M-estimation (IRLS) range update.

References: the weight, influence and cost functions against their formulas and finite
differences; the update against an IRLS written here over a brute-force 2n-point UKF (full
Cholesky factor, every iteration re-run from the prior with Σuwb/w, the residual normalised by
the brute-force UKF's own innovation std √P_y); the plain OnlineEstimator for small residuals,
for residuals large against σ_uwb but small against an uncertain state's innovation std, for
gross outliers and (bit for bit) for the recovery's un-weighted updates; the recovery's
trigger (the share of rejections in a full window) on crafted sequences of rejected and
accepted ranges; an estimate lost by 2 m with a small covariance where one anchor still
agrees, under the windowed rule, the rule of consecutive rejections and none, with and without
a hover IMU; a static hover with one biased anchor.
"""

import math

import numpy as np
import pytest

from uwb_ibe.onboard.estimator import EstimatorConfig, OnlineEstimator
from uwb_ibe.onboard.robust import (RECOVERY_SHARE, RECOVERY_WINDOW, RobustEstimator, geman_mcclure_psi, geman_mcclure_rho,
                            geman_mcclure_weight, make_robust)
from uwb_ibe.protocol.path import ReferencePath

ANCHORS = np.array([[-5.0, -4.0, 0.2], [5.0, -4.0, 3.0], [5.0, 4.0, 0.2], [-5.0, 4.0, 3.0],
                    [0.0, 0.0, 4.5], [0.0, 6.0, 0.5], [0.0, -6.0, 2.0]])


@pytest.fixture(scope="module")
def path():
    th = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    return ReferencePath(np.c_[3.0 * np.cos(th), 2.0 * np.sin(th), 1.5 + 0.3 * np.sin(2.0 * th)])


def random_spd(rng, stds):
    n = len(stds)
    A = rng.normal(size=(n, n))
    C = A @ A.T + 0.5 * np.eye(n)
    d = np.sqrt(np.diag(C))
    return (C / np.outer(d, d)) * np.outer(stds, stds)


def brute_ukf(p, P, anchor, z, noise_var, with_py=False):
    """2n sigma points p ± columns of chol(nP), weights 1/(2n) (3-5)–(3-9). Returns dx, P_post
    (and P_y with ``with_py``)."""
    n = P.shape[0]
    L = np.linalg.cholesky(n * P)
    off = np.vstack([L.T, -L.T])
    y = np.linalg.norm(anchor - (p + off[:, :3]), axis=1)
    yb = y.mean()
    Py = ((y - yb) ** 2).mean() + noise_var
    Pxy = (off * (y - yb)[:, None]).mean(0)
    K = Pxy / Py
    if with_py:
        return K * (z - yb), P - np.outer(K, K) * Py, Py
    return K * (z - yb), P - np.outer(K, K) * Py


def innovation_std(p, P, anchor, sigma):
    """√P_y of the prior (the brute-force UKF's, with Σuwb = σ²), m."""
    return math.sqrt(brute_ukf(p, P, anchor, 0.0, sigma ** 2, with_py=True)[2])


def irls_reference(p, P, anchor, z, sigma, c, iterations):
    """IRLS from the prior: w_j from the residual at x_j (x₀ = prior) in units of the prior's
    innovation std, x_{j+1} = UKF(prior, σ²/w_j)."""
    s = innovation_std(p, P, anchor, sigma)
    x_p = p.copy()
    for _ in range(iterations):
        e = (z - np.linalg.norm(anchor - x_p)) / s
        w = 1.0 / (1.0 + (e / c) ** 2) ** 2
        dx, P_post = brute_ukf(p, P, anchor, z, sigma ** 2 / w)
        x_p = p + dx[:3]
    return dx, P_post, w


def pair(path, rng, **kw):
    """A RobustEstimator and an OnlineEstimator in the same random state."""
    p = path.position(rng.uniform(0.0, path.length))[0] + rng.normal(0.0, 0.05, 3)
    P = random_spd(rng, [0.06, 0.05, 0.04, 0.1, 0.1, 0.1, 0.03, 0.03, 0.03])
    rob = RobustEstimator(path, ANCHORS, position=p, **kw)
    plain = OnlineEstimator(path, ANCHORS, position=p)
    rob.P, plain.P = P.copy(), P.copy()
    return rob, plain


# ------------------------------------------------------------------ 1. the Geman–McClure functions


def test_weight_influence_and_cost_relations():
    e = np.linspace(-12.0, 12.0, 481)
    for c in (1.0, 2.0, 3.0):
        u = e / c
        np.testing.assert_allclose(geman_mcclure_weight(e, c), 1.0 / (1.0 + u * u) ** 2, rtol=1e-15)
        np.testing.assert_allclose(geman_mcclure_rho(e, c), c * c * (u * u / 2.0) / (1.0 + u * u), rtol=1e-14)
        # ψ = dρ/de by central differences, and ψ = w·e
        h = 1e-5
        fd = (geman_mcclure_rho(e + h, c) - geman_mcclure_rho(e - h, c)) / (2.0 * h)
        np.testing.assert_allclose(geman_mcclure_psi(e, c), fd, rtol=0, atol=1e-9)
        np.testing.assert_allclose(geman_mcclure_psi(e, c), geman_mcclure_weight(e, c) * e, rtol=1e-14)
        w = geman_mcclure_weight(e[e >= 0], c)
        assert np.all(np.diff(w) < 0) and w[0] == 1.0
        # redescending: ψ → 0 for |e| ≫ c, maximal at |e| = c/√3
        assert abs(geman_mcclure_psi(1e4 * c, c)) < 1e-6 * c
        assert np.argmax(geman_mcclure_psi(e, c)) == np.argmin(np.abs(e - c / math.sqrt(3.0)))
    # the documented defaults: c = 3σ → w(0.1 m) ≈ 0.52, w(0.3 m) = 0.04 with σ = 0.05 m
    np.testing.assert_allclose(geman_mcclure_weight(0.3 / 0.05, 3.0), 0.04, rtol=1e-12)
    np.testing.assert_allclose(geman_mcclure_weight(0.1 / 0.05, 3.0), 1.0 / (1.0 + 4.0 / 9.0) ** 2, rtol=1e-12)


# ------------------------------------------------------------------ 2. the update


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("offset", [0.03, 0.2, 1.0])
def test_update_equals_irls_over_brute_force_ukf(path, seed, offset):
    """The scalar-rescaling implementation equals IRLS re-running the full UKF each iteration."""
    rng = np.random.default_rng(seed)
    rob, _ = pair(path, rng)
    a = int(rng.integers(0, 7))
    p0, P0 = rob.p.copy(), rob.P.copy()
    z = float(np.linalg.norm(ANCHORS[a] - p0)) + offset
    dx, P_post, w = irls_reference(p0, P0, ANCHORS[a], z, rob.config.uwb_std, rob.scale, rob.iterations)
    rob.update_range(a, z)
    np.testing.assert_allclose(rob.p, p0 + dx[:3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(rob.P, P_post, rtol=0, atol=1e-14)
    np.testing.assert_allclose(rob.last_weight, w, rtol=1e-9)


@pytest.mark.parametrize("k_sigma", [0.5, 1.0])
def test_small_residual_close_to_plain_update(path, k_sigma):
    """Residuals of 0.5σ and 1σ (σ = 0.05 m; state σ ≈ 5 cm, so P_y ≈ 2σ² and they are ≈ 0.35
    and 0.7 innovation stds): final weight > 0.9, and the correction differs from the plain UKF's
    by < 5 % of its size."""
    diffs = []
    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        rob, plain = pair(path, rng)
        a = seed % 7
        p0, P0 = rob.p.copy(), rob.P.copy()
        z = float(np.linalg.norm(ANCHORS[a] - p0)) + k_sigma * 0.05
        rob.update_range(a, z)
        plain.update_range(a, z)
        d_rob, d_plain = rob.p - p0, plain.p - p0
        assert rob.last_weight > 0.9
        rel = np.linalg.norm(d_rob - d_plain) / np.linalg.norm(d_plain)
        diffs.append(rel)
        assert np.linalg.norm(d_rob) <= np.linalg.norm(d_plain) * (1 + 1e-12)  # w ≤ 1 only shrinks
        # the covariance reduction likewise within 5 % of the plain one's
        np.testing.assert_allclose(P0 - rob.P, P0 - plain.P, rtol=0, atol=0.05 * np.abs(P0 - plain.P).max())
    assert max(diffs) < 0.05
    assert max(diffs) > 1e-4  # yet not identical: the weight is in effect


def test_gross_outlier_barely_moves_the_state(path):
    """A residual of 20 innovation stds (√P_y of the brute-force UKF, ≈ 1.4 m here) keeps
    w < 1e-3 and moves the state < 1 % of the plain update's step."""
    ratios = []
    for seed in range(5):
        rng = np.random.default_rng(200 + seed)
        rob, plain = pair(path, rng)
        a = (2 * seed + 1) % 7
        p0 = rob.p.copy()
        s = innovation_std(p0, rob.P, ANCHORS[a], rob.config.uwb_std)
        assert s > 1.2 * rob.config.uwb_std  # the state's share is not negligible here
        z = float(np.linalg.norm(ANCHORS[a] - p0)) + 20.0 * s
        innov = rob.update_range(a, z)
        plain.update_range(a, z)
        assert abs(innov - 20.0 * s) < 0.05
        np.testing.assert_allclose(rob.last_innovation_std, s, rtol=1e-6)
        assert rob.last_weight < 1e-3
        assert rob.rejected_in_window == 1 and rob.recoveries == 0
        ratios.append(np.linalg.norm(rob.p - p0) / np.linalg.norm(plain.p - p0))
    assert max(ratios) < 0.01
    assert np.linalg.norm(plain.p - p0) > 0.01  # the plain update does move a lot


def test_residual_large_against_sigma_uwb_but_small_against_innovation_std(path):
    """A large prior covariance (position std 0.25–0.35 m): a residual of 4σ_uwb = 0.2 m is
    < 1 innovation std, so the update is the plain UKF's within 1 % (the σ_uwb rule would have
    started from w = 1/(1 + (4/3)²)² ≈ 0.13)."""
    for seed in range(5):
        rng = np.random.default_rng(300 + seed)
        p = path.position(rng.uniform(0.0, path.length))[0]
        P = random_spd(rng, [0.3, 0.25, 0.35, 0.3, 0.3, 0.3, 0.05, 0.05, 0.05])
        rob = RobustEstimator(path, ANCHORS, position=p)
        plain = OnlineEstimator(path, ANCHORS, position=p)
        rob.P, plain.P = P.copy(), P.copy()
        a = seed % 7
        sigma = rob.config.uwb_std
        s = innovation_std(p, P, ANCHORS[a], sigma)
        z = float(np.linalg.norm(ANCHORS[a] - p)) + 4.0 * sigma
        assert 4.0 * sigma < s  # the premise: < 1 innovation std
        rob.update_range(a, z)
        plain.update_range(a, z)
        assert rob.last_weight > 0.98
        d_rob, d_plain = rob.p - p, plain.p - p
        assert np.linalg.norm(d_plain) > 0.1  # the plain update moves a lot: it is a real test
        assert np.linalg.norm(d_rob - d_plain) < 0.01 * np.linalg.norm(d_plain)
        np.testing.assert_allclose(rob.P, plain.P, rtol=0, atol=0.01 * np.abs(P - plain.P).max())


# ------------------------------------------------------------------ 3. the recovery


CONSECUTIVE = {"recovery_share": 1.0, "recovery_updates": 1}  # the rule "40 rejected in a row, then one plain"


def _far(est, a, offset=1.5):
    """A range to anchor a that the estimate rejects: offset (m) beyond its predicted range."""
    return float(np.linalg.norm(ANCHORS[a] - est.p)) + offset


def _near(est, a):
    """A range to anchor a that agrees with the estimate (residual 0: w = 1)."""
    return float(np.linalg.norm(ANCHORS[a] - est.p))


def _feed(est, pattern, start=0):
    """Weighted updates round robin from anchor ``start``: 'r' a rejected range, 'a' an accepted
    one; asserts each got the weight it was meant to get."""
    for k, c in enumerate(pattern):
        a = (start + k) % 7
        est.update_range(a, _far(est, a) if c == "r" else _near(est, a))
        assert (est.last_weight < 0.1) if c == "r" else (est.last_weight > 0.9), (k, c, est.last_weight)


@pytest.mark.parametrize("accepted", [10, 11])
def test_recovery_triggers_at_the_share_of_a_full_window(path, accepted):
    """Window 40, share 0.75: a full window with 30 rejections (10 accepted, spread over it)
    triggers a recovery at the next update, one with 29 does not (until the window has slid on
    to 30); fewer than 40 updates never trigger, however many were rejected."""
    rng = np.random.default_rng(11)
    rob, _ = pair(path, rng)
    assert (rob.recovery_window, rob.recovery_share, rob.recovery_updates) == (40, 0.75, 7)
    _feed(rob, "r" * 39)  # 39 rejections in a row, window not full yet: nothing
    assert rob.rejected_in_window == 39 and rob.recoveries == 0 and rob.plain_left == 0
    rob, _ = pair(path, rng)
    pattern = ["r"] * 40
    for k in np.linspace(0, 39, accepted).round().astype(int):
        pattern[k] = "a"
    assert pattern.count("a") == accepted
    _feed(rob, pattern)
    assert rob.rejected_in_window == 40 - accepted and rob.recoveries == 0
    rob.update_range(5, _far(rob, 5))  # the 41st: the window before it decides
    if accepted == 10:
        assert rob.recoveries == 1 and rob.last_weight == 1.0 and rob.plain_left == 6
        assert rob.rejected_in_window == 0  # the window was emptied
    else:
        assert rob.recoveries == 0 and rob.last_weight < 0.1 and rob.plain_left == 0
        # the window slides: the oldest (accepted) left, a rejection came in, so 30 now …
        assert rob.rejected_in_window == 30
        rob.update_range(6, _far(rob, 6))  # … and the next update is a recovery
        assert rob.recoveries == 1 and rob.last_weight == 1.0


@pytest.mark.parametrize("recovery_updates", [None, 3])
def test_recovery_applies_the_plain_update_n_times_then_weights_again(path, recovery_updates):
    """Once triggered, the next recovery_updates (default: one per anchor, 7) updates are
    uwb_ibe.onboard.estimator's plain UKF update bit for bit (with a bias profile set, so its path is
    covered too), however far the range; then the weighted update resumes, the emptied window
    must fill again (40 weighted updates) before the next trigger, and ``recoveries`` counts
    the triggers."""
    from uwb_ibe.onboard.link import profiles_from_update

    rng = np.random.default_rng(12)
    rob, plain = pair(path, rng, recovery_updates=recovery_updates)
    body = {"parametrization": "piecewise_linear", "n_basis": 8,
            "theta_mean": rng.uniform(-0.2, 0.3, (7, 8)), "theta_var": rng.uniform(0.002, 0.03, (7, 8))}
    rob.bias = plain.bias = profiles_from_update(body, path.length, ("mean", "variance"))
    n = 7 if recovery_updates is None else recovery_updates
    _feed(rob, "r" * 40)
    for trigger in (1, 2):  # the first update of each block triggers (the window before it is full)
        p_before = rob.p.copy()
        for k in range(n):
            plain.p, plain.v, plain.R, plain.P = rob.p.copy(), rob.v.copy(), rob.R.copy(), rob.P.copy()
            plain.eta = rob.eta
            a = (3 + k) % 7
            z = _far(rob, a, 1.0)
            assert rob.update_range(a, z) == plain.update_range(a, z)
            assert rob.recoveries == trigger and rob.last_weight == 1.0 and rob.plain_left == n - 1 - k
            np.testing.assert_array_equal(rob.p, plain.p)
            np.testing.assert_array_equal(rob.v, plain.v)
            np.testing.assert_array_equal(rob.R, plain.R)
            np.testing.assert_array_equal(rob.P, plain.P)
        assert np.linalg.norm(rob.p - p_before) > 0.1  # the plain updates did move it
        rob.update_range(1, _far(rob, 1))  # weighted again
        assert rob.last_weight < 0.1 and rob.recoveries == trigger and rob.rejected_in_window == 1
        _feed(rob, "r" * 38, start=2)  # 39 weighted since the trigger: no new one yet
        assert rob.recoveries == trigger and rob.rejected_in_window == 39
        rob.update_range(5, _far(rob, 5))  # the 40th fills the window; the next update triggers
        assert rob.recoveries == trigger and rob.last_weight < 0.1 and rob.rejected_in_window == 40
    assert rob.recoveries == 2


def test_share_one_and_one_update_is_the_consecutive_rule(path):
    """recovery_share=1, recovery_updates=1: a window of 40 with one accepted range never
    triggers; 40 rejections in a row do, for exactly one plain update, after which the run
    starts again from 0."""
    rob, _ = pair(path, np.random.default_rng(14), **CONSECUTIVE)
    _feed(rob, "r" * 39 + "a" + "r" * 39)
    assert rob.recoveries == 0 and rob.rejected_in_window == 39
    _feed(rob, "r")  # the 40th in a row
    rob.update_range(3, _far(rob, 3))
    assert rob.recoveries == 1 and rob.last_weight == 1.0 and rob.plain_left == 0
    _feed(rob, "r" * 40, start=4)  # weighted again at once; 40 more in a row needed
    assert rob.recoveries == 1
    rob.update_range(2, _far(rob, 2))
    assert rob.recoveries == 2 and rob.last_weight == 1.0


def test_recovery_none_disables_it(path):
    rob, _ = pair(path, np.random.default_rng(13), recovery_window=None)
    _feed(rob, "r" * 200)
    assert rob.recoveries == 0 and rob.plain_left == 0 and rob.rejected_in_window == 0


def _lost_by_2_m(path, direction_deg, predict, **kw):
    """Estimate 2 m from a hovering truth (horizontal, ``direction_deg``) with a small
    covariance (position std 3 cm), 3000 steps of consistent noisy ranges (σ = 5 cm) from the
    true position round robin over the seven anchors; with ``predict`` a hover IMU (small
    noise: accelerometer 0.5 m/s² per sample, as the realistic setups'), else updates only.
    Returns the estimator, its final error (m), the weights and the longest run of rejections
    before its first recovery (all of them if none)."""
    p_true = path.position(2.0)[0]
    d = 2.0 * np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg)), 0.0])
    cfg = EstimatorConfig(accel_std=0.5, gyro_std=0.01)
    est = RobustEstimator(path, ANCHORS, cfg, position=p_true + d, **kw)
    est.P = np.diag([0.03 ** 2] * 3 + [0.05 ** 2] * 3 + [0.02 ** 2] * 3)
    rng = np.random.default_rng(0)
    weights, run, longest = [], 0, 0
    for i in range(3000):
        if predict:
            est.predict(np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.5 / math.sqrt(5), 3),
                        rng.normal(0.0, 0.01 / math.sqrt(5), 3), 0.005)
        a = i % 7
        est.update_range(a, float(np.linalg.norm(ANCHORS[a] - p_true)) + rng.normal(0.0, 0.05))
        weights.append(est.last_weight)
        if est.recoveries == 0:
            run = run + 1 if est.last_weight < 0.1 else 0
            longest = max(longest, run)
    return est, float(np.linalg.norm(est.p - p_true)), np.array(weights), longest


@pytest.mark.parametrize("direction,windowed_err", [(240, 0.1), (135, 0.4), (300, 0.4)])
def test_lost_estimate_with_one_agreeing_anchor_windowed_recovers_consecutive_never_triggers(
        path, direction, windowed_err):
    """Lost by 2 m in a direction where one of the seven anchors (its line of sight about
    perpendicular to the error) still agrees with the estimate: 6 of 7 ranges rejected (> 75 %),
    but no run of 40 in a row. Updates only, so P cannot grow. The consecutive rule never
    triggers and the estimate stays > 1.1 m off; the windowed rule triggers at the 41st update
    and its round of plain updates brings it back (240°: < 0.1 m, the ordinary updates take
    over; 135°, 300°: within 0.4 m — from a 3 cm covariance one round removes only part of the
    error and, with P unable to grow, the rest stays; the hover test below has process noise)."""
    est_c, err_c, w_c, longest_c = _lost_by_2_m(path, direction, False, **CONSECUTIVE)
    est_w, err_w, w_w, _ = _lost_by_2_m(path, direction, False)
    # the premise: at the start more than 75 % are rejected, but the agreeing anchor breaks every run
    assert 0.8 <= np.mean(w_c[:40] < 0.1) < 1.0 and np.mean(w_w[:40] < 0.1) >= 0.8
    assert longest_c < 40
    assert est_c.recoveries == 0 and err_c > 1.1
    assert est_w.recoveries >= 1 and w_w[40] == 1.0 and err_w < windowed_err
    assert err_w < 0.3 * err_c


@pytest.mark.slow
def test_lost_hovering_estimate_windowed_recovers_in_every_direction(path):
    """The same 2 m error with a hover IMU of small noise in seven directions: without a
    recovery the estimate runs away (> 5 m: its velocity is never corrected); the consecutive
    rule triggers only once everything is rejected and still ends lost (> 1 m) in some; the
    windowed rule brings every one back to < 0.1 m."""
    errs = {"windowed": [], "consecutive": [], "none": []}
    for direction in (0, 45, 90, 135, 180, 240, 300):
        errs["windowed"].append(_lost_by_2_m(path, direction, True)[1])
        errs["consecutive"].append(_lost_by_2_m(path, direction, True, **CONSECUTIVE)[1])
        errs["none"].append(_lost_by_2_m(path, direction, True, recovery_window=None)[1])
    assert min(errs["none"]) > 5.0
    assert max(errs["consecutive"]) > 1.0
    assert max(errs["windowed"]) < 0.1


# ------------------------------------------------------------------ 4. in use


def test_hover_with_biased_anchor_beats_online_estimator(path):
    """Static hover, seven anchors, anchor 2 biased by +0.3 m (6σ), noisy IMU and ranges, 2000
    steps: the plain UKF absorbs the bias into the position (≈ 0.1 m), the robust update
    down-weights it (w ≈ 0.04)."""
    p_true = path.position(2.0)[0]
    errs = {}
    for name, cls in (("plain", OnlineEstimator), ("robust", RobustEstimator)):
        rng = np.random.default_rng(7)
        est = cls(path, ANCHORS, EstimatorConfig(), position=p_true + np.array([0.05, -0.05, 0.02]))
        e = []
        for i in range(2000):
            acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 3.4 / math.sqrt(5), 3)
            gyro = rng.normal(0.0, 0.14 / math.sqrt(5), 3)
            est.predict(acc, gyro, 0.005)
            a = i % 7
            z = float(np.linalg.norm(ANCHORS[a] - p_true)) + rng.normal(0.0, 0.05) + (0.3 if a == 2 else 0.0)
            est.update_range(a, z)
            e.append(np.linalg.norm(est.p - p_true))
        errs[name] = np.mean(e[500:])
    assert errs["plain"] > 0.07
    assert errs["robust"] < 0.5 * errs["plain"]
    assert errs["robust"] < 0.05


def test_options_and_factory(path):
    p0 = path.position(0.0)[0]
    est = make_robust(path, ANCHORS, None, p0, scale=2.0, iterations=2)
    assert isinstance(est, RobustEstimator) and est.scale == 2.0 and est.iterations == 2
    assert RobustEstimator(path, ANCHORS, position=p0).scale == 3.0
    est = RobustEstimator(path, ANCHORS, position=p0)
    assert est.recovery_window == RECOVERY_WINDOW == 40 and est.recovery_share == RECOVERY_SHARE == 0.75
    assert est.recovery_updates == len(ANCHORS) and est.recovery_weight == 0.1
    assert RobustEstimator(path, ANCHORS[:5], position=p0).recovery_updates == 5  # one round, whatever the count
    assert est.recoveries == 0 and est.rejected_in_window == 0 and est.plain_left == 0
    assert RobustEstimator(path, ANCHORS, position=p0, recovery_window=None).recovery_window is None
    for bad in ({"scale": 0.0}, {"scale": float("nan")}, {"iterations": 0}, {"recovery_window": 0},
                {"recovery_share": 0.0}, {"recovery_share": 1.01}, {"recovery_share": float("nan")},
                {"recovery_updates": 0}, {"recovery_weight": 0.0}, {"recovery_weight": 1.5},
                {"recovery_weight": float("nan")}):
        with pytest.raises(ValueError):
            RobustEstimator(path, ANCHORS, position=p0, **bad)

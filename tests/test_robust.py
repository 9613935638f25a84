"""Tests of onboard.robust: the Geman–McClure M-estimation (IRLS) range update.

References: the weight, influence and cost functions against their formulas and finite
differences; the update against an IRLS written here over a brute-force 2n-point UKF (full
Cholesky factor, every iteration re-run from the prior with Σuwb/w, the residual normalised by
the brute-force UKF's own innovation std √P_y); the plain OnlineEstimator for small residuals,
for residuals large against σ_uwb but small against an uncertain state's innovation std, for
gross outliers and for the recovery's un-weighted update; a static hover with one biased
anchor; an estimator lost by 2 m with a small covariance, with and without the recovery.
"""

import math

import numpy as np
import pytest

from onboard.estimator import EstimatorConfig, OnlineEstimator
from onboard.robust import (RECOVERY_AFTER, RobustEstimator, geman_mcclure_psi, geman_mcclure_rho,
                            geman_mcclure_weight, make_robust)
from protocol.path import ReferencePath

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
    dx, P_post, w = irls_reference(p0, P0, ANCHORS[a], z, rob.config.uwb_noise, rob.scale, rob.iterations)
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
        s = innovation_std(p0, rob.P, ANCHORS[a], rob.config.uwb_noise)
        assert s > 1.2 * rob.config.uwb_noise  # the state's share is not negligible here
        z = float(np.linalg.norm(ANCHORS[a] - p0)) + 20.0 * s
        innov = rob.update_range(a, z)
        plain.update_range(a, z)
        assert abs(innov - 20.0 * s) < 0.05
        np.testing.assert_allclose(rob.last_innovation_std, s, rtol=1e-6)
        assert rob.last_weight < 1e-3
        assert rob.rejected_run == 1 and rob.recoveries == 0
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
        sigma = rob.config.uwb_noise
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


def test_recovery_update_is_the_plain_update_and_resets_the_count(path):
    """After recovery_after consecutive rejections the next update is the plain UKF's exactly;
    an accepted update resets the run."""
    rng = np.random.default_rng(5)
    rob, plain = pair(path, rng, recovery_after=4)
    p0 = rob.p.copy()
    far = lambda a: float(np.linalg.norm(ANCHORS[a] - rob.p)) + 1.5  # noqa: E731
    for k in range(3):
        rob.update_range(k, far(k))
    assert rob.rejected_run == 3
    rob.update_range(0, float(np.linalg.norm(ANCHORS[0] - rob.p)))  # consistent: accepted
    assert rob.rejected_run == 0 and rob.last_weight > 0.9
    for k in range(4):
        rob.update_range(k, far(k))
        assert rob.last_weight < 0.1
    assert rob.rejected_run == 4 and rob.recoveries == 0
    plain.p, plain.v, plain.R, plain.P = rob.p.copy(), rob.v.copy(), rob.R.copy(), rob.P.copy()
    z = far(5)
    rob.update_range(5, z)
    plain.update_range(5, z)
    assert rob.recoveries == 1 and rob.rejected_run == 0 and rob.last_weight == 1.0
    np.testing.assert_allclose(rob.p, plain.p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rob.v, plain.v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rob.P, plain.P, rtol=0, atol=1e-14)
    assert np.linalg.norm(rob.p - p0) > 0.05
    rob.update_range(6, far(6))  # rejected again: the run restarts from 1
    assert rob.rejected_run == 1 and rob.recoveries == 1


@pytest.mark.parametrize("recovery_after", [RECOVERY_AFTER, None])
def test_recovery_brings_back_an_estimate_lost_by_2_m(path, recovery_after):
    """Estimate 2 m from the truth with a small covariance (position std 3 cm), 3000 consistent
    noisy ranges from the true position round robin over the seven anchors (updates only, so P
    cannot grow back): every range is an outlier to the estimate. With the recovery the
    un-weighted updates walk it back (< 0.3 m, then the ordinary updates take over: < 0.1 m);
    without it the estimate stays > 1 m away."""
    p_true = path.position(2.0)[0]
    est = RobustEstimator(path, ANCHORS, position=p_true + np.array([2.0, 0.0, 0.0]),
                          recovery_after=recovery_after)
    est.P = np.diag([0.03 ** 2] * 3 + [0.05 ** 2] * 3 + [0.02 ** 2] * 3)
    rng = np.random.default_rng(0)
    weights = []
    for i in range(3000):
        a = i % 7
        est.update_range(a, float(np.linalg.norm(ANCHORS[a] - p_true)) + rng.normal(0.0, 0.05))
        weights.append(est.last_weight)
    err = float(np.linalg.norm(est.p - p_true))
    assert max(weights[:recovery_after or 40]) < 0.1  # the premise: all rejected at first
    if recovery_after is None:
        assert est.recoveries == 0 and err > 1.0
    else:
        assert est.recoveries >= 1 and err < 0.1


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
    assert est.recovery_after == RECOVERY_AFTER == 40 and est.recovery_weight == 0.1
    assert est.recoveries == 0 and est.rejected_run == 0
    assert RobustEstimator(path, ANCHORS, position=p0, recovery_after=None).recovery_after is None
    for bad in ({"scale": 0.0}, {"scale": float("nan")}, {"iterations": 0}, {"recovery_after": 0},
                {"recovery_weight": 0.0}, {"recovery_weight": 1.5}, {"recovery_weight": float("nan")}):
        with pytest.raises(ValueError):
            RobustEstimator(path, ANCHORS, position=p0, **bad)

"""Tests of onboard.robust: the Geman–McClure M-estimation (IRLS) range update.

References: the weight, influence and cost functions against their formulas and finite
differences; the update against an IRLS written here over a brute-force 2n-point UKF (full
Cholesky factor, every iteration re-run from the prior with Σuwb/w); the plain OnlineEstimator
for small residuals and gross outliers; a static hover with one biased anchor.
"""

import math

import numpy as np
import pytest

from onboard.estimator import EstimatorConfig, OnlineEstimator
from onboard.robust import (RobustEstimator, geman_mcclure_psi, geman_mcclure_rho, geman_mcclure_weight,
                            make_robust)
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


def brute_ukf(p, P, anchor, z, noise_var):
    """2n sigma points p ± columns of chol(nP), weights 1/(2n) (3-5)–(3-9). Returns dx, P_post."""
    n = P.shape[0]
    L = np.linalg.cholesky(n * P)
    off = np.vstack([L.T, -L.T])
    y = np.linalg.norm(anchor - (p + off[:, :3]), axis=1)
    yb = y.mean()
    Py = ((y - yb) ** 2).mean() + noise_var
    Pxy = (off * (y - yb)[:, None]).mean(0)
    K = Pxy / Py
    return K * (z - yb), P - np.outer(K, K) * Py


def irls_reference(p, P, anchor, z, sigma, c, iterations):
    """IRLS from the prior: w_j from the residual at x_j (x₀ = prior), x_{j+1} = UKF(prior, σ²/w_j)."""
    x_p = p.copy()
    for _ in range(iterations):
        e = (z - np.linalg.norm(anchor - x_p)) / sigma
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
    """Residuals of 0.5σ and 1σ (σ = 0.05 m): final weight > 0.9, and the correction differs from
    the plain UKF's by < 5 % of its size (state σ ≈ 5 cm, so P_y ≈ 2σ² and the weight's effect on
    the gain is diluted by about one half)."""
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
    ratios = []
    for seed in range(5):
        rng = np.random.default_rng(200 + seed)
        rob, plain = pair(path, rng)
        a = (2 * seed + 1) % 7
        p0 = rob.p.copy()
        z = float(np.linalg.norm(ANCHORS[a] - p0)) + 1.0
        innov = rob.update_range(a, z)
        plain.update_range(a, z)
        assert abs(innov - 1.0) < 0.05
        assert rob.last_weight < 1e-3
        ratios.append(np.linalg.norm(rob.p - p0) / np.linalg.norm(plain.p - p0))
    assert max(ratios) < 0.01
    assert np.linalg.norm(plain.p - p0) > 0.01  # the plain update does move a lot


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
    for bad in ({"scale": 0.0}, {"scale": float("nan")}, {"iterations": 0}):
        with pytest.raises(ValueError):
            RobustEstimator(path, ANCHORS, position=p0, **bad)

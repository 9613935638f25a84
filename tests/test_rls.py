"""Tests for uwb_ibe.offboard.rls: regularised RLS with exponential forgetting, thesis (5-14)–(5-18), 5-1-1.

References are computed independently in the tests: batch (weighted) regularised least squares
solved as an augmented ``np.linalg.lstsq`` problem (no normal equations, no recursion), the
prior weight Π₀⁻¹ = UᵀU built from the parametrization's regressors, closed-form scalar RLS,
and statistical tolerances derived from the sampling design.
"""

import numpy as np
import pytest

from uwb_ibe.offboard.rls import BiasProfileFilter, RecursiveLeastSquares, uniform_prior_weight, unit_coefficients
from uwb_ibe.protocol.bias import BiasProfiles, Fourier, PiecewiseLinear

L = 23.7  # metres, deliberately not a round number
NB = 50  # thesis 5-1-1: N_b = 50 piece-wise linear knots
N_SUB = 429  # thesis 5-1-1: expected ranges per anchor per lap
LAM = 0.9  # thesis 5-1-1: forgetting factor
PRIOR_VAR = 0.15 ** 2  # thesis 5-1-1: initial variance guess θ̄_σ²


def _parametrizations():
    return [PiecewiseLinear(NB, L), Fourier(21, L)]


def _uniform_eta(n):
    """n uniformly spaced path variables in [0, L) (cell midpoints)."""
    return (np.arange(n) + 0.5) * (L / n)


def _laps(rng, n_laps, m_range=(150, 500)):
    """Random lap data: list of (eta (M,), e (M,)) with varying M, eta beyond one lap too."""
    out = []
    for _ in range(n_laps):
        m = int(rng.integers(*m_range))
        eta = rng.uniform(-L, 2 * L, m)
        e = 0.3 * np.sin(2 * np.pi * eta / L) + 0.1 * rng.standard_normal(m)
        out.append((eta, e))
    return out


def _weighted_batch(U, prior_mean, Hs, ys, weights, prior_scale):
    """argmin prior_scale ‖U(θ−θ̄)‖² + Σ_i w_i ‖y_i − H_i θ‖², via augmented lstsq (no recursion).

    This is (5-14) with Π₀⁻¹ = UᵀU, generalised with the exponential-forgetting weights.
    """
    rows = [np.sqrt(prior_scale) * U]
    rhs = [np.zeros(U.shape[0])]
    for H, y, w in zip(Hs, ys, weights):
        rows.append(np.sqrt(w) * H)
        rhs.append(np.sqrt(w) * (y - H @ prior_mean))
    delta = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return prior_mean + delta


# ------------------------------------------------------------------ 1. batch equivalence, λ̄ = 1


@pytest.mark.parametrize("param", _parametrizations(), ids=lambda p: p.kind)
@pytest.mark.parametrize("nonzero_prior", [False, True], ids=["zero_prior", "nonzero_prior"])
def test_no_forgetting_equals_batch_solution(param, nonzero_prior):
    rng = np.random.default_rng(101)
    n = param.n_basis
    U = param.regressors(_uniform_eta(N_SUB))
    prior_mean = 0.2 * rng.standard_normal(n) if nonzero_prior else np.zeros(n)
    rls = RecursiveLeastSquares(U.T @ U, prior_mean, forgetting=1.0)
    Hs, ys = [], []
    for eta, e in _laps(rng, 6):
        H = param.regressors(eta)
        Hs.append(H)
        ys.append(e)
        theta = rls.update(H, e)
        # after every lap, θ(j) is the batch solution of (5-14) over B(1..j) stacked
        ref = _weighted_batch(U, prior_mean, Hs, ys, np.ones(len(Hs)), 1.0)
        np.testing.assert_allclose(theta, ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rls.theta, theta)
    # the returned θ is not the prior: the data moved it
    assert np.max(np.abs(theta - prior_mean)) > 0.05


def test_no_forgetting_batch_with_scalar_prior_mean():
    """A scalar prior mean broadcasts to every parameter."""
    rng = np.random.default_rng(102)
    p = PiecewiseLinear(NB, L)
    U = p.regressors(_uniform_eta(N_SUB))
    rls = RecursiveLeastSquares(U.T @ U, 0.37, forgetting=1.0)
    np.testing.assert_array_equal(rls.theta, np.full(NB, 0.37))
    Hs, ys = [], []
    for eta, e in _laps(rng, 4):
        Hs.append(p.regressors(eta))
        ys.append(e)
        rls.update(Hs[-1], e)
    ref = _weighted_batch(U, np.full(NB, 0.37), Hs, ys, np.ones(len(Hs)), 1.0)
    np.testing.assert_allclose(rls.theta, ref, rtol=0, atol=1e-9)


# ------------------------------------------------------------------ 2. exponential forgetting


@pytest.mark.parametrize("param", _parametrizations(), ids=lambda p: p.kind)
@pytest.mark.parametrize("lam", [0.9, 0.6])
@pytest.mark.slow
def test_forgetting_equals_weighted_batch_solution(param, lam):
    """Unrolling (5-15): Φ(j) = λ̄ʲ Π₀⁻¹ + Σᵢ λ̄^(j−i) HᵢᵀHᵢ,  S(j) = Σᵢ λ̄^(j−i) Hᵢᵀ(eᵢ − Hᵢθ̄),
    i.e. θ(j) minimises λ̄ʲ‖U(θ−θ̄)‖² + Σᵢ λ̄^(j−i)‖eᵢ − Hᵢθ‖²."""
    rng = np.random.default_rng(202)
    n = param.n_basis
    U = param.regressors(_uniform_eta(N_SUB))
    prior_mean = 0.1 * rng.standard_normal(n)
    rls = RecursiveLeastSquares(U.T @ U, prior_mean, forgetting=lam)
    Hs, ys = [], []
    for j, (eta, e) in enumerate(_laps(rng, 8), start=1):
        Hs.append(param.regressors(eta))
        ys.append(e)
        rls.update(Hs[-1], e)
        weights = lam ** (j - np.arange(1, j + 1))
        ref = _weighted_batch(U, prior_mean, Hs, ys, weights, lam ** j)
        np.testing.assert_allclose(rls.theta, ref, rtol=0, atol=1e-9)
        # Φ itself follows the unrolled recursion
        phi_ref = lam ** j * (U.T @ U) + sum(w * H.T @ H for w, H in zip(weights, Hs))
        np.testing.assert_allclose(rls.phi, phi_ref, rtol=1e-12, atol=1e-9)
    # and differs from the unweighted (λ̄ = 1) batch, so the weights matter
    unweighted = _weighted_batch(U, prior_mean, Hs, ys, np.ones(len(Hs)), 1.0)
    assert np.max(np.abs(rls.theta - unweighted)) > 1e-3


def test_scalar_rls_closed_form_lap_weights():
    """One parameter, H = column of ones: lap 1 has n samples of c1, laps 2..j n samples of 0,
    Φ(0) = p0, θ̄ = 0.  Closed form θ(j) = λ̄^(j−1) n c1 / (λ̄ʲ p0 + n Σ_{k<j} λ̄ᵏ)."""
    lam, p0, n, c1 = 0.9, 7.0, 11, 2.5
    rls = RecursiveLeastSquares([[p0]], 0.0, forgetting=lam)
    ones = np.ones((n, 1))
    rls.update(ones, np.full(n, c1))
    for j in range(2, 16):
        rls.update(ones, np.zeros(n))
        expected = lam ** (j - 1) * n * c1 / (lam ** j * p0 + n * (1 - lam ** j) / (1 - lam))
        assert rls.theta[0] == pytest.approx(expected, rel=1e-12)


def test_lap_k_laps_old_weighs_lambda_to_the_k():
    """θ is linear in the targets; with the same regressors every lap, perturbing lap i's targets
    by δ moves θ(j) by λ̄^(j−i) Φ(j)⁻¹ Hᵀδ, so the effect of a lap k laps old is λ̄ᵏ times that
    of the newest lap — exactly, element-wise."""
    rng = np.random.default_rng(203)
    p = PiecewiseLinear(NB, L)
    eta = rng.uniform(0, L, 300)
    H = p.regressors(eta)
    base = [0.1 * rng.standard_normal(eta.size) for _ in range(7)]
    delta = rng.standard_normal(eta.size)
    W = uniform_prior_weight(p, N_SUB)

    def run(perturbed_lap):
        rls = RecursiveLeastSquares(W, 0.0, forgetting=LAM)
        for i, y in enumerate(base):
            rls.update(H, y + delta if i == perturbed_lap else y)
        return rls.theta

    theta0 = run(None)
    newest = run(len(base) - 1) - theta0
    assert np.max(np.abs(newest)) > 1e-2
    for k in range(1, len(base)):
        old = run(len(base) - 1 - k) - theta0
        np.testing.assert_allclose(old, LAM ** k * newest, rtol=1e-8, atol=1e-12)


def test_stale_region_keeps_its_estimate_recent_region_forgets():
    """Lap 1: targets c1 at the prior's own η grid (so H₁ᵀH₁ = Π₀⁻¹). Laps 2..j: targets c2 only
    on the first half [0, L/2). Away from the region boundary (coupling through the tridiagonal
    Φ decays like (2−√3)^k ≈ 0.27^k per knot):
      second half, no new data: θ = λ̄^(j−1)c1 / (λ̄ʲ + λ̄^(j−1)) = c1/(1+λ̄), for every j — prior
        and data decay together, so an unvisited region keeps its estimate;
      first half: θ = (λ̄^(j−1)c1 + Σ_{k=0}^{j−2} λ̄ᵏ c2) / (λ̄ʲ + λ̄^(j−1) + Σ_{k=0}^{j−2} λ̄ᵏ)."""
    p = PiecewiseLinear(NB, L)
    c1, c2 = 1.0, -0.5
    eta = _uniform_eta(N_SUB)
    U = p.regressors(eta)
    rls = RecursiveLeastSquares(uniform_prior_weight(p, N_SUB), 0.0, forgetting=LAM)
    rls.update(U, np.full(N_SUB, c1))
    first = eta < L / 2
    knots = np.arange(NB)
    interior_first = (knots >= 8) & (knots <= NB // 2 - 8)
    interior_second = (knots >= NB // 2 + 8) & (knots <= NB - 8)
    assert interior_first.sum() >= 9 and interior_second.sum() >= 9
    for j in range(2, 14):
        rls.update(U[first], np.full(first.sum(), c2))
        np.testing.assert_allclose(rls.theta[interior_second], c1 / (1 + LAM), rtol=0, atol=2e-4)
        g = (1 - LAM ** (j - 1)) / (1 - LAM)
        expected_first = (LAM ** (j - 1) * c1 + g * c2) / (LAM ** j + LAM ** (j - 1) + g)
        np.testing.assert_allclose(rls.theta[interior_first], expected_first, rtol=0, atol=2e-4)
    # after 13 laps the first half is dominated by the recent data
    assert abs(rls.theta[interior_first].mean() - c2) < 0.1


# ------------------------------------------------------------------ 3. prior weight Π₀⁻¹ = UᵀU


@pytest.mark.parametrize("param", _parametrizations(), ids=lambda p: p.kind)
def test_uniform_prior_weight_is_gram_of_uniform_regressors(param):
    W = uniform_prior_weight(param, N_SUB)
    U = np.array([param.regressors(np.array([x]))[0] for x in _uniform_eta(N_SUB)])
    assert W.shape == (param.n_basis, param.n_basis)
    np.testing.assert_allclose(W, U.T @ U, rtol=0, atol=1e-10)
    np.testing.assert_allclose(W, W.T, rtol=0, atol=0)
    assert np.linalg.eigvalsh(W).min() > 0  # positive definite: a proper regulariser


def test_piecewise_linear_prior_weight_is_periodic_tridiagonal():
    p = PiecewiseLinear(NB, L)
    W = uniform_prior_weight(p, N_SUB)
    i, j = np.indices(W.shape)
    d = np.abs(i - j)
    band = (d <= 1) | (d == NB - 1)  # periodic: knot N_b−1 couples to knot 0
    assert np.all(W[~band] == 0.0)
    assert np.all(W[band] > 0.0)
    assert W[0, NB - 1] > 0 and W[NB - 1, 0] > 0
    # rows of H sum to one, so row sums of UᵀU are the column sums of U; total = n
    assert W.sum() == pytest.approx(N_SUB, rel=1e-12)


def test_piecewise_linear_prior_weight_scaling_with_n():
    """With n = k·N_b uniform midpoints, each segment holds k samples at w = (m + ½)/k, so exactly
    Σ w² = k/3 − 1/(12k) and Σ w(1−w) = k/6 + 1/(12k): UᵀU = circ(2k/3 − 1/(6k), k/6 + 1/(12k)),
    i.e. linear in n up to O(1/k) and → n × the continuous hat-function Gram (1/N_b)circ(2/3, 1/6)."""
    p = PiecewiseLinear(NB, L)

    def circ(diag, off):
        c = np.diag(np.full(NB, diag)) + np.diag(np.full(NB - 1, off), 1) + np.diag(np.full(NB - 1, off), -1)
        c[0, -1] = c[-1, 0] = off
        return c

    gram = circ(2 / 3, 1 / 6) / NB
    prev = None
    for k in (1, 4, 16, 64):
        n = k * NB
        W = uniform_prior_weight(p, n)
        np.testing.assert_allclose(W, circ(2 * k / 3 - 1 / (6 * k), k / 6 + 1 / (12 * k)),
                                   rtol=0, atol=1e-9 * k)
        err = np.max(np.abs(W / n - gram)) * NB
        assert err == pytest.approx(1 / (6 * k * k), rel=1e-6)
        if prev is not None:
            assert err < prev
        prev = err
    # doubling the samples doubles the prior weight (to O(1/k²) relative)
    W1, W2 = uniform_prior_weight(p, 16 * NB), uniform_prior_weight(p, 32 * NB)
    np.testing.assert_allclose(W2, 2 * W1, rtol=1 / 16 ** 2, atol=0)
    # n not a multiple of N_b: still ≈ n·Gram
    W = uniform_prior_weight(p, N_SUB)
    np.testing.assert_allclose(W / N_SUB, gram, rtol=0, atol=0.1 / NB)


def test_fourier_prior_weight_is_diagonal():
    """Uniform samples (n > 2C) make the Fourier regressors discretely orthogonal:
    UᵀU = n · diag(1, ½, ½, …), exactly; so it scales exactly with n."""
    f = Fourier(21, L)
    for n in (43, 100, N_SUB):
        W = uniform_prior_weight(f, n)
        expected = n * np.diag(np.r_[1.0, np.full(20, 0.5)])
        np.testing.assert_allclose(W, expected, rtol=0, atol=1e-9 * n)


# ------------------------------------------------------------------ helpers for the filter tests


def _smooth_knot_values(rng, amplitude=0.15):
    raw = rng.standard_normal(NB)
    # circular smoothing -> a smooth periodic bias, still exactly piece-wise linear on the knots
    kernel = np.array([1, 2, 3, 2, 1], dtype=float)
    smooth = np.convolve(np.r_[raw[-2:], raw, raw[:2]], kernel / kernel.sum(), mode="valid")
    return amplitude * smooth / np.abs(smooth).max()


# ------------------------------------------------------------------ 4. mean profile recovery


def test_filter_mean_profile_recovers_known_bias():
    """Known piece-wise linear mean b(η) (random smooth knot values, |b| ≤ 0.15 m) plus N(0, σ²),
    σ = 0.05 m, m = N_sub = 429 samples per anchor per lap, 15 laps, λ̄ = 0.9.

    Tolerance: with HᵢᵀHᵢ ≈ m G, G = (1/N_b) circ(2/3, 1/6, 1/6), and W₁ = Σ λ̄ᵏ ≈ 7.9,
    W₂ = Σ λ̄²ᵏ ≈ 5.0 (k < 15), Cov θ ≈ σ² W₂/(m W₁²) G⁻¹; diag(G⁻¹) = N_b/√(1/3) = 1.73 N_b, so
    std θᵢ ≈ σ √(1.73·50·5.0/(429·7.9²)) ≈ 0.13 σ ≈ 0.0064 m. Prior shrinkage toward θ̄ = 0 is a
    fraction ≈ λ̄¹⁵/(λ̄¹⁵ + W₁) ≈ 2.5 % of |b|. Allowed: 5 std + 4 % of |b|  (max over ~50 knots
    of Gaussian errors is ≈ 3 std)."""
    rng = np.random.default_rng(404)
    p = PiecewiseLinear(NB, L)
    truth = _smooth_knot_values(rng)
    sigma = 0.05
    filt = BiasProfileFilter(p, n_anchors=2, forgetting=LAM, prior_variance=PRIOR_VAR,
                             n_prior_samples=N_SUB, variance_floor=1e-4)
    for _ in range(15):
        anchor = rng.integers(0, 2, 2 * N_SUB)
        eta = rng.uniform(0, 3 * L, anchor.size)  # path variable over several laps: modulo L
        err = p.evaluate(eta, truth) + sigma * rng.standard_normal(eta.size)
        err[anchor == 1] = 0.0  # anchor 1 sees no bias at all
        prof = filt.update(anchor, eta, err)
    assert isinstance(prof, BiasProfiles)
    assert prof.n_anchors == 2 and filt.iterations == 15
    grid = np.linspace(0, L, 997, endpoint=False)
    b = p.evaluate(grid, truth)
    std = sigma * np.sqrt(1.732 * NB * 5.0 / (N_SUB * 7.9 ** 2))
    err0 = prof.mean(0, grid) - b
    assert np.all(np.abs(err0) <= 5 * std + 0.04 * np.abs(b)), np.abs(err0).max()
    assert np.sqrt(np.mean(err0 ** 2)) < 2 * std  # rms close to the predicted std, not just bounded
    assert np.max(np.abs(prof.mean(1, grid))) < 5 * std  # noise-only anchor: ≈ 0
    # profiles() is the same as the last update's return value
    np.testing.assert_array_equal(filt.profiles().theta_mean, prof.theta_mean)
    np.testing.assert_array_equal(filt.profiles().theta_var, prof.theta_var)


@pytest.mark.slow
def test_filter_matches_independent_batch_reference():
    """Every lap the filter's mean θ is the weighted batch solution of (5-14) and its variance θ is
    the weighted batch solution of (5-17) on r = (e − Hθ_b̄(j))² of each lap (5-18) (with θ_b̄(j)
    the mean estimate of that same lap), prior θ̄_σ² = 0.15² at every knot, Π₀⁻¹ = UᵀU."""
    rng = np.random.default_rng(405)
    p = PiecewiseLinear(NB, L)
    truth = _smooth_knot_values(rng)
    U = p.regressors(_uniform_eta(N_SUB))
    filt = BiasProfileFilter(p, n_anchors=1, forgetting=LAM, prior_variance=PRIOR_VAR,
                             n_prior_samples=N_SUB)
    Hs, es, rs = [], [], []
    for j in range(1, 9):
        eta = rng.uniform(0, L, int(rng.integers(200, 600)))
        e = p.evaluate(eta, truth) + 0.05 * rng.standard_normal(eta.size)
        filt.update(np.zeros(eta.size, dtype=int), eta, e)
        H = p.regressors(eta)
        Hs.append(H)
        es.append(e)
        weights = LAM ** (j - np.arange(1, j + 1))
        theta_mean = _weighted_batch(U, np.zeros(NB), Hs, es, weights, LAM ** j)
        rs.append((e - H @ theta_mean) ** 2)
        theta_var = _weighted_batch(U, np.full(NB, PRIOR_VAR), Hs, rs, weights, LAM ** j)
        prof = filt.profiles()
        np.testing.assert_allclose(prof.theta_mean[0], theta_mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(prof.theta_var[0], theta_var, rtol=0, atol=1e-9)


# ------------------------------------------------------------------ 5. variance profile recovery


@pytest.mark.slow
def test_filter_variance_profile_recovers_known_variance():
    """errors = b(η) + N(0, σ²(η)), σ = 0.02 m on [0, L/2) and 0.2 m on [L/2, L); 8000 samples per
    lap, 40 laps, λ̄ = 0.9 (the prior has decayed to λ̄⁴⁰ ≈ 1.5 %·N_sub/8000 of one lap: negligible).

    Tolerance: r = (e − hᵀθ)² has mean σ²(1 − O(leverage)) and std √2 σ². Leverage per sample is
    hᵀΦ⁻¹h ≈ 1.73 N_b/(m W₁) ≈ 0.1 % (m = 8000, W₁ ≈ 10), so the degrees-of-freedom bias of the
    squared residuals is negligible. In steady state W₁²/W₂ = (1+λ̄)/(1−λ̄) = 19 effective laps,
    so the relative std of θ_σ² at a knot is √2·√(1.73·50/(8000·19)) ≈ 3.4 %; ≤ 18 % is > 5 std.
    A step in σ² is not representable: the least-squares hat-function fit rings with a decay of
    (2−√3) ≈ 0.27 per knot, and the 100× step needs ~5 knots to fall below 1 % of the low side,
    so points within 6 knot spacings of the transitions (η = 0 ≡ L and L/2) are excluded."""
    rng = np.random.default_rng(505)
    p = PiecewiseLinear(NB, L)
    truth = _smooth_knot_values(rng, amplitude=0.1)

    def sigma(eta):
        return np.where(np.mod(eta, L) < L / 2, 0.02, 0.2)

    filt = BiasProfileFilter(p, n_anchors=1, forgetting=LAM, prior_variance=PRIOR_VAR,
                             n_prior_samples=N_SUB, variance_floor=1e-6)
    m = 8000
    for _ in range(40):
        eta = rng.uniform(0, L, m)
        err = p.evaluate(eta, truth) + sigma(eta) * rng.standard_normal(m)
        prof = filt.update(np.zeros(m, dtype=int), eta, err)
    grid = np.linspace(0, L, 1000, endpoint=False)
    spacing = L / NB
    dist = np.minimum.reduce([grid, np.abs(grid - L / 2), L - grid])
    away = dist > 6 * spacing
    rel = prof.variance(0, grid) / sigma(grid) ** 2 - 1
    low, high = away & (grid < L / 2), away & (grid > L / 2)
    assert low.sum() > 200 and high.sum() > 200
    assert np.max(np.abs(rel[low])) < 0.18, np.max(np.abs(rel[low]))
    assert np.max(np.abs(rel[high])) < 0.18, np.max(np.abs(rel[high]))
    # the two halves are clearly distinguished (true ratio 100)
    assert np.median(prof.variance(0, grid[high])) / np.median(prof.variance(0, grid[low])) > 70
    # the mean is still recovered under heteroscedastic noise
    assert np.max(np.abs(prof.mean(0, grid[away]) - p.evaluate(grid[away], truth))) < 0.02


# ------------------------------------------------------------------ 6. prior variance, floor


@pytest.mark.parametrize("param", _parametrizations(), ids=lambda p: p.kind)
def test_anchor_without_data_keeps_prior_variance(param):
    rng = np.random.default_rng(606)
    filt = BiasProfileFilter(param, n_anchors=3, forgetting=LAM, prior_variance=PRIOR_VAR,
                             n_prior_samples=N_SUB, variance_floor=1e-4)
    grid = np.linspace(0, L, 301, endpoint=False)
    # before any data: prior everywhere, for every anchor
    prof = filt.profiles()
    for a in range(3):
        np.testing.assert_allclose(prof.variance(a, grid), PRIOR_VAR, rtol=1e-12, atol=0)
        np.testing.assert_array_equal(prof.mean(a, grid), 0.0)
    for _ in range(12):
        anchor = rng.choice([0, 2], 500)  # anchor 1 never ranged
        eta = rng.uniform(0, L, anchor.size)
        err = 0.1 + 0.03 * rng.standard_normal(anchor.size)
        prof = filt.update(anchor, eta, err)
    np.testing.assert_allclose(prof.variance(1, grid), PRIOR_VAR, rtol=1e-12, atol=0)
    np.testing.assert_allclose(prof.mean(1, grid), 0.0, rtol=0, atol=1e-15)
    if param.kind == "fourier":
        # the constant term carries the prior variance; the harmonics stay 0
        expected = np.zeros(param.n_basis)
        expected[0] = PRIOR_VAR
        np.testing.assert_allclose(prof.theta_var[1], expected, rtol=0, atol=1e-15)
    else:
        np.testing.assert_allclose(prof.theta_var[1], PRIOR_VAR, rtol=1e-12, atol=0)
    # the anchors with data (~250 samples/lap) have moved far from the prior toward 0.03²: after
    # 12 laps the prior keeps weight λ̄¹²·N_sub ≈ 121 samples vs ≈ 250·Σλ̄ᵏ ≈ 1800, so the variance
    # is ≈ (121·0.15² + 1800·0.03²)/1921 ≈ 0.0023 m²
    for a in (0, 2):
        med = np.median(prof.variance(a, grid))
        assert 0.03 ** 2 < med < 0.2 * PRIOR_VAR, med
        assert abs(np.median(prof.mean(a, grid)) - 0.1) < 0.01


@pytest.mark.parametrize("param", _parametrizations(), ids=lambda p: p.kind)
def test_variance_floor_applied_when_evaluated(param):
    rng = np.random.default_rng(607)
    floor = 0.01
    filt = BiasProfileFilter(param, n_anchors=1, forgetting=LAM, prior_variance=PRIOR_VAR,
                             n_prior_samples=N_SUB, variance_floor=floor)
    for _ in range(12):
        eta = rng.uniform(0, L, N_SUB)
        prof = filt.update(np.zeros(eta.size, dtype=int), eta, 0.001 * rng.standard_normal(eta.size))
    grid = np.linspace(0, L, 301, endpoint=False)
    raw = param.evaluate(grid, prof.theta_var[0])
    # λ̄¹² 0.15² / (λ̄¹² + Σλ̄ᵏ) ≈ 0.0225·0.28/7.5 ≈ 8e-4 < floor: the raw profile is below it
    assert np.all(raw < floor)
    assert prof.variance_floor == floor
    np.testing.assert_array_equal(prof.variance(0, grid), floor)
    _, var = prof.mean_and_variance(0, grid)
    np.testing.assert_array_equal(var, floor)


# ------------------------------------------------------------------ 7. anchor independence


def test_anchors_are_independent():
    rng = np.random.default_rng(707)
    p = PiecewiseLinear(NB, L)
    fa = BiasProfileFilter(p, n_anchors=2, forgetting=LAM)
    fb = BiasProfileFilter(p, n_anchors=2, forgetting=LAM)
    solo = BiasProfileFilter(p, n_anchors=2, forgetting=LAM)
    for _ in range(6):
        eta1 = rng.uniform(0, L, 300)
        e1 = 0.05 * np.cos(2 * np.pi * eta1 / L) + 0.02 * rng.standard_normal(300)
        eta0 = rng.uniform(0, L, 250)
        e0a = 0.3 + 0.1 * rng.standard_normal(250)
        e0b = -0.2 + 0.05 * rng.standard_normal(250)
        a = np.r_[np.zeros(250, dtype=int), np.ones(300, dtype=int)]
        perm = rng.permutation(a.size)  # interleaved anchors, as in a real lap
        fa.update(a[perm], np.r_[eta0, eta1][perm], np.r_[e0a, e1][perm])
        fb.update(a[perm], np.r_[eta0, eta1][perm], np.r_[e0b, e1][perm])
        solo.update(np.ones(300, dtype=int), eta1, e1)
    pa, pb, ps = fa.profiles(), fb.profiles(), solo.profiles()
    # anchor 0 differs, anchor 1 is unaffected by anchor 0's data (same data order => same θ)
    assert np.max(np.abs(pa.theta_mean[0] - pb.theta_mean[0])) > 0.1
    np.testing.assert_allclose(pa.theta_mean[1], pb.theta_mean[1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(pa.theta_var[1], pb.theta_var[1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(pa.theta_mean[1], ps.theta_mean[1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(pa.theta_var[1], ps.theta_var[1], rtol=0, atol=1e-13)
    # and the solo filter's anchor 0 (never ranged) is still at the prior
    np.testing.assert_array_equal(ps.theta_mean[0], 0.0)


@pytest.mark.parametrize("param", _parametrizations(), ids=lambda p: p.kind)
def test_filter_stacked_solve_is_the_per_anchor_update_bit_for_bit(param):
    """The filter solves all anchors' systems in one stacked call: the same θ, bit for bit, as one
    ``RecursiveLeastSquares.update`` per anchor on that anchor's rows (mean first, then the
    variance on the squared residuals of the new mean), lap after lap, with an anchor that has no
    ranges in some laps."""
    rng = np.random.default_rng(709)
    n_anchors = 5
    filt = BiasProfileFilter(param, n_anchors=n_anchors, forgetting=LAM, n_prior_samples=N_SUB)
    W = uniform_prior_weight(param, N_SUB)
    unit = unit_coefficients(param)
    mean = [RecursiveLeastSquares(W, 0.0, LAM) for _ in range(n_anchors)]
    var = [RecursiveLeastSquares(W, PRIOR_VAR * unit, LAM) for _ in range(n_anchors)]
    for lap in range(6):
        a = rng.integers(0, n_anchors - (lap % 2), 1200)   # anchor 4 silent on odd laps
        eta = rng.uniform(0, L, a.size)
        e = 0.1 * np.sin(2 * np.pi * eta / L + a) + 0.03 * rng.standard_normal(a.size)
        prof = filt.update(a, eta, e)
        for k in range(n_anchors):
            H = param.regressors(eta[a == k])
            theta_mean = mean[k].update(H, e[a == k])
            var[k].update(H, (e[a == k] - H @ theta_mean) ** 2)
        assert np.array_equal(prof.theta_mean, np.stack([f.theta for f in mean]))
        assert np.array_equal(prof.theta_var, np.stack([f.theta for f in var]))


# ------------------------------------------------------------------ 8. state round trip


@pytest.mark.parametrize("param", _parametrizations(), ids=lambda p: p.kind)
@pytest.mark.slow
def test_state_round_trip_continues_identically(param):
    rng = np.random.default_rng(808)
    laps = []
    for _ in range(8):
        a = rng.integers(0, 3, 600)
        eta = rng.uniform(0, L, a.size)
        laps.append((a, eta, 0.1 * np.sin(eta) + 0.05 * rng.standard_normal(a.size)))
    f1 = BiasProfileFilter(param, n_anchors=3, forgetting=LAM)
    for lap in laps[:4]:
        f1.update(*lap)
    state = f1.state()
    f2 = BiasProfileFilter(param, n_anchors=3, forgetting=LAM)
    f2.load_state(state)
    assert f2.iterations == f1.iterations == 4
    np.testing.assert_array_equal(f2.profiles().theta_mean, f1.profiles().theta_mean)
    np.testing.assert_array_equal(f2.profiles().theta_var, f1.profiles().theta_var)
    snapshot = {k: [{kk: vv.copy() for kk, vv in s.items()} for s in state[k]] for k in ("mean", "var")}
    for lap in laps[4:]:
        p1, p2 = f1.update(*lap), f2.update(*lap)
        np.testing.assert_array_equal(p1.theta_mean, p2.theta_mean)
        np.testing.assert_array_equal(p1.theta_var, p2.theta_var)
    assert f2.iterations == f1.iterations == 8
    # continuing did not modify the state dict that was loaded
    for k in ("mean", "var"):
        for s, snap in zip(state[k], snapshot[k]):
            for kk in snap:
                np.testing.assert_array_equal(s[kk], snap[kk])
    # a fresh filter differs (the round trip carried real information)
    fresh = BiasProfileFilter(param, n_anchors=3, forgetting=LAM)
    for lap in laps[4:]:
        fresh.update(*lap)
    assert np.max(np.abs(fresh.profiles().theta_mean - f1.profiles().theta_mean)) > 1e-6


def test_rls_state_round_trip_and_shape_errors():
    rng = np.random.default_rng(809)
    p = PiecewiseLinear(NB, L)
    W = uniform_prior_weight(p, N_SUB)
    r1 = RecursiveLeastSquares(W, 0.0, LAM)
    for eta, e in _laps(rng, 3):
        r1.update(p.regressors(eta), e)
    st = r1.state()
    r2 = RecursiveLeastSquares(W, 0.0, LAM)
    r2.load_state(st)
    for eta, e in _laps(rng, 2):
        H = p.regressors(eta)
        np.testing.assert_array_equal(r1.update(H, e), r2.update(H, e))
    # state() returns copies
    st2 = r1.state()
    st2["theta"][:] = 99.0
    assert not np.any(r1.theta == 99.0)
    good = r1.state()
    for key, bad in (("phi", np.eye(NB - 1)), ("phi", np.zeros(NB)), ("s", np.zeros(NB + 1)),
                     ("theta", np.zeros((NB, 1))), ("theta", np.zeros(3))):
        broken = dict(good, **{key: bad})
        with pytest.raises(ValueError):
            RecursiveLeastSquares(W, 0.0, LAM).load_state(broken)


def test_filter_load_state_rejects_wrong_shapes():
    p = PiecewiseLinear(NB, L)
    f3 = BiasProfileFilter(p, n_anchors=3)
    with pytest.raises(ValueError):
        BiasProfileFilter(p, n_anchors=2).load_state(f3.state())
    with pytest.raises(ValueError):
        BiasProfileFilter(p, n_anchors=4).load_state(f3.state())
    # state of a filter with a different N_b
    other = BiasProfileFilter(PiecewiseLinear(NB + 1, L), n_anchors=3).state()
    with pytest.raises(ValueError):
        f3.load_state(other)
    with pytest.raises(ValueError):
        BiasProfileFilter(Fourier(21, L), n_anchors=3).load_state(f3.state())


# ------------------------------------------------------------------ 9. forgetting factor range


@pytest.mark.parametrize("lam", [0.0, -0.1, 1.0 + 1e-12, 1.5, float("nan")])
def test_forgetting_outside_unit_interval_raises(lam):
    W = np.eye(3)
    with pytest.raises(ValueError):
        RecursiveLeastSquares(W, 0.0, forgetting=lam)
    with pytest.raises(ValueError):
        BiasProfileFilter(PiecewiseLinear(NB, L), n_anchors=2, forgetting=lam)


@pytest.mark.parametrize("lam", [1e-6, 0.5, 1.0])
def test_forgetting_inside_unit_interval_accepted(lam):
    assert RecursiveLeastSquares(np.eye(3), 0.0, forgetting=lam).forgetting == lam
    BiasProfileFilter(PiecewiseLinear(NB, L), n_anchors=1, forgetting=lam)

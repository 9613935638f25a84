"""Tests for uwb_ibe.protocol.bias (thesis (2-7)..(2-13)) against independent references."""

import math

import numpy as np
import pytest

from uwb_ibe.protocol.bias import (
    BiasProfiles,
    Fourier,
    PiecewiseLinear,
    fit_least_squares,
    make_parametrization,
)

L = 23.7  # metres, deliberately not a round number


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def _eta(rng, m=200):
    # includes negatives and values beyond one lap to exercise the modulo
    return rng.uniform(-2 * L, 3 * L, m)


# ---------------------------------------------------------------- piece-wise linear


@pytest.mark.parametrize("n", [2, 3, 7, 100])
def test_pwl_regressors_partition_of_unity(rng, n):
    h = PiecewiseLinear(n, L).regressors(_eta(rng))
    assert h.shape == (200, n) and h.dtype == np.float64
    assert np.all(h >= 0.0)
    np.testing.assert_allclose(h.sum(axis=1), 1.0, atol=1e-14)
    assert np.all((h > 0).sum(axis=1) <= 2)


@pytest.mark.parametrize("n", [2, 5, 12])
def test_pwl_interpolates_at_knots(rng, n):
    p = PiecewiseLinear(n, L)
    knots = np.arange(n) * L / n
    np.testing.assert_allclose(p.regressors(knots), np.eye(n), atol=1e-12)
    theta = rng.normal(size=n)
    np.testing.assert_allclose(p.evaluate(knots, theta), theta, atol=1e-12)
    # the knot after the last one is knot 0 again (eta = L)
    np.testing.assert_allclose(p.evaluate([L, 2 * L, -L], theta), theta[0], atol=1e-12)


def test_pwl_periodic(rng):
    p = PiecewiseLinear(9, L)
    eta = rng.uniform(0, L, 50)
    theta = rng.normal(size=9)
    for k in (-2, 1, 3):
        np.testing.assert_allclose(p.regressors(eta + k * L), p.regressors(eta), atol=1e-12)
        np.testing.assert_allclose(p.evaluate(eta + k * L, theta), p.evaluate(eta, theta), atol=1e-12)


@pytest.mark.parametrize("n", [2, 6, 31])
def test_pwl_midpoints_linear_including_wrap(rng, n):
    p = PiecewiseLinear(n, L)
    theta = rng.normal(size=n)
    dx = L / n
    mids = (np.arange(n) + 0.5) * dx
    expected = 0.5 * (theta + np.roll(theta, -1))  # segment n-1 averages theta[n-1] and theta[0]
    np.testing.assert_allclose(p.evaluate(mids, theta), expected, atol=1e-12)
    # a quarter of the way along each segment, too
    q = (np.arange(n) + 0.25) * dx
    np.testing.assert_allclose(p.evaluate(q, theta), 0.75 * theta + 0.25 * np.roll(theta, -1), atol=1e-12)


def test_pwl_against_np_interp(rng):
    n = 13
    p = PiecewiseLinear(n, L)
    theta = rng.normal(size=n)
    eta = _eta(rng)
    ref = np.interp(np.mod(eta, L), np.arange(n + 1) * L / n, np.append(theta, theta[0]))
    np.testing.assert_allclose(p.evaluate(eta, theta), ref, atol=1e-12)


# ---------------------------------------------------------------- shared evaluate contract


@pytest.mark.parametrize("p", [PiecewiseLinear(8, L), Fourier(11, L), Fourier(1, L)])
def test_evaluate_matches_regressors(rng, p):
    eta = _eta(rng, 40)
    h = p.regressors(eta)
    theta = rng.normal(size=p.n_basis)
    np.testing.assert_allclose(p.evaluate(eta, theta), h @ theta, atol=1e-12)
    thetas = rng.normal(size=(4, p.n_basis))
    out = p.evaluate(eta, thetas)
    assert out.shape == (4, 40)
    np.testing.assert_allclose(out, thetas @ h.T, atol=1e-12)
    rows = rng.normal(size=(40, p.n_basis))
    np.testing.assert_allclose(p.evaluate_at(eta, rows), np.sum(h * rows, axis=1), atol=1e-12)
    with pytest.raises(ValueError):
        p.evaluate(eta, np.zeros(p.n_basis + 1))
    with pytest.raises(ValueError):
        p.evaluate_at(eta, np.zeros((39, p.n_basis)))


# ---------------------------------------------------------------- Fourier


@pytest.mark.parametrize("n", [1, 3, 11])
def test_fourier_direct_formula(rng, n):
    eta = _eta(rng, 30)
    ref = np.empty((eta.size, n))
    for m, e in enumerate(eta):
        for i in range(1, n + 1):  # 1-based, (2-13)
            arg = 2 * math.pi * (i // 2) * e / L
            ref[m, i - 1] = math.cos(arg) if i % 2 == 1 else math.sin(arg)
    np.testing.assert_allclose(Fourier(n, L).regressors(eta), ref, atol=1e-12)
    assert np.all(ref[:, 0] == 1.0)


def test_fourier_orthogonal_on_uniform_grid():
    n, m = 11, 64
    eta = np.arange(m) * L / m
    h = Fourier(n, L).regressors(eta)
    gram = h.T @ h / m
    expected = np.diag([1.0] + [0.5] * (n - 1))
    np.testing.assert_allclose(gram, expected, atol=1e-12)


def test_fourier_periodic(rng):
    p = Fourier(9, L)
    eta = rng.uniform(0, L, 50)
    np.testing.assert_allclose(p.regressors(eta + L), p.regressors(eta), atol=1e-12)
    np.testing.assert_allclose(p.regressors(eta - 3 * L), p.regressors(eta), atol=1e-11)


# ---------------------------------------------------------------- construction


def test_constructor_validation():
    for bad in (0, 1, -3):
        with pytest.raises(ValueError):
            PiecewiseLinear(bad, L)
    for bad in (0, 2, 10, -1):
        with pytest.raises(ValueError):
            Fourier(bad, L)
    for bad_len in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            PiecewiseLinear(4, bad_len)
        with pytest.raises(ValueError):
            Fourier(5, bad_len)
    with pytest.raises(ValueError):
        PiecewiseLinear(4.5, L)


def test_make_parametrization():
    p = make_parametrization("fourier", 11, L)
    assert isinstance(p, Fourier) and p.n_basis == 11 and p.path_length == L
    q = make_parametrization("piecewise_linear", 100, L)
    assert isinstance(q, PiecewiseLinear) and q.kind == "piecewise_linear"
    with pytest.raises(ValueError, match="fourier.*piecewise_linear|piecewise_linear.*fourier"):
        make_parametrization("spline", 5, L)


# ---------------------------------------------------------------- least squares


@pytest.mark.parametrize("p", [PiecewiseLinear(20, L), Fourier(11, L)])
def test_fit_recovers_theta_noise_free(rng, p):
    theta = rng.normal(size=p.n_basis)
    eta = rng.uniform(0, L, 500)
    fit = fit_least_squares(p, eta, p.evaluate(eta, theta))
    np.testing.assert_allclose(fit, theta, atol=1e-8)


@pytest.mark.parametrize("p", [PiecewiseLinear(15, L), Fourier(7, L)])
def test_fit_matches_lstsq_noisy(rng, p):
    eta = rng.uniform(0, L, 300)
    values = 0.3 * np.sin(eta) + rng.normal(scale=0.05, size=eta.size)
    ref = np.linalg.lstsq(p.regressors(eta), values, rcond=None)[0]
    np.testing.assert_allclose(fit_least_squares(p, eta, values), ref, atol=1e-7)
    np.testing.assert_allclose(fit_least_squares(p, eta, values, ridge=0.0), ref, atol=1e-12)


def test_fit_ridge_is_scale_free_and_regularises(rng):
    p = PiecewiseLinear(10, L)
    eta = rng.uniform(0, L / 2, 100)  # half the knots see no data
    values = rng.normal(size=100)
    ridge = 1e-3
    a = fit_least_squares(p, eta, values, ridge=ridge)
    assert np.all(np.isfinite(a))
    # closed-form reference: (H^T H + lam I) theta = H^T y, lam = ridge * trace(H^T H) / N_b
    h = p.regressors(eta)
    g = h.T @ h
    ref = np.linalg.solve(g + ridge * np.trace(g) / 10 * np.eye(10), h.T @ values)
    np.testing.assert_allclose(a, ref, atol=1e-10)
    # scale-free: repeating every sample 5 times leaves the fit unchanged
    b = fit_least_squares(p, np.tile(eta, 5), np.tile(values, 5), ridge=ridge)
    np.testing.assert_allclose(b, a, atol=1e-10)
    # unseen knots are pulled to zero by the ridge
    np.testing.assert_allclose(a[6:10], 0.0, atol=1e-12)
    with pytest.raises(ValueError):
        fit_least_squares(p, eta, values[:-1])
    with pytest.raises(ValueError):
        fit_least_squares(p, eta, values, ridge=-1.0)


# ---------------------------------------------------------------- BiasProfiles


def _profiles(rng, p, a=4, floor=0.0):
    return BiasProfiles(p, rng.normal(size=(a, p.n_basis)), rng.normal(size=(a, p.n_basis)), floor)


@pytest.mark.parametrize("p", [PiecewiseLinear(12, L), Fourier(11, L)])
def test_profiles_agree_with_regressors(rng, p):
    bp = _profiles(rng, p, floor=0.1)
    eta = _eta(rng, 18)
    h = p.regressors(eta)
    for a in range(bp.n_anchors):
        m_ref = h @ bp.theta_mean[a]
        v_ref = np.maximum(h @ bp.theta_var[a], 0.1)
        np.testing.assert_allclose(bp.mean(a, eta), m_ref, atol=1e-12)
        np.testing.assert_allclose(bp.variance(a, eta), v_ref, atol=1e-12)
        m, v = bp.mean_and_variance(a, eta)
        np.testing.assert_allclose(m, m_ref, atol=1e-12)
        np.testing.assert_allclose(v, v_ref, atol=1e-12)
    with pytest.raises(IndexError):
        bp.mean(bp.n_anchors, eta)


def test_variance_floor_applied(rng):
    p = Fourier(5, L)
    tv = np.zeros((2, 5))
    tv[0, 0] = -1.0  # negative constant variance -> floor
    tv[1, 0] = 2.0
    bp = BiasProfiles(p, np.zeros((2, 5)), tv, variance_floor=0.25)
    eta = _eta(rng, 10)
    np.testing.assert_array_equal(bp.variance(0, eta), 0.25)
    np.testing.assert_allclose(bp.variance(1, eta), 2.0)
    assert np.all(bp.mean_and_variance(0, eta)[1] == 0.25)


def test_zeros(rng):
    bp = BiasProfiles.zeros(PiecewiseLinear(6, L), 3)
    assert bp.n_anchors == 3 and bp.theta_mean.shape == (3, 6) and bp.variance_floor == 0.0
    m, v = bp.mean_and_variance(2, _eta(rng, 5))
    assert np.all(m == 0.0) and np.all(v == 0.0)


@pytest.mark.parametrize("p", [PiecewiseLinear(12, L), Fourier(11, L)])
def test_round_trip(rng, p):
    bp = _profiles(rng, p, floor=0.01)
    d = bp.to_dict()
    assert set(d) == {"kind", "n_basis", "path_length", "theta_mean", "theta_var", "variance_floor"}
    assert type(d["kind"]) is str and type(d["n_basis"]) is int and type(d["path_length"]) is float
    back = BiasProfiles.from_dict(d)
    assert type(back.parametrization) is type(p)
    assert back.parametrization.n_basis == p.n_basis and back.parametrization.path_length == L
    np.testing.assert_array_equal(back.theta_mean, bp.theta_mean)
    np.testing.assert_array_equal(back.theta_var, bp.theta_var)
    assert back.variance_floor == 0.01
    eta = _eta(rng, 18)
    np.testing.assert_array_equal(back.mean(1, eta), bp.mean(1, eta))
    # to_dict returns copies
    d["theta_mean"][0, 0] += 1.0
    assert bp.theta_mean[0, 0] != d["theta_mean"][0, 0]


def test_bad_shapes_raise(rng):
    p = Fourier(5, L)
    good = np.zeros((3, 5))
    bad_cases = [
        (np.zeros((3, 4)), good),
        (good, np.zeros((3, 6))),
        (np.zeros(5), good),
        (good, np.zeros((2, 5))),
        (np.full((3, 5), np.nan), good),
        (good, np.full((3, 5), np.inf)),
    ]
    for tm, tv in bad_cases:
        with pytest.raises(ValueError):
            BiasProfiles(p, tm, tv)
    with pytest.raises(ValueError):
        BiasProfiles(p, good, good, variance_floor=-1.0)
    d = BiasProfiles(p, good, good).to_dict()
    for key, val in [("theta_mean", np.zeros((3, 4))), ("theta_var", np.full((3, 5), np.nan)),
                     ("kind", "nope"), ("n_basis", 4)]:
        with pytest.raises(ValueError):
            BiasProfiles.from_dict({**d, key: val})
    with pytest.raises(ValueError, match="missing"):
        BiasProfiles.from_dict({k: v for k, v in d.items() if k != "theta_var"})

"""The compiled MAP (offboard/map_jacobians.py) against PyTorch autodiff and LAPACK.

References, independent of the code under test:

* the hand-written Jacobians, accumulated into JᵀWJ and JᵀWr, against ``torch.func``'s
  forward-mode Jacobians of the residual functions in ``uwb_ibe.offboard.map_problem`` (the autodiff
  assembler, itself checked against central finite differences in test_spline_map.py), on
  noisy data with both priors, for antenna offsets and bias trajectories, least squares and
  the Huber loss with NLOS outliers in the ranges;
* the banded-plus-arrow Cholesky against ``np.linalg.solve``;
* a whole solve with the analytic Jacobians against the same solve with autodiff's;
* the compiled classifier iterations against the vectorised numpy ones they replaced.
"""
import numpy as np
import pytest
import torch

from uwb_ibe.offboard import classifier as cl
from uwb_ibe.offboard import map_problem as mp
from uwb_ibe.offboard import spline_map as sm
from uwb_ibe.offboard.bspline import UniformCubicBSpline
from uwb_ibe.offboard.map_jacobians import BANDWIDTH, CompiledProblem, solve_arrow, solver_order
from tests.test_spline_map import ANCHORS, make_problem, near_solution, onboard_guess, true_position


def _assembler(bias_control_points, robust_scale, outliers=0.0):
    return near_solution(bias_control_points, robust_scale, outliers=outliers, bias_jitter=0.01)


CASES = [(0, 0.0, 0.0, False), (0, 2.0, 0.3, False), (6, 0.0, 0.0, False), (6, 2.0, 0.3, False),
         (0, 2.0, 0.3, True)]
IDS = ["offsets-ls", "offsets-huber-nlos", "trajectories-ls", "trajectories-huber-nlos", "offsets-hardware-priors"]


@pytest.mark.parametrize("bias_cp, huber, outliers, hardware", CASES, ids=IDS)
@pytest.mark.slow
def test_normal_equations_equal_autodiffs(bias_cp, huber, outliers, hardware):
    asm, x = (_assembler(bias_cp, huber, outliers=outliers) if not hardware else
              near_solution(bias_cp, huber, outliers=outliers, bias_jitter=0.01, hardware_priors=True))
    _check_normal_equations(asm, x, huber)


def test_normal_equations_of_tdoa_differences_equal_autodiffs():
    """TDOA range differences with offsets o_B − o_A, the Huber loss and NLOS outliers."""
    asm, x = near_solution(0, 2.0, outliers=0.3, bias_jitter=0.01, tdoa=True)
    assert asm.rng[5].all() and asm.rng_bias_idx.shape[1] == 2
    _check_normal_equations(asm, x, 2.0)


def _check_normal_equations(asm, x, huber):
    r, J = asm.linearize(torch.as_tensor(x))          # rows already carry the IRLS weights √w
    order = solver_order(asm.K, asm.n)
    H_ref, g_ref = (J.T @ J)[np.ix_(order, order)], (J.T @ r)[order]
    compiled = CompiledProblem(asm)
    H, g, cost = compiled.normal_equations(x)
    scale_H, scale_g = np.abs(H_ref).max(), np.abs(g_ref).max()
    assert np.abs(H - H_ref).max() <= 1e-12 * scale_H
    assert np.abs(g - g_ref).max() <= 1e-12 * scale_g
    cost_ref = asm.cost(torch.as_tensor(x))
    assert cost == pytest.approx(cost_ref, rel=1e-12) and compiled.cost(x) == pytest.approx(cost_ref, rel=1e-12)
    r_imu, r_rng, r_bar, _ = (v.numpy() for v in asm.residuals(torch.as_tensor(x)))
    mine = compiled.residuals(x)
    for a, b in zip(mine, (r_imu, r_rng, r_bar)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    if huber:
        # the case exercises the Huber loss: some ranges lie on its linear part, and their weight
        # k/|r| < 1 shows in H (a least-squares H differs)
        assert np.mean(np.abs(r_rng) > huber) > 0.05
        asm.robust_scale = 0.0
        H_ls, _, _ = CompiledProblem(asm).normal_equations(x)
        assert np.abs(H_ls - H).max() > 1e-3 * scale_H


def test_h_is_banded_plus_arrow_in_the_solver_order():
    """The structure the arrow Cholesky relies on: outside the control points' band and the arrow,
    H is exactly zero."""
    asm, x = _assembler(0, 0.0)
    H, _, _ = CompiledProblem(asm).normal_equations(x)
    nb = 7 * asm.K
    i, j = np.indices(H.shape)
    outside = (i < nb) & (j < nb) & (np.abs(i - j) > BANDWIDTH)
    assert np.all(H[outside] == 0.0)
    assert np.any(H[(i < nb) & (np.abs(i - j) == BANDWIDTH)] != 0.0)  # the band is no wider than needed


def _arrow_matrix(rng, K, m, scale=1.0):
    n = 7 * K + m
    A = np.zeros((n, n))
    for blk in range(K - 3):                           # overlapping 28 × 28 blocks, as 4-point residuals give
        s = slice(7 * blk, 7 * blk + 28)
        G = rng.standard_normal((40, 28))
        A[s, s] += G.T @ G
    C = rng.standard_normal((7 * K, m)) * (rng.uniform(size=(7 * K, 1)) < 0.5)
    A[: 7 * K, 7 * K:] = C
    A[7 * K:, : 7 * K] = C.T
    A[7 * K:, 7 * K:] = rng.standard_normal((m, m))
    A[7 * K:, 7 * K:] = A[7 * K:, 7 * K:] @ A[7 * K:, 7 * K:].T
    return A + scale * n * np.eye(n)


@pytest.mark.parametrize("K, m", [(5, 1), (33, 9), (20, 49)])
def test_arrow_solve_equals_lapack(K, m):
    rng = np.random.default_rng(K + m)
    M = _arrow_matrix(rng, K, m)
    b = rng.standard_normal(M.shape[0])
    B = rng.standard_normal((M.shape[0], 5))
    np.testing.assert_allclose(solve_arrow(M, b, K), np.linalg.solve(M, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(solve_arrow(M, B, K), np.linalg.solve(M, B), rtol=1e-10, atol=1e-12)


def test_arrow_solve_falls_back_to_lapack_where_not_positive_definite():
    rng = np.random.default_rng(3)
    M = _arrow_matrix(rng, 6, 2)
    M[-1, -1] = -1e6                                  # indefinite: Cholesky fails at the last pivot
    b = rng.standard_normal(M.shape[0])
    np.testing.assert_array_equal(solve_arrow(M, b, 6), np.linalg.solve(M, b))
    with pytest.raises(np.linalg.LinAlgError):
        solve_arrow(np.zeros((7 * 6 + 2, 7 * 6 + 2)), b, 6)


@pytest.mark.parametrize("robust_scale", [pytest.param(0.0, marks=pytest.mark.slow), 2.0], ids=["ls", "huber"])
def test_a_solve_with_analytic_jacobians_equals_the_autodiff_solve(robust_scale):
    rng = np.random.default_rng(11)
    P = make_problem(4.0, rng=rng)
    P.robust_scale = robust_scale
    P.range = P.range.copy()
    P.range[::9] += 0.4                                # some NLOS ranges for the Huber loss to meet
    te, pe, qe = onboard_guess(4.0)
    runs = [sm.solve_map(P, pe, qe, te, baro_offset=0.0, max_iterations=15, jacobian=j)
            for j in ("analytic", "autodiff")]
    a, b = runs
    assert a.converged and b.converged and a.iterations == b.iterations
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-10)
    np.testing.assert_allclose(a.position_control, b.position_control, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.quaternion_control, b.quaternion_control, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.antenna_offset, b.antenna_offset, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.translation_std, b.translation_std, rtol=1e-8)
    assert a.rms == pytest.approx(b.rms, rel=1e-10)
    with pytest.raises(ValueError, match="jacobian"):
        sm.solve_map(P, pe, qe, te, jacobian="numeric")


def test_compiled_classifier_iterations_equal_the_numpy_ones():
    """Every (subsequence, combination) problem of a lap with NLOS ranges: the same residuals and
    positions to rounding (the 3×3 solve is a Cholesky instead of LU), the same choices."""
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 6.0, 1 / 200)
    anchor = np.arange(t.size) % len(ANCHORS)
    p = true_position(t)
    z = np.linalg.norm(ANCHORS[anchor] - p, axis=1) + 0.05 * rng.standard_normal(t.size)
    nlos = (anchor == 2) & (t > 2.0) | (anchor == 5) & (t < 3.5)
    z[nlos] += rng.uniform(0.2, 0.6, nlos.sum())
    mid = cl.subsequence_mid_times(t, len(ANCHORS))
    out = {}
    real = cl._gauss_newton
    for compiled in (True, False):
        cl._gauss_newton = lambda *a, compiled_=compiled, **k: real(*a, compiled=compiled_, **k)
        try:
            out[compiled] = cl.classify_reliable(t, anchor, z, ANCHORS, 5, initial_position=true_position(mid),
                                                 return_all=True)
        finally:
            cl._gauss_newton = real
    a, b = out[True], out[False]
    np.testing.assert_allclose(a.diagnostics["residual_all"], b.diagnostics["residual_all"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(a.diagnostics["position_all"], b.diagnostics["position_all"], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(a.reliable, b.reliable)
    assert a.diagnostics["n_unconverged"] == b.diagnostics["n_unconverged"]
    assert np.mean(~a.reliable[nlos]) > 0.5           # the case is not trivial: most NLOS ranges are excluded


def test_normal_equations_with_bias_regressors_equal_autodiffs():
    """The regressor form of the range bias (h_kᵀθ_a per range, the SBE's profile in batch form):
    compiled JᵀJ, Jᵀr and cost against autodiff's, with random regressor rows (N_b = 5)."""
    from tests.test_spline_map import make_problem, true_position, true_quaternion

    rng = np.random.default_rng(41)
    P = make_problem(3.0, rng=rng)
    P.attitude_prior_std = 0.02
    P.bias_regressors = rng.standard_normal((len(P.range_time), 5))
    s = UniformCubicBSpline(0.0, 3.0, 0.5)
    t = np.arange(3001) / 1000.0
    cp = s.fit(t, true_position(t)) + 0.01 * rng.standard_normal((s.n_control, 3))
    cq = s.fit(t, true_quaternion(t))
    asm = mp._Assembler(s, P)
    assert asm.L == 5
    asm.cq0 = torch.as_tensor(cq / np.linalg.norm(cq, axis=1, keepdims=True))
    x = np.concatenate([cp.ravel(), cq.ravel(), 0.05 * rng.standard_normal(len(ANCHORS) * 5), [0.3]])
    r, J = asm.linearize(torch.as_tensor(x))
    order = solver_order(asm.K, asm.n)
    H_ref, g_ref = (J.T @ J)[np.ix_(order, order)], (J.T @ r)[order]
    H, g, cost = CompiledProblem(asm).normal_equations(x)
    assert np.abs(H - H_ref).max() <= 1e-12 * np.abs(H_ref).max()
    assert np.abs(g - g_ref).max() <= 1e-12 * np.abs(g_ref).max()
    assert cost == pytest.approx(asm.cost(torch.as_tensor(x)), rel=1e-12)
    with pytest.raises(ValueError, match="bias_regressors must have shape"):
        P.bias_regressors = P.bias_regressors[1:]
        mp._Assembler(s, P)

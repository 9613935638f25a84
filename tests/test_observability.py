"""The lap MAP's observability (uwb_ibe.offboard.observability) and IBE's MAP examined against it.

The lap is synthetic and its data are generated independently of the estimator's models: a
circle flown at constant speed with the nose along the path (analytic position, acceleration,
attitude and body rate), bias trajectories drawn as scipy BSplines on the knots of IBE's bias
spline (so they are exactly representable), ranges ‖p_a − p‖ + b_a(t), a barometer z + o_bar.
* recovery: noise-free data, IBE's MAP from a start 0.3 m and 3° off finds the trajectory and
  every bias trajectory;
* Cramér–Rao: with noise, the spread of IBE's MAP estimates over noise draws equals the
  predicted std from the Fisher information at the truth (the solver finds the MAP the problem
  defines; a weak direction is the problem's, not the solver's);
* an undetermined case: hovering in place with a free offset per anchor, a common shift of the
  trajectory and a yaw rotation are not determined — the Fisher information says so, exactly.
"""
import numpy as np
import pytest
from scipy.interpolate import BSpline

from uwb_ibe.offboard.observability import (covariance, fisher_information, map_spline, parameter_blocks,
                                    range_bias_std, range_error_std, truth_parameters, weakest_directions)
from uwb_ibe.offboard.bspline import UniformCubicBSpline
from uwb_ibe.offboard.map_problem import MapProblem
from uwb_ibe.offboard.spline_map import solve_map

LAP = 15.0            # s
RADIUS = 1.5          # m
CENTRE = np.array([3.0, 3.0, 1.2])
OMEGA = 2 * np.pi / LAP
ANCHORS = np.array([[0.0, 0.0, 0.3], [6.0, 0.0, 2.5], [6.0, 6.0, 0.3], [0.0, 6.0, 2.5], [3.0, -0.5, 1.5],
                    [3.0, 6.5, 1.0]])
BARO_OFFSET = 0.7     # m
N_C = 6               # IBE's bias control points per anchor


def _trajectory(t, wobble=0.2):
    """Position (N, 3), acceleration (N, 3), quaternion (N, 4), body rate (N, 3) of the circle
    (height wobbling ``wobble`` m twice a lap), yaw along the velocity."""
    a = OMEGA * t
    p = CENTRE + np.column_stack([RADIUS * np.cos(a), RADIUS * np.sin(a), wobble * np.sin(2 * a)])
    acc = np.column_stack([-RADIUS * OMEGA ** 2 * np.cos(a), -RADIUS * OMEGA ** 2 * np.sin(a),
                           -wobble * 4 * OMEGA ** 2 * np.sin(2 * a)])
    yaw = a + np.pi / 2
    q = np.column_stack([np.cos(yaw / 2), np.zeros_like(t), np.zeros_like(t), np.sin(yaw / 2)])
    rate = np.column_stack([np.zeros_like(t), np.zeros_like(t), np.full_like(t, OMEGA)])
    return p, acc, q, rate


def _bias_knots():
    """The knot vector of IBE's bias spline over [0, LAP] (``_Assembler``: N_c − 3 segments)."""
    dt = LAP / (N_C - 3)
    return dt * np.arange(-3, N_C + 1)


def _lap(noise=None, rng=None, bias_control=None, hover=False, anchors=ANCHORS, wobble=0.2, **stds):
    """(problem kwargs, truth dict): IMU 100 Hz, ranges 200 Hz round robin, barometer 25 Hz.
    noise: dict of stds added (accel, gyro, uwb, baro), else noise-free."""
    t_imu = np.linspace(0.0, LAP, int(LAP * 100) + 1)
    t_rng = np.arange(0.0, LAP, 0.005)
    anchor = np.arange(t_rng.size) % len(anchors)
    t_bar = np.linspace(0.0, LAP, int(LAP * 25) + 1)
    if hover:
        traj = lambda t: (np.tile(CENTRE, (t.size, 1)), np.zeros((t.size, 3)),
                          np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1)), np.zeros((t.size, 3)))
    else:
        traj = lambda t: _trajectory(t, wobble)
    p, acc, q, rate = traj(t_imu)
    yaw = 2 * np.arctan2(q[:, 3], q[:, 0])
    f_world = acc + np.array([0.0, 0.0, 9.81])
    accel = np.column_stack([np.cos(yaw) * f_world[:, 0] + np.sin(yaw) * f_world[:, 1],
                             -np.sin(yaw) * f_world[:, 0] + np.cos(yaw) * f_world[:, 1], f_world[:, 2]])
    gyro = rate.copy()
    p_r = traj(t_rng)[0]
    z = np.linalg.norm(anchors[anchor] - p_r, axis=1)
    if bias_control is not None:
        if bias_control.shape[1] == 1:
            z = z + bias_control[anchor, 0]
        else:
            z = z + np.array([BSpline(_bias_knots(), bias_control[a], 3)(t) for a, t in zip(anchor, t_rng)])
    baro = traj(t_bar)[0][:, 2] + BARO_OFFSET
    if noise:
        accel = accel + noise["accel"] * rng.standard_normal(accel.shape)
        gyro = gyro + noise["gyro"] * rng.standard_normal(gyro.shape)
        z = z + noise["uwb"] * rng.standard_normal(z.shape)
        baro = baro + noise["baro"] * rng.standard_normal(baro.shape)
    problem = MapProblem(t_imu, accel, gyro, np.ones(t_imu.size), t_rng, anchor, z, t_bar, baro, anchors,
                         **{"accel_std": 0.5, "gyro_std": 0.05, "uwb_std": 0.05, "baro_std": 0.3, **stds})
    return problem, {"time": t_imu, "position": p, "quaternion": q}


def _truth_x(problem, spline, truth, bias_control):
    return truth_parameters(problem, spline, truth["time"], truth["position"], truth["quaternion"], BARO_OFFSET,
                            bias_control.ravel())


def _start(truth, shift=(0.3, -0.2, 0.1), yaw=np.radians(3.0)):
    """An onboard-like start: the truth shifted, with a slow wobble, and turned by ``yaw``."""
    t = truth["time"]
    p = truth["position"] + np.asarray(shift) + 0.1 * np.column_stack([np.sin(t), np.cos(0.7 * t), 0 * t])
    q = truth["quaternion"]
    turn = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    q = np.column_stack([turn[0] * q[:, 0] - turn[3] * q[:, 3], 0 * t, 0 * t, turn[0] * q[:, 3] + turn[3] * q[:, 0]])
    return p, q, t


@pytest.fixture(scope="module")
def bias_control():
    return np.random.default_rng(31).uniform(-0.3, 0.3, (len(ANCHORS), N_C))


def test_bias_knots_are_those_of_the_map(bias_control):
    """The generator's scipy BSpline is IBE's bias trajectory (same knots), so the truth is in the model."""
    problem, truth = _lap(bias_control=bias_control, bias_control_points=N_C)
    spline = map_spline(problem, truth["time"])
    bias_spline = UniformCubicBSpline(spline.t0, spline.t0 + spline.n_segments * spline.dt,
                                      spline.n_segments * spline.dt / (N_C - 3))
    t = np.linspace(0, LAP, 301)
    np.testing.assert_allclose(bias_spline.evaluate(bias_control.T, t),
                               np.column_stack([BSpline(_bias_knots(), c, 3)(t) for c in bias_control]), atol=1e-12)


def test_ibe_map_recovers_trajectory_and_bias_from_noise_free_data(bias_control):
    """Noise-free, truth in the model: the MAP from a start 0.3 m / 3° off and zero biases recovers
    the trajectory to 2 mm, every bias control point to 5 mm and o_bar to 2 mm (what is left is
    the B-spline's approximation of the circle: ~1e-5 m in position, ~1e-3 m/s² in acceleration)."""
    problem, truth = _lap(bias_control=bias_control, bias_control_points=N_C)
    p0, q0, t0 = _start(truth)
    result = solve_map(problem, p0, q0, t0, baro_offset=0.0, max_iterations=60, tolerance=1e-14,
                       position_tolerance=1e-10)
    assert result.converged
    t = problem.range_time
    error = np.linalg.norm(result.position(t) - _trajectory(t)[0], axis=1)
    start_error = np.linalg.norm(np.column_stack([np.interp(t, t0, p0[:, k]) for k in range(3)]) - _trajectory(t)[0], axis=1)
    assert start_error.min() > 0.2
    assert error.max() < 2e-3, error.max()
    assert np.max(np.abs(result.bias_control - bias_control)) < 5e-3
    assert abs(result.baro_offset - BARO_OFFSET) < 2e-3


@pytest.mark.slow
def test_ibe_map_spread_over_noise_draws_is_the_cramer_rao_bound(bias_control):
    """With noise (σ as the problem assumes), IBE's MAP estimates over 40 draws spread as the
    Fisher information at the truth predicts: the std of the mean position shift (x, y, z), of
    o_bar and of three bias control points within [0.67, 1.5] × the predicted std (40 draws
    estimate a std to ±11 %), and their means within 4 predicted standard errors of the truth.
    A solver that stopped short, or a wrong Jacobian, would spread wider than the bound."""
    noise = {"accel": 0.5, "gyro": 0.05, "uwb": 0.05, "baro": 0.3}
    problem, truth = _lap(bias_control=bias_control, bias_control_points=N_C)
    spline = map_spline(problem, truth["time"])
    x_true = _truth_x(problem, spline, truth, bias_control)
    C = covariance(fisher_information(problem, spline, x_true))
    blocks = parameter_blocks(problem, spline)
    K = spline.n_control
    # the functionals: mean position shift (3), o_bar, interior bias control points (anchor 0: 2 and 3,
    # anchor 4: 2; an end point of a cubic spline is barely determined: std ~2.6 m here)
    rows = np.zeros((7, x_true.size))
    for c in range(3):
        rows[c, c: 3 * K: 3] = 1.0 / K
    rows[3, blocks["baro_offset"]] = 1.0
    o = blocks["range_bias"].start
    for r, (a, j) in enumerate(((0, 2), (0, 3), (4, 2)), 4):
        rows[r, o + a * N_C + j] = 1.0
    predicted = np.sqrt(np.einsum("ij,jk,ik->i", rows, C, rows))
    assert np.all(np.isfinite(predicted)) and predicted[:3].max() > 0.01  # IBE's shift is weakly determined
    rng = np.random.default_rng(77)
    estimates = []
    for _ in range(40):
        noisy, _ = _lap(noise=noise, rng=rng, bias_control=bias_control, bias_control_points=N_C)
        p0, q0, t0 = _start(truth, shift=(0.05, -0.05, 0.02), yaw=np.radians(1.0))
        result = solve_map(noisy, p0, q0, t0, baro_offset=0.0, max_iterations=400, tolerance=1e-10,
                           position_tolerance=1e-9)
        assert result.converged
        x = np.concatenate([result.position_control.ravel(), result.quaternion_control.ravel(),
                            result.bias_control.ravel(), [result.baro_offset]])
        estimates.append(rows @ x - rows @ x_true)
    estimates = np.array(estimates)
    ratio = estimates.std(axis=0, ddof=1) / predicted
    assert np.all((ratio > 0.67) & (ratio < 1.5)), ratio
    assert np.all(np.abs(estimates.mean(axis=0)) < 4 * predicted / np.sqrt(len(estimates))), estimates.mean(axis=0) / predicted


def test_hovering_with_free_offsets_leaves_shift_and_yaw_undetermined():
    """Hovering in place, one free offset per anchor (RIBE's model): a common shift of the trajectory
    changes every range by a constant the offsets absorb, the barometer offset absorbs its height, and
    nothing measures yaw — four directions the Fisher information does not determine (relative
    information < 1e-12), the shift and the yaw among them; the predicted std of the shift is
    infinite. Flying the circle determines all of them (the accelerometer sees the path turn)."""
    problem, truth = _lap(bias_control=np.zeros((len(ANCHORS), 1)), hover=True)
    spline = map_spline(problem, truth["time"])
    x = _truth_x(problem, spline, truth, np.zeros(len(ANCHORS)))
    F = fisher_information(problem, spline, x)
    weak = weakest_directions(F, problem, spline, x, count=5)
    assert all(d.information < 1e-12 for d in weak[:4]), [d.information for d in weak]
    assert weak[4].information > 1e-9
    shift = np.array([d.translation for d in weak[:4]])
    assert np.linalg.matrix_rank(shift, tol=1e-3) == 3                  # x, y and z shifts
    # and the yaw: the undetermined space holds the attitude's rotation about the vertical, the
    # direction (0, 0, 0, 1) of every quaternion control point (q = (1, 0, 0, 0) hovering)
    K = spline.n_control
    yaw = np.zeros(x.size)
    yaw[3 * K + 3: 7 * K: 4] = 1.0 / np.sqrt(K)
    basis = np.array([d.vector for d in weak[:4]])
    assert np.linalg.norm(basis.T @ np.linalg.lstsq(basis.T, yaw, rcond=None)[0] - yaw) < 1e-3   # (unit vector)
    C = covariance(F)
    assert np.all(np.isinf(range_bias_std(C, problem, spline, [1.0])))
    assert np.all(np.isinf(range_error_std(C, problem, spline, x, [1.0, 5.0], [0, 3])))   # inf, not nan
    # flying the circle: every direction determined
    problem, truth = _lap(bias_control=np.zeros((len(ANCHORS), 1)))
    spline = map_spline(problem, truth["time"])
    x = _truth_x(problem, spline, truth, np.zeros(len(ANCHORS)))
    F = fisher_information(problem, spline, x)
    assert weakest_directions(F, problem, spline, x, count=1)[0].information > 1e-9
    C = covariance(F)
    std = range_bias_std(C, problem, spline, [1.0])
    assert np.all(np.isfinite(std)) and std.max() < 0.05


def test_predicted_stds_are_quadratic_forms_of_the_covariance(bias_control):
    """range_bias_std and range_error_std against their definitions, brute force on a random
    covariance: var b_a(t) = wᵀ C_bb w with w the bias spline's basis row; var e = gᵀ C_pp g with
    g = ∂e/∂c_p by central differences of e(c_p) = z − ‖p_a − p(t; c_p)‖."""
    problem, truth = _lap(bias_control=bias_control, bias_control_points=N_C)
    spline = map_spline(problem, truth["time"])
    x = _truth_x(problem, spline, truth, bias_control)
    rng = np.random.default_rng(5)
    G = rng.standard_normal((x.size, x.size))
    C = G @ G.T / x.size
    t = np.array([0.3, 7.1, 14.9])
    std = range_bias_std(C, problem, spline, t)
    o = parameter_blocks(problem, spline)["range_bias"].start
    for a in (0, 5):
        for k, tk in enumerate(t):
            w = np.array([BSpline.basis_element(_bias_knots()[j: j + 5], extrapolate=False)(tk) for j in range(N_C)])
            w = np.nan_to_num(w)
            cols = o + a * N_C + np.arange(N_C)
            assert std[a, k] == pytest.approx(np.sqrt(w @ C[np.ix_(cols, cols)] @ w), rel=1e-9)
    K = spline.n_control
    anchor = np.array([1, 4, 2])
    got = range_error_std(C, problem, spline, x, t, anchor)
    for k in range(3):
        def e(cp):
            p = spline.evaluate(cp.reshape(K, 3), t[k: k + 1])[0]
            return -np.linalg.norm(ANCHORS[anchor[k]] - p)
        g = np.zeros(3 * K)
        for j in range(3 * K):
            h = np.zeros(3 * K)
            h[j] = 1e-6
            g[j] = (e(x[: 3 * K] + h) - e(x[: 3 * K] - h)) / 2e-6
        assert got[k] == pytest.approx(np.sqrt(g @ C[: 3 * K, : 3 * K] @ g), rel=1e-6)


@pytest.mark.parametrize("accel_std", [1e4, 0.05])
def test_appendix_e_constant_bias_with_the_anchor_at_the_centre(accel_std):
    """Appendix E's trivial case: a circle of radius R_c, one anchor at its centre (at the flight's
    height), a constant bias: z = R_c − r + θ (E-10), so the radius and the bias trade one for the
    other — not observable. Here the direction v (the position control points scaled radially by s,
    the offset by −s·R_c) leaves ranges and barometer unchanged (up to the spline's 1e-4 m
    approximation of the circle). The thesis's model takes the accelerations as inputs; with an
    accelerometer that says nothing (σ = 1e4 m/s²) the radius along v has a predicted std of
    hundreds of metres: undetermined, as the thesis finds. Our MAP also sees the centripetal
    acceleration (R_c − r)ω²: with σ = 0.05 m/s², vᵀFv = N (s R_c ω²)² / σ² (N IMU samples), as the
    Fisher information holds, and the radius is determined to σ / (ω² √N) = 7 mm."""
    centre_anchor = np.array([CENTRE])
    problem, truth = _lap(bias_control=np.full((1, 1), 0.2), anchors=centre_anchor, wobble=0.0, accel_std=accel_std)
    spline = map_spline(problem, truth["time"])
    x = _truth_x(problem, spline, truth, np.array([0.2]))
    F = fisher_information(problem, spline, x)
    K = spline.n_control
    s = 1e-3
    v = np.zeros_like(x)
    cp = x[: 3 * K].reshape(K, 3)
    v[: 3 * K] = (s * np.column_stack([cp[:, 0] - CENTRE[0], cp[:, 1] - CENTRE[1], 0 * cp[:, 2]])).ravel()
    v[parameter_blocks(problem, spline)["range_bias"]] = -s * RADIUS
    information = v @ F @ v
    radius_std = RADIUS * s / np.sqrt(information)        # along v, all else held
    n = problem.imu_time.size
    if accel_std > 1:
        assert radius_std > 100.0
    else:
        assert information == pytest.approx(n * (s * RADIUS * OMEGA ** 2) ** 2 / accel_std ** 2, rel=1e-3)
        assert radius_std == pytest.approx(accel_std / (OMEGA ** 2 * np.sqrt(n)), rel=1e-3)

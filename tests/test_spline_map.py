"""Tests for uwb_ibe.offboard.spline_map: the continuous-time (cubic B-spline) MAP estimator of one lap,
thesis chapter 5 "Non-causal State Estimator" (5-2)–(5-9) and chapter 6 (6-7)–(6-9).

References are independent of the code under test:

* the B-spline basis against ``scipy.interpolate.BSpline`` on the same uniform knot vector and
  against finite differences;
* the measurement models against formulas written here with numpy/scipy: the specific force
  Rᵀ(p̈ − g) with p̈ from finite differences of the analytic trajectory and R from
  ``scipy.spatial.transform.Rotation``; the body rate vee(RᵀṘ) from finite differences of the
  rotation, (R(t−h)ᵀ R(t+h)).as_rotvec() / 2h;
* the assembled Jacobian against central finite differences of the residual vector;
* the estimator on a synthetic lap whose measurements are generated from the analytic trajectory
  (analytic p̈, analytic ZYX body rates — both checked here against the finite-difference
  references above).

Conventions (module doc): q = (w, x, y, z) Hamilton, body → world; g = (0, 0, −9.81) m/s².
"""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline
from scipy.spatial.transform import Rotation

from uwb_ibe.offboard import map_problem as mp
from uwb_ibe.offboard import spline_map as sm
from uwb_ibe.offboard.bspline import UniformCubicBSpline
from uwb_ibe.offboard.map_problem import MapProblem
from uwb_ibe.offboard.spline_map import average_imu, solve_map

G = np.array([0.0, 0.0, -9.81])

# ---------------------------------------------------------------------- synthetic lap
# A figure-eight (lissajous) loop of ≈ 18 m flown in T = 17 m / 1.5 m/s ≈ 11.3 s (thesis: a ≈ 17 m
# loop at 1.5 m/s); speeds 1.1–2.4 m/s, accelerations up to ≈ 2 m/s².
T_LAP = 17.0 / 1.5
OMEGA = 2 * np.pi / T_LAP


def _harmonic(t, amp, w, phase, d):
    """d-th time derivative of amp·sin(w t + phase)."""
    return amp * w ** d * np.sin(w * t + phase + d * np.pi / 2)


def true_position(t, d=0):
    """Position (d = 0), velocity (1) or acceleration (2) of the loop, (M, 3)."""
    t = np.asarray(t, dtype=np.float64)
    z0 = 1.5 if d == 0 else 0.0
    return np.stack([_harmonic(t, 3.0, OMEGA, 0.0, d),
                     _harmonic(t, 1.5, 2 * OMEGA, 0.0, d),
                     z0 + _harmonic(t, 0.3, OMEGA, 0.5, d)], axis=1)


def _euler(t, d=0):
    """Roll, pitch, yaw (rad) and their derivatives: smooth, up to 0.15, 0.10, 0.70 rad."""
    t = np.asarray(t, dtype=np.float64)
    yaw0 = 0.2 if d == 0 else 0.0
    return (_harmonic(t, 0.15, OMEGA, 0.3, d), _harmonic(t, 0.10, 2 * OMEGA, 0.0, d),
            yaw0 + _harmonic(t, 0.5, OMEGA, 0.0, d))


def true_rotation(t) -> Rotation:
    """Body → world: R = Rz(yaw) Ry(pitch) Rx(roll) (intrinsic ZYX)."""
    roll, pitch, yaw = _euler(t)
    return Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1))


def true_quaternion(t):
    """(w, x, y, z) of true_rotation (scipy's as_quat is scalar-last)."""
    q = true_rotation(t).as_quat()
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1)


def true_body_rate(t):
    """Analytic body rate of the ZYX Euler angles (generator of the synthetic gyro)."""
    r, p, _ = _euler(t)
    rd, pd, yd = _euler(t, 1)
    return np.stack([rd - yd * np.sin(p),
                     pd * np.cos(r) + yd * np.cos(p) * np.sin(r),
                     -pd * np.sin(r) + yd * np.cos(p) * np.cos(r)], axis=1)


def true_specific_force(t):
    """Analytic accelerometer reading Rᵀ(p̈ − g) (generator of the synthetic accelerometer)."""
    return true_rotation(t).inv().apply(true_position(t, 2) - G)


# references by finite differences (independent of the analytic derivatives above)
def fd_acceleration(t, h=1e-3):
    return (true_position(t + h) - 2 * true_position(t) + true_position(t - h)) / h ** 2


def fd_body_rate(t, h=1e-4):
    """vee(RᵀṘ) ≈ log(R(t−h)ᵀ R(t+h)) / 2h."""
    return (true_rotation(t - h).inv() * true_rotation(t + h)).as_rotvec() / (2 * h)


# 7 anchors on the walls of a 10 m room, alternately near the floor (0.3 m) and the ceiling
# (2.8 m): the vertical geometry is what makes z (and o_bar) observable next to the free antenna
# offsets (with heights clustered near the flight height the z posterior std roughly doubles).
ANCHORS = np.array([[-5.0, -5.0, 0.3], [5.0, -5.0, 2.8], [5.0, 5.0, 0.3], [-5.0, 5.0, 2.8],
                    [0.0, -5.0, 0.3], [5.0, 0.0, 2.8], [-5.0, 0.0, 0.3]])
ANTENNA_OFFSET = np.array([0.03, -0.02, 0.05, 0.01, -0.04, 0.025, 0.0])
BARO_OFFSET = 0.3
IMU_PERIOD = 0.02  # offboard/session.py default "imu_period"

NOISE = dict(accel=3.4, gyro=0.14, uwb=0.05, baro=0.44)  # per sample, MapProblem defaults


def make_problem(t_end=T_LAP, rng=None, imu_period=IMU_PERIOD):
    """IMU at 1 kHz (averaged over imu_period), ranges at 200 Hz round robin, baro at 50 Hz;
    exact unless rng is given (then with the NOISE standard deviations per sample)."""
    t_imu = np.arange(int(round(t_end * 1000)) + 1) / 1000.0
    accel = true_specific_force(t_imu)
    gyro = true_body_rate(t_imu)
    t_rng = np.arange(int(round(t_end * 200)) + 1) / 200.0
    anchor = np.arange(t_rng.size) % len(ANCHORS)
    rng_ = np.linalg.norm(ANCHORS[anchor] - true_position(t_rng), axis=1) + ANTENNA_OFFSET[anchor]
    t_bar = np.arange(int(round(t_end * 50)) + 1) / 50.0
    alt = true_position(t_bar)[:, 2] + BARO_OFFSET
    if rng is not None:
        accel = accel + NOISE["accel"] * rng.standard_normal(accel.shape)
        gyro = gyro + NOISE["gyro"] * rng.standard_normal(gyro.shape)
        rng_ = rng_ + NOISE["uwb"] * rng.standard_normal(rng_.shape)
        alt = alt + NOISE["baro"] * rng.standard_normal(alt.shape)
    t, a, g, count = average_imu(t_imu, accel, gyro, imu_period)
    return MapProblem(t, a, g, count, t_rng, anchor, rng_, t_bar, alt, ANCHORS)


def tdoa_problem(P, rng=None):
    """``P`` with its ranges replaced by TDOA range differences of consecutive anchors (B, B − 1),
    ‖p − p_B‖ − ‖p − p_A‖ + o_B − o_A at the true position (with rng: plus noise of σ_uwb)."""
    anchor = np.asarray(P.range_anchor)
    reference = (anchor - 1) % len(ANCHORS)
    p = true_position(P.range_time)
    z = (np.linalg.norm(ANCHORS[anchor] - p, axis=1) - np.linalg.norm(ANCHORS[reference] - p, axis=1)
         + ANTENNA_OFFSET[anchor] - ANTENNA_OFFSET[reference])
    if rng is not None:
        z = z + NOISE["uwb"] * rng.standard_normal(z.shape)
    return dataclasses.replace(P, range=z, range_reference=reference)


def onboard_guess(t_end=T_LAP):
    """An onboard-like start at 100 Hz: position off by a smooth error of 1–10 cm (≈ 7 cm typical),
    attitude by a smooth rotation of up to 4°."""
    te = np.arange(int(round(t_end * 100)) + 1) / 100.0
    pe = true_position(te) + 0.07 * np.stack([np.sin(0.9 * te + 1.0), np.cos(1.3 * te),
                                              0.5 * np.sin(0.7 * te + 2.0)], axis=1)
    d_rot = Rotation.from_rotvec(np.deg2rad(3.0) * np.stack([np.sin(0.5 * te), np.cos(0.4 * te),
                                                             0.5 * np.sin(0.3 * te)], axis=1))
    q = (true_rotation(te) * d_rot).as_quat()
    return te, pe, np.concatenate([q[:, 3:], q[:, :3]], axis=1)


def attitude_error_deg(q_wxyz, t):
    r = Rotation.from_quat(np.concatenate([q_wxyz[:, 1:], q_wxyz[:, :1]], axis=1))
    return np.rad2deg((true_rotation(t).inv() * r).magnitude())


def test_synthetic_generator_matches_finite_differences():
    """The analytic p̈ and ZYX body rates used to synthesise the IMU agree with the independent
    finite-difference references (so the data of the lap tests are exact)."""
    t = np.linspace(0.0, T_LAP, 301)
    np.testing.assert_allclose(true_position(t, 2), fd_acceleration(t), atol=1e-5)
    h = 1e-4
    np.testing.assert_allclose(true_position(t, 1), (true_position(t + h) - true_position(t - h)) / (2 * h),
                               atol=1e-7)
    np.testing.assert_allclose(true_body_rate(t), fd_body_rate(t), atol=1e-7)


# ---------------------------------------------------------------------- 1. B-spline basis
def _knots(s: UniformCubicBSpline):
    return s.t0 + s.dt * np.arange(-3, s.n_segments + 4)


def test_basis_partition_of_unity_and_derivatives_sum_to_zero():
    rng = np.random.default_rng(1)
    s = UniformCubicBSpline(0.37, 8.91, 0.5)
    t = np.concatenate([rng.uniform(s.t0, 8.91, 500), s.t0 + s.dt * np.arange(s.n_segments + 1)])
    i, w0 = s.basis(t, 0)
    assert w0.shape == (t.size, 4)
    assert i.min() == 0 and i.max() == s.n_segments - 1
    assert np.all(w0 >= -1e-15)
    np.testing.assert_allclose(w0.sum(axis=1), 1.0, atol=1e-14)
    for order in (1, 2):
        _, w = s.basis(t, order)
        np.testing.assert_allclose(w.sum(axis=1), 0.0, atol=1e-12 / s.dt ** order)
    with pytest.raises(ValueError):
        s.basis(t, 3)
    with pytest.raises(ValueError):
        UniformCubicBSpline(1.0, 1.0)


def test_evaluate_matches_scipy_bspline():
    """Same uniform knot vector t0 + dt·(−3 … n_seg + 3): value, first and second derivative."""
    rng = np.random.default_rng(2)
    s = UniformCubicBSpline(-1.3, 6.2, 0.5)
    assert s.n_control == s.n_segments + 3
    c = rng.standard_normal((s.n_control, 3))
    t = rng.uniform(-1.3, 6.2, 400)
    ref = BSpline(_knots(s), c, 3)
    for order in (0, 1, 2):
        np.testing.assert_allclose(s.evaluate(c, t, order), ref(t, nu=order), rtol=1e-10, atol=1e-10)


def test_evaluate_is_the_gathered_sum_bit_for_bit():
    """The compiled evaluation sums the four basis terms in order: for 3 or 4 columns equal, bit
    for bit, to einsum over the gathered control points (the arithmetic before it was compiled), and a
    control array of the wrong shape is refused by name."""
    rng = np.random.default_rng(12)
    s = UniformCubicBSpline(0.0, 15.0, 0.5)
    t = np.sort(rng.uniform(-0.5, 15.5, 3000))  # also outside [t0, t1]: the end segments extended
    for d in (1, 3, 4):
        c = rng.standard_normal((s.n_control, d))
        for order in (0, 1, 2):
            i, W = s.basis(t, order)
            reference = np.einsum("mj,mjd->md", W, c[i[:, None] + np.arange(4)])
            if d == 1:  # einsum reduces a single column in another order: equal to rounding
                np.testing.assert_allclose(s.evaluate(c, t, order), reference, rtol=0, atol=1e-13)
            else:  # positions (3) and quaternions (4), what the MAP evaluates
                assert np.array_equal(s.evaluate(c, t, order), reference)
    with pytest.raises(ValueError, match="control must have shape"):
        s.evaluate(np.zeros((s.n_control - 1, 3)), t)


def test_evaluate_derivatives_match_central_differences():
    rng = np.random.default_rng(3)
    s = UniformCubicBSpline(0.0, 7.5, 0.5)
    c = rng.standard_normal((s.n_control, 2))
    h = 1e-4
    t = rng.uniform(0.01, 7.49, 300)
    u = (t - s.t0) / s.dt
    t = t[np.abs(u - np.round(u)) > 3 * h / s.dt]  # not within h of a knot (f''' jumps there)
    f = lambda tt: s.evaluate(c, tt, 0)
    d1 = (f(t + h) - f(t - h)) / (2 * h)
    d2 = (f(t + h) - 2 * f(t) + f(t - h)) / h ** 2
    e1, e2 = s.evaluate(c, t, 1), s.evaluate(c, t, 2)
    assert np.linalg.norm(e1 - d1) <= 1e-6 * np.linalg.norm(e1)
    assert np.linalg.norm(e2 - d2) <= 1e-6 * np.linalg.norm(e2)
    # C² across the knots
    knots = s.t0 + s.dt * np.arange(1, s.n_segments)
    for order in (0, 1, 2):
        np.testing.assert_allclose(s.evaluate(c, knots - 1e-9, order), s.evaluate(c, knots + 1e-9, order),
                                   atol=1e-6)


def test_fit_reproduces_a_cubic_polynomial():
    rng = np.random.default_rng(4)
    s = UniformCubicBSpline(0.5, 9.5, 0.5)
    coef = rng.standard_normal((4, 3)) * np.array([[1.0], [0.5], [0.1], [0.01]])
    poly = lambda tt: np.stack([tt ** k for k in range(4)], axis=1) @ coef
    t_fit = np.sort(rng.uniform(0.5, 9.5, 2000))
    t_chk = rng.uniform(0.5, 9.5, 500)
    dpoly = np.stack([np.zeros_like(t_chk), np.ones_like(t_chk), 2 * t_chk, 3 * t_chk ** 2], axis=1) @ coef
    scale, dscale = np.abs(poly(t_chk)).max(), np.abs(dpoly).max()
    c = s.fit(t_fit, poly(t_fit), ridge=0.0)  # plain least squares: exact
    np.testing.assert_allclose(s.evaluate(c, t_chk), poly(t_chk), atol=1e-11 * scale)
    np.testing.assert_allclose(s.evaluate(c, t_chk, 1), dpoly, atol=1e-10 * dscale)
    ddpoly = np.stack([np.zeros_like(t_chk), np.zeros_like(t_chk), np.full_like(t_chk, 2.0), 6 * t_chk], axis=1) @ coef
    np.testing.assert_allclose(s.evaluate(c, t_chk, 2), ddpoly, atol=1e-9 * np.abs(ddpoly).max())
    # the default ridge (1e-6, absolute) shrinks the weakly supported end control points a little:
    # observed 8e-7 relative in value, 4e-5 in the first derivative
    c = s.fit(t_fit, poly(t_fit))
    np.testing.assert_allclose(s.evaluate(c, t_chk), poly(t_chk), atol=1e-5 * scale)
    np.testing.assert_allclose(s.evaluate(c, t_chk, 1), dpoly, atol=3e-4 * dscale)


# ---------------------------------------------------------------------- 2. measurement models
@pytest.fixture(scope="module")
def fine_fit():
    """Splines fitted with 0.05 s knots to the first 4 s of the true trajectory (1 kHz samples)."""
    t = np.arange(4001) / 1000.0
    s = UniformCubicBSpline(0.0, 4.0, 0.05)
    return s, s.fit(t, true_position(t)), s.fit(t, true_quaternion(t))


def _imu_model_at(s, cp, cq, t):
    """−_imu_residual with zero measurements and unit weights: (f (M, 3), ω (M, 3))."""
    i, w0 = s.basis(t, 0)
    _, w1 = s.basis(t, 1)
    _, w2 = s.basis(t, 2)
    out = []
    zero = torch.zeros(3, dtype=torch.float64)
    for k in range(t.size):
        idx = i[k] + np.arange(4)
        r = mp._imu_residual(torch.as_tensor(cp[idx]), torch.as_tensor(cq[idx]), torch.as_tensor(w0[k]),
                             torch.as_tensor(w1[k]), torch.as_tensor(w2[k]), zero, zero, 1.0, 1.0)
        out.append(-r.numpy())
    out = np.array(out)
    return out[:, :3], out[:, 3:]


def test_accelerometer_model_is_specific_force_in_body_frame(fine_fit):
    s, cp, cq = fine_fit
    t = np.linspace(0.3, 3.7, 137)
    f, _ = _imu_model_at(s, cp, cq, t)
    ref = true_rotation(t).inv().apply(fd_acceleration(t) - G)  # Rᵀ(p̈ − g), g = (0, 0, −9.81)
    # 0.05 s knots: spline p̈ error ≈ dt²/12·max|p⁗| ≈ 5e-4 m/s²
    np.testing.assert_allclose(f, ref, atol=2e-3)
    # a wrong convention (R instead of Rᵀ, g sign) would be off by ≳ 0.5 m/s²
    wrong = true_rotation(t).apply(fd_acceleration(t) - G)
    assert np.abs(f - wrong).max() > 0.5


def test_gyro_model_is_body_rate(fine_fit):
    s, cp, cq = fine_fit
    t = np.linspace(0.3, 3.7, 137)
    _, omega = _imu_model_at(s, cp, cq, t)
    ref = fd_body_rate(t)
    np.testing.assert_allclose(omega, ref, atol=2e-4)
    world = true_rotation(t).apply(ref)  # the world-frame rate differs clearly
    assert np.abs(omega - world).max() > 0.05


def test_imu_model_invariant_to_quaternion_scale(fine_fit):
    """The model normalises q: f and ω depend only on the attitude, not on ‖q‖."""
    s, cp, cq = fine_fit
    t = np.linspace(0.5, 3.5, 23)
    f1, w1 = _imu_model_at(s, cp, cq, t)
    f2, w2 = _imu_model_at(s, cp, 1.7 * cq, t)
    np.testing.assert_allclose(f2, f1, atol=1e-12)
    np.testing.assert_allclose(w2, w1, atol=1e-12)


def test_imu_residual_whitening():
    rng = np.random.default_rng(5)
    cp, cq = torch.as_tensor(rng.standard_normal((4, 3))), torch.as_tensor(rng.standard_normal((4, 4)))
    w = [torch.as_tensor(rng.standard_normal(4)) for _ in range(3)]
    acc, gyr = torch.as_tensor(rng.standard_normal(3)), torch.as_tensor(rng.standard_normal(3))
    zero = torch.zeros(3, dtype=torch.float64)
    model = -mp._imu_residual(cp, cq, *w, zero, zero, 1.0, 1.0).numpy()
    r = mp._imu_residual(cp, cq, *w, acc, gyr, 0.5, 4.0).numpy()
    np.testing.assert_allclose(r[:3], (acc.numpy() - model[:3]) * 0.5, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r[3:], (gyr.numpy() - model[3:]) * 4.0, rtol=1e-12, atol=1e-12)


def test_range_baro_and_norm_residuals():
    rng = np.random.default_rng(6)
    s = UniformCubicBSpline(0.0, 3.0, 0.5)
    cp = rng.uniform(-3, 3, (s.n_control, 3))
    t = np.array([0.13, 1.77, 2.99])
    i, w0 = s.basis(t)
    p = s.evaluate(cp, t)
    for k in range(t.size):
        idx = i[k] + np.arange(4)
        a, z, o = ANCHORS[k], 4.2 + k, 0.037 * (k - 1)
        tz = lambda v: torch.tensor(v, dtype=torch.float64)
        # RIBE: one antenna offset (L = 1, weight 1)
        r = mp._range_residual(torch.as_tensor(cp[idx]), tz([o]), torch.as_tensor(w0[k]), tz([1.0]),
                               torch.as_tensor(a), tz(z), 1 / 0.05, torch.as_tensor(a), tz(0.0)).numpy()
        assert r.shape == (1,)
        np.testing.assert_allclose(r[0], (z - np.linalg.norm(a - p[k]) - o) / 0.05, rtol=1e-12)
        # IBE: 4 local bias control points with their basis weights
        b, wb = rng.normal(0, 0.1, 4), rng.uniform(0, 1, 4)
        r = mp._range_residual(torch.as_tensor(cp[idx]), torch.as_tensor(b), torch.as_tensor(w0[k]),
                               torch.as_tensor(wb), torch.as_tensor(a), tz(z), 1 / 0.05, torch.as_tensor(a),
                               tz(0.0)).numpy()
        np.testing.assert_allclose(r[0], (z - np.linalg.norm(a - p[k]) - wb @ b) / 0.05, rtol=1e-12)
        # a TDOA range difference: less the distance to the reference anchor, offsets o_B − o_A
        ref, ob = ANCHORS[k + 1], rng.normal(0, 0.1, 2)
        r = mp._range_residual(torch.as_tensor(cp[idx]), torch.as_tensor(ob), torch.as_tensor(w0[k]), tz([1.0, -1.0]),
                               torch.as_tensor(a), tz(z), 1 / 0.05, torch.as_tensor(ref), tz(1.0)).numpy()
        np.testing.assert_allclose(r[0], (z - np.linalg.norm(a - p[k]) + np.linalg.norm(ref - p[k]) - ob[0] + ob[1])
                                   / 0.05, rtol=1e-12)
        rb = mp._baro_residual(torch.as_tensor(cp[idx, 2]), tz(o), torch.as_tensor(w0[k]), tz(z), 1 / 0.44).numpy()
        np.testing.assert_allclose(rb[0], (z - p[k, 2] - o) / 0.44, rtol=1e-12)
    c, c0 = rng.standard_normal(4), rng.standard_normal(4)
    rn = mp._norm_residual(torch.as_tensor(c), torch.as_tensor(c0), 10.0, 3.0).numpy()
    np.testing.assert_allclose(rn, np.concatenate([[(c @ c - 1) * 10.0], (c - c0) * 3.0]), rtol=1e-12)


# ---------------------------------------------------------------------- 3. Jacobian
def near_solution(bias_control_points, robust_scale=0.0, outliers=0.0, bias_jitter=0.005, seed=7,
                  hardware_priors=False, tdoa=False):
    """(assembler, x): a 3 s problem with noisy data, both priors active, at x = truth fit +
    perturbation; range biases as one offset per anchor (bias_control_points 0, RIBE) or as
    bias trajectories (IBE); outliers > 0 adds NLOS-like positive errors of 0.5–1.5 × outliers m
    to every 7th range (for the Huber loss, robust_scale); hardware_priors: also the offsets'
    deviation prior and the height offset's prior (``arrow_prior_rows``); tdoa: the ranges made
    TDOA range differences to the previous anchor (``tdoa_problem``)."""
    rng = np.random.default_rng(seed)
    t_end = 3.0
    P = make_problem(t_end, rng=rng)
    if tdoa:
        P = tdoa_problem(P, rng)
    P.attitude_prior_std = 0.02
    P.range_bias_prior_std = 0.05
    if hardware_priors:
        P.offset_deviation_std = 0.03
        P.baro_offset_prior_std = 0.02
        P.baro_offset_prior_mean = 0.25
    P.bias_control_points = bias_control_points
    P.robust_scale = robust_scale
    if outliers:
        P.range = P.range.copy()
        P.range[::7] += outliers * rng.uniform(0.5, 1.5, P.range[::7].size)
    s = UniformCubicBSpline(0.0, t_end, 0.5)
    t = np.arange(3001) / 1000.0
    cp = s.fit(t, true_position(t)) + 0.01 * rng.standard_normal((s.n_control, 3))
    cq = s.fit(t, true_quaternion(t)) + 0.01 * rng.standard_normal((s.n_control, 4))
    asm = mp._Assembler(s, P)
    cq0 = s.fit(t, true_quaternion(t)) + 0.02 * rng.standard_normal((s.n_control, 4))
    asm.cq0 = torch.as_tensor(cq0 / np.linalg.norm(cq0, axis=1, keepdims=True))
    L = max(1, bias_control_points)
    bias = np.repeat(ANTENNA_OFFSET, L) + bias_jitter * rng.standard_normal(len(ANCHORS) * L)
    x = np.concatenate([cp.ravel(), cq.ravel(), bias, [BARO_OFFSET + 0.02]])
    assert x.size == asm.n
    return asm, x


@pytest.fixture(scope="module", params=[0, 6, "tdoa"], ids=["antenna_offsets", "bias_trajectories", "tdoa"])
def assembler_near_solution(request):
    """``near_solution`` with antenna offsets (RIBE), 6-control-point bias trajectories (IBE), or
    TDOA range differences with offsets."""
    if request.param == "tdoa":
        return near_solution(0, tdoa=True)
    return near_solution(request.param)


def _residual_vector(asm, x):
    r_imu, r_rng, r_bar, r_norm = asm.residuals(torch.as_tensor(x))
    return np.concatenate([r_imu.numpy().reshape(-1), r_rng.numpy(), r_bar.numpy(), r_norm.numpy()])


def test_linearize_residual_matches_residuals(assembler_near_solution):
    asm, x = assembler_near_solution
    r, J = asm.linearize(torch.as_tensor(x))
    ref = _residual_vector(asm, x)
    assert r.shape == ref.shape and J.shape == (r.size, asm.n)
    np.testing.assert_allclose(r, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(asm.cost(torch.as_tensor(x)), 0.5 * ref @ ref, rtol=1e-12)


def test_assembled_range_and_baro_residuals_match_formulas(assembler_near_solution):
    """Each range uses its own anchor's offset (or its anchor's bias trajectory b_a(t), evaluated
    here with scipy's BSpline on the lap-long uniform knot vector of L − 3 segments)."""
    asm, x = assembler_near_solution
    _, r_rng, r_bar, _ = (v.numpy() for v in asm.residuals(torch.as_tensor(x)))
    P = make_problem(3.0, rng=np.random.default_rng(7))  # the same data as the fixture
    s = UniformCubicBSpline(0.0, 3.0, 0.5)
    K, A, L = asm.K, asm.A, asm.L
    p = s.evaluate(x[:3 * K].reshape(K, 3), P.range_time)
    bias = x[7 * K:7 * K + A * L].reshape(A, L)
    if L == 1:
        b = bias[P.range_anchor, 0]
    else:
        dt_b = 3.0 / (L - 3)
        knots = dt_b * np.arange(-3, L + 1)
        b = np.array([BSpline(knots, bias[a], 3)(t) for t, a in zip(P.range_time, P.range_anchor)])
    ref = (P.range - np.linalg.norm(ANCHORS[P.range_anchor] - p, axis=1) - b) / NOISE["uwb"]
    if asm.rng_bias_idx.shape[1] == 2:   # TDOA: the same data made differences (as the fixture's)
        rng = np.random.default_rng(7)
        make_problem(3.0, rng=rng)
        P = tdoa_problem(P, rng)
        a, c = P.range_anchor, P.range_reference
        ref = (P.range - np.linalg.norm(ANCHORS[a] - p, axis=1) + np.linalg.norm(ANCHORS[c] - p, axis=1)
               - bias[a, 0] + bias[c, 0]) / NOISE["uwb"]
    np.testing.assert_allclose(r_rng, ref, rtol=1e-10, atol=1e-10)
    z = s.evaluate(x[:3 * K].reshape(K, 3), P.baro_time)[:, 2]
    np.testing.assert_allclose(r_bar, (P.baro_altitude - z - x[-1]) / NOISE["baro"], rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_jacobian_matches_central_differences(assembler_near_solution):
    asm, x = assembler_near_solution
    _, J = asm.linearize(torch.as_tensor(x))
    h = 1e-6
    J_fd = np.empty_like(J)
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        J_fd[:, j] = (_residual_vector(asm, x + e) - _residual_vector(asm, x - e)) / (2 * h)
    assert np.linalg.norm(J - J_fd) <= 1e-6 * np.linalg.norm(J)
    big = np.abs(J) > 1e-3 * np.abs(J).max()
    np.testing.assert_allclose(J[big], J_fd[big], rtol=1e-5)
    np.testing.assert_allclose(J[~big], J_fd[~big], atol=1e-6 * np.abs(J).max())
    # the structure: every block is non-trivial and the column layout is the documented one
    K, A = asm.K, asm.A
    assert np.abs(J[:, :3 * K]).max() > 0 and np.abs(J[:, 3 * K:7 * K]).max() > 0
    assert np.abs(J[:, 7 * K:asm.o_bar]).max() > 0 and np.abs(J[:, -1]).max() > 0
    assert asm.o_bar == 7 * K + A * asm.L


@pytest.mark.slow
def test_gradient_matches_cost_differences(assembler_near_solution):
    asm, x = assembler_near_solution
    r, J = asm.linearize(torch.as_tensor(x))
    g = J.T @ r
    h = 1e-6
    g_fd = np.array([(asm.cost(torch.as_tensor(x + h * e)) - asm.cost(torch.as_tensor(x - h * e))) / (2 * h)
                     for e in np.eye(x.size)])
    assert np.linalg.norm(g - g_fd) <= 1e-6 * np.linalg.norm(g)


# ---------------------------------------------------------------------- 5. average_imu
def test_average_imu_equals_loop_average():
    rng = np.random.default_rng(8)
    period = 0.02
    t = 100.0 + np.cumsum(rng.uniform(0.0005, 0.0015, 3000))
    t = np.delete(t, np.flatnonzero((t > t[0] + 0.71) & (t < t[0] + 0.77)))  # ≥ 1 empty window
    u = (t - t[0]) / period
    t = t[np.abs(u - np.round(u)) > 1e-6]  # no sample on a window boundary
    accel, gyro = rng.standard_normal((t.size, 3)), rng.standard_normal((t.size, 3))
    ref_t, ref_a, ref_g, ref_n = [], [], [], []
    k = 0
    while t[0] + k * period <= t[-1]:
        sel = [j for j in range(t.size) if t[0] + k * period <= t[j] < t[0] + (k + 1) * period]
        if sel:
            ref_t.append(np.mean(t[sel]))
            ref_a.append(accel[sel].mean(axis=0))
            ref_g.append(gyro[sel].mean(axis=0))
            ref_n.append(len(sel))
        k += 1
    ta, a, g, n = average_imu(t, accel, gyro, period)
    assert len(ref_t) < k  # the gap dropped windows
    np.testing.assert_array_equal(n, ref_n)
    np.testing.assert_allclose(ta, ref_t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, ref_a, atol=1e-12)
    np.testing.assert_allclose(g, ref_g, atol=1e-12)
    assert n.sum() == t.size


def test_average_imu_regular_grid_has_full_windows():
    """1 kHz samples on an exact grid, 20 ms windows: 20 samples each, times at the window means
    (floating-point t/period just below an integer must not move a sample to the previous window)."""
    t = 3.0 + np.arange(2000) / 1000.0
    x = np.stack([t, 2 * t, -t], axis=1)
    ta, a, g, n = average_imu(t, x, x, 0.02)
    assert ta.size == 100
    np.testing.assert_array_equal(n, 20)
    np.testing.assert_allclose(ta, 3.0 + 0.0095 + 0.02 * np.arange(100), atol=1e-12)
    np.testing.assert_allclose(a[:, 0], ta, atol=1e-12)


# ---------------------------------------------------------------------- 4. noise-free lap
@pytest.fixture(scope="module")
def noise_free_solution():
    P = make_problem()
    te, pe, qe = onboard_guess()
    assert P.attitude_prior_std == 0.0  # the prior is a regulariser for noisy data
    trace = []
    res = solve_map(P, pe, qe, te, baro_offset=0.0, knot_spacing=0.5, max_iterations=40, trace=trace)
    return P, res, trace


def test_noise_free_lap_recovers_truth(noise_free_solution):
    P, res, _ = noise_free_solution
    assert res.converged
    t = P.range_time
    err = np.linalg.norm(res.position(t) - true_position(t), axis=1)
    assert err.max() < 0.01  # observed ≈ 0.2 mm: the 0.5 s knots represent the loop to ≈ 0.2 mm
    np.testing.assert_allclose(res.antenna_offset, ANTENNA_OFFSET, atol=1e-3)
    assert abs(res.baro_offset - BARO_OFFSET) < 1e-3
    assert attitude_error_deg(res.quaternion(t), t).max() < 0.2
    v_err = np.linalg.norm(res.velocity(t) - true_position(t, 1), axis=1)
    assert v_err.max() < 0.01
    # whitened residuals at the solution: spline approximation only
    assert max(res.rms.values()) < 0.05


def test_noise_free_lap_cost_decreases_monotonically(noise_free_solution):
    _, res, trace = noise_free_solution
    cost = np.asarray(res.cost)
    assert cost.size == res.iterations + 1 >= 3
    assert np.all(np.diff(cost) < 0)
    assert cost[-1] < 1e-3 * cost[0]
    np.testing.assert_allclose([d["cost"] for d in trace], cost[1:])


# ---------------------------------------------------------------------- 6. noisy lap
def test_noisy_lap_map_error_small_and_below_initial_guess():
    P = make_problem(rng=np.random.default_rng(0))
    te, pe, qe = onboard_guess()
    res = solve_map(P, pe, qe, te, baro_offset=0.0, knot_spacing=0.5, max_iterations=40)
    assert res.converged
    t = P.range_time
    p_true = true_position(t)
    err = np.linalg.norm(res.position(t) - p_true, axis=1)
    err0 = np.linalg.norm(np.stack([np.interp(t, te, pe[:, k]) for k in range(3)], axis=1) - p_true, axis=1)
    # linearised posterior at the truth for this geometry: σ ≈ (0.9, 0.9, 2.5) cm, i.e. a median
    # 3D error of ≈ 2 cm (seeds 0–7 gave 1.6–3.1 cm)
    assert np.median(err) < 0.035
    assert np.median(err) < 0.6 * np.median(err0)
    assert np.median(np.linalg.norm(res.position(t)[:, :2] - p_true[:, :2], axis=1)) < 0.02
    assert np.all(np.diff(res.cost) < 0)
    # whitened residual rms ≈ 1 per measurement type (the weights match the injected noise,
    # IMU averages with σ/√count)
    for k, v in res.rms.items():
        assert 0.85 < v < 1.15, (k, v)


def test_the_hardware_priors_cost_what_their_formula_says():
    """arrow_prior_rows against the formulas written out: ½Σ_a (o_a − ō)²/σ_d² for the deviation
    prior (ō the mean offset) and ½(o_bar − m)²/σ² for the height offset; their gradient against
    central finite differences of the assembler's cost."""
    asm, x = near_solution(0, hardware_priors=True)
    plain, _ = near_solution(0)
    o, o_bar = x[asm.o_uwb: asm.o_bar], x[asm.o_bar]
    expected = 0.5 * np.sum((o - o.mean()) ** 2) / 0.03 ** 2 + 0.5 * (o_bar - 0.25) ** 2 / 0.02 ** 2
    assert asm.cost(torch.as_tensor(x)) - plain.cost(torch.as_tensor(x)) == pytest.approx(expected, rel=1e-10)
    r, J = asm.linearize(torch.as_tensor(x))
    grad = J.T @ r
    for i in list(range(asm.o_uwb, asm.n)):
        h = 1e-6
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        fd = (asm.cost(torch.as_tensor(xp)) - asm.cost(torch.as_tensor(xm))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-5, abs=1e-6)
    with pytest.raises(ValueError, match="one antenna offset per anchor"):
        mp.arrow_prior_rows(dataclasses.replace(make_problem(1.0), offset_deviation_std=0.03, bias_control_points=6),
                            len(ANCHORS) * 6)


def test_the_shift_rows_cost_the_offsets_part_that_looks_like_a_shift():
    """offset_shift_std σ_s: ½‖Π o‖²/σ_s² on top of the deviation prior, Π the orthogonal projector
    onto the columns of (I − 11ᵀ/A)U (here by least squares, not the rows' SVD): a deviation
    pattern u_a·δ costs it in full, one orthogonal to every such pattern nothing."""
    rng = np.random.default_rng(5)
    U = mp.anchor_directions(ANCHORS, [0.3, -0.2, 1.0])
    assert np.allclose(np.linalg.norm(U, axis=1), 1.0) and np.allclose(
        U[0], ([0.3, -0.2, 1.0] - ANCHORS[0]) / np.linalg.norm([0.3, -0.2, 1.0] - ANCHORS[0]))
    P = dataclasses.replace(make_problem(1.0), offset_deviation_std=0.03, offset_shift_std=0.005,
                            offset_shift_directions=U)
    A = len(ANCHORS)
    S, m = mp.arrow_prior_rows(P, A)
    centred = (np.eye(A) - 1.0 / A) @ U
    for o in (rng.normal(0, 0.1, A), centred @ [0.05, -0.02, 0.01]):
        x = np.concatenate([o, [0.0]])
        coef, *_ = np.linalg.lstsq(centred, o - o.mean(), rcond=None)
        projected = centred @ coef
        expected = 0.5 * np.sum((o - o.mean()) ** 2) / 0.03 ** 2 + 0.5 * projected @ projected / 0.005 ** 2
        assert 0.5 * np.sum((S @ (x - m)) ** 2) == pytest.approx(expected, rel=1e-10)
    orthogonal = rng.normal(0, 0.1, A)
    orthogonal -= orthogonal.mean()
    orthogonal -= centred @ np.linalg.lstsq(centred, orthogonal, rcond=None)[0]
    x = np.concatenate([orthogonal, [0.0]])
    assert 0.5 * np.sum((S @ (x - m)) ** 2) == pytest.approx(0.5 * orthogonal @ orthogonal / 0.03 ** 2, rel=1e-10)
    with pytest.raises(ValueError, match="offset_shift_directions"):
        mp.arrow_prior_rows(dataclasses.replace(P, offset_shift_directions=None), A)


def test_the_deviation_prior_determines_a_shift_that_free_offsets_cannot():
    """A small hover (0.3 m across) at the centre of the 10 m anchor box: each anchor's direction
    hardly changes, so with free offsets a common shift of the lap trades against them (o_a +
    u_a·δ): its Cramér–Rao std is several cm however many ranges come. Offsets held as a common
    delay plus 3 cm deviations (offset_deviation_std) bring it under 2 cm; the MAP's solution
    from a start shifted by 0.3 m then lands within 2 cm of the truth, where with free offsets it
    stays near the shifted start (the cost is nearly flat along the shift)."""
    rng = np.random.default_rng(3)
    t_end = 6.0
    offsets = -0.28 + 0.01 * rng.standard_normal(len(ANCHORS))
    t_imu = np.arange(int(t_end * 1000) + 1) / 1000.0

    def small_loop(t):
        w = 2 * np.pi / t_end
        return np.stack([0.15 * np.cos(w * t), 0.15 * np.sin(w * t), 1.0 + 0.0 * t], axis=1)

    w = 2 * np.pi / t_end
    acc_world = np.stack([-0.15 * w * w * np.cos(w * t_imu), -0.15 * w * w * np.sin(w * t_imu), 0 * t_imu], axis=1)
    accel = acc_world + [0.0, 0.0, 9.81] + 0.02 * rng.standard_normal(acc_world.shape)
    gyro = 0.002 * rng.standard_normal((t_imu.size, 3))
    t_avg, a_avg, g_avg, count = sm.average_imu(t_imu, accel, gyro, IMU_PERIOD)
    t_rng = np.arange(int(t_end * 200)) / 200.0
    ra = np.arange(t_rng.size) % len(ANCHORS)
    z = (np.linalg.norm(ANCHORS[ra] - small_loop(t_rng), axis=1) + offsets[ra]
         + 0.02 * rng.standard_normal(t_rng.size))
    t_bar = np.arange(int(t_end * 50)) / 50.0
    P = mp.MapProblem(t_avg, a_avg, g_avg, count, t_rng, ra, z, t_bar, small_loop(t_bar)[:, 2], ANCHORS,
                      accel_std=0.05, gyro_std=0.005, uwb_std=0.02, baro_std=0.01, attitude_prior_std=0.01,
                      baro_offset_prior_std=0.005)
    te = np.arange(int(t_end * 200)) / 200.0
    start = small_loop(te) + [0.3, 0.0, 0.0]
    q = np.tile([1.0, 0.0, 0.0, 0.0], (te.size, 1))
    free = sm.solve_map(P, start, q, te, max_iterations=30)
    held = sm.solve_map(dataclasses.replace(P, offset_deviation_std=0.03), start, q, te, max_iterations=30)
    err = lambda res: float(np.median(np.linalg.norm(res.position(te) - small_loop(te), axis=1)))
    assert free.translation_std[:2].max() > 0.04 > 0.02 > held.translation_std[:2].max()
    assert err(held) < 0.02 < 0.2 < err(free)
    assert held.antenna_offset.mean() == pytest.approx(offsets.mean(), abs=0.03)
    # with the shift rows the solved offsets have (next to) no part that looks like a shift
    U = mp.anchor_directions(ANCHORS, [0.0, 0.0, 1.0])
    gauged = sm.solve_map(dataclasses.replace(P, offset_deviation_std=0.03, offset_shift_std=0.001,
                                              offset_shift_directions=U), start, q, te, max_iterations=30)
    centred = (np.eye(len(ANCHORS)) - 1.0 / len(ANCHORS)) @ U
    shift_part = lambda o: np.linalg.norm(centred @ np.linalg.lstsq(centred, o - o.mean(), rcond=None)[0])  # noqa: E731
    assert shift_part(gauged.antenna_offset) < 0.002 < shift_part(free.antenna_offset)
    assert err(gauged) < 0.02

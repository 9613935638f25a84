"""Tests of uwb_ibe.sim.quadcopter: the rigid body with first-order rate and thrust lags.

References are analytic solutions of the model in the module doc
(ṗ = v, v̇ = R e₃ T + g − d v, Ṙ = R [[ω]]×, ω̇ = (ω_c − ω)/τ_ω, Ṫ = (T_c − T)/τ_T)
and scipy's rotations.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uwb_ibe.sim.quadcopter import Quadcopter

G = 9.81
DT = 1e-3


def quat_wxyz(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


def same_rotation_angle(q_wxyz, rot: Rotation) -> float:
    """Angle (rad) of the rotation between the vehicle's quaternion and a scipy rotation."""
    w, x, y, z = q_wxyz
    return (Rotation.from_quat([x, y, z, w]).inv() * rot).magnitude()


def test_hover_stays_put_and_reads_gravity():
    p0 = (1.0, -2.0, 3.0)
    qc = Quadcopter(DT, 0.03, 0.03, 0.0, p0)
    forces, rates = qc.step(G, (0.0, 0.0, 0.0), 5000)
    assert len(forces) == len(rates) == 5000
    np.testing.assert_allclose(qc.p, p0, atol=1e-9)
    np.testing.assert_allclose(qc.v, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.array(forces), np.broadcast_to([0.0, 0.0, G], (5000, 3)), atol=1e-12)
    np.testing.assert_allclose(np.array(rates), 0.0, atol=0)
    np.testing.assert_allclose(qc.q, [1.0, 0.0, 0.0, 0.0], atol=1e-15)
    assert qc.time == pytest.approx(5.0)


def test_free_fall_without_thrust_is_exact_parabola():
    z0 = 50.0
    qc = Quadcopter(DT, 0.03, 0.03, 0.0, (0.0, 0.0, z0))
    qc.thrust = 0.0                       # no thrust lag: constant acceleration −g
    v0 = np.array([0.4, -0.2, 1.0])
    qc.set_state(v=v0)
    t = 0.0
    for _ in range(20):
        forces, _ = qc.step(0.0, (0.0, 0.0, 0.0), 100)
        t += 100 * DT
        expected = np.array([v0[0] * t, v0[1] * t, z0 + v0[2] * t - 0.5 * G * t * t])
        np.testing.assert_allclose(qc.p, expected, atol=1e-9)
        np.testing.assert_allclose(qc.v, v0 + np.array([0.0, 0.0, -G * t]), atol=1e-9)
        np.testing.assert_allclose(np.array(forces), 0.0, atol=1e-12)   # free fall: no specific force


def test_free_fall_with_thrust_lag():
    """Thrust cut from hover: T(t) = T0 e^{-t/τ}, so v_z = T0 τ (1 − e^{-t/τ}) − g t and
    z = z0 + T0 τ (t − τ (1 − e^{-t/τ})) − ½ g t²; the accelerometer reads T(t)."""
    tau, z0 = 0.05, 10.0
    qc = Quadcopter(DT, 0.03, tau, 0.0, (0.0, 0.0, z0))
    forces, _ = qc.step(0.0, (0.0, 0.0, 0.0), 1000)
    t = DT * np.arange(1, 1001)
    T = G * np.exp(-t / tau)
    np.testing.assert_allclose(np.array(forces)[:, 2], T, atol=1e-12)
    np.testing.assert_allclose(np.array(forces)[:, :2], 0.0, atol=1e-12)
    # trapezoidal thrust over each step: error bounded by ~ T0 dt² / (12 τ) in v
    tt = 1.0
    vz = G * tau * (1 - math.exp(-tt / tau)) - G * tt
    z = z0 + G * tau * (tt - tau * (1 - math.exp(-tt / tau))) - 0.5 * G * tt * tt
    assert abs(qc.v[2] - vz) < 2 * G * DT**2 / (12 * tau) + 1e-9
    assert abs(qc.p[2] - z) < 2 * G * DT**2 / (12 * tau) * tt + 1e-9
    # and that bound is meaningful: without the lag the answer would be off by T0 τ ≈ 0.49 m/s
    assert abs(qc.v[2] - (-G * tt)) > 0.4


def test_rate_follows_first_order_lag_exactly():
    tau = 0.02
    qc = Quadcopter(DT, tau, 0.03, 0.0, (0.0, 0.0, 0.0))
    wc = np.array([0.7, -1.3, 0.4])
    _, rates = qc.step(G, wc, 200)
    t = DT * np.arange(1, 201)[:, None]
    np.testing.assert_allclose(np.array(rates), wc * (1.0 - np.exp(-t / tau)), rtol=0, atol=1e-12)
    # a new command from a non-zero rate: ω(t) = ω_c2 + (ω(0) − ω_c2) e^{-t/τ}
    w_start = qc.w
    wc2 = np.array([-0.5, 0.0, 2.0])
    _, rates = qc.step(G, wc2, 50)
    t = DT * np.arange(1, 51)[:, None]
    np.testing.assert_allclose(np.array(rates), wc2 + (w_start - wc2) * np.exp(-t / tau), rtol=0, atol=1e-12)


@pytest.mark.parametrize("axis", [np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                                  np.array([0.3, -0.5, 0.8])])
def test_constant_rate_command_attitude_with_lag(axis):
    """From rest, ω(t) = ω_c (1 − e^{-t/τ}) keeps its direction, so R(t) = exp([u]× θ(t)) with
    θ(t) = |ω_c| (t − τ (1 − e^{-t/τ})). The integrator's trapezoidal rate average errs by at most
    ~ |ω_c| dt² / (12 τ) in total; once the lag has settled, each interval adds exactly |ω_c| Δt."""
    tau = 0.03
    speed = 1.2
    u = axis / np.linalg.norm(axis)
    wc = speed * u
    qc = Quadcopter(DT, tau, 0.03, 0.0, (0.0, 0.0, 5.0))
    bound = 1.5 * speed * DT**2 / (12 * tau) + 1e-10
    t = 0.0
    prev_err = None
    for k in range(12):
        qc.step(G, wc, 250)
        t += 0.25
        theta = speed * (t - tau * (1.0 - math.exp(-t / tau)))
        ref = Rotation.from_rotvec(u * theta)
        err = same_rotation_angle(qc.q, ref)
        assert err < bound
        if k >= 2:  # settled (t ≥ 0.75 s = 25 τ): the error no longer grows
            assert abs(err - prev_err) < 1e-8
        prev_err = err
    # the R property is the matrix of the quaternion
    np.testing.assert_allclose(qc.R, ref.as_matrix(), atol=2 * bound)


def test_constant_body_rate_composes_in_the_body_frame():
    """Starting already at the commanded rate there is no lag: R(t) = R0 exp([ω]× t) exactly
    (the rate is in the body frame, so it composes on the right)."""
    r0 = Rotation.from_euler("xyz", [0.4, -0.3, 1.1])
    w = np.array([0.5, 1.5, -0.8])
    qc = Quadcopter(DT, 0.03, 0.03, 0.0, (0.0, 0.0, 0.0))
    qc.set_state(q=quat_wxyz(r0), w=w)
    np.testing.assert_allclose(qc.R, r0.as_matrix(), atol=1e-14)
    _, rates = qc.step(G, w, 1500)
    np.testing.assert_allclose(np.array(rates), np.broadcast_to(w, (1500, 3)), atol=1e-14)
    body = r0 * Rotation.from_rotvec(w * 1.5)
    world = Rotation.from_rotvec(w * 1.5) * r0
    assert same_rotation_angle(qc.q, body) < 1e-9
    assert same_rotation_angle(qc.q, world) > 0.1
    np.testing.assert_allclose(qc.R, body.as_matrix(), atol=1e-9)


def test_tilted_thrust_with_drag_reaches_terminal_velocity():
    """Constant attitude and thrust: v → v∞ = (T z_b + g)/d with v(t) = v∞ + (v0 − v∞) e^{-d t};
    at v∞ the accelerometer reads T e3 − d Rᵀ v∞ = Rᵀ (0, 0, g)."""
    d, T = 0.8, 12.0
    rot = Rotation.from_rotvec([0.35, -0.2, 0.6])
    Rm = rot.as_matrix()
    qc = Quadcopter(DT, 0.03, 0.03, d, (0.0, 0.0, 0.0))
    qc.set_state(q=quat_wxyz(rot))
    qc.thrust = T
    v_inf = (T * Rm[:, 2] + np.array([0.0, 0.0, -G])) / d
    t = 0.0
    for _ in range(6):
        forces, _ = qc.step(T, (0.0, 0.0, 0.0), 500)
        t += 0.5
        v_ref = v_inf * (1.0 - math.exp(-d * t))
        # explicit per-step velocity update: relative error O(d dt)
        np.testing.assert_allclose(qc.v, v_ref, atol=2 * d * DT * np.linalg.norm(v_inf))
    qc.step(T, (0.0, 0.0, 0.0), 40_000)                          # 40 s = 32 time constants
    forces, _ = qc.step(T, (0.0, 0.0, 0.0), 10)
    np.testing.assert_allclose(qc.v, v_inf, atol=1e-9)
    np.testing.assert_allclose(forces[-1], Rm.T @ np.array([0.0, 0.0, G]), atol=1e-8)
    np.testing.assert_allclose(qc.R, Rm, atol=1e-12)              # no rates: attitude unchanged


def test_thrust_lag_and_specific_force_formula():
    """Thrust follows its first-order lag at the samples, and each sample's specific force is
    T e3 − d Rᵀ v of the state at the end of that period."""
    tau_t, d = 0.04, 0.3
    qc = Quadcopter(DT, 0.03, tau_t, d, (0.0, 0.0, 0.0))
    qc.set_state(v=[1.0, -0.5, 0.2])
    rng = np.random.default_rng(3)
    T0 = qc.thrust
    Tc = 14.0
    for k in range(200):
        cmd_w = rng.uniform(-2, 2, 3)
        forces, _ = qc.step(Tc, cmd_w, 1)
        expected_T = Tc + (T0 - Tc) * math.exp(-(k + 1) * DT / tau_t)
        assert qc.thrust == pytest.approx(expected_T, abs=1e-12)
        f_ref = qc.thrust * np.array([0.0, 0.0, 1.0]) - d * qc.R.T @ qc.v
        np.testing.assert_allclose(forces[0], f_ref, atol=1e-9)


def test_rotation_stays_orthonormal_after_100k_steps():
    rng = np.random.default_rng(4)
    qc = Quadcopter(DT, 0.02, 0.03, 0.1, (0.0, 0.0, 0.0))
    for _ in range(100):
        qc.step(G, rng.uniform(-3.0, 3.0, 3), 1000)
    R = qc.R
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.linalg.norm(qc.q) == pytest.approx(1.0, abs=1e-14)
    w, x, y, z = qc.q
    np.testing.assert_allclose(R, Rotation.from_quat([x, y, z, w]).as_matrix(), atol=1e-12)
    assert qc.time == pytest.approx(100.0)


def test_set_state_normalises_quaternion_and_properties_copy():
    qc = Quadcopter(DT, 0.03, 0.03, 0.0, (1.0, 2.0, 3.0))
    qc.set_state(q=[2.0, 0.0, 0.0, 2.0])
    np.testing.assert_allclose(qc.q, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-15)
    np.testing.assert_allclose(qc.R, Rotation.from_rotvec([0, 0, math.pi / 2]).as_matrix(), atol=1e-15)
    p = qc.p
    p[0] = 99.0
    assert qc.p[0] == 1.0

"""The compiled kernels (numba) of the closed loop against references that are not compiled:
each kernel's own Python (``.py_func``: catches a compiled semantics that differs from Python's,
e.g. ``%`` of negative floats), the numpy formulas they replaced, the vectorised routines they
specialise, and the simulator's random stream drawn one number at a time."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from uwb_ibe.onboard.controller import ControllerConfig, PathFollowingController, control_law
from uwb_ibe.onboard.estimator import OnlineEstimator
from uwb_ibe.onboard.filter_kernels import apply_correction, linear_height_update, predict_state, unscented_update_no_bias
from uwb_ibe.protocol.path import ReferencePath, track_local
from uwb_ibe.protocol.rotation import GRAVITY, skew, so3_exp
from uwb_ibe.sim import world as world_module
from uwb_ibe.sim.nlos import field_bias_and_std_one, nlos_bias_and_std, segment_length_in_boxes, segment_lengths_one
from uwb_ibe.sim.quadcopter import integrate
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.sim.world import World

RNG = np.random.default_rng(20261217)


def _spd(n, rng):
    A = rng.normal(size=(n, n))
    return A @ A.T / n + 0.01 * np.eye(n)


def test_integrate_compiled_equals_its_python_and_adds_the_noise_it_is_given():
    state0 = np.concatenate([RNG.normal(size=6), [0.9, 0.1, -0.3, 0.2], RNG.normal(size=3), [9.0]])
    state0[6:10] /= np.linalg.norm(state0[6:10])
    normals = RNG.normal(size=60)
    outs = []
    for fn, start in ((integrate, -1), (integrate.py_func, -1), (integrate, 5), (integrate.py_func, 5)):
        st, f, r = state0.copy(), np.empty((8, 3)), np.empty((8, 3))
        fn(st, (11.0, 0.4, -0.2, 0.3), 8, (1e-3, 0.1, 0.97, 0.96), f, r, (normals, start, 0.5, 0.02))
        outs.append((st, f, r))
    for a, b in ((0, 1), (2, 3)):
        for x, y in zip(outs[a], outs[b]):
            assert np.array_equal(x, y)
    # the noise is added to the noiseless samples, row k from normals[5 + 6k : 5 + 6k + 6]
    rows = normals[5:5 + 48].reshape(8, 6)
    np.testing.assert_array_equal(outs[2][1], outs[0][1] + 0.5 * rows[:, :3])
    np.testing.assert_array_equal(outs[2][2], outs[0][2] + 0.02 * rows[:, 3:])
    assert np.array_equal(outs[0][0], outs[2][0])  # the noise does not touch the state


def test_predict_state_equals_the_numpy_formula():
    p, v = RNG.normal(size=3), RNG.normal(size=3)
    R = so3_exp(RNG.normal(size=3))
    P, Q = _spd(9, RNG), np.diag(RNG.uniform(0.1, 1.0, 9))
    acc, gyro, dt = RNG.normal(size=3) + [0, 0, 9.81], RNG.normal(size=3), 0.005
    F = np.empty((9, 9))
    out = [np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((9, 9))]
    predict_state(p, v, R, P, acc, gyro, dt, Q, F, *out)
    # the formula (3-2) as numpy writes it
    a_world = R @ acc + np.array(GRAVITY)
    dR = so3_exp(gyro * dt)
    Ra = R @ skew(acc)
    F_ref = np.eye(9)
    F_ref[0:3, 3:6] = dt * np.eye(3)
    F_ref[0:3, 6:9] = -0.5 * dt * dt * Ra
    F_ref[3:6, 6:9] = -dt * Ra
    F_ref[6:9, 6:9] = dR.T
    np.testing.assert_allclose(out[0], p + dt * v + 0.5 * dt * dt * a_world, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out[1], v + dt * a_world, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out[2], R @ dR, rtol=0, atol=1e-15)
    np.testing.assert_allclose(F, F_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out[3], F_ref @ P @ F_ref.T + Q, rtol=1e-13, atol=1e-15)
    # and the compiled code is its own Python
    F2 = np.empty((9, 9))
    out2 = [np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((9, 9))]
    predict_state.py_func(p, v, R, P, acc, gyro, dt, Q, F2, *out2)
    for x, y in zip(out + [F], out2 + [F2]):
        assert np.array_equal(x, y)


def test_corrections_equal_the_numpy_formulas():
    P = _spd(12, RNG)
    dx, P_post = np.empty(12), np.empty((12, 12))
    linear_height_update(P, 0.3, 0.2, dx, P_post)
    K = P[:, 2] / (P[2, 2] + 0.2)
    np.testing.assert_allclose(dx, 0.3 * K, rtol=1e-15)
    np.testing.assert_allclose(P_post, P - np.outer(K, P[2]), rtol=0, atol=1e-15)
    p, v, R, d = RNG.normal(size=3), RNG.normal(size=3), so3_exp(RNG.normal(size=3)), RNG.normal(size=9) * 0.1
    out = [np.empty(3), np.empty(3), np.empty((3, 3))]
    apply_correction(p, v, R, d, *out)
    np.testing.assert_array_equal(out[0], p + d[:3])
    np.testing.assert_array_equal(out[1], v + d[3:6])
    np.testing.assert_allclose(out[2], R @ so3_exp(d[6:9]), rtol=0, atol=1e-15)


@pytest.mark.parametrize("n", [9, 15])
def test_unscented_kernel_equals_its_python(n):
    P, x, a = _spd(n, RNG), RNG.normal(size=3), RNG.normal(size=3) * 4
    res = []
    for fn in (unscented_update_no_bias, unscented_update_no_bias.py_func):
        dx, Pp = np.empty(n), np.empty((n, n))
        ok, innovation, P_y = fn(x, P, a, 3.0, 0.01, dx, Pp)
        res.append((ok, innovation, P_y, dx, Pp))
    assert res[0][0] and res[1][0]
    assert res[0][1] == res[1][1] and res[0][2] == res[1][2]
    assert np.array_equal(res[0][3], res[1][3]) and np.array_equal(res[0][4], res[1][4])


@pytest.fixture(scope="module")
def path():
    return ReferencePath(load_scenario("A").waypoints)


def test_track_local_compiled_equals_its_python_and_the_windowed_search(path):
    pts = path.position(RNG.uniform(0, path.length, 200)) + RNG.normal(0, 0.2, (200, 3))
    guesses = path.path_variable(pts) + RNG.normal(0, 0.02, 200)
    for p, g in zip(pts, guesses):
        a, b = np.empty(7), np.empty(7)
        ok = track_local(path._grid_table, path._grid_step_eta, path.length, *p, g - path.length, a)
        ok2 = track_local.py_func(path._grid_table, path._grid_step_eta, path.length, *p, g - path.length, b)
        assert ok == ok2 and (not ok or np.array_equal(a, b))
        if ok:
            ref = path.closest(p, eta_guess=g, window=0.5)
            d = (a[0] - ref.eta[0] + 0.5 * path.length) % path.length - 0.5 * path.length
            assert abs(d) < 1e-5 and np.allclose(a[1:4], ref.offset[0], atol=1e-5)  # two local models: µm apart


def _reference_command(ctl, p, v, R, dt, track):
    """The controller's law as it was written on Python floats and numpy before it was compiled."""
    c, path = ctl.config, ctl.path
    eta = float(track[0])
    tx, ty, tz, nx, ny, nz, bx, by, bz, kx, ky, kz = path.frame_at(eta).tolist()
    ex, ey, ez = track[1].tolist()
    vx, vy, vz = v.tolist()
    xi1, xi2 = ex * nx + ey * ny + ez * nz, ex * bx + ey * by + ez * bz
    xd1, xd2 = vx * nx + vy * ny + vz * nz, vx * bx + vy * by + vz * bz
    eta_dot = (vx * tx + vy * ty + vz * tz) / max(1.0 - (kx * ex + ky * ey + kz * ez), 0.2)
    I = ctl._ref_int
    speed_err = c.reference_speed - eta_dot
    I[2] = min(max(I[2] + speed_err * dt, -c.tangential_integral_limit), c.tangential_integral_limit)
    u_eta = c.tangential_kp * speed_err + c.tangential_ki * I[2]
    lim = c.transversal_integral_limit
    I[0] = min(max(I[0] + xi1 * dt, -lim), lim)
    I[1] = min(max(I[1] + xi2 * dt, -lim), lim)
    u1 = -c.transversal_kp * xi1 - c.transversal_kd * xd1 - c.transversal_ki * I[0]
    u2 = -c.transversal_kp * xi2 - c.transversal_kd * xd2 - c.transversal_ki * I[1]
    ed2 = eta_dot ** 2
    a = np.array([u_eta * tx + u1 * nx + u2 * bx + kx * ed2, u_eta * ty + u1 * ny + u2 * by + ky * ed2,
                  u_eta * tz + u1 * nz + u2 * bz + kz * ed2])
    if np.linalg.norm(a) > c.max_acceleration:
        a *= c.max_acceleration / np.linalg.norm(a)
    f = a + [0.0, 0.0, 9.81]
    max_h = max(f[2], 0.1) * math.tan(c.max_tilt)
    if math.hypot(f[0], f[1]) > max_h:
        f[:2] *= max_h / math.hypot(f[0], f[1])
    z = f / np.linalg.norm(f)
    y = np.cross(z, [1.0, 0.0, 0.0])
    y /= np.linalg.norm(y)
    R_des = np.column_stack([np.cross(y, z), y, z])
    unit = lambda w: w / np.linalg.norm(w)  # noqa: E731
    k1 = path.frame_at(eta + c.feedforward_step)
    a0, a1 = unit(np.array([kx, ky, kz]) * ed2 + [0, 0, 9.81]), unit(k1[9:12] * ed2 + [0, 0, 9.81])
    w_ff = R.T @ np.cross(a0, (a1 - a0) * eta_dot / c.feedforward_step)
    E = R_des.T @ R
    e_R = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    return max(float(f @ R[:, 2]), 0.0), -c.attitude_gain * e_R + w_ff, eta_dot, (xi1, xi2)


def test_control_law_equals_the_uncompiled_law(path):
    ctl = PathFollowingController(path, ControllerConfig(reference_speed=1.3))
    ctl._ref_int = np.zeros(3)
    for k in range(300):
        eta = RNG.uniform(0, path.length)
        p = path.position(eta)[0] + RNG.normal(0, 0.3, 3)
        v = RNG.normal(0, 1.5, 3)
        R = so3_exp(RNG.normal(0, 0.3, 3))
        track = path.track(p, eta)
        before = ctl._integrators.copy()
        cmd = ctl.command(p, v, R, 0.005, track=track)
        thrust, rate, eta_dot, xi = _reference_command(ctl, p, v, R, 0.005, track)
        assert cmd.thrust == pytest.approx(thrust, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(cmd.body_rate, rate, rtol=1e-10, atol=1e-10)
        assert cmd.eta_dot == pytest.approx(eta_dot, rel=1e-14) and cmd.xi == pytest.approx(xi, rel=1e-14)
        np.testing.assert_allclose(ctl._integrators, ctl._ref_int, rtol=1e-14, atol=1e-16)
        # the compiled law is its own Python, bit for bit
        ints, out, br = before.copy(), np.empty(6), np.empty(3)
        control_law.py_func(ctl._gains, ints, float(track[0]), track[1], v, R, path._grid_frames,
                            path._grid_step_eta, path.length, 0.005, out, br)
        assert np.array_equal(ints, ctl._integrators) and np.array_equal(br, cmd.body_rate)
        assert out[0] == cmd.thrust


def test_one_segment_kernels_equal_the_vectorised_routines():
    lo = RNG.uniform(-3, 2, (5, 3))
    hi = lo + RNG.uniform(0.1, 2, (5, 3))
    kb, kn = RNG.uniform(0, 0.3, 5), RNG.uniform(0, 0.1, 5)
    for _ in range(300):
        s, e = RNG.uniform(-4, 4, 3), RNG.uniform(-4, 4, 3)
        if RNG.random() < 0.2:
            e[RNG.integers(3)] = s[RNG.integers(3)]  # parallel to a slab now and then
        L = np.empty(5)
        segment_lengths_one(s, e, lo, hi, L)
        np.testing.assert_array_equal(L, segment_length_in_boxes(s, e, lo, hi)[0])
        b, sd = field_bias_and_std_one(s, e, lo, hi, kb, kn)
        b_ref, s_ref = nlos_bias_and_std(s, e, lo, hi, kb, kn)
        assert b == pytest.approx(float(b_ref[0]), rel=1e-14, abs=1e-16)
        assert sd == pytest.approx(float(s_ref[0]), rel=1e-14, abs=1e-16)


@pytest.mark.parametrize("setup", ["A", "A-real"])
def test_the_normals_drawn_in_blocks_are_the_stream_drawn_one_by_one(setup, monkeypatch):
    """World draws the thesis's normals ahead in blocks; a block of 7 (refilled mid-period,
    straddling every draw) gives the flight of a block of 4096, and both are numpy's stream."""
    sc = load_scenario(setup)
    path = ReferencePath(sc.waypoints)
    flights = []
    for block in (4096, 7):
        monkeypatch.setattr(world_module, "NORMALS_BLOCK", block)
        w = World(sc, path, 3)
        steps = [w.step(9.81 + 0.1 * math.sin(k / 30), np.array([0.01, -0.02, 0.0])) for k in range(400)]
        flights.append(steps)
    for a, b in zip(*flights):
        assert np.array_equal(a.accel, b.accel) and np.array_equal(a.gyro, b.gyro)
        assert a.baro == b.baro
        assert (a.range is None and b.range is None) or (a.range.range == b.range.range)
    # the first period's IMU noise is the first 30 numbers of the seed's stream
    w = World(sc, path, 3)
    noise_free = World(sc, path, 3)
    noise_free.noise = False
    m, m0 = w.step(9.81, np.zeros(3)), noise_free.step(9.81, np.zeros(3))
    stream = np.random.default_rng(3).standard_normal(30).reshape(5, 6)
    if w.imu_errors is None:
        np.testing.assert_array_equal(m.accel, m0.accel + sc.sensors.accel_noise * stream[:, :3])
        np.testing.assert_array_equal(m.gyro, m0.gyro + sc.sensors.gyro_noise * stream[:, 3:])


def test_the_estimator_keeps_no_array_the_lap_log_holds():
    """predict and the updates make new arrays: the runner's log keeps references to p, v, R."""
    path = ReferencePath(load_scenario("A").waypoints)
    est = OnlineEstimator(path, load_scenario("A").anchor_positions)
    held = (est.p, est.v, est.R)
    copies = tuple(x.copy() for x in held)
    est.predict(np.array([0.1, 0.0, 9.9]), np.array([0.1, 0.2, 0.0]), 0.005)
    est.update_baro(1.3)
    est.update_range(0, 4.0)
    for x, y in zip(held, copies):
        assert np.array_equal(x, y)
    assert not np.array_equal(est.p, copies[0])


GOLDEN_METRICS = Path(__file__).parent / "golden" / "flight_metrics.json"
#: how far a lap's MAE may move from the uncompiled code's: the compiled kernels sum small
#: products in another order than numpy's BLAS (no fused multiply-add, no fast-math), which moves
#: results by ~1e-16 per operation and a lap's metrics by up to ~1e-9 relative
METRICS_RTOL = 1e-7

#: OpenBLAS picks its kernels by CPU (DYNAMIC_ARCH), and they sum in different orders: on an AMD
#: EPYC (Haswell kernels) A-real/oracle's lap moved by 4.6e-4 from the golden numbers (a 1e-16
#: difference crosses one of the flight's discrete decisions), with Prescott's or Sandybridge's
#: kernels it is the golden to 1e-13. The golden flights run with the generic x86-64 kernels.
_GOLDEN_ENV = {"OPENBLAS_CORETYPE": "Prescott"}


def _golden_pin_applies() -> str:
    """"" where ``_GOLDEN_ENV`` selects the kernels the golden numbers were made with (numpy on an
    OpenBLAS built with DYNAMIC_ARCH, on x86-64), else why it does not: another BLAS, or OpenBLAS
    for one CPU, ignores OPENBLAS_CORETYPE and sums in its own order."""
    import platform

    blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
    if "openblas" not in str(blas.get("name", "")).lower():
        return f"numpy's BLAS is {blas.get('name')!r}, not OpenBLAS: OPENBLAS_CORETYPE does not apply"
    if "DYNAMIC_ARCH" not in str(blas.get("openblas configuration", "")):
        return "numpy's OpenBLAS is built for one CPU (no DYNAMIC_ARCH): OPENBLAS_CORETYPE does not apply"
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return f"the golden kernels are x86-64's (Prescott), this machine is {platform.machine()}"
    return ""

_FLY_GOLDEN = """
import json, sys
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import estimator_config_for, fly
golden = json.load(open(sys.argv[1]))
scenarios = {key: load_scenario(key.split("/")[0]) for key in golden}
# the nine-state filter of b8089ed: no gyro-bias state
print(json.dumps({key: fly(sc, key.split("/")[1], len(golden[key]), 0,
                           estimator_config=estimator_config_for(sc, gyro_bias=False)).iterations
                  for key, sc in scenarios.items()}, default=float))
"""


@pytest.mark.slow
@pytest.mark.skipif(bool(_golden_pin_applies()), reason=_golden_pin_applies() or "the pin applies")
def test_every_local_framework_flies_the_laps_it_flew_before_compilation():
    """One lap of every framework that flies without a server, on A, A-real and B (seed 0),
    against the metrics the uncompiled code (commit b8089ed, before the kernels) gave: the
    ``mae_*`` fields of ``fly(load_scenario(setup), framework, 1, 0).iterations`` for each key
    ``setup/framework`` of tests/golden/flight_metrics.json — flown in a process with OpenBLAS's
    generic kernels (``_GOLDEN_ENV``), so that the comparison does not depend on the CPU — and
    with the nine-state filter of that commit (A-real's gyro-bias state came later; it is
    checked against the Python periods in tests/test_fast_loop.py and on its own in
    tests/test_estimator.py)."""
    import os
    import subprocess
    import sys

    golden = json.loads(GOLDEN_METRICS.read_text())
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _FLY_GOLDEN, str(GOLDEN_METRICS)], cwd=root, check=True,
                         capture_output=True, text=True, env={**os.environ, **_GOLDEN_ENV, "PYTHONPATH": str(root)})
    flights = json.loads(out.stdout.strip().splitlines()[-1])
    worst = 0.0
    for key, rows in golden.items():
        flown = flights[key]
        for old, new in zip(rows, flown):
            for name, value in old.items():
                worst = max(worst, abs(new[name] - value) / abs(value))
                assert new[name] == pytest.approx(value, rel=METRICS_RTOL), (key, name)
    print(f"largest relative change of a lap's MAE: {worst:.1e}")


def test_the_periods_imu_mean_is_numpys_bit_for_bit():
    from uwb_ibe.onboard.runner_kernels import imu_mean

    for n in (1, 2, 5, 10, 40):
        accel, gyro = RNG.normal(0, 5, (n, 3)), RNG.normal(0, 1, (n, 3))
        acc, gyr = np.empty(3), np.empty(3)
        assert imu_mean(accel, gyro, acc, gyr)
        assert np.array_equal(acc, accel.mean(0)) and np.array_equal(gyr, gyro.mean(0))
        accel[RNG.integers(n), RNG.integers(3)] = np.nan
        assert not imu_mean(accel, gyro, acc, gyr)


def test_the_path_variable_near_a_guess_is_the_windowed_closest_point(path):
    for window in (0.5, 0.2):
        guess = RNG.uniform(0, path.length)
        pts = path.position(guess + RNG.uniform(-0.3, 0.3, 7)) + RNG.normal(0, 0.05, (7, 3))
        ref = path.closest(pts, eta_guess=guess, window=window).eta
        got = path.path_variable_near(pts, guess, window)
        d = (got - ref + 0.5 * path.length) % path.length - 0.5 * path.length
        assert np.abs(d).max() < 1e-12


@pytest.mark.parametrize("kind,n", [("piecewise_linear", 50), ("fourier", 11)])
def test_the_compiled_profile_is_the_parametrizations_regressors_times_theta(kind, n):
    from uwb_ibe.protocol.bias import BiasProfiles, make_parametrization

    param = make_parametrization(kind, n, 23.7)
    tm, tv = RNG.normal(0, 0.1, (3, n)), RNG.normal(0.01, 0.01, (3, n))
    prof = BiasProfiles(param, tm, tv, variance_floor=0.004)
    eta = np.concatenate([RNG.uniform(-30, 60, 500), [0.0, 23.7, 23.7 - 1e-15]])
    H = param.regressors(eta)
    for a in range(3):
        mean, var = prof.mean_and_variance(a, eta)
        np.testing.assert_allclose(mean, H @ tm[a], rtol=0, atol=1e-14)
        np.testing.assert_allclose(var, np.maximum(H @ tv[a], 0.004), rtol=0, atol=1e-14)


def test_eval_quintic_equals_its_python_and_the_numpy_horner_it_replaced():
    from uwb_ibe.protocol.path import eval_quintic

    path = ReferencePath(load_scenario("A").waypoints)
    u = np.concatenate([RNG.uniform(0, path._u_period, 500), path._u_breaks[:5]])
    piece = np.clip(np.searchsorted(path._u_breaks, u, side="right") - 1, 0, path._coef.shape[1] - 1)
    outs = []
    for fn in (eval_quintic, eval_quintic.py_func):
        out = np.empty((3, u.size, 3))
        fn(path._coef, path._u_breaks, u, piece, out)
        outs.append(out)
    assert np.array_equal(outs[0], outs[1])
    x = (u - path._u_breaks[piece])[:, None]
    c = path._coef[:, piece]
    ref = (((((c[5] * x + c[4]) * x + c[3]) * x + c[2]) * x + c[1]) * x + c[0],
           (((5 * c[5] * x + 4 * c[4]) * x + 3 * c[3]) * x + 2 * c[2]) * x + c[1],
           ((20 * c[5] * x + 12 * c[4]) * x + 6 * c[3]) * x + 2 * c[2])
    for k in range(3):
        assert np.array_equal(outs[0][k], ref[k])

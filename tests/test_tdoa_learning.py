"""Learning per-anchor bias profiles from TDOA range differences (offboard).

The filter over differences against the batch least-squares solution, its gauge (the anchors'
profiles sum to zero; a common profile is unobservable and does not matter to the vehicle), the
recovery of known profiles, the errors of differences against a brute-force reference, and the
session's handling of a TDOA hello and laps.
"""
from __future__ import annotations

import numpy as np
import pytest

from uwb_ibe.offboard.holdout import prediction_error
from uwb_ibe.offboard.lap_map import range_errors
from uwb_ibe.offboard.rls import DifferenceProfileFilter, uniform_prior_weight
from uwb_ibe.protocol.bias import Fourier, PiecewiseLinear
from uwb_ibe.protocol.ranging import difference_rows, model_distance, model_gradient

A, NB, L = 5, 8, 12.0


def _pairs(rng, m, scheme):
    if scheme == "consecutive":   # TDoA2-like: (k+1, k)
        a = np.arange(m) % A
        return (a + 1) % A, a
    b = rng.integers(0, A, m)
    a = (b + rng.integers(1, A, m)) % A
    return b, a


@pytest.mark.parametrize("parametrization", [PiecewiseLinear(NB, L), Fourier(7, L)])
def test_the_filter_equals_the_batch_least_squares_solution_and_its_profiles_sum_to_zero(parametrization):
    rng = np.random.default_rng(1)
    nb = parametrization.n_basis
    f = DifferenceProfileFilter(parametrization, A, forgetting=1.0, n_prior_samples=30)
    laps = []
    for j in range(3):
        b, a = _pairs(rng, 400, "random")
        eta = rng.uniform(0, L, 400)
        e = rng.normal(0.0, 0.1, 400) + 0.2 * np.sin(eta) * (b == 2) - 0.1 * (a == 0)
        laps.append((b, a, eta, e))
        got = f.update(b, eta, e, reference=a)
    # batch: min θᵀ(I ⊗ UᵀU)θ + ‖e − Rθ‖² over every lap's rows
    W = np.kron(np.eye(A), uniform_prior_weight(parametrization, 30))
    R = np.vstack([difference_rows(parametrization.regressors(eta), b, a, A) for b, a, eta, _ in laps])
    e = np.concatenate([lap[3] for lap in laps])
    theta = np.linalg.solve(W + R.T @ R, R.T @ e).reshape(A, nb)
    np.testing.assert_allclose(got.theta_mean, theta, rtol=0, atol=1e-10)
    np.testing.assert_allclose(theta.sum(axis=0), 0.0, atol=1e-10)   # the prior fixes the gauge at zero mean
    # the variance: the squared residuals of the final mean regress on σ²_B + σ²_A — checked on the last lap
    assert got.theta_var.shape == (A, nb) and np.all(np.isfinite(got.theta_var))


def test_known_profiles_are_recovered_up_to_their_common_part():
    """Differences of known per-anchor profiles plus a profile common to all anchors: the filter
    recovers each profile less the anchors' mean (the gauge), and the variance σ²_B + σ²_A."""
    rng = np.random.default_rng(2)
    par = PiecewiseLinear(NB, L)
    knots = np.arange(NB) * L / NB
    true = np.stack([0.2 * np.sin(2 * np.pi * knots / L + k) for k in range(A)])
    true[3] += 0.3 * (knots > 6)                    # an NLOS region of anchor 3
    common = 0.5 + 0.2 * np.cos(2 * np.pi * knots / L)
    std = np.array([0.03, 0.03, 0.1, 0.05, 0.03])
    f = DifferenceProfileFilter(par, A, forgetting=1.0, n_prior_samples=10)
    for _ in range(6):
        b, a = _pairs(rng, 3000, "random")
        eta = rng.uniform(0, L, 3000)
        H = par.regressors(eta)
        mean = np.einsum("mi,mi->m", H, true[b] + common) - np.einsum("mi,mi->m", H, true[a] + common)
        e = mean + rng.normal(0, 1, 3000) * np.hypot(std[b], std[a])
        profiles = f.update(b, eta, e, reference=a)
    np.testing.assert_allclose(profiles.theta_mean, true - true.mean(axis=0), atol=0.02)
    eta = np.linspace(0, L, 50, endpoint=False)
    var = np.array([profiles.mean_and_variance(k, eta)[1].mean() for k in range(A)])
    # each anchor's variance from sums σ²_B + σ²_A of random pairs (a non-bipartite pair graph)
    np.testing.assert_allclose(var, std ** 2, atol=0.0015)


def test_tdoa_range_errors_and_prediction_errors_against_a_brute_force_reference():
    rng = np.random.default_rng(3)
    anchors = rng.uniform(-4, 4, (A, 3))
    p = rng.uniform(-1, 1, (50, 3))
    b, a = _pairs(rng, 50, "random")
    ref = np.where(np.arange(50) % 3 == 0, -1, a)            # some rows two-way
    z = rng.normal(0, 3, 50)
    want = np.array([z[k] - np.linalg.norm(p[k] - anchors[b[k]]) + (np.linalg.norm(p[k] - anchors[ref[k]])
                                                                     if ref[k] >= 0 else 0.0) for k in range(50)])
    np.testing.assert_allclose(range_errors(anchors, b, z, p, ref), want, atol=1e-12)
    np.testing.assert_allclose(z - model_distance(anchors, b, ref, p), want, atol=1e-12)
    f = DifferenceProfileFilter(PiecewiseLinear(NB, L), A, n_prior_samples=10)
    eta = rng.uniform(0, L, 50)
    profiles = f.update(b, eta, rng.normal(0.1, 0.1, 50), reference=a)
    m_b = profiles.parametrization.evaluate_at(eta, profiles.theta_mean[b])
    m_a = profiles.parametrization.evaluate_at(eta, profiles.theta_mean[a])
    np.testing.assert_allclose(prediction_error(profiles, b, eta, want, a), (want - m_b + m_a) ** 2, atol=1e-12)


def test_the_filter_state_round_trips_and_refuses_a_two_way_state():
    rng = np.random.default_rng(4)
    par = PiecewiseLinear(NB, L)
    f = DifferenceProfileFilter(par, A, n_prior_samples=10)
    b, a = _pairs(rng, 200, "consecutive")
    f.update(b, rng.uniform(0, L, 200), rng.normal(0, 0.1, 200), reference=a)
    g = DifferenceProfileFilter(par, A, n_prior_samples=10)
    g.load_state(f.state())
    np.testing.assert_array_equal(g.profiles().theta_mean, f.profiles().theta_mean)
    from uwb_ibe.offboard.rls import BiasProfileFilter

    with pytest.raises(ValueError, match="two-way"):
        g.load_state(BiasProfileFilter(par, A, n_prior_samples=10).state())
    with pytest.raises(ValueError, match="reference"):
        f.update(b, rng.uniform(0, L, 200), rng.normal(0, 0.1, 200))


# ---------------------------------------------------------------------- the session


def _circle_lap(anchors, theta_true, par, rng, j, n_est=2000):
    """A synthetic TDOA lap of a 10 s circle (r 1.5 m, z 1.5 m) with its truth: the differences
    of consecutive anchor pairs at 200 Hz with each anchor's true profile at the true η, 2 cm
    noise; IMU and barometer empty (mc needs neither)."""
    t = j * 10.0 + np.arange(1, n_est + 1) * 0.005
    w = 2 * np.pi / 10.0
    p = np.stack([1.5 * np.cos(w * t), 1.5 * np.sin(w * t), np.full_like(t, 1.5)], axis=1)
    k = np.arange(n_est)
    b, a = (k + 1) % len(anchors), k % len(anchors)
    eta = np.mod(w * (t - j * 10.0) * 1.5, par.path_length)
    H = par.regressors(eta)
    z = (model_distance(anchors, b, a, p) + np.einsum("mi,mi->m", H, theta_true[b] - theta_true[a])
         + rng.normal(0, 0.02, n_est))
    q = np.tile([1.0, 0, 0, 0], (n_est, 1))
    return {"iteration": j, "baro_offset": 0.0, "imu_time": np.zeros(0), "accel": np.zeros((0, 3)),
            "gyro": np.zeros((0, 3)), "baro_time": np.zeros(0), "baro_altitude": np.zeros(0), "range_time": t,
            "range_anchor": b.astype(np.int32), "range": z, "range_reference": a.astype(np.int32), "est_time": t,
            "est_position": p, "est_velocity": np.zeros((n_est, 3)), "est_quaternion": q, "est_eta": eta,
            "true_position": p, "true_velocity": np.zeros((n_est, 3)), "true_quaternion": q}


def _hello(anchors, framework, ranging="tdoa"):
    th = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    wp = np.stack([1.5 * np.cos(th), 1.5 * np.sin(th), np.full_like(th, 1.5)], axis=1)
    return {"framework": framework, "anchors": anchors, "waypoints": wp, "parametrization": "piecewise_linear",
            "n_basis": 12, "ranging": ranging}


ANCHORS8 = np.array([[-3.1, -4.0, 0.2], [-3.2, 3.8, 3.0], [3.7, 3.7, 0.2], [4.0, -4.4, 3.2],
                     [-3.1, -4.4, 3.0], [3.9, -3.9, 0.2], [4.1, 3.8, 3.2], [-3.1, 3.4, 0.2]])


def test_an_mc_session_learns_the_profiles_from_differences_and_the_vehicle_sees_the_truth():
    from uwb_ibe.offboard.session import Session

    rng = np.random.default_rng(5)
    session = Session("v", _hello(ANCHORS8, "mc"))
    par = session.parametrization
    theta_true = rng.uniform(-0.15, 0.15, (8, 12))
    theta_true[2, 3:6] += 0.4                     # NLOS of anchor 2 along part of the path
    for j in range(1, 9):   # laps enough for the prior (one lap's weight, forgotten at 0.9 a lap) to fade
        reply = session.process(_circle_lap(ANCHORS8, theta_true, par, rng, j))
        assert reply["status"] == "updated", reply.get("reason")
    learned = reply["theta_mean"]
    np.testing.assert_allclose(learned.sum(axis=0), 0.0, atol=1e-9)
    # what the vehicle uses, b_B − b_A of every pair, is the truth's (the common part aside)
    diff = learned[:, None, :] - learned[None, :, :]
    want = theta_true[:, None, :] - theta_true[None, :, :]
    assert np.sqrt(np.mean((diff - want) ** 2)) < 0.03


@pytest.mark.parametrize("framework", ["ribe-thesis", "ibe"])
def test_a_tdoa_hello_for_a_framework_without_differences_is_unsupported_in_one_line(framework):
    from uwb_ibe.offboard.session import Session
    from uwb_ibe.protocol.messages import ProtocolError

    with pytest.raises(ProtocolError) as info:
        Session("v", _hello(ANCHORS8, framework))
    assert info.value.code == "unsupported" and "TDOA" in info.value.reason and "\n" not in info.value.reason


def test_a_lap_that_contradicts_the_hello_is_kept_with_the_reason():
    from uwb_ibe.offboard.session import Session

    rng = np.random.default_rng(6)
    par_lap = _circle_lap(ANCHORS8, np.zeros((8, 12)), Session("v", _hello(ANCHORS8, "mc")).parametrization, rng, 1)
    twr = Session("w", _hello(ANCHORS8, "mc", "twr"))
    assert "TDOA" in twr.process(par_lap)["reason"]
    lap = dict(par_lap)
    del lap["range_reference"]
    assert "range_reference" in Session("x", _hello(ANCHORS8, "mc")).process(lap)["reason"]
    lap = dict(par_lap, range_reference=par_lap["range_anchor"].copy())
    assert "itself" in Session("y", _hello(ANCHORS8, "mc")).process(lap)["reason"]


# ---------------------------------------------------------------------- the classifier of differences


def _classifier_case(seed=7, biased_anchor=3, bias=0.6):
    """2 s of TDoA2 differences at 400 Hz along a circle; anchor ``biased_anchor`` NLOS by
    ``bias`` m in the last 0.6 s (a minority of the lap: its pairs' medians are line of sight); linearised about the truth shifted by 3 cm (which each
    window's correction takes)."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 2.0, 800))
    w = 2 * np.pi / 10.0
    p = np.stack([1.5 * np.cos(w * t), 1.5 * np.sin(w * t), np.full_like(t, 1.5)], axis=1)
    a = np.arange(t.size) % 8          # TDoA2: consecutive pairs, ~100 rows each over the 2 s
    b = (a + 1) % 8
    z = model_distance(ANCHORS8, b, a, p) + rng.normal(0, 0.05, t.size)
    nlos = t > 1.4
    z = z + bias * (nlos & (b == biased_anchor)) - bias * (nlos & (a == biased_anchor))
    return t, b, a, z, p + 0.03


def _brute_force_choice(t, b, a, z, positions, n_out, uwb_std, window):
    """Per window: the residual per degree of freedom of every set of ``n_out`` anchors left out,
    by np.linalg.lstsq on that set's rows (residuals less each pair's median over the lap)."""
    from itertools import combinations

    rho = z - model_distance(ANCHORS8, b, a, positions)
    for pair in set(zip(b.tolist(), a.tolist())):
        m = (b == pair[0]) & (a == pair[1])
        rho[m] -= np.median(rho[m])
    g = model_gradient(ANCHORS8, b, a, positions)
    win = np.floor((t - t.min()) / window).astype(int)
    out = {}
    for k in np.unique(win):
        best = None
        for left in combinations(range(8), n_out):
            m = (win == k) & ~np.isin(b, left) & ~np.isin(a, left)
            if m.sum() < 4:
                continue
            x, *_ = np.linalg.lstsq(g[m] / uwb_std, rho[m] / uwb_std, rcond=None)
            cost = np.sum((rho[m] / uwb_std - g[m] @ x / uwb_std) ** 2) / (m.sum() - 3)
            if best is None or cost < best[0]:
                best = (cost, left)
        out[k] = best
    return out


def test_the_classifier_leaves_out_the_nlos_anchor_where_the_differences_disagree():
    from uwb_ibe.offboard.tdoa_classifier import classify_differences

    t, b, a, z, lin = _classifier_case()
    cls = classify_differences(t, b, a, z, ANCHORS8, lin, n_reliable=7, uwb_std=0.05, window_s=0.1)
    win = np.floor((t - t.min()) / 0.1).astype(int)
    late = np.unique(win[t > 1.45])
    early = np.unique(win[t < 1.35])
    assert np.all(cls.excluded[late, 0] == 3)                  # the NLOS anchor, where it is NLOS
    assert np.mean(cls.excluded[early, 0] == -1) >= 0.8        # elsewhere nothing left out (consistent)
    involved = (b == 3) | (a == 3)
    assert not cls.reliable[(t > 1.45) & involved].any()
    assert cls.reliable[(t < 1.35) & ~involved].mean() > 0.95
    # the winning set and its residual per degree of freedom against the brute force
    ref = _brute_force_choice(t, b, a, z, lin, 1, 0.05, 0.1)
    for k in late:
        assert ref[k][1] == (int(cls.excluded[k, 0]),)
        np.testing.assert_allclose(cls.residual[k], ref[k][0], rtol=1e-8)

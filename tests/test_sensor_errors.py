"""Tests of the realistic error model (uwb_ibe.sim.sensor_errors) and its wiring into the world: each part
against an analytic value or a Monte Carlo reference, and the thesis's setups unchanged."""

import math
import textwrap

import numpy as np
import pytest
from scipy.stats import skew

from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.sim.scenario import ImuErrorConfig, UwbErrorConfig, load_scenario, parse_scenario
from uwb_ibe.sim.scenario_model import Obstacles
from uwb_ibe.sim.sensor_errors import ImuErrors, UwbErrors, loss_transitions, tukey_gh, tukey_gh_moments
from uwb_ibe.sim.world import World


@pytest.mark.parametrize("g,h", [(0.0, 0.0), (0.0, 0.2), (0.8, 0.1), (1.2, 0.0)])
def test_tukey_gh_is_standardised_and_its_moments_match_monte_carlo(g, h):
    x = np.random.default_rng(0).standard_normal(2_000_000)
    raw = (np.expm1(g * x) / g if g else x) * np.exp(0.5 * h * x * x)
    mean, var = tukey_gh_moments(g, h)
    assert raw.mean() == pytest.approx(mean, abs=0.01)
    assert raw.var() == pytest.approx(var, rel=0.03)
    t = tukey_gh(x, g, h)
    assert t.mean() == pytest.approx(0.0, abs=0.01)
    assert t.std() == pytest.approx(1.0, rel=0.02)
    if g > 0:
        assert skew(t) > 1.0
    with pytest.raises(ValueError):
        tukey_gh_moments(0.1, 0.5)


@pytest.mark.parametrize("drop,burst", [(0.1, 1.0), (0.2, 3.0)])
@pytest.mark.slow
def test_loss_chain_has_the_stated_share_and_burst_length(drop, burst):
    c = UwbErrorConfig(drop_probability=drop, drop_burst_length=burst)
    err = UwbErrors(c, np.zeros((4, 3)), Obstacles(), np.random.default_rng(1))
    lost = np.array([err.dropped() for _ in range(200_000)])
    assert lost.mean() == pytest.approx(drop, rel=0.05)
    starts = np.flatnonzero(np.diff(lost.astype(int)) == 1)
    ends = np.flatnonzero(np.diff(lost.astype(int)) == -1)
    n = min(len(starts), len(ends) - 1)
    bursts = ends[1:n + 1] - starts[:n] if ends[0] < starts[0] else ends[:n] - starts[:n]
    assert bursts.mean() == pytest.approx(burst, rel=0.05)
    p_lose, p_back = loss_transitions(drop, burst)
    assert p_lose / (p_lose + p_back) == pytest.approx(drop)


def test_non_repeatable_nlos_error_is_an_ou_process_in_distance():
    """Per anchor, σ_b T(x) with x an OU process in travelled distance: std σ_b and the
    correlation of consecutive draws exp(−Δs/ℓ) (Monte Carlo over many independent chains)."""
    ell, step, sigma = 0.4, 0.1, 0.3
    c = UwbErrorConfig(nlos_correlation_length=ell)
    obstacles = Obstacles(names=("box",), lower=[[0, 0, 0]], upper=[[1, 1, 1]], bias_per_m=[0.0],
                          noise_per_m=[0.0], random_per_m=[1.0])
    chains = 4000
    e = np.empty((chains, 3))
    for k in range(chains):
        err = UwbErrors(c, np.zeros((1, 3)), obstacles, np.random.default_rng(k))
        for i in range(3):
            e[k, i] = err.error(0, np.array([i * step, 0.0, 0.0]), None, np.array([sigma]))
    assert e[:, 2].std() == pytest.approx(sigma, rel=0.05)
    rho = np.corrcoef(e[:, 1], e[:, 2])[0, 1]
    assert rho == pytest.approx(math.exp(-step / ell), abs=0.04)
    # 2 steps apart: exp(−2Δs/ℓ)
    assert np.corrcoef(e[:, 0], e[:, 2])[0, 1] == pytest.approx(math.exp(-2 * step / ell), abs=0.04)


def test_orientation_bias_follows_the_anchor_direction_in_the_body_frame():
    c = UwbErrorConfig(orientation_amplitude=0.1, orientation_axis=(1.0, 0.0, 0.0))
    anchors = np.array([[5.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    err = UwbErrors(c, anchors, Obstacles(), np.random.default_rng(0), noise=False)
    p = np.zeros(3)
    yaw90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # body x points to world y
    assert err.error(0, p, np.eye(3), None) == pytest.approx(0.1)
    assert err.error(1, p, np.eye(3), None) == pytest.approx(0.0)
    assert err.error(1, p, yaw90, None) == pytest.approx(0.1)
    assert err.error(0, p, yaw90, None) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.slow
def test_excess_and_outliers_have_the_stated_sizes():
    c = UwbErrorConfig(los_excess_mean=0.04, outlier_rate=0.02, outlier_scale=0.5, outlier_negative_share=0.25)
    err = UwbErrors(c, np.array([[5.0, 0, 0]]), Obstacles(), np.random.default_rng(3))
    e = np.array([err.error(0, np.zeros(3), None, None) for _ in range(100_000)])
    big = np.abs(e) > 0.4  # excess (exponential, mean 0.04) beyond 0.4 m: e^-10, none
    assert big.mean() == pytest.approx(0.02 * math.exp(-0.4 / 0.5), rel=0.15)
    assert (e < -0.4).sum() / big.sum() == pytest.approx(0.25, abs=0.05)
    assert np.median(e[~big]) == pytest.approx(0.04 * math.log(2), rel=0.05)


@pytest.mark.slow
def test_imu_biases_walk_and_low_pass():
    c = ImuErrorConfig(accel_bias_std=0.1, gyro_bias_std=0.01, accel_bias_walk=0.02, lowpass_cutoff=40.0)
    starts = np.array([ImuErrors(c, 1000.0, np.random.default_rng(k)).accel_bias for k in range(3000)])
    assert starts.std() == pytest.approx(0.1, rel=0.05)
    # random walk: Var grows as walk² t (Monte Carlo over chains, 1 s of 5 ms periods)
    ends = []
    for k in range(1500):
        m = ImuErrors(ImuErrorConfig(accel_bias_walk=0.02), 1000.0, np.random.default_rng(k))
        for _ in range(200):
            m.apply(np.zeros((5, 3)), np.zeros((5, 3)), 0.005)
        ends.append(m.accel_bias)
    assert np.std(ends) == pytest.approx(0.02 * 1.0, rel=0.06)
    # the low-pass is the first-order IIR y_k = y_{k-1} + α (x_k − y_{k-1}), state carried across calls
    m = ImuErrors(ImuErrorConfig(lowpass_cutoff=40.0), 1000.0, np.random.default_rng(0))
    x = np.random.default_rng(1).standard_normal((50, 3))
    out = np.vstack([m.apply(x[i:i + 5], x[i:i + 5], 0.005)[0] for i in range(0, 50, 5)])
    alpha = 1 - math.exp(-2 * math.pi * 40.0 / 1000.0)
    y = np.empty_like(x)
    prev = x[0]
    for k in range(50):
        prev = prev + alpha * (x[k] - prev)
        y[k] = prev
    np.testing.assert_allclose(out, y, atol=1e-12)


SMALL = textwrap.dedent("""\
    name = "t"
    [path]
    waypoints = [[2, 0, 1.5], [0, 2, 1.5], [-2, 0, 1.5], [0, -2, 1.5]]
    [[anchors]]
    position = [-4, -4, 0.5]
    [[anchors]]
    position = [4, -4, 2.5]
    [[anchors]]
    position = [4, 4, 0.5]
    [[anchors]]
    position = [-4, 4, 2.5]
    [[obstacles]]
    name = "box"
    min = [2.5, 2.5, 0]
    max = [3.2, 3.2, 2]
    bias_per_m = 0.3
    noise_per_m = 0.1
    {extra_obstacle}
    {extra}
    """)


def _world(extra="", extra_obstacle="", seed=0):
    sc = parse_scenario(SMALL.format(extra=extra, extra_obstacle=extra_obstacle))
    return World(sc, ReferencePath(sc.waypoints), seed)


def _streams(world, steps=600):
    acc, rng = [], []
    for _ in range(steps):
        m = world.step(9.81, np.zeros(3))
        acc.append(m.accel)
        if m.range is not None:
            rng.append((m.range.time, m.range.anchor, m.range.error))
    return np.concatenate(acc), rng


def test_realistic_parts_draw_from_their_own_streams():
    """Switching the UWB outliers on leaves the IMU samples bit-identical; switching the IMU
    biases on leaves the range errors bit-identical; the thesis's streams are unchanged by both."""
    acc0, rng0 = _streams(_world())
    acc1, rng1 = _streams(_world("[sensors.uwb]\noutlier_rate = 0.5"))
    acc2, rng2 = _streams(_world("[sensors.imu]\naccel_bias_std = 0.1"))
    np.testing.assert_array_equal(acc0, acc1)
    assert [r[:2] for r in rng0] == [r[:2] for r in rng1] and rng0 != rng1
    assert rng0 == rng2
    assert not np.array_equal(acc0, acc2)


def test_drawn_offsets_are_added_to_every_range_and_reported():
    w = _world("[sensors.uwb]\noffset_range = [-0.3, -0.1]\n[bias]\nnoise = false")
    offsets = w.range_offsets
    assert np.all((offsets >= -0.3) & (offsets <= -0.1)) and len(set(offsets)) == 4
    _, rng = _streams(w, 200)
    for _, a, e in rng:  # noise off, hovering in line of sight except through the box
        assert e == pytest.approx(offsets[a], abs=1e-12) or e > offsets[a]


def test_density_sets_the_per_sample_noise():
    sc = parse_scenario(SMALL.format(extra="[sensors]\nimu_rate = 400\n[sensors.imu]\naccel_noise_density = 0.02",
                                     extra_obstacle=""))
    assert sc.sensors.accel_noise == pytest.approx(0.02 * math.sqrt(400))


def test_an_obstacle_moves_after_the_stated_lap():
    sc = parse_scenario(SMALL.format(extra='[[changes]]\nafter_lap = 1\nobstacle = "box"\nmove_by = [0, 0, 5]',
                                     extra_obstacle=""))
    path = ReferencePath(sc.waypoints)
    w = World(sc, path, 0)
    before = w.bias_field._lower.copy()
    for eta in np.arange(0.1, path.length, 0.1):  # the true position goes once round the loop
        w._track_true_eta(path.position(eta)[0])
    assert w.true_laps == 0
    np.testing.assert_array_equal(w.bias_field._lower, before)
    w._track_true_eta(path.position(0.05)[0])
    assert w.true_laps == 1
    np.testing.assert_allclose(w.bias_field._lower[0], before[0] + [0, 0, 5])


def test_thesis_setups_build_no_realistic_model():
    for name in ("A", "B"):
        sc = load_scenario(name)
        w = World(sc, ReferencePath(sc.waypoints), 0)
        assert w.uwb_errors is None and w.imu_errors is None
        np.testing.assert_array_equal(w.range_offsets, sc.antenna_offsets)

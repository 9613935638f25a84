"""Tests of the calibration statistics (uwb_ibe.sim.calibration) against brute force and synthetic logs with
known errors, and of the calibration report on the shipped realistic scenarios."""

import math

import numpy as np
import pytest
from scipy.stats import skew

from uwb_ibe.protocol.rotation import GRAVITY
from uwb_ibe.sim.calibration import (REAL_ARENA, flight_statistics, pair_correlation, range_error_sample, rows,
                             skewness)
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.calibrate import calibrate, constant_truth, format_table


def test_pair_correlation_matches_brute_force():
    rng = np.random.default_rng(0)
    n = 400
    t = np.sort(rng.uniform(0, 60, n))
    p = rng.uniform(0, 1.0, (n, 3)) * [1, 1, 0.1]
    e = np.sin(4 * p[:, 0]) + 0.5 * rng.standard_normal(n)
    got, pairs = pair_correlation(p, t, e, 0.1, 5.0)
    a, b = [], []
    for i in range(n):
        for j in range(i + 1, n):
            if np.linalg.norm(p[i] - p[j]) <= 0.1 and abs(t[i] - t[j]) >= 5.0:
                a += [e[i], e[j]]
                b += [e[j], e[i]]
    assert pairs == len(a) // 2 > 100
    assert got == pytest.approx(np.corrcoef(a, b)[0, 1], abs=1e-12)


def test_skewness_is_the_sample_skewness():
    x = np.random.default_rng(1).exponential(1.0, 5000)
    assert skewness(x) == pytest.approx(skew(x), rel=1e-10)


def _synthetic_logs(bias, rho, offset, walk, baro_noise, anchors, range_offsets, range_noise, seed=0, laps=2):
    """``laps`` laps (60 s each) of a swaying tag with known sensor errors (see the tests)."""
    rng = np.random.default_rng(seed)
    logs, t0 = [], 0.0
    state = np.zeros(3)
    baro_off = offset
    for _ in range(laps):
        t = t0 + np.arange(1, 12001) * 0.005                          # 60 s at 200 Hz
        p = np.stack([np.sin(0.5 * t), np.cos(0.3 * t), 1.5 + 0.2 * np.sin(0.2 * t)], axis=1)
        v = np.stack([0.5 * np.cos(0.5 * t), -0.3 * np.sin(0.3 * t), 0.04 * np.cos(0.2 * t)], axis=1)
        imu_t = t0 + np.arange(1, 60001) * 0.001
        a_true = np.stack([-0.25 * np.sin(0.5 * imu_t), -0.09 * np.cos(0.3 * imu_t), -0.008 * np.sin(0.2 * imu_t)], axis=1)
        noise = np.empty((imu_t.size, 3))
        for k in range(imu_t.size):  # AR(1) noise with lag-1 correlation rho
            state = rho * state + math.sqrt(1 - rho * rho) * 0.3 * rng.standard_normal(3)
            noise[k] = state
        accel = a_true - np.asarray(GRAVITY) + bias + noise           # identity attitude: f = v̇ − g
        baro_t = t0 + np.arange(1, 3001) * 0.02
        steps = walk * math.sqrt(0.02) * rng.standard_normal(baro_t.size)
        offs = baro_off + np.cumsum(steps)
        baro_off = offs[-1]
        z = np.interp(baro_t, t, p[:, 2]) + offs + baro_noise * rng.standard_normal(baro_t.size)
        rt = t[::20]
        ra = np.arange(rt.size) % len(anchors)
        pr = p[::20]
        dist = np.linalg.norm(anchors[ra] - pr, axis=1)
        r = dist + range_offsets[ra] + range_noise * rng.standard_normal(rt.size)
        logs.append({"range_time": rt, "range_anchor": ra, "range": r, "range_los": np.ones(rt.size, bool),
                     "est_time": t, "true_position": p, "true_velocity": v,
                     "true_quaternion": np.tile([1.0, 0, 0, 0], (t.size, 1)),
                     "imu_time": imu_t, "accel": accel, "gyro": np.zeros_like(accel),
                     "baro_time": baro_t, "baro_altitude": z})
        t0 = t[-1]
    return logs


def test_flight_statistics_recover_known_sensor_errors():
    anchors = np.array([[-4.0, -4, 0.5], [4, -4, 2.5], [4, 4, 0.5], [-4, 4, 2.5]])
    offsets = np.array([-0.3, -0.1, 0.05, -0.2])
    bias = np.array([0.06, -0.04, 0.03])
    logs = _synthetic_logs(bias, 0.7, 190.0, 0.02, 0.13, anchors, offsets, 0.05)
    s = range_error_sample(logs, anchors)
    for a in range(4):
        assert s.error[s.anchor == a].mean() == pytest.approx(offsets[a], abs=0.01)
    st = flight_statistics(logs, anchors)
    assert [p["class"] for p in st["anchors"]] == ["los"] * 4
    for p in st["anchors"]:
        assert p["rate_hz"] == pytest.approx(10.0 / 4, rel=0.01)
        assert p["std"] == pytest.approx(0.05, rel=0.1)
    assert st["accel_bias"] == pytest.approx(np.linalg.norm(bias), rel=0.05)
    assert st["accel_noise_rho"] == pytest.approx(0.7, abs=0.03)
    assert st["baro_offset"] == pytest.approx(190.0, abs=0.3)
    assert st["baro_noise"] == pytest.approx(0.13, rel=0.05)
    # white noise gives ρ ≈ 0
    white = _synthetic_logs(bias, 0.0, 0.0, 0.0, 0.1, anchors, offsets, 0.05, seed=1)
    assert flight_statistics(white, anchors)["accel_noise_rho"] == pytest.approx(0.0, abs=0.03)


@pytest.mark.slow
def test_constant_truth_is_each_anchors_mean_and_excess_variance():
    sc = load_scenario("A")
    anchors = sc.anchor_positions
    offsets = np.linspace(-0.3, 0.0, sc.n_anchors)
    logs = _synthetic_logs(np.zeros(3), 0.0, 0.0, 0.0, 0.1, anchors, offsets, 0.2, laps=8)
    prof = constant_truth(logs, sc)
    eta = np.linspace(0, 10, 7)
    for a in range(sc.n_anchors):
        mean, var = prof.mean_and_variance(a, eta)
        np.testing.assert_allclose(mean, offsets[a], atol=4 * 0.2 / math.sqrt(690))  # 4 standard errors
        np.testing.assert_allclose(var, 0.2 ** 2 - 0.05 ** 2, rtol=0.2)  # ~690 ranges: 3σ of the estimate
    no_var = constant_truth(logs, sc, with_variance=False)
    assert np.all(no_var.theta_var == 0) and np.array_equal(no_var.theta_mean, prof.theta_mean)


@pytest.mark.parametrize("setup", ["A-real", "B-real"])
@pytest.mark.slow
def test_shipped_realistic_scenarios_fall_inside_the_real_arena(setup):
    """The acceptance of the calibration: every row of the table inside its band (seed 0)."""
    report = calibrate(load_scenario(setup), laps=20, seed=0)
    bad = {k: v for k, (v, holds) in report["checks"].items() if not holds}
    assert set(report["checks"]) == set(REAL_ARENA)
    assert not bad, format_table(report)


def test_without_los_flags_anchors_are_classed_by_their_spread():
    """A real log has no range_los: an anchor with many errors far from its median is obstructed."""
    anchors = np.array([[-4.0, -4, 0.5], [4, -4, 2.5], [4, 4, 0.5], [-4, 4, 2.5]])
    logs = _synthetic_logs(np.zeros(3), 0.0, 0.0, 0.0, 0.1, anchors, np.zeros(4), 0.05)
    rng = np.random.default_rng(5)
    for log in logs:
        del log["range_los"]
        far = (log["range_anchor"] == 2) & (rng.random(log["range"].size) < 0.5)
        log["range"] = log["range"] + far * rng.choice([-0.5, 0.5], log["range"].size)
    classes = [p["class"] for p in flight_statistics(logs, anchors)["anchors"]]
    assert classes == ["los", "los", "obstructed", "los"]


def test_calibrate_on_recorded_logs_gives_the_statistics_of_the_flight(tmp_path):
    """`uwb-ibe calibrate --logs DIR` on a flight's --save-logs: the same statistics as computed from
    the flight's logs in memory (the on-disk route loses nothing), and one line for a bad folder."""
    import json

    from click.testing import CliRunner

    from uwb_ibe.cli import main
    from uwb_ibe.flight import fly

    sc = load_scenario("A-real")
    flight = fly(sc, "base", 3, 4, keep_logs=True, save_logs=tmp_path / "logs")
    res = CliRunner().invoke(main, ["calibrate", "--logs", str(tmp_path / "logs"), "--json", str(tmp_path / "r.json")])
    assert "recorded flight, 3 laps" in res.output and res.exit_code == 1  # 3 laps: the drift row is n/a
    assert "n/a (the flight is too short" in res.output
    doc = json.loads((tmp_path / "r.json").read_text())
    ref = rows(flight_statistics(flight.logs, sc.anchor_positions))
    for key in ("offset_each", "los_std", "pooled_skew", "pair_pooled", "baro_noise", "accel_bias"):
        np.testing.assert_allclose(doc["rows"][key]["values"], ref[key], rtol=1e-12, atol=1e-15)
    bad = CliRunner().invoke(main, ["calibrate", "--logs", str(tmp_path)])
    assert bad.exit_code != 0 and bad.output.strip().count("\n") == 0 and "no lap_NNNN.msgpack" in bad.output

"""Closed-loop flight: the sim wired to the onboard stack (uwb_ibe.flight)."""
import dataclasses

import numpy as np
import pytest

from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.sim.bias_field import along_path_profile
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly


@pytest.fixture(scope="module")
def setup_a():
    return load_scenario("A")


@pytest.mark.parametrize("name", ["A", "B"])
def test_shipped_setup_geometry(name):
    """Appendix-A-like constraints: a lap of 10–20 s; everywhere on the path all but two
    anchors in line of sight (A: at least 5 of 7); at least 3 anchors lose it somewhere."""
    sc = load_scenario(name)
    path = ReferencePath(sc.waypoints)
    lap_time = path.length / sc.reference_speed
    assert 10.0 <= lap_time <= 20.0
    prof = along_path_profile(sc, path, n_samples=4000)
    los_count = prof.los.sum(axis=0)
    assert los_count.min() >= sc.n_anchors - 2
    assert (~prof.los).any(axis=1).sum() >= 3
    # the bias is zero exactly where the line of sight is clear
    assert np.all(prof.bias[prof.los] == 0.0)
    assert np.all(prof.bias[~prof.los] > 0.0)


def test_truth_tracks_the_path(setup_a):
    """Flying on the true state (appendix D): tracking error well below 5 cm from lap 2."""
    res = fly(setup_a, "truth", 2, seed=3)
    lap2 = res.iterations[1]
    assert lap2["mae_xi"] < 0.05
    assert 10.0 <= lap2["duration_s"] <= 20.0
    # one range per 5 ms control step, every anchor in turn
    assert abs(lap2["n_range"] - 200 * lap2["duration_s"]) <= 2


def test_same_seed_same_flight_and_other_seed_differs(setup_a):
    a = fly(setup_a, "base", 1, seed=11).iterations
    b = fly(setup_a, "base", 1, seed=11).iterations
    c = fly(setup_a, "base", 1, seed=12).iterations
    assert a == b
    assert a[0]["mae_p"] != c[0]["mae_p"]


@pytest.mark.slow
def test_oracle_beats_base(setup_a):
    """The true bias profile in the estimator must cut the position error (40 % over the whole
    run is the requirement; two laps of one seed must already show most of it)."""
    base = fly(setup_a, "base", 2, seed=5).iterations[1]
    oracle = fly(setup_a, "oracle", 2, seed=5).iterations[1]
    assert oracle["mae_p"] < 0.6 * base["mae_p"]
    assert oracle["mae_xi"] < base["mae_xi"]


def test_noise_free_flight_without_obstacles_is_accurate(setup_a):
    """No noise, no obstacles, no antenna offsets: the estimator must follow the truth closely
    (an independent check of the estimator/dynamics conventions: a sign error in gravity, the
    specific force or the attitude would show up as metres of error)."""
    sc = dataclasses.replace(setup_a, bias_noise=False, obstacles=type(setup_a.obstacles)(),
                             antenna_offsets=np.zeros(setup_a.n_anchors))
    res = fly(sc, "base", 1, seed=0, keep_logs=True)
    log = res.logs[0]
    err = np.linalg.norm(log["est_position"] - log["true_position"], axis=1)
    assert np.median(err) < 0.01
    assert res.iterations[0]["mae_xi"] < 0.05


def test_lap_log_holds_every_measurement(setup_a):
    res = fly(setup_a, "base", 1, seed=2, keep_logs=True)
    log = res.logs[0]
    n_steps = log["est_time"].size
    assert log["imu_time"].size == 5 * n_steps
    assert np.allclose(np.diff(log["imu_time"]), 1e-3)
    assert np.allclose(np.diff(log["range_time"]), 5e-3)
    assert np.all(np.diff(log["range_anchor"]) % setup_a.n_anchors == 1)
    assert np.allclose(np.diff(log["baro_time"]), 0.02)
    assert log["true_position"].shape == log["est_position"].shape == (n_steps, 3)
    assert log["range_los"].dtype == bool and (~log["range_los"]).any()
    assert np.allclose(np.linalg.norm(log["est_quaternion"], axis=1), 1.0)


def test_sbe_tuning_of_a_flight():
    """fly's sbe_tuning replaces the SBE's P̃0 and Σbias: the defaults given explicitly fly the same
    lap bit for bit, other values another lap; a key the SBE does not take, a bad value, or onboard
    tuning for a framework without any is refused by name."""
    from uwb_ibe.flight import SBE_SIM_TUNING

    sc = load_scenario("A")
    default = fly(sc, "sbe", 1, 0).iterations[0]
    same = fly(sc, "sbe", 1, 0, sbe_tuning=dict(SBE_SIM_TUNING)).iterations[0]
    other = fly(sc, "sbe", 1, 0, sbe_tuning={"initial_bias_std": 0.2, "bias_process_std": 1e-4}).iterations[0]
    assert default["mae_p"] == same["mae_p"] and default["mae_xi"] == same["mae_xi"]
    assert other["mae_p"] != default["mae_p"]
    with pytest.raises(ValueError, match="SBE tuning key 'gain' is not taken"):
        fly(sc, "sbe", 1, 0, sbe_tuning={"gain": 1.0})
    with pytest.raises(ValueError, match="initial_bias_std must be a positive number"):
        fly(sc, "sbe", 1, 0, sbe_tuning={"initial_bias_std": 0.0})
    with pytest.raises(ValueError, match="framework base takes no onboard tuning"):
        fly(sc, "base", 1, 0, sbe_tuning={"initial_bias_std": 0.1})


def test_a_compare_run_hands_an_sbe_its_tuning():
    """compare.fly_run's tuning reaches an SBE flight (what results' per-family tuning relies on):
    the same lap as fly(..., sbe_tuning=) with those values, another than the default's."""
    from uwb_ibe.compare import fly_run

    tuning = (("initial_bias_std", 0.2), ("bias_process_std", 1e-4))
    doc, _ = fly_run("A", "sbe", 0, 1, tuning=tuning)
    direct = fly(load_scenario("A"), "sbe", 1, 0, sbe_tuning=dict(tuning)).iterations[0]
    default, _ = fly_run("A", "sbe", 0, 1)
    assert doc["iterations"][0]["mae_p"] == direct["mae_p"] != default["iterations"][0]["mae_p"]


def _steady_tilt_error(log) -> float:
    """The steady part of a lap's tilt error (rad): the norm of the lap's mean of the estimate's
    body z axis less the truth's (its noise averages out; a bias the filter leaves does not)."""
    from uwb_ibe.protocol.rotation import matrix_from_quat

    ze = np.array([matrix_from_quat(q)[:, 2] for q in log["est_quaternion"][::10]])
    zt = np.array([matrix_from_quat(q)[:, 2] for q in log["true_quaternion"][::10]])
    return float(np.linalg.norm((ze - zt).mean(0)))


@pytest.mark.slow
def test_the_gyro_bias_state_finds_the_simulators_bias_and_levels_the_estimate(monkeypatch):
    """B-real (a gyroscope turn-on bias of 0.003 rad/s std per axis and a random walk), base, 3
    seeds × 5 laps: the estimator's gyro bias at the end against the simulator's at that moment
    (rms error under half the bias's rms; measured 0.40), and the steady tilt error of laps 2–5
    against the thesis's nine-state filter flown on the same seeds (at most 0.6 of it; measured
    0.49: the nine-state filter holds ~1° of steady tilt on seed 2)."""
    import uwb_ibe.flight as flight
    from uwb_ibe.onboard.runner import VehicleRunner

    held = {}

    class World(flight.World):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            held["world"] = self

    runner_init = VehicleRunner.__init__

    def init(self, path, estimator, *a, **k):
        held["estimator"] = estimator
        runner_init(self, path, estimator, *a, **k)

    monkeypatch.setattr(flight, "World", World)
    monkeypatch.setattr(VehicleRunner, "__init__", init)
    sc = load_scenario("B-real")
    errors, biases, tilt, tilt_nine = [], [], [], []
    for seed in (0, 1, 2):
        r = fly(sc, "base", 5, seed, keep_logs=True)
        assert held["estimator"].P.shape == (12, 12)
        errors.append(held["estimator"].gyro_bias - held["world"].imu_errors.gyro_bias)
        biases.append(held["world"].imu_errors.gyro_bias)
        tilt += [_steady_tilt_error(log) for log in r.logs[1:]]
        nine = fly(sc, "base", 5, seed, keep_logs=True,
                   estimator_config=flight.estimator_config_for(sc, gyro_bias=False))
        assert held["estimator"].P.shape == (9, 9)
        tilt_nine += [_steady_tilt_error(log) for log in nine.logs[1:]]
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    assert rms(errors) < 0.5 * rms(biases), (rms(errors), rms(biases))
    assert np.mean(tilt) < 0.6 * np.mean(tilt_nine), (np.mean(tilt), np.mean(tilt_nine))

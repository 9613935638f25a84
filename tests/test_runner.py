"""The vehicle runner (uwb_ibe.onboard.runner) on its sensor sources (uwb_ibe.onboard.sources).

The reference is the simulated flight itself: replaying its recorded sensors (the on-disk lap
logs) through a new runner with a new estimator of the same framework must reproduce its onboard
estimates, lap boundaries and — with the recorded θ — a learning flight's estimates too.
"""
import numpy as np
import pytest

from uwb_ibe.onboard.controller import ControllerConfig, PathFollowingController
from uwb_ibe.onboard.estimators import make_estimator
from uwb_ibe.onboard.link import profiles_from_update
from uwb_ibe.onboard.runner import FlightDiverged, VehicleRunner
from uwb_ibe.onboard.sources import RecordedLink, RecordedSource, SensorStep, read_recorded_flight
from uwb_ibe.protocol.bias import BiasProfiles, PiecewiseLinear
from uwb_ibe.protocol.logfiles import LapLogWriter, lap_files, read_message
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import estimator_config_for, fly


def _replay(sc, framework, directory, link=None, laps=99):
    """A fresh estimator + runner over the recorded flight in ``directory``."""
    path = ReferencePath(sc.waypoints)
    hello, recorded = read_recorded_flight(directory)
    assert hello["framework"] == framework
    start = sc.waypoints[0] + sc.vehicle.start_offset  # where the simulated vehicle started
    est = make_estimator(framework, path, sc.anchor_positions, estimator_config_for(sc), start)
    ctl = PathFollowingController(path, ControllerConfig(reference_speed=sc.reference_speed), eta=est.eta)
    runner = VehicleRunner(path, est, ctl, framework=framework, link=link)
    logs = []
    result = runner.run(RecordedSource(recorded), laps, on_lap_log=lambda row, log: logs.append(log))
    return result, logs, recorded


def _same_estimates(original_logs, replayed_logs, atol):
    assert len(replayed_logs) == len(original_logs)
    for a, b in zip(original_logs, replayed_logs):
        np.testing.assert_array_equal(a["est_time"], b["est_time"])
        for key in ("est_position", "est_velocity", "est_eta"):
            np.testing.assert_allclose(b[key], a[key], rtol=0, atol=atol, err_msg=key)
        # the logged quaternion (uwb_ibe.protocol.rotation.quat_from_matrix) is as accurate as R
        np.testing.assert_allclose(b["est_quaternion"], a["est_quaternion"], rtol=0, atol=atol)
        for key in ("imu_time", "accel", "range", "range_anchor", "baro_altitude"):
            np.testing.assert_array_equal(b[key], a[key])


@pytest.mark.slow
def test_replaying_recorded_sensors_reproduces_the_onboard_estimates(tmp_path):
    sc = load_scenario("A")
    flown = fly(sc, "base", 2, seed=3, keep_logs=True, save_logs=tmp_path)
    result, logs, _ = _replay(sc, "base", tmp_path)
    # the replayed periods' dt is est_time's difference (5 ms ± 1 ulp): equal to ~1e-12 m
    _same_estimates(flown.logs, logs, atol=1e-9)
    assert [r["duration_s"] for r in result.iterations] == [r["duration_s"] for r in flown.iterations]
    assert [r["n_range"] for r in result.iterations] == [r["n_range"] for r in flown.iterations]
    # sensitivity: a replay that drops one range per lap does not reproduce them
    hello, recorded = read_recorded_flight(tmp_path)
    for lap in recorded:
        lap["range"][100] += 0.5
    path = ReferencePath(sc.waypoints)
    est = make_estimator("base", path, sc.anchor_positions, estimator_config_for(sc),
                         sc.waypoints[0] + sc.vehicle.start_offset)
    other = []
    VehicleRunner(path, est, PathFollowingController(path, ControllerConfig(reference_speed=sc.reference_speed),
                                                     eta=est.eta)).run(
        RecordedSource(recorded), 2, on_lap_log=lambda row, log: other.append(log))
    assert np.abs(other[0]["est_position"] - flown.logs[0]["est_position"]).max() > 1e-4


@pytest.mark.slow
def test_replay_of_a_learning_flight_with_its_recorded_theta(tmp_path):
    from uwb_ibe.onboard.link import LinkClient
    from uwb_ibe.compare import local_server
    from uwb_ibe.flight import hello_body

    sc = load_scenario("A")
    with local_server() as endpoint:
        link = LinkClient(endpoint, "replay-mc", hello_body(sc, "mc"), timeout_s=30)
        try:
            flown = fly(sc, "mc", 3, seed=2, link=link, keep_logs=True, save_logs=tmp_path)
        finally:
            link.close()
    updates = sorted(p.name for p in tmp_path.glob("update_*.msgpack"))
    assert updates == ["update_0001.msgpack", "update_0002.msgpack", "update_0003.msgpack"]
    result, logs, _ = _replay(sc, "mc", tmp_path, link=RecordedLink(tmp_path))
    _same_estimates(flown.logs, logs, atol=1e-9)
    assert all(not r.get("degraded") for r in result.iterations)
    # without θ the later laps' estimates differ: the recorded θ is what reproduces them
    _, plain, _ = _replay_without_link(sc, tmp_path)
    assert np.abs(plain[2]["est_position"] - flown.logs[2]["est_position"]).max() > 1e-3


def _replay_without_link(sc, directory):
    path = ReferencePath(sc.waypoints)
    _, recorded = read_recorded_flight(directory)
    est = make_estimator("base", path, sc.anchor_positions, estimator_config_for(sc),
                         sc.waypoints[0] + sc.vehicle.start_offset)
    logs = []
    res = VehicleRunner(path, est, PathFollowingController(
        path, ControllerConfig(reference_speed=sc.reference_speed), eta=est.eta)).run(
        RecordedSource(recorded), 99, on_lap_log=lambda row, log: logs.append(log))
    return res, logs, recorded


def test_save_logs_writer_holds_every_sample_of_the_flight(tmp_path):
    sc = load_scenario("A")
    flown = fly(sc, "base", 2, seed=1, keep_logs=True, save_logs=tmp_path)
    files = lap_files(tmp_path)
    assert [f.name for f in files] == ["lap_0001.msgpack", "lap_0002.msgpack"]
    assert not list(tmp_path.glob("*.tmp"))
    for f, log in zip(files, flown.logs):
        body = read_message(f, "iteration_log")["body"]
        for key, value in log.items():
            np.testing.assert_array_equal(body[key], value, err_msg=key)
    first, second = (read_message(f, "iteration_log")["body"] for f in files)
    # consecutive laps: no sample lost or repeated at the boundary
    assert first["imu_time"][-1] < second["imu_time"][0]
    assert np.isclose(second["imu_time"][0] - first["imu_time"][-1], 1.0 / sc.sensors.imu_rate)
    assert first["est_time"][-1] + 0.005 == pytest.approx(second["est_time"][0])


def test_recorded_source_cuts_samples_into_periods():
    lap = {"est_time": np.array([0.01, 0.02, 0.03]),
           "imu_time": np.array([0.004, 0.008, 0.01, 0.013, 0.021, 0.029]),
           "accel": np.arange(18.0).reshape(6, 3), "gyro": np.zeros((6, 3)),
           "baro_time": np.array([0.02]), "baro_altitude": np.array([1.5]),
           "range_time": np.array([0.025, 0.015]), "range_anchor": np.array([1, 0]), "range": np.array([2.0, 3.0])}
    src = RecordedSource([lap])
    steps = [src.next_step(None) for _ in range(3)]
    assert src.next_step(None) is None
    assert [s.imu_time.tolist() for s in steps] == [[0.004, 0.008, 0.01], [0.013], [0.021, 0.029]]
    assert [s.baro for s in steps] == [[], [(0.02, 1.5)], []]
    # out-of-order ranges are sorted with their anchors
    assert [s.ranges for s in steps] == [[], [(0.015, 0, 3.0, None)], [(0.025, 1, 2.0, None)]]
    assert steps[1].dt == pytest.approx(0.01) and steps[0].dt == pytest.approx(0.01)
    with pytest.raises(ValueError, match="strictly increasing"):
        RecordedSource([{**lap, "est_time": np.array([0.01, 0.01, 0.03])}])


_A = load_scenario("A")
_HOVER = ReferencePath(_A.waypoints).position(0.0)[0]   # where _hover_runner's estimate starts


class _Scripted:
    """A source of still-standing steps (hover at the path's start, ranges and barometer exact)
    for the runner's own logic."""

    def __init__(self, n, dt=0.005, position=None, nan_at=None, thrust=9.81, aiding=True):
        self.k, self.n, self.dt, self.position, self.nan_at, self.thrust = 0, n, dt, position, nan_at, thrust
        self.aiding = aiding
        self.ranges = np.linalg.norm(_A.anchor_positions - _HOVER, axis=1)

    def next_step(self, command):
        if self.k >= self.n:
            return None
        self.k += 1
        t = self.k * self.dt
        acc = np.array([[0.0, 0.0, self.thrust]])
        baro = [(t, float(_HOVER[2]))] if self.aiding else []
        ranges = [(t, self.k % 7, float(self.ranges[self.k % 7]), None)] if self.aiding else []
        if self.nan_at is not None and self.k == self.nan_at:
            acc, baro, ranges = acc * np.nan, [(t, np.nan)], [(t, 0, np.inf, None), (t, 99, 3.0, None)]
        truth = None if self.position is None else (self.position, np.zeros(3), np.array([1.0, 0, 0, 0]), None)
        return SensorStep(t, np.array([t]), acc, np.zeros((1, 3)), baro, ranges, None, truth)


def _hover_runner(framework="base", **kw):
    sc = load_scenario("A")
    path = ReferencePath(sc.waypoints)
    est = make_estimator(framework, path, sc.anchor_positions, position=path.position(0.0)[0])
    return VehicleRunner(path, est, framework=framework, **kw), path


def test_source_ending_mid_lap_keeps_the_partial_lap():
    runner, _ = _hover_runner()
    res = runner.run(_Scripted(300), 5)
    assert len(res.iterations) == 1 and res.iterations[0]["completed"] is False
    assert res.iterations[0]["duration_s"] == pytest.approx(1.5)
    assert res.sim_time_s == pytest.approx(1.5)


def test_non_finite_samples_are_skipped_and_counted():
    runner, _ = _hover_runner()
    clean = _hover_runner()[0].run(_Scripted(100), 1).iterations[0]
    res = runner.run(_Scripted(100, nan_at=50), 1).iterations[0]
    assert res["skipped_samples"] == 4 and "skipped_samples" not in clean
    assert np.all(np.isfinite(runner.estimator.p))


def test_a_runaway_estimate_aborts_with_a_clear_error():
    runner, _ = _hover_runner()
    with pytest.raises(FlightDiverged, match="lap 1 at t = .*estimate"):
        runner.run(_Scripted(4000, thrust=500.0, aiding=False), 5)


def test_truth_framework_needs_truth_and_offboard_needs_a_link():
    runner, path = _hover_runner("truth")
    with pytest.raises(ValueError, match="controls on the true state"):
        runner.run(_Scripted(10), 1)
    runner, _ = _hover_runner("truth")
    runner.run(_Scripted(10, position=path.position(0.0)[0]), 1)
    with pytest.raises(ValueError, match="needs a link"):
        _hover_runner("ribe")


@pytest.mark.parametrize("framework, mean_applied, var_applied", [
    ("ribe", True, True), ("ribe-var", False, True), ("ribe-const", True, True), ("mc", True, True)])
def test_runner_applies_the_profiles_its_framework_applies(framework, mean_applied, var_applied):
    runner, path = _hover_runner(framework, link=RecordedLink("/nonexistent"))
    rng = np.random.default_rng(0)
    tm, tv = rng.uniform(-0.2, 0.3, (7, 10)), rng.uniform(0.002, 0.03, (7, 10))
    body = {"iteration": 4, "status": "updated", "parametrization": "piecewise_linear", "n_basis": 10,
            "theta_mean": tm, "theta_var": tv, "baro_offset": 0.25, "variance_floor": 0.01}
    assert runner.apply_update(body)
    est = runner.estimator
    eta = np.linspace(0, path.length, 37, endpoint=False)
    full = BiasProfiles(PiecewiseLinear(10, path.length), tm, tv, 0.01)
    for a in range(7):
        mean, var = est.bias.mean_and_variance(a, eta)
        ref_mean, ref_var = full.mean_and_variance(a, eta)
        np.testing.assert_allclose(mean, ref_mean if mean_applied else 0.0, atol=1e-15)
        np.testing.assert_allclose(var, ref_var if var_applied else 0.0, atol=1e-15)
    assert est.baro_offset == 0.25 and runner.theta_iteration == 4
    assert not runner.apply_update({**body, "status": "kept"}) and runner.theta_iteration == 4
    assert not runner.apply_update(None)


def test_variance_floor_reaches_the_estimator():
    body = {"parametrization": "piecewise_linear", "n_basis": 4, "theta_mean": np.zeros((2, 4)),
            "theta_var": np.full((2, 4), -1.0), "variance_floor": 0.003}
    prof = profiles_from_update(body, 10.0)
    np.testing.assert_allclose(prof.variance(1, np.array([0.0, 3.3])), 0.003)
    np.testing.assert_allclose(profiles_from_update({**body, "variance_floor": 0.0}, 10.0).variance(1, np.array([1.0])), 0.0)


def test_server_variance_floor_tuning_reaches_the_vehicle():
    """tuning.variance_floor set in the hello → every bias_update and welcome carry it → the
    vehicle's profiles are floored there (before, the vehicle floored at 0 whatever the tuning)."""
    from uwb_ibe.offboard.session import Session
    from uwb_ibe.flight import hello_body

    sc = load_scenario("A")
    flown = fly(sc, "base", 1, seed=0, keep_logs=True)
    hello = hello_body(sc, "mc")
    hello["tuning"]["variance_floor"] = 0.02
    session = Session("v", hello)
    body = session.process({"iteration": 1, "baro_offset": 0.0, **flown.logs[0]})
    assert body["status"] == "updated" and body["variance_floor"] == 0.02
    assert session.welcome_body()["variance_floor"] == 0.02
    runner, path = _hover_runner("mc", link=RecordedLink("/nonexistent"))
    runner.apply_update(body)
    eta = np.linspace(0.0, path.length, 200, endpoint=False)
    var = np.concatenate([runner.estimator.bias.variance(a, eta) for a in range(sc.n_anchors)])
    assert var.min() == pytest.approx(0.02) and runner.estimator.bias.variance_floor == 0.02


def test_a_vehicle_that_zeroes_its_barometer_fuses_only_the_readings_after_it():
    """baro_zero_samples = 3: the first three readings set o_bar = their mean − the initial height
    and move nothing; the fourth is fused against that offset (a Kalman update by hand)."""
    sc = load_scenario("A")
    path = ReferencePath(sc.waypoints)
    est = make_estimator("base", path, sc.anchor_positions, estimator_config_for(sc), path.position(0.0)[0])
    runner = VehicleRunner(path, est, baro_zero_samples=3)
    h0 = float(est.p[2])
    still = dict(imu_time=np.zeros(0), accel=np.zeros((0, 3)), gyro=np.zeros((0, 3)))
    runner._last_imu = (np.array([0.0, 0.0, 9.81]), np.zeros(3))  # hover: the prediction keeps p
    for k, dz in enumerate((0.1, -0.2, 0.4)):
        runner.step(SensorStep(time=0.005 * (k + 1), baro=[(0.005 * (k + 1), 190.0 + h0 + dz)], **still))
        assert est.p[2] == pytest.approx(h0, abs=1e-9)
    assert est.baro_offset == pytest.approx(190.0 + 0.1, abs=1e-12)
    P = est.P.copy()
    est.predict(np.array([0.0, 0.0, 9.81]), np.zeros(3), 0.005)
    P_pred, z_pred = est.P.copy(), float(est.p[2])
    est.P, est.p[2] = P, h0
    runner.step(SensorStep(time=0.02, baro=[(0.02, 190.0 + h0 + 0.6)], **still))
    gain = P_pred[2, 2] / (P_pred[2, 2] + sc.sensors.baro_noise ** 2)
    assert est.p[2] == pytest.approx(z_pred + gain * (190.0 + h0 + 0.6 - 190.1 - z_pred), abs=1e-9)
    with pytest.raises(ValueError, match="baro_zero_samples"):
        VehicleRunner(path, est, baro_zero_samples=-1)


def test_the_servers_barometer_offset_is_applied_only_when_better_supported():
    """A vehicle that zeroed its barometer on N readings holds its offset with std σ_bar/√N, grown
    by the drift as a random walk; a server offset with a larger std is not applied, one with a
    smaller std is (and its std becomes the vehicle's); an update that gives no std is applied
    (the thesis's vehicle: no offset of its own, always applies)."""
    import dataclasses

    sc = load_scenario("A-real")
    path = ReferencePath(sc.waypoints)
    config = dataclasses.replace(estimator_config_for(sc), baro_std=0.2, baro_drift=0.02)
    est = make_estimator("base", path, sc.anchor_positions, config, path.position(0.0)[0])
    runner = VehicleRunner(path, est, baro_zero_samples=4)
    assert runner.own_baro_offset_std() == np.inf
    still = dict(imu_time=np.zeros(0), accel=np.zeros((0, 3)), gyro=np.zeros((0, 3)))
    runner._last_imu = (np.array([0.0, 0.0, 9.81]), np.zeros(3))
    for k in range(4):
        runner.step(SensorStep(time=0.01 * (k + 1), baro=[(0.01 * (k + 1), 190.0)], **still))
    own = float(est.baro_offset)
    assert runner.own_baro_offset_std() == pytest.approx(0.2 / 2, rel=1e-12)   # σ/√N at the zeroing time
    body = {"iteration": 1, "status": "updated", "parametrization": "piecewise_linear", "n_basis": 4,
            "theta_mean": np.zeros((sc.n_anchors, 4)), "theta_var": np.zeros((sc.n_anchors, 4)), "baro_offset": 190.5}
    assert runner.apply_update({**body, "baro_offset_std": 0.15})
    assert est.baro_offset == own and runner.baro_offsets_refused == 1
    # 100 s later the drift has grown the vehicle's std to √(0.1² + 0.02²·100) = 0.2236 m
    runner.step(SensorStep(time=100.04, **still))
    assert runner.own_baro_offset_std() == pytest.approx(np.sqrt(0.01 + 0.04), rel=1e-9)
    assert runner.apply_update({**body, "iteration": 2, "baro_offset_std": 0.15})
    assert est.baro_offset == 190.5 and runner.own_baro_offset_std() == pytest.approx(0.15)
    assert runner.apply_update({**body, "iteration": 3, "baro_offset": 190.7})   # no std: applied
    assert est.baro_offset == 190.7


def test_a_finite_runaway_is_caught_by_the_path_and_innovation_checks(tmp_path):
    """Every number finite, the vehicle lost all the same: ranges that all disagree with the
    estimate by more than a metre, or an estimate 3 m off the path, end the flight with the reason."""
    sc = load_scenario("A")
    fly(sc, "base", 1, seed=3, save_logs=tmp_path)
    hello, recorded = read_recorded_flight(tmp_path)
    lap = recorded[0]
    late = lap["range_time"] > 4.0
    lap["range"] = lap["range"] + 3.0 * late  # from t = 4 s every range is 3 m long
    path = ReferencePath(sc.waypoints)
    est = make_estimator("base", path, sc.anchor_positions, estimator_config_for(sc), sc.waypoints[0])
    with pytest.raises(FlightDiverged, match=r"the estimate is 4.\d m from the path") as info:
        VehicleRunner(path, est).run(RecordedSource([lap]), 1)   # the long ranges drag it away
    assert "lap 1 at t = 4.1" in str(info.value)
    est = make_estimator("base", path, sc.anchor_positions, estimator_config_for(sc), sc.waypoints[0])
    runner = VehicleRunner(path, est)
    runner._check_sane(1, 0.0, None)  # on the path, no ranges yet: nothing
    runner._far.extend([False] * 6 + [True] * 44)
    runner._check_sane(1, 0.0, None)  # 44 of 50 disagree: below the 90 %
    runner._far.append(True)
    with pytest.raises(FlightDiverged, match=r"45 of the last 50 ranges disagree with the estimate by more than 1 m"):
        runner._check_sane(1, 0.0, None)
    runner._far.clear()
    est.p = est.p + np.array([0.0, 0.0, 3.5])
    with pytest.raises(FlightDiverged, match=r"the estimate is 3.5 m from the path"):
        runner._check_sane(1, 0.0, None)


def test_a_theta_that_does_not_fit_the_vehicle_is_refused_and_the_flight_goes_on():
    """Well-formed replies whose θ does not fit (another anchor count, an n_basis that is not the
    arrays', no parametrization, an even Fourier n_basis) are not applied: apply_update says
    False, the θ flown stays, and a flight fed only such replies completes with degraded laps."""
    runner, path = _hover_runner("ribe", link=RecordedLink("/nonexistent"))
    good = {"iteration": 1, "status": "updated", "parametrization": "piecewise_linear", "n_basis": 10,
            "theta_mean": np.full((7, 10), 0.1), "theta_var": np.full((7, 10), 0.01), "baro_offset": 0.0}
    assert runner.apply_update(good)
    flown = runner.estimator.bias
    bad = [{**good, "theta_mean": np.zeros((6, 10)), "theta_var": np.zeros((6, 10))},
           {**good, "n_basis": 12},
           {k: v for k, v in good.items() if k != "parametrization"},
           {**good, "parametrization": "fourier", "n_basis": 10},
           {**good, "parametrization": "splines"}]
    for j, body in enumerate(bad, 2):
        assert not runner.apply_update({**body, "iteration": j, "baro_offset": 5.0})
        assert runner.estimator.bias is flown and runner.theta_iteration == 1 and runner.estimator.baro_offset == 0.0
    assert runner.theta_refused == len(bad)

    class BadServer:  # the lockstep link interface, answering every lap with a θ of 3 anchors
        mode = "lockstep"

        def connect(self, timeout_s=None):
            return None

        def end_of_lap(self, iteration, log, baro_offset):
            return {**good, "iteration": iteration, "theta_mean": np.zeros((3, 10)), "theta_var": np.zeros((3, 10))}

    sc = load_scenario("A")
    res = fly(sc, "ribe", 2, seed=0, link=BadServer())
    assert len(res.iterations) == 2 and all(r.get("degraded") for r in res.iterations)

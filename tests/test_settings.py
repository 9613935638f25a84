"""One declaration per setting, one verdict on every route: a value one route refuses, every
route refuses, with the same message (uwb_ibe.protocol.spec, uwb_ibe.protocol.tuning, EstimatorConfig,
uwb_ibe.sim.settings)."""
import dataclasses
import re

import pytest
from click.testing import CliRunner

from uwb_ibe.offboard.replay import hello_with_tuning
from uwb_ibe.offboard.session import Session
from uwb_ibe.onboard.estimator import EstimatorConfig, config_with_tuning
from uwb_ibe.protocol.messages import ProtocolError
from uwb_ibe.protocol.spec import SettingError
from uwb_ibe.protocol.tuning import (RIBE_ADDITIONS, VEHICLE_TUNING_KEYS, MapTuning, RibeThesisTuning, RibeTuning,
                             TuningError, addition_off, off_values, parse_tuning)
from uwb_ibe.sim.scenario import ScenarioError, load_scenario, parse_scenario, scenarios_dir
from uwb_ibe.sim.settings import SensorConfig, VehicleConfig
from uwb_ibe.cli import main
from uwb_ibe.flight import hello_body
from uwb_ibe.onboard_replay import check_tuning
from uwb_ibe.tuning_files import import_tuning

TOO_SMALL = "accel_std must be >= 0.0001 m/s^2, got 1e-05"


def _refusals(key, value, tmp_path):
    """The message of each route that takes the vehicle's tuning key ``key`` = ``value``."""
    out = {}
    hello = hello_body(load_scenario("A"), "ribe")
    with pytest.raises(ProtocolError) as exc:          # the server's hello
        Session("v", {**hello, "tuning": {**hello["tuning"], key: value}})
    out["hello"] = (exc.value.code, str(exc.value))
    for route, call in (("parse_tuning", lambda: parse_tuning(RibeTuning, {key: value})),
                        ("import --set", lambda: import_tuning({key: value})),
                        ("onboard replay --set", lambda: check_tuning("base", {key: value})),
                        ("offboard replay --set", lambda: hello_with_tuning(hello, "ribe", {key: value})),
                        ("estimator", lambda: config_with_tuning(EstimatorConfig(), {key: value}))):
        with pytest.raises(TuningError) as exc:
            call()
        out[route] = str(exc.value)
    with pytest.raises(SettingError) as exc:
        EstimatorConfig(**{key: value})
    out["EstimatorConfig"] = str(exc.value)
    empty = tmp_path / "csv"
    empty.mkdir(exist_ok=True)
    profile = tmp_path / "profile.toml"
    profile.write_text(f"{key} = {value!r}\n")
    for route, args in (("import csv --set", ["import", "csv", str(empty), "--set", f"{key}={value!r}"]),
                        ("import csv --tuning", ["import", "csv", str(empty), "--tuning", str(profile)])):
        res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "o"), "--gate", "0,0,1"])
        assert res.exit_code != 0
        out[route] = " ".join(res.output.split())
    return out


def test_a_too_small_accelerometer_noise_is_refused_alike_on_every_route(tmp_path):
    """accel_std = 1e-5: below the one declared floor; refused by the server, by an import's
    --set and tuning file, by a replay's --set, by the estimator, with the same words."""
    out = _refusals("accel_std", 1e-5, tmp_path)
    code, message = out.pop("hello")
    assert code == "bad_field" and "tuning." + TOO_SMALL in message
    for route, message in out.items():
        assert TOO_SMALL in message, (route, message)
    assert MapTuning().accel_std == EstimatorConfig().accel_std == 3.4
    assert parse_tuning(RibeTuning, {"accel_std": 1e-4}).accel_std == 1e-4   # the floor itself is taken
    assert import_tuning({"accel_std": 1e-4})[0].accel_std == 1e-4


@pytest.mark.parametrize("key, value, words", [
    ("accel_std", -1, "accel_std must be >= 0.0001 m/s^2, got -1"),
    ("uwb_std", 0, "uwb_std must be >= 0.0001 m, got 0"),
    ("baro_std", 200.0, "baro_std must be <= 100 m, got 200.0"),
    ("gyro_bias_std", -0.1, "gyro_bias_std must be >= 0 rad/s, got -0.1"),
])
def test_an_estimator_setting_is_refused_alike_on_every_route(tmp_path, key, value, words):
    for route, message in _refusals(key, value, tmp_path).items():
        assert words in (message[1] if route == "hello" else message), (route, message)


def test_estimator_config_checks_every_setting():
    """EstimatorConfig(accel_std=-1, uwb_std=0, imu_samples_per_step=0): each refused, built
    directly or by dataclasses.replace, naming the setting."""
    for changes, words in (({"accel_std": -1}, "accel_std must be >= 0.0001"), ({"uwb_std": 0}, "uwb_std must be >="),
                           ({"imu_samples_per_step": 0}, "imu_samples_per_step must be >= 1, got 0"),
                           ({"imu_samples_per_step": 2.5}, "imu_samples_per_step must be a whole number"),
                           ({"initial_position_std": 0}, "initial_position_std must be > 0"),
                           ({"baro_drift": float("nan")}, "baro_drift must be a finite number")):
        with pytest.raises(SettingError, match=re.escape(words)):
            EstimatorConfig(**changes)
        with pytest.raises(SettingError, match=re.escape(words)):
            dataclasses.replace(EstimatorConfig(), **changes)
    with pytest.raises(SettingError, match="accel_std"):   # the first one refused
        EstimatorConfig(accel_std=-1, uwb_std=0, imu_samples_per_step=0)
    with pytest.raises(SettingError, match="baro_std must be a number, got true"):
        EstimatorConfig(baro_std=True)
    c = EstimatorConfig(imu_samples_per_step=4.0, uwb_std=1)
    assert type(c.imu_samples_per_step) is int and type(c.uwb_std) is float


def test_the_estimator_settings_are_the_tuning_keys():
    """One name per quantity: the estimator's noise and gyro-bias settings are the hello's keys,
    with the server's declaration (bounds, unit, default)."""
    estimator = {f.name: f for f in dataclasses.fields(EstimatorConfig)}
    server = {f.name: f for f in dataclasses.fields(MapTuning)}
    for key in VEHICLE_TUNING_KEYS:
        assert key in estimator
        if key in server:
            assert estimator[key].metadata == server[key].metadata and estimator[key].default == server[key].default
    assert not {"accel_noise", "gyro_noise", "uwb_noise", "baro_noise"} & set(estimator)
    tuned = config_with_tuning(EstimatorConfig(), {"accel_std": 0.5, "uwb_std": 0.02, "knot_spacing": 9})
    assert (tuned.accel_std, tuned.uwb_std, tuned.gyro_std) == (0.5, 0.02, 0.14)


def test_a_scenario_file_refuses_a_noise_the_estimator_cannot_assume(tmp_path):
    text = (scenarios_dir() / "A.toml").read_text()
    assert "[sensors]" in text
    bad = text.replace("[sensors]", "[sensors]\naccel_noise = 1e-5", 1)
    with pytest.raises(ScenarioError, match=re.escape("sensors.accel_noise is the noise the vehicle's estimator "
                                                      "assumes (accel_std), which must be >= 0.0001 m/s^2, got 1e-05")):
        parse_scenario(bad)
    assert parse_scenario(text.replace("[sensors]", "[sensors]\naccel_noise = 1e-4", 1)).sensors.accel_noise == 1e-4


def test_the_simulator_takes_zero_noise_but_not_a_negative_one():
    """The simulated noise is not the estimator's: 0 is a noiseless sensor."""
    a = load_scenario("A")
    quiet = dataclasses.replace(a.sensors, baro_noise=0.0, uwb_noise=0.0)
    assert quiet.baro_noise == 0.0
    with pytest.raises(SettingError, match=re.escape("baro_noise must be >= 0 m, got -0.1")):
        dataclasses.replace(a.sensors, baro_noise=-0.1)
    with pytest.raises(SettingError, match="imu_rate must be a whole multiple"):
        SensorConfig(imu_rate=300.0)
    with pytest.raises(SettingError, match="drag must be >= 0"):
        VehicleConfig(drag=-1)


def test_the_uwb_mode_is_one_of_three_on_every_route():
    """sensors.uwb_mode: twr by default; tdoa2 and tdoa3 taken; anything else refused with the
    same words built directly, by dataclasses.replace or from a scenario file."""
    assert SensorConfig().uwb_mode == "twr" and not SensorConfig().tdoa
    assert SensorConfig(uwb_mode="tdoa2").tdoa and SensorConfig(uwb_mode="tdoa3").tdoa
    words = "uwb_mode must be one of 'twr', 'tdoa2', 'tdoa3', got 'TDOA'"
    with pytest.raises(SettingError, match=re.escape(words)):
        SensorConfig(uwb_mode="TDOA")
    with pytest.raises(SettingError, match=re.escape(words)):
        dataclasses.replace(SensorConfig(), uwb_mode="TDOA")
    with pytest.raises(SettingError, match=re.escape("uwb_mode must be one of 'twr', 'tdoa2', 'tdoa3', got true")):
        SensorConfig(uwb_mode=True)
    text = (scenarios_dir() / "A.toml").read_text().replace("[sensors]", '[sensors]\nuwb_mode = "TDOA"', 1)
    with pytest.raises(ScenarioError, match=re.escape("sensors." + words)):
        parse_scenario(text)


def test_a_tdoa_vehicle_says_so_in_its_hello():
    """hello_body: ranging "tdoa" for a TDOA scenario, which the server takes for a framework that
    flies range differences; no ranging field for a two-way one (as before)."""
    assert "ranging" not in hello_body(load_scenario("A"), "ribe")
    for name in ("A-tdoa", "B-tdoa", "C-tdoa"):
        hello = hello_body(load_scenario(name), "ribe")
        assert hello["ranging"] == "tdoa"
        Session("v", hello)
    with pytest.raises(ProtocolError, match="does not support TDOA"):
        Session("v", hello_body(load_scenario("A-tdoa"), "ribe-thesis"))
    from uwb_ibe.flight import fly
    with pytest.raises(ValueError, match=re.escape("scenario A-tdoa measures TDOA range differences: framework sbe "
                                                   "does not support TDOA")):
        fly(load_scenario("A-tdoa"), "sbe", 1, 0)
    res = CliRunner().invoke(main, ["onboard", "fly", "--setup", "A-tdoa", "--framework", "sbe", "--iterations", "1"])
    assert res.exit_code != 0 and "framework sbe does not support TDOA range differences" in res.output
    assert "Traceback" not in res.output
    res = CliRunner().invoke(main, ["calibrate", "--setup", "C-tdoa", "--laps", "2"])
    assert res.exit_code == 1 and "C-tdoa measures TDOA range differences" in res.output
    assert "Traceback" not in res.output


def test_every_shipped_scenario_still_parses():
    for path in sorted(scenarios_dir().glob("*.toml")):
        assert load_scenario(path).sensors.uwb_noise > 0


def test_ribe_thesis_is_ribe_with_each_declared_off_value():
    """Each addition of ribe declares its off value once; ribe-thesis's tuning object has every
    key ribe has, at those values; a misspelt key is an error, not a default."""
    thesis = RibeThesisTuning()
    for addition in RIBE_ADDITIONS:
        keys = addition_off(addition)
        assert keys, addition.label
        for key, off in keys:
            assert getattr(thesis, key) == off != getattr(RibeTuning(), key), (addition.label, key)
    assert dataclasses.asdict(thesis) == dataclasses.asdict(RibeTuning(**off_values()))
    with pytest.raises(AttributeError):
        thesis.vote_windw  # noqa: B018 - a misspelt key
    with pytest.raises(TuningError, match="vote_window are not taken"):   # a hello cannot turn one on
        parse_tuning(RibeThesisTuning, {"vote_window": 9})
    # the shared keys stay settable for ribe-thesis, with its own defaults
    assert parse_tuning(RibeThesisTuning, {"holdout_share": 0.1}).holdout_share == 0.1


def test_the_results_ablation_list_is_the_declared_one():
    from uwb_ibe.protocol.tuning import HARDWARE_ADDITIONS
    from uwb_ibe.experiments import HARDWARE_ABLATION, RIBE_ADDITION_TEXT, RIBE_ADDITIONS as ABLATION, experiments

    assert [name for name, _ in ABLATION] == [a.label for a in RIBE_ADDITIONS]
    assert [name for name, _ in HARDWARE_ABLATION] == [a.label for a in HARDWARE_ADDITIONS]
    assert dict(ABLATION)["MAP checks"] == (("max_map_departure", 0.0), ("max_translation_std", 0.0))
    assert dict(HARDWARE_ABLATION)["delay search"] == (("delay_search", 0.0),)
    assert set(RIBE_ADDITION_TEXT) == {a.label for a in RIBE_ADDITIONS + HARDWARE_ADDITIONS}
    runs = {e.label: e for e in experiments()}
    assert runs["ribe without vote A"].tuning == (("vote_window", 0),)

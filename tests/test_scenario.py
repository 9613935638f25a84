"""Tests of uwb_ibe.sim.scenario: TOML scenario files, validation and lookup of shipped scenarios."""

import dataclasses
import re
import textwrap
from pathlib import Path

import numpy as np
import pytest

import uwb_ibe.sim.scenario as scenario_module
from uwb_ibe.sim.scenario import (
    ScenarioError,
    SensorConfig,
    load_scenario,
    parse_scenario,
    shipped_scenarios,
)
from uwb_ibe.sim.scenario_model import Scenario

FULL = textwrap.dedent(
    """\
    name = "full"
    description = "every field given"

    [path]
    waypoints = [[0, 0, 1], [4.0, 0.0, 1.5], [4.0, 4.0, 2.0], [0.0, 4.0, 1.5], [-1.0, 2.0, 1.0]]
    reference_speed = 2

    [[anchors]]
    position = [-5.0, -5.0, 0.2]
    antenna_offset = 0.05

    [[anchors]]
    position = [5.0, -5.0, 2.5]

    [[anchors]]
    position = [5.0, 5.0, 0.2]
    antenna_offset = -0.02

    [[anchors]]
    position = [-5.0, 5.0, 2.5]

    [[anchors]]
    position = [0.0, 6.0, 3]

    [[obstacles]]
    name = "trolley 1"
    min = [1.0, -3.0, 0.0]
    max = [2.0, -2.0, 1.8]
    bias_per_m = 0.4
    noise_per_m = 0.15

    [[obstacles]]
    min = [-3.0, 1.0, 0.0]
    max = [-2.5, 3.0, 2]
    bias_per_m = 0
    noise_per_m = 0.1

    [bias]
    mode = "mismatch"
    noise = false

    [sensors]
    imu_rate = 400
    accel_noise = 1.0
    gyro_noise = 0.1
    baro_rate = 25.0
    baro_noise = 0.2
    baro_drift = 0.0
    baro_initial_offset = -0.5
    uwb_rate = 100.0
    uwb_noise = 0.08

    [vehicle]
    rate_time_constant = 0.05
    thrust_time_constant = 0.04
    drag = 0.2
    start_offset = [0.1, -0.2, 0.0]
    """
)

MINIMAL = textwrap.dedent(
    """\
    name = "minimal"

    [path]
    waypoints = [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]

    [[anchors]]
    position = [-3, -3, 0]

    [[anchors]]
    position = [3, -3, 0]

    [[anchors]]
    position = [3, 3, 2]

    [[anchors]]
    position = [-3, 3, 2]
    """
)

# A valid file with one obstacle and a few optional sections, for mutating into malformed ones.
BASE = MINIMAL + textwrap.dedent(
    """\

    [[obstacles]]
    name = "box"
    min = [0.2, 0.2, 0.0]
    max = [0.8, 0.8, 0.5]
    bias_per_m = 0.4
    noise_per_m = 0.15

    [bias]
    mode = "field"
    noise = true

    [sensors]
    uwb_noise = 0.05
    imu_rate = 1000.0

    [vehicle]
    drag = 0.1
    """
)


def write(tmp_path, text, name="case.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_full_file_parses_with_right_shapes_and_values(tmp_path):
    path = write(tmp_path, FULL, "full.toml")
    sc = load_scenario(path)
    assert isinstance(sc, Scenario)
    assert sc.name == "full" and sc.description == "every field given"
    assert sc.source == str(path)
    assert sc.waypoints.shape == (5, 3) and sc.waypoints.dtype == np.float64
    np.testing.assert_array_equal(sc.waypoints[0], [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(sc.waypoints[-1], [-1.0, 2.0, 1.0])
    assert sc.reference_speed == 2.0 and isinstance(sc.reference_speed, float)
    assert sc.n_anchors == 5
    assert sc.anchor_positions.shape == (5, 3) and sc.anchor_positions.dtype == np.float64
    np.testing.assert_array_equal(sc.anchor_positions[4], [0.0, 6.0, 3.0])
    np.testing.assert_array_equal(sc.antenna_offsets, [0.05, 0.0, -0.02, 0.0, 0.0])
    ob = sc.obstacles
    assert len(ob) == 2
    assert ob.names == ("trolley 1", "obstacle 1")
    assert ob.lower.shape == ob.upper.shape == (2, 3)
    np.testing.assert_array_equal(ob.lower[0], [1.0, -3.0, 0.0])
    np.testing.assert_array_equal(ob.upper[1], [-2.5, 3.0, 2.0])
    np.testing.assert_array_equal(ob.bias_per_m, [0.4, 0.0])
    np.testing.assert_array_equal(ob.noise_per_m, [0.15, 0.1])
    assert sc.bias_mode == "mismatch" and sc.bias_noise is False
    assert sc.sensors == SensorConfig(
        imu_rate=400.0, accel_noise=1.0, gyro_noise=0.1, baro_rate=25.0, baro_noise=0.2,
        baro_drift=0.0, baro_initial_offset=-0.5, uwb_rate=100.0, uwb_noise=0.08,
    )
    assert sc.vehicle.rate_time_constant == 0.05
    assert sc.vehicle.thrust_time_constant == 0.04
    assert sc.vehicle.drag == 0.2
    np.testing.assert_array_equal(sc.vehicle.start_offset, [0.1, -0.2, 0.0])


def test_arrays_are_read_only_float64_and_dataclasses_frozen():
    sc = parse_scenario(FULL)
    arrays = [sc.waypoints, sc.anchor_positions, sc.antenna_offsets, sc.obstacles.lower, sc.obstacles.upper,
              sc.obstacles.bias_per_m, sc.obstacles.noise_per_m, sc.vehicle.start_offset]
    for a in arrays:
        assert a.dtype == np.float64
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[...] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.name = "other"
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.sensors.imu_rate = 1.0


def test_defaults_for_minimal_file():
    sc = parse_scenario(MINIMAL)
    assert sc.source == "<string>"
    assert sc.name == "minimal" and sc.description == ""
    assert sc.reference_speed == 1.5
    assert sc.n_anchors == 4
    np.testing.assert_array_equal(sc.antenna_offsets, np.zeros(4))
    assert len(sc.obstacles) == 0
    assert sc.obstacles.lower.shape == (0, 3) and sc.obstacles.upper.shape == (0, 3)
    assert sc.obstacles.bias_per_m.shape == (0,) and sc.obstacles.noise_per_m.shape == (0,)
    assert sc.bias_mode == "field" and sc.bias_noise is True
    s = sc.sensors
    assert (s.imu_rate, s.accel_noise, s.gyro_noise) == (1000.0, 3.4, 0.14)
    assert (s.baro_rate, s.baro_noise, s.baro_drift, s.baro_initial_offset) == (50.0, 0.44, 0.01, 0.3)
    assert (s.uwb_rate, s.uwb_noise) == (200.0, 0.05)
    v = sc.vehicle
    assert (v.rate_time_constant, v.thrust_time_constant, v.drag) == (0.03, 0.03, 0.1)
    np.testing.assert_array_equal(v.start_offset, np.zeros(3))


def test_base_file_is_valid():
    sc = parse_scenario(BASE)
    assert len(sc.obstacles) == 1 and sc.obstacles.names == ("box",)


def _replace(old, new, text=BASE):
    assert old in text, old
    return text.replace(old, new, 1)


def _drop_anchor(text=BASE):
    return _replace("[[anchors]]\nposition = [-3, 3, 2]\n", "", text)


MALFORMED = {
    "not toml": (_replace('name = "minimal"', 'name = "minimal"\n[path\n'), "not valid TOML"),
    "not toml key": (_replace("[bias]\n", "[bias]\nmode \"field\"\n"), "not valid TOML"),
    "missing name": (_replace('name = "minimal"\n', ""), "missing field 'name'"),
    "missing path": (_replace("[path]\nwaypoints = [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]\n", ""),
                     "missing field 'path'"),
    "missing waypoints": (_replace("waypoints = [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]\n",
                                   "reference_speed = 1.0\n"), "missing field 'path.waypoints'"),
    "missing anchors": (MINIMAL.split("[[anchors]]")[0], "missing field 'anchors'"),
    "missing position": (_replace("position = [3, -3, 0]", "antenna_offset = 0.1"),
                         "missing field 'anchors[1].position'"),
    "missing obstacle bias": (_replace("bias_per_m = 0.4\n", ""), "missing field 'obstacles[0].bias_per_m'"),
    "short position": (_replace("position = [3, 3, 2]", "position = [1, 2]"),
                       "anchors[2].position must be a list of 3 numbers, got [1, 2]"),
    "string position": (_replace("position = [3, 3, 2]", 'position = "3, 3, 2"'),
                        "anchors[2].position must be a list of 3 numbers"),
    "string number": (_replace("drag = 0.1", 'drag = "0.1"'), "vehicle.drag must be a number"),
    "bool as number": (_replace("drag = 0.1", "drag = true"), "vehicle.drag must be a number, got true"),
    "bool in vector": (_replace("position = [3, 3, 2]", "position = [3, true, 2]"),
                       "anchors[2].position must be a list of 3 numbers"),
    "bool waypoint": (_replace("[1, 1, 1], [0, 1, 1]]", "[1, 1, 1], [0, false, 1]]"), "path.waypoints[3]"),
    "number as bool": (_replace("noise = true", "noise = 1"), "bias.noise must be true or false"),
    "name not string": (_replace('name = "minimal"', "name = 3"), "name must be a string"),
    "empty name": (_replace('name = "minimal"', 'name = "  "'), "name must not be empty"),
    "sensors not table": (_replace("[sensors]\nuwb_noise = 0.05\nimu_rate = 1000.0\n", "")
                          .replace('name = "minimal"', 'name = "minimal"\nsensors = 3'), "sensors must be a table"),
    "anchors not array of tables": (
        re.sub(r"\[\[anchors\]\]\nposition = \[[^\]]*\]\n", "", BASE)
        .replace('name = "minimal"', 'name = "minimal"\nanchors = [1, 2, 3, 4]'),
        "anchors must be an array of tables"),
    "3 anchors": (_drop_anchor(), "needs at least 4 anchors, got 3"),
    "3 waypoints": (_replace("[[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]", "[[0, 0, 1], [1, 0, 1], [1, 1, 1]]"),
                    "path.waypoints needs at least 4 points, got 3"),
    "waypoints not list": (_replace("[[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]", "3"),
                           "path.waypoints must be a list"),
    "repeated first waypoint": (_replace("[1, 1, 1], [0, 1, 1]]", "[1, 1, 1], [0, 1, 1], [0, 0, 1]]"),
                                "path.waypoints[4] and path.waypoints[0] are the same point"),
    "unknown top key": (_replace('name = "minimal"', 'name = "minimal"\nnmae = "x"'), "unknown key 'nmae'"),
    "unknown sensor key": (_replace("imu_rate = 1000.0", "imu_rat = 1000.0"), "unknown key 'sensors.imu_rat'"),
    "unknown anchor key": (_replace("position = [3, 3, 2]", "position = [3, 3, 2]\noffset = 0.1"),
                           "unknown key 'anchors[2].offset'"),
    "unknown obstacle key": (_replace("bias_per_m = 0.4", "bias_per_m = 0.4\nbias = 0.1"),
                             "unknown key 'obstacles[0].bias'"),
    "unknown path key": (_replace("[path]\n", "[path]\nspeed = 2.0\n"), "unknown key 'path.speed'"),
    "unknown table": (BASE + "\n[controller]\ngain = 1.0\n", "unknown key 'controller'"),
    "min equals max": (_replace("max = [0.8, 0.8, 0.5]", "max = [0.8, 0.2, 0.5]"), "obstacles[0].min must be <"),
    "min above max": (_replace("max = [0.8, 0.8, 0.5]", "max = [0.8, 0.8, -0.5]"), "obstacles[0].min must be <"),
    "unknown bias mode": (_replace('mode = "field"', 'mode = "random"'), "bias.mode must be one of"),
    "nan speed": (_replace("[path]\n", "[path]\nreference_speed = nan\n"), "path.reference_speed must be a finite"),
    "inf waypoint": (_replace("[[0, 0, 1],", "[[0, inf, 1],"), "path.waypoints[0][1] must be a finite"),
    "nan noise": (_replace("uwb_noise = 0.05", "uwb_noise = nan"), "sensors.uwb_noise must be a finite"),
    "zero speed": (_replace("[path]\n", "[path]\nreference_speed = 0\n"), "path.reference_speed must be > 0"),
    "zero rate": (_replace("imu_rate = 1000.0", "imu_rate = 0"), "sensors.imu_rate must be > 0"),
    "negative noise": (_replace("uwb_noise = 0.05", "uwb_noise = -0.05"), "sensors.uwb_noise must be >= 0"),
    "negative bias_per_m": (_replace("bias_per_m = 0.4", "bias_per_m = -0.4"), "obstacles[0].bias_per_m must be >= 0"),
    "negative drag": (_replace("drag = 0.1", "drag = -0.1"), "vehicle.drag must be >= 0"),
    "zero time constant": (_replace("drag = 0.1", "drag = 0.1\nrate_time_constant = 0.0"),
                           "vehicle.rate_time_constant must be > 0"),
    "bad start offset": (_replace("drag = 0.1", "drag = 0.1\nstart_offset = [0, 0]"),
                         "vehicle.start_offset must be a list of 3 numbers"),
    "obstacle name not string": (_replace('name = "box"', "name = 7"), "obstacles[0].name must be a string"),
    "overflowing float": (_replace("drag = 0.1", "drag = 1e400"), "vehicle.drag must be a finite number"),
    # values of the right type that would break the flight
    "zero uwb noise": (_replace("uwb_noise = 0.05", "uwb_noise = 0"), "sensors.uwb_noise is the noise the vehicle's estimator assumes (uwb_std), which must be >= 0.0001 m"),
    "zero baro noise": (_replace("uwb_noise = 0.05", "uwb_noise = 0.05\nbaro_noise = 0"),
                        "sensors.baro_noise is the noise the vehicle's estimator assumes (baro_std), which must be >= 0.0001 m"),
    "anchor far away": (_replace("position = [3, 3, 2]", "position = [3, 1e300, 2]"),
                        "anchors[2].position = [3, 1e+300, 2] is outside the arena"),
    "waypoint 10 km out": (_replace("[[0, 0, 1],", "[[10000, 0, 1],"), "path.waypoints[0] = [10000, 0, 1] is outside"),
    "slow imu": (_replace("imu_rate = 1000.0", "imu_rate = 0.5"), "sensors.imu_rate must be a whole multiple of the 200"),
    "imu not a multiple": (_replace("imu_rate = 1000.0", "imu_rate = 300.0"), "whole multiple"),
    "huge imu rate": (_replace("imu_rate = 1000.0", "imu_rate = 1e7"), "sensors.imu_rate must be a whole multiple"),
    "unknown uwb mode": (_replace("uwb_noise = 0.05", 'uwb_noise = 0.05\nuwb_mode = "tdoa"'),
                         "sensors.uwb_mode must be one of 'twr', 'tdoa2', 'tdoa3', got 'tdoa'"),
    "uwb mode not a string": (_replace("uwb_noise = 0.05", "uwb_noise = 0.05\nuwb_mode = 2"),
                              "sensors.uwb_mode must be one of 'twr', 'tdoa2', 'tdoa3', got 2"),
    "uwb above the control rate": (_replace("uwb_noise = 0.05", "uwb_noise = 0.05\nuwb_rate = 400.0"),
                                   "sensors.uwb_rate must be <= 200 Hz"),
    "crawling speed": (_replace("[path]\n", "[path]\nreference_speed = 1e-6\n"), "would take 4e+06 s"),
    "waypoints 1 mm apart": (_replace("[[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]",
                                      "[[0, 0, 1], [0.001, 0, 1], [0.001, 0.001, 1], [0, 0.001, 1]]"),
                             "would take 0.00267 s"),
    # finite but absurd: a NaN truth, a flight lost in the first period
    "drag 1e300": (_replace("drag = 0.1", "drag = 1e300"), "vehicle.drag must be <= 50 1/s"),
    "antenna offset 1e300": (_replace("position = [3, 3, 2]", "position = [3, 3, 2]\nantenna_offset = 1e300"),
                             "anchors[2].antenna_offset = 1e+300 m is beyond ±5 m"),
    "baro offset 1e300": (_replace("uwb_noise = 0.05", "uwb_noise = 0.05\nbaro_initial_offset = 1e300"),
                          "sensors.baro_initial_offset must be <= 10000 m"),
    "start offset 1e300": (_replace("drag = 0.1", "drag = 0.1\nstart_offset = [1e300, 0, 0]"),
                           "vehicle.start_offset = [1e+300, 0, 0] is outside the arena"),
    "uwb noise 1e300": (_replace("uwb_noise = 0.05", "uwb_noise = 1e300"), "sensors.uwb_noise must be <= 5 m"),
    "17 anchors": (BASE.replace("[[anchors]]", "".join(f"[[anchors]]\nposition = [{k % 5}, {k // 5}, 2]\n"
                                                       for k in range(13)) + "[[anchors]]", 1),
                   "has 17 anchors, more than the protocol's 16"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_file_raises_one_line_error_naming_field(tmp_path, case):
    text, expected = MALFORMED[case]
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"scenario '{path}': ")
    assert expected in message
    # parse_scenario gives the same message with its own source name.
    with pytest.raises(ScenarioError) as info2:
        parse_scenario(text, "foo.toml")
    assert str(info2.value) == message.replace(str(path), "foo.toml")


def test_scenario_error_is_value_error():
    assert issubclass(ScenarioError, ValueError)


def test_toml_error_reports_position():
    with pytest.raises(ScenarioError, match=r"^scenario 'foo.toml': not valid TOML: .*line 3, column") as info:
        parse_scenario('name = "x"\n[path]\nwaypoints [1]\n', "foo.toml")
    assert "\n" not in str(info.value)


@pytest.fixture
def fake_shipped(tmp_path, monkeypatch):
    folder = tmp_path / "scenarios"
    folder.mkdir()
    (folder / "Y.toml").write_text(MINIMAL.replace('"minimal"', '"Y"'), encoding="utf-8")
    (folder / "X.toml").write_text(BASE.replace('"minimal"', '"X"'), encoding="utf-8")
    (folder / "notes.txt").write_text("not a scenario", encoding="utf-8")
    monkeypatch.setattr(scenario_module, "scenarios_dir", lambda: folder)
    return folder


def test_shipped_names_are_sorted_toml_stems(fake_shipped):
    assert shipped_scenarios() == ["X", "Y"]


def test_load_shipped_by_name(fake_shipped):
    sc = load_scenario("X")
    assert sc.name == "X" and len(sc.obstacles) == 1
    assert sc.source == str(fake_shipped / "X.toml")


def test_unknown_shipped_name_lists_shipped_names(fake_shipped):
    with pytest.raises(ScenarioError) as info:
        load_scenario("Z")
    message = str(info.value)
    assert "\n" not in message and "'Z'" in message
    assert "shipped scenarios: X, Y" in message


def test_missing_file_lists_shipped_names(fake_shipped, tmp_path):
    missing = tmp_path / "nowhere" / "missing.toml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(missing))
    message = str(info.value)
    assert "\n" not in message and str(missing) in message and "no such file" in message
    assert "shipped scenarios: X, Y" in message


def test_directory_and_non_utf8_file(tmp_path):
    with pytest.raises(ScenarioError, match="directory"):
        load_scenario(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "\xff\xfe"\n')
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def test_load_by_path_str_and_pathlike(tmp_path):
    path = write(tmp_path, MINIMAL, "mine.toml")
    assert load_scenario(str(path)).name == "minimal"
    assert load_scenario(path).name == "minimal"


def test_shipped_scenarios_listing_is_sorted_list():
    names = shipped_scenarios()
    assert isinstance(names, list) and names == sorted(names)


@pytest.mark.parametrize(
    "name", shipped_scenarios() or [pytest.param(None, marks=pytest.mark.skip(reason="no shipped scenarios yet"))]
)
def test_every_shipped_scenario_loads(name):
    sc = load_scenario(name)
    assert sc.n_anchors >= 4 and sc.waypoints.shape[0] >= 4


def test_readme_example_parses():
    readme = Path(scenario_module.__file__).with_name("README.md").read_text(encoding="utf-8")
    match = re.search(r"### Example\n\n```toml\n(.*?)```", readme, re.S)
    assert match, "sim/README.md lost its example"
    sc = parse_scenario(match.group(1), "sim/README.md")
    assert sc.n_anchors == 4 and len(sc.obstacles) == 1


def test_every_realistic_key_is_documented_in_the_sim_readme():
    """The README's tables of the realistic model list every key the parser takes, with its unit."""
    readme = (Path(scenario_module.__file__).resolve().parent / "README.md").read_text()
    for table, keys in scenario_module.REALISTIC_KEYS.items():
        assert f"`[{table}]`" in readme
        for k in keys:
            assert f"| `{k.name}` | {k.metadata['unit']} |" in readme, k.name
    for key in ("random_per_m", "random_skew", "random_tail", "zero_barometer", "after_lap", "move_by"):
        assert f"| `{key}` |" in readme, key


def test_realistic_scenarios_parse_and_set_their_model():
    a = load_scenario("A-real")
    assert a.sensors.uwb.drop_probability == 0.1 and a.sensors.accel_noise == pytest.approx(0.016 * 1000 ** 0.5)
    assert a.vehicle.zero_barometer and np.any(a.obstacles.random_per_m > 0)
    b = load_scenario("B-real")
    assert b.sensors.uwb.offset_range == (-0.38, -0.22)
    np.testing.assert_array_equal(b.anchor_positions, load_scenario("B").anchor_positions)
    np.testing.assert_array_equal(a.waypoints, load_scenario("A").waypoints)


def test_the_tdoa_setups_are_their_twr_setups_measured_by_tdoa():
    """A-tdoa and B-tdoa: A and B with TDoA2 and TDoA3 and nothing else changed; C-tdoa: 8
    anchors, TDoA3 with the realistic errors; every other set-up two-way, the default."""
    for name, twr, mode in (("A-tdoa", "A", "tdoa2"), ("B-tdoa", "B", "tdoa3")):
        tdoa, base = load_scenario(name), load_scenario(twr)
        assert tdoa.sensors.uwb_mode == mode and tdoa.sensors.tdoa
        assert tdoa.sensors == dataclasses.replace(base.sensors, uwb_mode=mode)
        np.testing.assert_array_equal(tdoa.anchor_positions, base.anchor_positions)
        np.testing.assert_array_equal(tdoa.waypoints, base.waypoints)
        np.testing.assert_array_equal(tdoa.obstacles.lower, base.obstacles.lower)
    c = load_scenario("C-tdoa")
    assert c.sensors.uwb_mode == "tdoa3" and c.n_anchors == 8 and c.sensors.uwb.drop_probability > 0
    assert sorted(np.round(c.anchor_positions[:, 2]).tolist()) == [0.0] * 4 + [3.0] * 4
    for name in shipped_scenarios():
        assert load_scenario(name).sensors.tdoa == name.endswith("-tdoa"), name
    assert parse_scenario(BASE).sensors.uwb_mode == "twr"

"""`uwb-ibe tune`: the noise settings learned from a recorded flight, against the simulator's own
noise, an independent unscented likelihood, the vehicle runner's estimate and the tuning reader;
and the noise profiles in profiles/."""

import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from uwb_ibe.onboard.estimator import EstimatorConfig, OnlineEstimator
from uwb_ibe.onboard.runner import VehicleRunner
from uwb_ibe.onboard.sources import RecordedSource, read_recorded_flight
from uwb_ibe.protocol.frameworks import FRAMEWORKS, FRAMEWORK_NAMES, OFFBOARD
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.protocol.tuning import MapTuning, parse_tuning
from uwb_ibe.sim.scenario import parse_scenario
from uwb_ibe.sim.sensor_errors import los_noise_std
from uwb_ibe.cli import main
from uwb_ibe.flight import fly
from uwb_ibe.protocol.tuning import HARDWARE_KEYS, VEHICLE_FILTER_KEYS
from uwb_ibe.onboard_replay import check_tuning, estimator_config_from_hello, replay_flight
from uwb_ibe.tune import TUNED_KEYS, RecordedSteps, innovation_likelihood, tune_flight, write_tuning_file
from uwb_ibe.tuning_files import tuning_overrides

PROFILES = Path(__file__).resolve().parent.parent / "profiles"

# A short loop (~7.5 s a lap) with no obstacles: every range is line of sight, and the noise the
# simulator adds is exactly the one given here (no offsets, no barometer offset or drift).
LOS_SCENARIO = """
name = "los"
description = "six anchors, no obstacles: line-of-sight ranges only"
[path]
reference_speed = 1.5
waypoints = [[2.0, 0.0, 1.5], [0.0, 1.5, 1.8], [-2.0, 0.0, 1.5], [0.0, -1.5, 1.2]]
[[anchors]]
position = [-4.5, -4.5, 0.4]
[[anchors]]
position = [4.5, -4.5, 2.6]
[[anchors]]
position = [4.5, 4.5, 0.4]
[[anchors]]
position = [-4.5, 4.5, 2.6]
[[anchors]]
position = [0.0, -4.8, 0.4]
[[anchors]]
position = [4.8, 0.0, 2.8]
[bias]
mode = "field"
[sensors]
accel_noise = 0.5
gyro_noise = 0.05
baro_noise = 0.2
baro_initial_offset = 0.0
baro_drift = 0.0
uwb_noise = 0.05
uwb_rate = 30.0
"""
WRONG_START = {"uwb_std": 0.25, "accel_std": 2.5}  # 5× the simulator's


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 4-lap base flight of LOS_SCENARIO (seed 0), its logs saved; and the scenario."""
    d = tmp_path_factory.mktemp("rec")
    scenario = parse_scenario(LOS_SCENARIO)
    fly(scenario, "base", 4, 0, save_logs=d)
    return d, scenario


@pytest.fixture(scope="module")
def tuned(recording):
    """tune on laps 1–2 from 5× too large uwb_std and accel_std."""
    d, _ = recording
    return tune_flight(d, laps=2, start=WRONG_START, max_evals=120)


@pytest.mark.slow
def test_tuned_settings_move_to_the_simulators_noise(recording, tuned):
    """From 5× too large, uwb_std lands within a factor of 1.5 of the simulator's LOS noise and
    accel_std nearer its truth than it started; the settings that started right stay near it."""
    _, scenario = recording
    s = scenario.sensors
    truth = {"uwb_std": los_noise_std(s), "accel_std": s.accel_noise, "gyro_std": s.gyro_noise, "baro_std": s.baro_noise}
    after = tuned.after
    assert tuned.before == {**{k: pytest.approx(v) for k, v in truth.items()}, **WRONG_START}
    assert 1 / 1.5 < after["uwb_std"] / truth["uwb_std"] < 1.5, after
    assert abs(math.log(after["accel_std"] / truth["accel_std"])) < abs(math.log(5.0)), after
    assert 1 / 1.5 < after["baro_std"] / truth["baro_std"] < 1.5, after
    assert 1 / 2 < after["gyro_std"] / truth["gyro_std"] < 2, after


def test_later_laps_fit_better_and_the_filter_becomes_consistent(tuned):
    """On laps 3–4 (not fitted) the innovation log-likelihood per range rises, and the ranges'
    mean normalised innovation squared ν²/S — 1 for a filter whose S is right, whatever the
    likelihood says — moves from far below 1 (S 25× too large) to within 25 % of it."""
    s = tuned.summary
    assert [row["lap"] for row in tuned.later] == [3, 4]
    assert s["range_ll_after"] > s["range_ll_before"] + 0.5, s
    assert all(row["range_ll_after"] > row["range_ll_before"] for row in tuned.later)
    assert s["range_nis_before"] < 0.2 and 0.75 < s["range_nis_after"] < 1.25, s
    assert s["median_p_after"] <= s["median_p_before"], s


def test_tuned_point_is_a_maximum_of_the_fitted_likelihood(recording, tuned):
    """Brute force around the optimiser's answer: no setting 10 % up or down raises the fitted
    laps' log-likelihood by more than 1 (of some 2500)."""
    d, _ = recording
    steps = RecordedSteps(*read_recorded_flight(d))

    def total(settings):
        ll = innovation_likelihood(steps, settings, 2)
        return float(ll["range_ll"].sum() + ll["baro_ll"].sum())

    best = total(tuned.after)
    assert best > total(tuned.before) + 100
    for k in TUNED_KEYS:
        for factor in (0.9, 1.1):
            assert total({**tuned.after, k: tuned.after[k] * factor}) < best + 1.0, (k, factor)


class _ReferenceUkf(OnlineEstimator):
    """The online estimator that sums log N(ν; 0, S) with S from all 2n sigma points of the full
    state computed here (numpy's Cholesky, no shortcut), before each update."""

    ll = 0.0
    n = 0

    def update_range(self, anchor, z):
        n = self.P.shape[0]
        L = np.linalg.cholesky(n * self.P)
        pts = np.concatenate([self.p + L[:3].T, self.p - L[:3].T])  # the 2n sigma points' positions
        y = np.linalg.norm(self.anchors[anchor] - pts, axis=1)
        s = np.mean((y - y.mean()) ** 2) + self.config.uwb_std ** 2
        self.ll += -0.5 * (math.log(2 * math.pi * s) + (z - y.mean()) ** 2 / s)
        self.n += 1
        return super().update_range(anchor, z)

    def update_baro(self, altitude):
        s = self.P[2, 2] + self.config.baro_std ** 2
        nu = altitude - self.baro_offset - self.p[2]
        self.ll += -0.5 * (math.log(2 * math.pi * s) + nu * nu / s)
        self.n += 1
        super().update_baro(altitude)


def test_likelihood_is_the_replays_estimator_scored_independently(recording):
    """innovation_likelihood runs the estimator the vehicle runner runs in `onboard replay` (the
    same final estimate) and sums the same log-likelihood as a plain 2n-sigma-point UKF."""
    d, _ = recording
    hello, logs = read_recorded_flight(d)
    settings = {"accel_std": 1.3, "gyro_std": 0.08, "uwb_std": 0.07, "baro_std": 0.3}
    ours = innovation_likelihood(RecordedSteps(hello, logs), settings)
    config = estimator_config_from_hello({**hello, "tuning": {**hello["tuning"], **settings}}, logs)
    path = ReferencePath(np.asarray(hello["waypoints"]))
    est = _ReferenceUkf(path, np.asarray(hello["anchors"]), config, position=np.asarray(logs[0]["est_position"][0]))
    est.baro_offset = float(logs[0]["baro_offset"])
    VehicleRunner(path, est, control_period=0.005).run(RecordedSource(logs), 10 ** 9)
    np.testing.assert_allclose(ours["position"], est.p, rtol=0, atol=1e-9)
    assert int(ours["range_n"].sum() + ours["baro_n"].sum()) == est.n
    assert float(ours["range_ll"].sum() + ours["baro_ll"].sum()) == pytest.approx(est.ll, rel=1e-9)


def test_the_written_file_round_trips_through_the_tuning_reader(recording, tuned, tmp_path):
    d, _ = recording
    f = tmp_path / "tuned.toml"
    write_tuning_file(f, tuned)
    text = f.read_text(encoding="utf-8")
    assert text.startswith("# uwb-ibe tune") and "laps 1–2" in text
    read = tuning_overrides(f, ())
    assert set(read) == set(TUNED_KEYS)
    for k in TUNED_KEYS:
        assert read[k] == pytest.approx(tuned.after[k], rel=1e-5)
    for fw in ("base", "ribe", "ibe"):
        assert check_tuning(fw, read) == read
    # the replay with the file is the tune's "after"
    rows = replay_flight(d, "base", tuning=read)["iterations"]
    assert [r["median_p"] for r in rows[2:]] == pytest.approx([row["median_p_after"] for row in tuned.later], rel=1e-4)


@pytest.mark.slow
def test_cli_tune_writes_the_file_and_rejects_what_it_cannot_tune(recording, tmp_path):
    d, _ = recording
    out = tmp_path / "sub" / "t.toml"
    res = CliRunner().invoke(main, ["tune", str(d), "--fit", "uwb_std", "--set", "uwb_std=0.25", "--max-evals", "25",
                                    "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "| uwb_std | m | 0.25 |" in res.output and "(not fitted)" in res.output and f"wrote {out}" in res.output
    read = tuning_overrides(out, ())
    assert 0.035 < read["uwb_std"] < 0.075 and read["accel_std"] == pytest.approx(0.5, rel=1e-5)
    (tmp_path / "empty").mkdir()
    cases = [([str(tmp_path / "empty")], "no lap_NNNN.msgpack"),
             ([str(tmp_path / "missing")], "not a directory"),
             ([str(d), "--laps", "4"], "needs at least 5"),
             ([str(d), "--set", "knot_spacing=0.3"], "tuning.knot_spacing is not a noise setting"),
             ([str(d), "--set", "uwb_std=-1"], "tuning.uwb_std must be >= 0.0001 m")]
    for args, needle in cases:
        res = CliRunner().invoke(main, ["tune", *args, "--out", str(tmp_path / "x.toml")])
        assert res.exit_code != 0 and needle in res.output, (args, res.output)
        assert len(res.output.strip().splitlines()) == 1, res.output
        assert not (tmp_path / "x.toml").exists()


# ------------------------------------------------------------------ profiles/


def _profiles():
    files = sorted(PROFILES.glob("*.toml"))
    assert {f.name for f in files} >= {"thesis.toml", "small-quadcopter.toml"}
    return files


def test_profiles_hold_the_documented_values():
    thesis = tuning_overrides(PROFILES / "thesis.toml", ())
    d, c = MapTuning(), EstimatorConfig()
    assert thesis == {"accel_std": d.accel_std, "gyro_std": d.gyro_std, "uwb_std": d.uwb_std, "baro_std": d.baro_std}
    assert thesis == {"accel_std": c.accel_std, "gyro_std": c.gyro_std, "uwb_std": c.uwb_std,
                      "baro_std": c.baro_std}
    small = tuning_overrides(PROFILES / "small-quadcopter.toml", ())
    assert (small["accel_std"], small["gyro_std"]) == (0.5, 0.05)  # a real Crazyflie-class flight's calibration
    readme = (PROFILES / "README.md").read_text(encoding="utf-8")
    for f in _profiles():
        assert f"`{f.name}`" in readme
        for k, v in tuning_overrides(f, ()).items():
            assert f"`{k}`" in readme and f"{v:g}" in readme, (f.name, k)


@pytest.mark.slow
def test_every_profile_is_taken_by_every_framework(recording, tmp_path):
    """Each profile is accepted by onboard replay's tuning check for every framework it replays,
    by the MAP frameworks' tuning class (offboard replay --tuning), and runs on the CLI both ways."""
    d, _ = recording
    replayable = [n for n in FRAMEWORK_NAMES if FRAMEWORKS[n].ground_truth != "bias"]
    map_frameworks = [n for n in FRAMEWORK_NAMES if FRAMEWORKS[n].runs == OFFBOARD
                      and FRAMEWORKS[n].tuning is not None and issubclass(FRAMEWORKS[n].tuning, MapTuning)]
    assert {"ribe", "ribe-var", "ribe-const", "ibe"} <= set(map_frameworks)
    for f in _profiles():
        values = tuning_overrides(f, ())
        shared = {k: v for k, v in values.items() if k not in VEHICLE_FILTER_KEYS and k not in HARDWARE_KEYS}
        assert set(shared) == set(TUNED_KEYS), f.name
        hardware = {k: v for k, v in values.items() if k in HARDWARE_KEYS}
        ribe = parse_tuning(FRAMEWORKS["ribe"].tuning, {**shared, **hardware})   # ribe takes them,
        assert all(getattr(ribe, k) == v for k, v in hardware.items())
        parse_tuning(FRAMEWORKS["mc"].tuning, hardware)                         # the others ignore them
        for fw in replayable:
            assert check_tuning(fw, values) == values
        for fw in map_frameworks:
            parsed = parse_tuning(FRAMEWORKS[fw].tuning, shared)
            assert all(getattr(parsed, k) == v for k, v in shared.items())
        res = CliRunner().invoke(main, ["onboard", "replay", str(d), "--framework", "base", "--tuning", str(f),
                                        "--out", str(tmp_path / f.stem / "on"), "--quiet"])
        assert res.exit_code == 0, res.output
    f = PROFILES / "small-quadcopter.toml"
    res = CliRunner().invoke(main, ["offboard", "replay", str(d / "lap_0001.msgpack"), "--framework", "ribe",
                                    "--tuning", str(f), "--out", str(tmp_path / "off")])
    assert res.exit_code == 0 and "1 laps" in res.output, res.output

"""`uwb-ibe onboard replay`: the vehicle runner re-estimating a recorded flight lap by lap with the
θ the offboard pipeline learns, against the flight itself and the server route."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from uwb_ibe.onboard.link import LinkClient
from uwb_ibe.onboard.sources import read_recorded_flight
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.cli import main
from uwb_ibe.compare import local_server
from uwb_ibe.flight import fly
from uwb_ibe.onboard_replay import replay_flight, replay_hello


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 10-lap base flight on A-real, seed 0, its logs saved (and its own metrics)."""
    d = tmp_path_factory.mktemp("rec")
    flight = fly(load_scenario("A-real"), "base", 10, 0, save_logs=d)
    return d, flight


@pytest.mark.slow
def test_replaying_base_reproduces_the_flight(recording):
    """Same sensors, same estimator: every lap's boundaries and range count; the position error of
    lap 1 to 5 mm (the replay starts from the recording's first estimate, one period late, with
    the initial covariance again) and, once that start is forgotten, of laps 3–10 to 10 µm."""
    d, flight = recording
    doc = replay_flight(d, "base")
    assert [r["n_range"] for r in doc["iterations"]] == [r["n_range"] for r in flight.iterations]
    np.testing.assert_allclose([r["mae_p"] for r in doc["iterations"]], [r["mae_p"] for r in flight.iterations],
                               atol=5e-3)
    np.testing.assert_allclose([r["mae_p"] for r in doc["iterations"][2:]], [r["mae_p"] for r in flight.iterations[2:]],
                               rtol=0, atol=1e-5)


@pytest.mark.slow
def test_ribe_replay_beats_base_on_the_recording(recording):
    """On a recorded A-real flight: laps 3–10 median position error of
    the ribe replay below the base replay's."""
    d, _ = recording
    medians = {fw: np.median([r["median_p"] for r in replay_flight(d, fw)["iterations"][2:10]]) for fw in ("base", "ribe")}
    assert medians["ribe"] < medians["base"], medians


@pytest.mark.slow
def test_in_process_and_server_routes_learn_the_same(tmp_path):
    sc = load_scenario("A-real")
    fly(sc, "base", 3, 1, save_logs=tmp_path)
    local = replay_flight(tmp_path, "ribe")
    hello, _ = read_recorded_flight(tmp_path)
    with local_server() as endpoint:
        link = LinkClient(endpoint, "replay-ribe", replay_hello(hello, "ribe"), timeout_s=60.0)
        try:
            remote = replay_flight(tmp_path, "ribe", link=link)
        finally:
            link.close()
    statuses = [r["offboard"]["status"] for r in remote["iterations"]]
    assert statuses == [r["offboard"]["status"] for r in local["iterations"]]
    # the recording's three laps learn; a replayed estimate may cross the lap line again in the
    # recording's last period: that partial lap has no ranges, is not completed and is kept
    assert statuses[:3] == ["updated"] * 3
    assert all(r.get("completed") is False and r["n_range"] == 0 for r in remote["iterations"][3:])
    np.testing.assert_allclose([r["mae_p"] for r in remote["iterations"]], [r["mae_p"] for r in local["iterations"]],
                               rtol=0, atol=1e-9)
    # the document's final θ is the one the session sent last, as the vehicle applied it
    from uwb_ibe.offboard.session import Session
    from uwb_ibe.onboard_replay import InProcessLink

    session = Session("replay", replay_hello(hello, "ribe"))
    own = replay_flight(tmp_path, "ribe", link=InProcessLink(session))
    for key in ("theta_mean", "theta_var"):
        np.testing.assert_array_equal(own["final_theta"][key], getattr(session.profiles, key))
        np.testing.assert_allclose(remote["final_theta"][key], own["final_theta"][key], rtol=0, atol=1e-9)
    assert own["final_theta"]["n_basis"] == session.profiles.parametrization.n_basis
    assert "final_theta" not in replay_flight(tmp_path, "base")


def test_cli_replay_writes_metrics_and_rejects_what_it_cannot_do(recording, tmp_path):
    d, _ = recording
    res = CliRunner().invoke(main, ["onboard", "replay", str(d), "--framework", "mc", "--out", str(tmp_path / "o"), "--quiet"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert doc["schema"] == "uwb-ibe/replay/1" and len(doc["iterations"]) == 10 and "median_p" in doc["iterations"][3]
    bad = CliRunner().invoke(main, ["onboard", "replay", str(tmp_path), "--out", str(tmp_path / "p")])
    assert bad.exit_code != 0 and "no lap_NNNN.msgpack" in bad.output and not (tmp_path / "p").exists()
    oracle = CliRunner().invoke(main, ["onboard", "replay", str(d), "--framework", "oracle"])
    assert oracle.exit_code != 0 and "is not one of" in oracle.output


@pytest.mark.slow
def test_tuning_overrides_reach_the_estimator_and_bad_keys_are_refused(recording, tmp_path):
    """--set accel_std=… replays as a recording whose hello says so, and the gyro-bias keys reach
    the estimator too; unknown or out-of-range keys get one line naming the key."""
    import shutil

    from uwb_ibe.protocol.logfiles import read_message, write_message

    d, _ = recording
    edited = tmp_path / "edited"
    shutil.copytree(d, edited)
    hello = read_message(edited / "hello.msgpack", "hello")["body"]
    hello["tuning"]["accel_std"] = 0.3
    write_message(edited / "hello.msgpack", "hello", hello)
    by_option = replay_flight(d, "base", tuning={"accel_std": 0.3})["iterations"]
    by_file = replay_flight(edited, "base")["iterations"]
    default = replay_flight(d, "base")["iterations"]
    assert [r["mae_p"] for r in by_option] == [r["mae_p"] for r in by_file]
    assert abs(by_option[4]["mae_p"] - default[4]["mae_p"]) > 1e-4
    # the gyro-bias state: the recording's own (the simulator's A-real values) against none
    assert hello["tuning"]["gyro_bias_std"] > 0
    nine = replay_flight(d, "base", tuning={"gyro_bias_std": 0.0, "gyro_bias_walk": 0.0})["iterations"]
    assert abs(nine[4]["mae_p"] - default[4]["mae_p"]) > 1e-4
    for setting, needle in (("knot_spacing=0.3", "tuning.knot_spacing is not a key of base"),
                            ("accel_std=-1", "tuning.accel_std must be >= 0.0001 m/s^2"), ("accel_std=x", "must be a number"),
                            ("gyro_bias_std=-1", "tuning.gyro_bias_std must be >= 0 rad/s")):
        res = CliRunner().invoke(main, ["onboard", "replay", str(d), "--framework", "base", "--set", setting,
                                        "--out", str(tmp_path / "o")])
        assert res.exit_code != 0 and needle in res.output and not (tmp_path / "o").exists(), res.output


def _damaged_copy(src, dst, damage):
    import shutil

    shutil.copytree(src, dst)
    damage(dst)
    return dst


def _drop_lap_2(d):
    (d / "lap_0002.msgpack").unlink()


def _laps_3_and_5_swapped(d):
    (d / "lap_0003.msgpack").rename(d / "tmp")
    (d / "lap_0005.msgpack").rename(d / "lap_0003.msgpack")
    (d / "tmp").rename(d / "lap_0005.msgpack")


def _cut_groundtruth(d):
    data = (d / "groundtruth.npz").read_bytes()
    (d / "groundtruth.npz").write_bytes(data[: len(data) // 2])


def _nan_groundtruth(d):
    with np.load(d / "groundtruth.npz") as gt:
        arrays = {k: gt[k] for k in gt.files}
    arrays["position"][5, 1] = np.nan
    np.savez(d / "groundtruth.npz", **arrays)


@pytest.mark.parametrize("damage, needle", [
    (_drop_lap_2, "lap_0002.msgpack is missing"),
    (_laps_3_and_5_swapped, "holds lap 5, its name says lap 3"),
    (_cut_groundtruth, "not a ground-truth file of an import"),
    (_nan_groundtruth, "holds values that are not finite"),
])
def test_a_damaged_recording_is_refused_with_one_line_and_no_metrics(recording, tmp_path, damage, needle):
    """A recording with a lap missing in the middle, a lap file holding another lap, or a side
    ground-truth file that is cut or holds a NaN: `onboard replay` says so in one line and writes
    no metrics (not "diverged", not a replay against a wrong truth)."""
    d, _ = recording
    src = tmp_path / "src"
    _damaged_copy(d, src, lambda x: None)
    if damage in (_cut_groundtruth, _nan_groundtruth):   # the side file an import writes
        from uwb_ibe.onboard_replay import GROUNDTRUTH_FILE

        hello, laps = read_recorded_flight(src)
        cat = lambda k: np.concatenate([lap[k] for lap in laps])  # noqa: E731
        np.savez(src / GROUNDTRUTH_FILE, time=cat("est_time"), position=cat("true_position"),
                 velocity=cat("true_velocity"), quaternion=cat("true_quaternion"), attitude=True)
        from uwb_ibe.protocol.logfiles import LapLogWriter

        writer = LapLogWriter(src)
        for lap in laps:
            writer.lap({k: v for k, v in lap.items() if not k.startswith("true_")})
    damage(src)
    res = CliRunner().invoke(main, ["onboard", "replay", str(src), "--framework", "base", "--out", str(tmp_path / "o"),
                                    "--quiet"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code != 0 and len(lines) == 1 and needle in lines[0], res.output
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_a_recorded_update_of_another_lap_is_refused(tmp_path):
    """RecordedLink: update_0002.msgpack holding lap 3's update is refused naming the file, not
    applied after lap 2."""
    from uwb_ibe.onboard.sources import RecordedLink
    from uwb_ibe.protocol.logfiles import LapLogWriter
    from tests.protocol_examples import examples

    LapLogWriter(tmp_path).update({**examples()["bias_update"]["body"], "iteration": 3})
    (tmp_path / "update_0003.msgpack").rename(tmp_path / "update_0002.msgpack")
    with pytest.raises(ValueError, match="holds the update of lap 3, its name says lap 2"):
        RecordedLink(tmp_path).end_of_lap(2, {}, 0.0)
    assert RecordedLink(tmp_path).end_of_lap(1, {}, 0.0) is None


def test_a_tdoa_recording_replays_with_a_tdoa_framework_and_refuses_another_in_one_line(tmp_path):
    """A simulated TDOA flight's logs (A-tdoa): base replays them as it flew them (per-lap MAE p
    within 0.1 %: the replay starts from the first recorded estimate, one period late), the SBE — which flies no differences — is refused in one line naming TDOA."""
    run = fly(load_scenario("A-tdoa"), "base", 2, 1, save_logs=tmp_path / "logs")
    doc = replay_flight(tmp_path / "logs", "base")
    np.testing.assert_allclose([r["mae_p"] for r in doc["iterations"]][:2],
                               [r["mae_p"] for r in run.iterations][:2], rtol=1e-3)
    res = CliRunner().invoke(main, ["onboard", "replay", str(tmp_path / "logs"), "--framework", "sbe",
                                    "--out", str(tmp_path / "out")])
    assert res.exit_code != 0 and "TDOA" in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1
    from uwb_ibe.calibrate import recorded_flight_report

    with pytest.raises(ValueError, match="TDOA"):   # its statistics are of two-way ranges
        recorded_flight_report(tmp_path / "logs")


def test_the_noise_of_a_simulated_difference_is_two_anchors_noise():
    """A TDOA row carries each anchor's white noise (sim/world.py): the vehicle's and the hello's
    σ of a difference is √2 times the two-way set-up's σ of a range."""
    import math

    from uwb_ibe.flight import estimator_config_for, hello_body

    twr, tdoa = load_scenario("A"), load_scenario("A-tdoa")
    assert estimator_config_for(tdoa).uwb_std == pytest.approx(math.sqrt(2.0) * estimator_config_for(twr).uwb_std)
    assert hello_body(tdoa, "ribe")["tuning"]["uwb_std"] == pytest.approx(estimator_config_for(tdoa).uwb_std)

"""RIBE end to end: replay of real-like logs, the link, bad laps."""
import threading
from dataclasses import asdict, fields

import numpy as np
import pytest

from uwb_ibe.offboard.lap_map import positions_at
from uwb_ibe.offboard.replay import replay
from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.offboard.session import Session
from uwb_ibe.onboard.link import LinkClient
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body


@pytest.fixture(scope="module")
def laps():
    sc = load_scenario("A")
    res = fly(sc, "base", 2, seed=7, keep_logs=True)
    return sc, res.logs


def _lap_body(log, j):
    return {"iteration": j, "baro_offset": 0.0, **{k: v.copy() for k, v in log.items()}}


def test_replay_of_a_real_like_log(laps, tmp_path):
    """No ground truth, an anchor removed (6 anchors, so N_rel = 4), IMU at 500 Hz, ranges shuffled
    and 10 % of them dropped at random (subsequences then repeat anchors): the pipeline must still
    converge and beat the onboard estimate. (With fewer anchors the classifier has less
    redundancy; removing a line-of-sight anchor instead — 5 — leaves three obstructed anchors of
    six, and lap 1's MAP is then no better than the onboard estimate: 10 cm median. That case is
    reported in offboard/README.md, not hidden here.)"""
    from uwb_ibe.protocol.codec import encode
    from uwb_ibe.protocol.messages import make_message

    sc, logs = laps
    rng = np.random.default_rng(0)
    files, truths = [], []
    keep_anchors = np.array([0, 1, 2, 3, 5, 6])  # anchor 4 is gone; indices are relabelled
    relabel = -np.ones(7, int)
    relabel[keep_anchors] = np.arange(6)
    for j, log in enumerate(logs, 1):
        body = _lap_body(log, j)
        truths.append((body.pop("true_position"), body["est_time"].copy()))
        for k in ("true_velocity", "true_quaternion", "range_los"):
            body.pop(k)
        sel = (relabel[body["range_anchor"]] >= 0) & (rng.random(body["range"].size) > 0.1)
        order = rng.permutation(np.flatnonzero(sel))
        body["range_time"] = body["range_time"][order]
        body["range_anchor"] = relabel[body["range_anchor"][order]].astype(np.int32)
        body["range"] = body["range"][order]
        for k in ("imu_time", "accel", "gyro"):
            body[k] = body[k][::2]
        path = tmp_path / f"lap_{j:04d}.msgpack"
        path.write_bytes(encode(make_message("iteration_log", "real", j, body)))
        files.append(path)
    hello = hello_body(sc, "ribe")
    hello["anchors"] = hello["anchors"][keep_anchors]
    out = tmp_path / "out"
    summaries = replay(hello, files, out)
    assert [s["status"] for s in summaries] == ["updated", "updated"]
    for j, (true_p, t) in enumerate(truths, 1):
        traj = np.load(out / f"trajectory_{j:04d}.npz")
        err = np.linalg.norm(traj["position"] - true_p, axis=1)
        onboard = np.linalg.norm(logs[j - 1]["est_position"] - true_p, axis=1)
        assert np.median(err) < 0.12 and np.median(err) < 0.8 * np.median(onboard), (np.median(err), np.median(onboard))
        theta = np.load(out / f"theta_{j:04d}.npz")
        assert theta["theta_mean"].shape == (6, 50) and np.all(np.isfinite(theta["theta_mean"]))
        errs = np.load(out / f"range_errors_{j:04d}.npz")
        assert errs["error"].size == errs["eta"].size == errs["reliable"].size
        assert summaries[j - 1]["diagnostics"]["map_converged"] is True


def test_map_trajectory_accuracy_on_a_simulated_lap(laps):
    sc, logs = laps
    session = Session("v", hello_body(sc, "ribe"))
    for j, log in enumerate(logs, 1):
        upd = session.process(_lap_body(log, j))
        d = upd["diagnostics"]
        assert upd["status"] == "updated"
        assert d["map_position_error_median"] < 0.05
        assert d["reliable_precision"] >= 0.95
        # the MAP improves on the onboard estimate at the range times
        p_onboard = positions_at(log["range_time"], log["est_time"], log["est_position"])
        p_true = positions_at(log["range_time"], log["est_time"], log["true_position"])
        assert d["map_position_error_median"] < np.median(np.linalg.norm(p_onboard - p_true, axis=1))


@pytest.mark.parametrize("spoil, needle", [
    (lambda b: b.update({k: b[k][b["range_anchor"] != 3] for k in ("range_time", "range", "range_los", "range_anchor")}),
     "sent no range"),
    (lambda b: b.update({k: b[k][(b["range_time"] < b["range_time"][0] + 3) | (b["range_time"] > b["range_time"][0] + 5)]
                         for k in ("range_anchor", "range", "range_los", "range_time")}), "gap of"),
])
def test_bad_laps_keep_theta(laps, spoil, needle):
    sc, logs = laps
    session = Session("v", hello_body(sc, "ribe"))
    first = session.process(_lap_body(logs[0], 1))
    body = _lap_body(logs[1], 2)
    spoil(body)
    upd = session.process(body)
    assert upd["status"] == "kept" and needle in upd["reason"]
    assert np.array_equal(upd["theta_mean"], first["theta_mean"])


def test_map_that_does_not_converge_keeps_theta(laps):
    sc, logs = laps
    hello = hello_body(sc, "ribe")
    session = Session("v", hello)
    import uwb_ibe.offboard.frameworks as fw

    original = fw.ribe_pipeline
    upd = None
    try:
        from uwb_ibe.offboard import spline_map

        real = spline_map.solve_map

        def one_iteration(*args, **kwargs):
            kwargs["max_iterations"] = 1
            kwargs["tolerance"] = 0.0
            return real(*args, **kwargs)

        spline_map.solve_map = one_iteration
        upd = session.process(_lap_body(logs[0], 1))
    finally:
        spline_map.solve_map = real
        fw.ribe_pipeline = original
    assert upd["status"] == "kept" and "did not converge" in upd["reason"]


def test_ribe_over_the_link_learns():
    """Two laps of RIBE against a real server: lap 2 flies with θ(1) and beats the base case."""
    sc = load_scenario("A")
    srv = OffboardServer("tcp://127.0.0.1:*")
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    th.start()
    try:
        link = LinkClient(srv.endpoint, "ribe-test", hello_body(sc, "ribe"), timeout_s=60)
        res = fly(sc, "ribe", 2, seed=4, link=link)
        link.close()
    finally:
        stop.set()
        th.join(5)
        srv.close()
    base = fly(sc, "base", 2, seed=4)
    rows = res.iterations
    assert rows[0]["offboard"]["status"] == "updated" and not rows[0].get("degraded")
    assert rows[0]["offboard"]["reliable_precision"] > 0.9
    assert rows[1]["mae_p"] < 0.7 * base.iterations[1]["mae_p"]


# ---------------------------------------------------------------- ribe-thesis: chapter 6 as written
def test_ribe_thesis_is_the_classifier_then_one_least_squares_map(laps):
    """ribe-thesis composed by hand from the primitives, lap by lap: the classifier (6-2)–(6-6) on
    the raw ranges with the session's barometer offset and no motion compensation, every range it
    picks reliable (no vote, no refinement); one least-squares MAP (6-9) on those ranges, no
    attitude prior, the antenna offsets free and started at zero; the errors (2-2) of every range
    from its trajectory; the RLS filter fed all of them (no held-out share). θ and o_bar equal."""
    from uwb_ibe.offboard.classifier import classify_reliable, subsequence_mid_times
    from uwb_ibe.offboard.lap_map import MAP_MAX_ITERATIONS, range_errors
    from uwb_ibe.offboard.rls import BiasProfileFilter
    from uwb_ibe.offboard.map_problem import MapProblem
    from uwb_ibe.offboard.spline_map import average_imu, solve_map

    sc, logs = laps
    hello = hello_body(sc, "ribe-thesis")
    session = Session("v", hello)
    tun = session.tuning
    rls = None
    for j, log in enumerate(logs, 1):
        baro_offset = session.baro_offset if j > 1 else float(
            np.mean(log["baro_altitude"] - np.interp(log["baro_time"], log["est_time"], log["est_position"][:, 2])))
        upd = session.process(_lap_body(log, j))
        assert upd["status"] == "updated"
        mid = subsequence_mid_times(log["range_time"], 7)
        cls = classify_reliable(log["range_time"], log["range_anchor"], log["range"], sc.anchor_positions, 5,
                                baro_time=log["baro_time"], baro_altitude=log["baro_altitude"],
                                baro_offset=baro_offset, uwb_std=0.05, baro_std=0.44,
                                initial_position=positions_at(mid, log["est_time"], log["est_position"]))
        rel = cls.reliable
        assert np.array_equal(session.last_errors.reliable, rel)
        problem = MapProblem(*average_imu(log["imu_time"], log["accel"], log["gyro"], 0.02),
                             log["range_time"][rel], log["range_anchor"][rel], log["range"][rel], log["baro_time"],
                             log["baro_altitude"], sc.anchor_positions, accel_std=3.4, gyro_std=0.14, uwb_std=0.05,
                             baro_std=0.44)
        result = solve_map(problem, log["est_position"], log["est_quaternion"], log["est_time"],
                           baro_offset=baro_offset, knot_spacing=0.5, max_iterations=MAP_MAX_ITERATIONS)
        assert result.converged
        p = result.position(log["range_time"])
        np.testing.assert_allclose(session.last_errors.trajectory.position(log["range_time"]), p, rtol=0, atol=1e-12)
        e = range_errors(sc.anchor_positions, log["range_anchor"], log["range"], p)
        if rls is None:
            n_sub = int(np.median(np.bincount(log["range_anchor"], minlength=7)))
            rls = BiasProfileFilter(session.parametrization, 7, forgetting=tun.forgetting,
                                    prior_variance=tun.prior_variance, n_prior_samples=n_sub)
        prof = rls.update(log["range_anchor"], session.path.closest(p).eta, e)
        np.testing.assert_allclose(upd["theta_mean"], prof.theta_mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(upd["theta_var"], prof.theta_var, rtol=0, atol=1e-9)
        assert upd["baro_offset"] == pytest.approx(result.baro_offset, abs=1e-12)


def test_ribe_with_every_addition_off_is_ribe_thesis(laps):
    """Each addition of ribe has an "off" value that is the thesis's method: ribe with all of them
    off gives ribe-thesis's θ, bit for bit (the departure and conditioning checks, which can only
    keep a lap, set out of reach)."""
    from uwb_ibe.protocol.tuning import ClassifierTuning, RibeThesisTuning, RibeTuning, off_values

    sc, logs = laps
    off = off_values(RibeTuning)
    # every key ribe has beyond ribe-thesis's (a new addition must declare its "off") is among them,
    # and ribe-thesis's tuning is ribe's with each at its off value
    assert set(f.name for f in fields(RibeTuning)) - set(f.name for f in fields(ClassifierTuning)) \
        == set(off) - {"attitude_prior_std", "holdout_share"} | {"vote_threshold"}
    assert asdict(RibeThesisTuning()) == asdict(RibeTuning(**off))
    hello = hello_body(sc, "ribe")
    hello["tuning"].update(off)
    ribe, thesis = Session("a", hello), Session("b", hello_body(sc, "ribe-thesis"))
    for j, log in enumerate(logs, 1):
        a, b = ribe.process(_lap_body(log, j)), thesis.process(_lap_body(log, j))
        assert a["status"] == b["status"] == "updated"
        assert np.array_equal(a["theta_mean"], b["theta_mean"]) and np.array_equal(a["theta_var"], b["theta_var"])
        assert a["baro_offset"] == b["baro_offset"]
    # and with the defaults, the additions act: another θ
    default = Session("c", hello_body(sc, "ribe"))
    for j, log in enumerate(logs, 1):
        c = default.process(_lap_body(log, j))
    assert not np.allclose(c["theta_mean"], b["theta_mean"], atol=1e-3)


def _lap_map(sc, log, **tuning):
    """(session, log, imu, MAP result) of one simulated lap: the MAP on the ranges the truth labels
    line of sight, with ``tuning`` over ribe's hello."""
    from uwb_ibe.offboard.lap_map import _lap_imu, _solve_lap_map
    from uwb_ibe.offboard.session import sorted_log

    hello = hello_body(sc, "ribe")
    hello["tuning"].update(tuning)
    session = Session("v", hello)
    log = sorted_log({k: v.copy() for k, v in log.items()})
    imu = _lap_imu(session, log)
    return session, log, imu, _solve_lap_map(session, log, log["range_los"].copy(), imu)


def _map_error(log, result):
    truth = positions_at(log["range_time"], log["est_time"], log["true_position"])
    return float(np.median(np.linalg.norm(result.position(log["range_time"]) - truth, axis=1)))


def test_the_refinement_drops_the_ranges_the_map_contradicts(laps):
    """Ranges with a 1 m NLOS excess slipped into the reliable set (every 20th line-of-sight range):
    the refinement's passes leave none of them reliable, keep nearly all the others, and the MAP
    solved again is closer to the truth."""
    from uwb_ibe.offboard.lap_map import _solve_lap_map, refine_reliable

    sc, logs = laps
    session, log, imu, _ = _lap_map(sc, logs[1])
    spoiled = np.zeros(log["range"].size, bool)
    spoiled[np.flatnonzero(log["range_los"])[::20]] = True
    log["range"] = log["range"] + np.where(spoiled, 1.0, 0.0)
    classified = log["range_los"].copy()
    result = _solve_lap_map(session, log, classified, imu)
    reliable, refined = refine_reliable(session, log, imu, classified, classified, result, 3.0, 3)
    assert not np.any(reliable & spoiled)
    assert np.mean(reliable[classified & ~spoiled]) > 0.97
    assert _map_error(log, refined) < _map_error(log, result)
    same, unchanged = refine_reliable(session, log, imu, classified, classified, result, 0.0, 3)
    assert same is classified and unchanged is result      # threshold 0: off


def test_an_anchor_whose_offset_leaves_the_common_delay_loses_its_ranges(laps):
    """Anchors of one kind (offset_deviation_std 3 cm): one anchor's ranges all carry a steady
    0.4 m excess (an obstacle in the way all lap), which the MAP can only take into its offset:
    the outlier test finds that one anchor, drops (nearly) all its ranges and none of the
    others', and the MAP solved again is closer to the truth."""
    from uwb_ibe.offboard.lap_map import drop_outlier_anchors

    sc, logs = laps
    log = {k: v.copy() for k, v in logs[1].items()}
    log["range"] = log["range"] + np.where(log["range_anchor"] == 2, 0.4, 0.0)
    session, log, imu, result = _lap_map(sc, log, offset_deviation_std=0.03)
    reliable, cleaned, found = drop_outlier_anchors(session, log, imu, log["range_los"], result, 3.0)
    assert found == 1
    anchor = log["range_anchor"] == 2
    assert np.sum(reliable & anchor) <= 0.05 * np.sum(log["range_los"] & anchor)
    assert np.array_equal(reliable[log["range_anchor"] != 2], log["range_los"][log["range_anchor"] != 2])
    assert _map_error(log, cleaned) < 0.5 * _map_error(log, result)

"""RIBE end to end: replay of real-like logs, the link, bad laps."""
import threading

import numpy as np
import pytest

from offboard.frameworks import positions_at
from offboard.replay import replay
from offboard.server import OffboardServer
from offboard.session import Session
from onboard.link import LinkClient
from sim.scenario import load_scenario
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
    from protocol.codec import encode
    from protocol.messages import make_message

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
    import offboard.frameworks as fw

    original = fw.ribe_pipeline
    upd = None
    try:
        from offboard import spline_map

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

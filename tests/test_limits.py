"""The protocol's limits (protocol/limits.py, protocol/README.md §4 "Limits"): every bound
refused with bad_field naming the field, at the bound accepted, and refused before the server
allocates anything that grows with the value."""
import tracemalloc

import numpy as np
import pytest

from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.protocol import limits
from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.protocol.messages import ProtocolError, make_message, validate
from uwb_ibe.protocol.tuning import IbeTuning, RibeTuning, TuningError, parse_tuning
from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body


def _hello(**changes):
    body = {"framework": "ribe", "anchors": ANCHORS.copy(), "waypoints": WAYPOINTS.copy(),
            "parametrization": "piecewise_linear", "n_basis": 3}
    body.update(changes)
    return make_message("hello", "v", 1, body)


def _refused(msg, field):
    with pytest.raises(ProtocolError) as err:
        validate(msg)
    assert err.value.code == "bad_field" and field in err.value.reason, err.value.reason
    return err.value.reason


def _anchors(n):
    return np.random.default_rng(n).uniform(-5, 5, (n, 3))


def test_anchor_count_is_bounded_both_ways():
    validate(_hello(anchors=_anchors(limits.MAX_ANCHORS)))
    validate(_hello(anchors=_anchors(limits.MIN_ANCHORS)))
    assert "limit of 16" in _refused(_hello(anchors=_anchors(limits.MAX_ANCHORS + 1)), "hello.anchors")
    _refused(_hello(anchors=_anchors(limits.MIN_ANCHORS - 1)), "hello.anchors")


def test_n_basis_waypoints_and_theta_rows_are_bounded():
    validate(_hello(n_basis=limits.MAX_N_BASIS))
    assert "<= 256" in _refused(_hello(n_basis=limits.MAX_N_BASIS + 1), "hello.n_basis")
    ring = np.c_[np.cos(np.linspace(0, 6, limits.MAX_WAYPOINTS + 1)), np.sin(np.linspace(0, 6, limits.MAX_WAYPOINTS + 1)),
                 np.ones(limits.MAX_WAYPOINTS + 1)]
    validate(_hello(waypoints=ring[:-1]))
    _refused(_hello(waypoints=ring), "hello.waypoints")
    theta = np.zeros((4, limits.MAX_N_BASIS + 1))
    update = make_message("bias_update", "server", 1, {
        "iteration": 1, "status": "updated", "parametrization": "fourier", "n_basis": 3, "theta_mean": theta,
        "theta_var": theta, "baro_offset": 0.0})
    _refused(update, "bias_update.theta_mean")


def test_lap_span_and_sample_counts_are_bounded():
    body = _log_body()
    body["imu_time"] = body["imu_time"].copy()
    body["imu_time"][-1] = limits.MAX_LAP_DURATION_S + body["range_time"].min()
    validate(make_message("iteration_log", "v", 2, body))  # exactly the limit
    body["imu_time"][-1] = 1e7
    assert "120 s" in _refused(make_message("iteration_log", "v", 2, body), "spans")
    body["imu_time"][-1] = np.nan  # a NaN is not a span: the session keeps such a lap with its reason
    validate(make_message("iteration_log", "v", 2, body))
    n = limits.MAX_RANGES + 1
    body = _log_body(n_range=4)
    body.update(range_time=np.zeros(n), range_anchor=np.zeros(n, dtype=np.int32), range=np.ones(n))
    del body["range_los"]
    _refused(make_message("iteration_log", "v", 2, body), "iteration_log.range_time")
    body = _log_body()
    body["iteration"] = limits.MAX_ITERATION + 1
    _refused(make_message("iteration_log", "v", 2, body), "iteration_log.iteration")


def test_strings_and_maps_are_bounded():
    _refused(_hello(setup="x" * (limits.MAX_STRING + 1)), "hello.setup")
    _refused(_hello(tuning={f"k{i}": 1 for i in range(limits.MAX_MAP_ENTRIES + 1)}), "hello.tuning")
    _refused(_hello(tuning={"forgetting": "x" * (limits.MAX_STRING + 1)}), "hello.tuning")


@pytest.mark.parametrize("key, bad, good", [
    ("n_prior_samples", 20_000_000, 50_000), ("knot_spacing", 1e-9, 0.05), ("imu_period", 1e-9, 0.0),
    ("uwb_std", 1e-300, 1e-4), ("accel_std", 1e-300, 1.0), ("vote_window", 10 ** 6, 100),
])
def test_tuning_values_are_bounded(key, bad, good):
    with pytest.raises(TuningError, match=f"tuning.{key}"):
        parse_tuning(RibeTuning, {key: bad})
    assert getattr(parse_tuning(RibeTuning, {key: good}), key) == good


def test_ibe_control_points_are_bounded():
    with pytest.raises(TuningError, match="bias_control_points must be <= 64"):
        parse_tuning(IbeTuning, {"bias_control_points": 5000})


@pytest.mark.parametrize("hello", [
    _hello(n_basis=3000), _hello(anchors=np.zeros((20_000, 3))),
    _hello(tuning={"n_prior_samples": 20_000_000}), _hello(framework="ibe", tuning={"bias_control_points": 5000}),
    _hello(tuning={"knot_spacing": 1e-9}), _hello(tuning={"imu_period": 1e-9}),
])
def test_the_server_refuses_before_allocating(hello):
    """What took gigabytes is answered bad_field with a few megabytes at most (tracemalloc peak
    over the whole handle, the frame's own decoding included). The lap pipeline's modules, which
    a server loads once at its first hello, are loaded before the measurement."""
    import uwb_ibe.offboard.session  # noqa: F401

    srv = OffboardServer("tcp://127.0.0.1:*")
    try:
        frame = encode(hello)
        tracemalloc.start()
        reply = decode(srv.handle([frame]))
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    finally:
        srv.close()
    assert reply["type"] == "error" and reply["body"]["code"] == "bad_field", reply
    assert peak < 8 * len(frame) + 4e6, peak


def test_a_lap_with_too_many_map_knots_is_refused_before_solving():
    """knot_spacing at its floor (0.05 s) on a 100 s lap: 2000 knots, above MAX_MAP_KNOTS."""
    srv = OffboardServer("tcp://127.0.0.1:*")
    try:
        welcome = decode(srv.handle([encode(_hello(tuning={"knot_spacing": 0.05}))]))
        body = {**_log_body(), "session": welcome["body"]["session"]}
        body["imu_time"] = body["imu_time"].copy()
        body["imu_time"][-1] = 100.0
        reply = decode(srv.handle([encode(make_message("iteration_log", "v", 2, body))]))
    finally:
        srv.close()
    assert reply["body"]["code"] == "bad_field" and "2000 knots" in reply["body"]["reason"], reply


def test_an_implausible_jump_of_the_lap_index_is_refused():
    """A session that has learned lap 1 takes lap 1 + MAX_ITERATION_JUMP and refuses one more
    (a lap index of 1e9 would make every later θ stale)."""
    srv = OffboardServer("tcp://127.0.0.1:*")
    try:
        hello = _hello(framework="mc", tuning={"n_prior_samples": 10})
        welcome = decode(srv.handle([encode(hello)]))
        body = {**_log_body(), "iteration": 1, "session": welcome["body"]["session"]}
        assert decode(srv.handle([encode(make_message("iteration_log", "v", 2, body))]))["body"]["status"] == "updated"
        body["iteration"] = 2 + limits.MAX_ITERATION_JUMP
        reply = decode(srv.handle([encode(make_message("iteration_log", "v", 3, body))]))
        assert reply["type"] == "error" and reply["body"]["code"] == "bad_field", reply
        assert srv.sessions[welcome["body"]["session"]].iteration == 1
        body["iteration"] = 1 + limits.MAX_ITERATION_JUMP
        assert decode(srv.handle([encode(make_message("iteration_log", "v", 4, body))]))["body"]["status"] == "updated"
    finally:
        srv.close()


def test_the_readme_lists_every_limit():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "protocol" / "README.md").read_text()
    assert limits.limits_table() in text


def test_a_hello_does_not_build_the_rls_prior_in_the_socket_loop():
    """The 100,000-message fuzz run found a 1.2 s stall of the socket loop: a hello with a Fourier
    N_b of 255 and n_prior_samples 50,000 built the prior Π₀⁻¹ from 50,000 regressor rows. The
    filter is now made with the first lap (in the worker where there is a pool); the state sent
    to a worker carries no filter until then, and the session built from it learns the same."""
    from uwb_ibe.offboard.session import Session

    srv = OffboardServer("tcp://127.0.0.1:*")
    try:
        hello = _hello(framework="mc", parametrization="fourier", n_basis=255, tuning={"n_prior_samples": 50_000})
        welcome = decode(srv.handle([encode(hello)]))
        session = srv.sessions[welcome["body"]["session"]]
        assert session._filter is None and session.to_state()["filter"] is None
    finally:
        srv.close()
    small = _hello(framework="mc", tuning={"n_prior_samples": 10})["body"]
    body = {**_log_body(), "iteration": 1}
    direct = Session("v", small).process(body)
    fresh = Session("v", small)
    rebuilt = Session.from_state(fresh.to_state())
    assert rebuilt._filter is None
    np.testing.assert_array_equal(rebuilt.process(body)["theta_mean"], direct["theta_mean"])

"""Server behaviour without sockets (OffboardServer.handle): sessions resumed, restarted on a
geometry change, refused when the server is full."""
import numpy as np
import pytest

from uwb_ibe.offboard.server import UNLEARNED_GRACE_S, OffboardServer
from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.protocol.messages import make_message, validate
from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body


@pytest.fixture
def server():
    srv = OffboardServer("tcp://127.0.0.1:*", max_sessions=2)
    yield srv
    srv.close()


def _hello(vehicle, seq=1, **changes):
    body = {"framework": "mc", "anchors": ANCHORS.copy(), "waypoints": WAYPOINTS.copy(),
            "parametrization": "piecewise_linear", "n_basis": 3, "tuning": {"n_prior_samples": 10}}
    body.update(changes)
    return encode(make_message("hello", vehicle, seq, body))


def _ask(srv, frame):
    return validate(decode(srv.handle([frame])))


def _hovering_lap(token):
    """A first lap's iteration_log body: 8 estimator samples at one point, its truth there."""
    body = {**_log_body(n_imu=40, n_baro=4, n_range=4, n_est=8), "iteration": 1, "session": token}
    body["est_time"] = np.arange(8) * 5e-3
    body["est_position"] = np.tile([3.0, 2.5, 1.5], (8, 1))
    body["est_velocity"] = np.zeros((8, 3))
    body["est_quaternion"] = np.tile([1.0, 0, 0, 0], (8, 1))
    body["est_eta"] = np.zeros(8)
    for k in ("true_position", "true_velocity", "true_quaternion"):
        body[k] = np.tile(body[k][:1], (8, 1))
    return body


def _learn_one_lap(srv, vehicle, token):
    reply = _ask(srv, encode(make_message("iteration_log", vehicle, 2, _hovering_lap(token))))
    assert reply["type"] == "bias_update" and reply["body"]["status"] == "updated", reply
    return reply


def test_same_hello_resumes_changed_geometry_starts_a_new_session(server):
    """A hello that resumes its session with another framework, geometry, parametrization or
    tuning gets a new session (a changed tuning is never ignored)."""
    welcome = _ask(server, _hello("v"))["body"]
    assert welcome["iteration"] == 0
    _learn_one_lap(server, "v", welcome["session"])
    resumed = _ask(server, _hello("v", seq=3, resume=welcome["session"]))["body"]
    assert resumed["iteration"] == 1 and "theta_mean" in resumed and resumed["session"] == welcome["session"]
    for change in (dict(anchors=ANCHORS + [0.0, 0.0, 0.1]), dict(waypoints=WAYPOINTS[::-1].copy()),
                   dict(n_basis=4), dict(parametrization="fourier"), dict(framework="ribe"),
                   dict(tuning={"n_prior_samples": 11})):
        server.sessions.clear()
        token = _ask(server, _hello("v", seq=4))["body"]["session"]
        _learn_one_lap(server, "v", token)
        assert _ask(server, _hello("v", seq=5, resume=token))["body"]["iteration"] == 1
        fresh = _ask(server, _hello("v", seq=6, resume=token, **change))["body"]
        assert fresh["iteration"] == 0 and "theta_mean" not in fresh and fresh["session"] != token, change
        session = server.sessions[fresh["session"]]
        assert session.framework == change.get("framework", "mc") and session.iteration == 0


def test_busy_when_full_but_known_vehicles_still_served(server):
    """Full of sessions that learned: a new vehicle is busy, the known ones are served. A
    session that never learned gives way to a new one (squatters cannot fill the server)."""
    ta = _ask(server, _hello("a"))["body"]["session"]
    tb = _ask(server, _hello("b"))["body"]["session"]
    assert _ask(server, _hello("c"))["body"]["code"] == "busy"   # a and b are within their grace
    server.sessions[ta].last_seen -= UNLEARNED_GRACE_S
    server.sessions[tb].last_seen -= UNLEARNED_GRACE_S - 1.0
    tc = _ask(server, _hello("c"))["body"]["session"]  # takes the place of a, the longest idle that never learned
    assert set(server.sessions) == {tb, tc}
    _learn_one_lap(server, "b", tb)
    _learn_one_lap(server, "c", tc)
    refused = _ask(server, _hello("d"))
    assert refused["type"] == "error" and refused["body"]["code"] == "busy"
    assert "maximum of 2 sessions" in refused["body"]["reason"] and refused["re"] == 1
    assert {s.vehicle for s in server.sessions.values()} == {"b", "c"}
    # the two known vehicles are still answered, resumed
    assert _ask(server, _hello("b", seq=2, resume=tb))["body"]["iteration"] == 1
    assert ta not in server.sessions


def test_a_flood_of_hellos_never_evicts_a_vehicle_flying_its_first_lap():
    """--max-sessions 50; a vehicle says hello and flies its first lap; one peer sends 60
    hellos in a second under as many ids: the first 49 fill the server, the rest are busy; the
    flying vehicle's session is still there and learns its first lap."""
    srv = OffboardServer("tcp://127.0.0.1:*", max_sessions=50)
    try:
        token = _ask(srv, _hello("flyer"))["body"]["session"]
        codes = [_ask(srv, _hello(f"flood-{k}")).get("body", {}).get("code") for k in range(60)]
        assert codes.count("busy") == 11 and token in srv.sessions
        _learn_one_lap(srv, "flyer", token)
    finally:
        srv.close()


def test_the_error_reply_never_carries_an_invalid_vehicle_id(server):
    """A request with an empty or over-long vehicle id gets an error reply without that id
    copied in, which the vehicle's own validation would refuse."""
    for vehicle in ("", "x" * 129):
        reply = _ask(server, encode(make_message("hello", vehicle, 1, {})))
        assert reply["body"]["code"] == "bad_envelope" and reply["vehicle"] == "?"


def test_a_theta_outside_the_protocols_bounds_is_kept_not_sent(server):
    """A lap whose range errors are 50 m (a vehicle's ranges in another unit, say) would give a θ
    the vehicle refuses (MAX_RANGE_BIAS_M): the session keeps its θ and says why; the same lap
    with plausible ranges is learned."""
    token = _ask(server, _hello("v"))["body"]["session"]
    body = _hovering_lap(token)
    body["range"] = body["range"] + 50.0
    reply = _ask(server, encode(make_message("iteration_log", "v", 2, body)))["body"]
    assert reply["status"] == "kept" and "outside the protocol's bounds" in reply["reason"], reply
    assert "theta_mean" in reply["reason"] and np.all(reply["theta_mean"] == 0)
    _learn_one_lap(server, "v", token)     # the lap with its own ranges: learned

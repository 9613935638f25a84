"""Server behaviour without sockets (OffboardServer.handle): sessions resumed, restarted on a
geometry change, refused when the server is full."""
import numpy as np
import pytest

from offboard.server import OffboardServer
from protocol.codec import decode, encode
from protocol.messages import make_message, validate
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


def _learn_one_lap(srv, vehicle):
    body = {**_log_body(n_imu=40, n_baro=4, n_range=4, n_est=8), "iteration": 1}
    body["est_time"] = np.arange(8) * 5e-3
    body["est_position"] = np.tile([3.0, 2.5, 1.5], (8, 1))
    body["est_velocity"] = np.zeros((8, 3))
    body["est_quaternion"] = np.tile([1.0, 0, 0, 0], (8, 1))
    body["est_eta"] = np.zeros(8)
    for k in ("true_position", "true_velocity", "true_quaternion"):
        body[k] = np.tile(body[k][:1], (8, 1))
    reply = _ask(srv, encode(make_message("iteration_log", vehicle, 2, body)))
    assert reply["type"] == "bias_update" and reply["body"]["status"] == "updated", reply
    return reply


def test_same_hello_resumes_changed_geometry_starts_a_new_session(server):
    assert _ask(server, _hello("v"))["body"]["iteration"] == 0
    _learn_one_lap(server, "v")
    resumed = _ask(server, _hello("v", seq=3))["body"]
    assert resumed["iteration"] == 1 and "theta_mean" in resumed
    for change in (dict(anchors=ANCHORS + [0.0, 0.0, 0.1]), dict(waypoints=WAYPOINTS[::-1].copy()),
                   dict(n_basis=4), dict(parametrization="fourier"), dict(framework="ribe")):
        server.sessions.pop("v", None)  # a session that has learned one lap under the first geometry
        _ask(server, _hello("v", seq=4))
        _learn_one_lap(server, "v")
        assert _ask(server, _hello("v", seq=5))["body"]["iteration"] == 1
        fresh = _ask(server, _hello("v", seq=6, **change))["body"]
        assert fresh["iteration"] == 0 and "theta_mean" not in fresh, change
        session = server.sessions["v"]
        assert session.framework == change.get("framework", "mc") and session.iteration == 0


def test_busy_when_full_but_known_vehicles_still_served(server):
    assert _ask(server, _hello("a"))["type"] == "welcome"
    assert _ask(server, _hello("b"))["type"] == "welcome"
    refused = _ask(server, _hello("c"))
    assert refused["type"] == "error" and refused["body"]["code"] == "busy"
    assert "maximum of 2 sessions" in refused["body"]["reason"] and refused["re"] == 1
    assert "c" not in server.sessions
    # the two known vehicles are still answered, resumed and allowed to learn
    assert _ask(server, _hello("a", seq=2))["type"] == "welcome"
    _learn_one_lap(server, "b")

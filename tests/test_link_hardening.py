"""The vehicle's link against a server that refuses: a
new flight with the same vehicle id gets a new session; a refused re-hello mid-flight and laps
the server fails are degraded laps, never a lost flight; a lap refused as it is goes once, one
that failed is re-sent with a backoff."""
import logging
import threading

import numpy as np
import pytest

from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.onboard.link import LinkClient
from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.protocol.messages import make_message
from uwb_ibe.sim.scenario import load_scenario
from tests.util import serving_in_a_thread
from uwb_ibe.flight import fly, hello_body


class ScriptedServer(OffboardServer):
    """An OffboardServer whose answers can be replaced: ``script(msg)`` → an (code, reason) error
    to answer instead, or None to answer normally. Counts the requests by type."""

    def __init__(self, *args, script=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.script = script or (lambda msg: None)
        self.seen = []

    def handle(self, frames, peer=None, identity=None):
        msg = decode(frames[0])
        self.seen.append(msg["type"])
        refusal = self.script(msg)
        if refusal is not None:
            return encode(make_message("error", "server", 1, {"code": refusal[0], "reason": refusal[1]}, re=msg["seq"]))
        return super().handle(frames, peer, identity)


@pytest.fixture()
def serving():
    started = []

    def start(**kwargs):
        srv = ScriptedServer("tcp://127.0.0.1:*", **kwargs)
        stop = threading.Event()
        th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
        th.start()
        started.append((srv, stop, th))
        return srv

    yield start
    for srv, stop, th in started:
        stop.set()
        th.join(5)
        srv.close()


def test_a_second_flight_with_the_same_id_gets_a_new_session(serving):
    """The second flight does not resume the first's session: there its laps 1–2 would be taken
    as re-sends (never learned, each waiting the full timeout) and lap 1 would fly the old θ."""
    srv = serving()
    sc = load_scenario("A")
    first = LinkClient(srv.endpoint, "same-id", hello_body(sc, "mc"), timeout_s=20.0)
    fly(sc, "mc", 2, seed=0, link=first)
    first.close()
    second = LinkClient(srv.endpoint, "same-id", hello_body(sc, "mc"), timeout_s=20.0)
    res = fly(sc, "mc", 2, seed=0, link=second)
    second.close()
    assert second.token != first.token and second.welcome["iteration"] == 0
    rows = res.iterations
    assert [r["offboard"]["status"] for r in rows] == ["updated", "updated"]
    assert not any(r.get("degraded") for r in rows) and max(r["offboard_latency_s"] for r in rows) < 10
    assert srv.sessions[second.token].iteration == 2 and srv.sessions[first.token].iteration == 2


@pytest.mark.slow
def test_a_busy_re_hello_mid_flight_is_a_degraded_lap_not_a_lost_flight(serving, caplog):
    """The server forgets the session after lap 1 and is full when the vehicle says hello
    again; the flight goes on (no ConnectionRefusedError) and writes its metrics."""
    state = {"hellos": 0}

    def script(msg):
        if msg["type"] == "hello":
            state["hellos"] += 1
            if state["hellos"] > 1:
                return ("busy", "the server already holds its maximum of 1 sessions")
        return None

    srv = serving(script=script)
    sc = load_scenario("A")
    caplog.set_level(logging.INFO, logger="uwb_ibe.onboard.link")
    link = LinkClient(srv.endpoint, "turned-away", hello_body(sc, "mc"), timeout_s=1.5, resend_s=0.3)
    def on_lap(row):
        if row["iteration"] == 1:
            srv.sessions.clear()  # the session is gone: lap 2 gets no_session, the re-hello busy

    res = fly(sc, "mc", 3, seed=0, link=link, on_lap=on_lap)
    link.close()
    assert len(res.iterations) == 3
    assert [bool(r.get("degraded")) for r in res.iterations] == [False, True, True]
    busy = [r.getMessage() for r in caplog.records if "answered hello with busy" in r.getMessage()]
    assert len(busy) == 1, busy  # said once


@pytest.mark.parametrize("code, most", [("bad_field", 1), ("internal", 4)])
@pytest.mark.slow
def test_a_refused_lap_is_not_re_sent_in_a_tight_loop(serving, code, most):
    """A lap refused as it is (bad_field) goes once; busy/internal back off 0.5, 1, 2 … s, never
    a re-send every few tens of ms."""
    srv = serving(script=lambda msg: (code, "refused for the test") if msg["type"] == "iteration_log" else None)
    sc = load_scenario("A")
    link = LinkClient(srv.endpoint, "refused", hello_body(sc, "mc"), timeout_s=3.0, resend_s=0.3)
    res = fly(sc, "mc", 2, seed=0, link=link)
    link.close()
    assert all(r.get("degraded") for r in res.iterations)
    per_lap = srv.seen.count("iteration_log") / 2
    assert 1 <= per_lap <= most, srv.seen


def test_a_hello_refused_at_the_start_flies_on_and_writes_every_lap(serving, tmp_path):
    """A server that refuses the flight's first hello (unsupported here): the flight flies
    without θ, its laps degraded, and writes its metrics."""
    import json

    from click.testing import CliRunner

    from uwb_ibe.cli import main

    srv = serving(script=lambda msg: ("unsupported", "not served here") if msg["type"] == "hello" else None)
    res = CliRunner().invoke(main, ["onboard", "fly", "--framework", "mc", "--iterations", "2", "--server",
                                    srv.endpoint, "--timeout", "1", "--out", str(tmp_path), "--quiet"])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "metrics.json").read_text())["iterations"]
    assert [r.get("degraded") for r in rows] == [True, True]


class AbsurdServer(OffboardServer):
    """An OffboardServer whose bias_updates fit the schema's shapes but carry ``changes``: values
    no learning gives (θ of 1e300, an offset of a thousand kilometres)."""

    def __init__(self, *args, changes=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.changes = changes or {}

    def handle(self, frames, peer=None, identity=None):
        reply = super().handle(frames, peer, identity)
        msg = decode(reply) if reply is not None else None
        if msg is not None and msg["type"] == "bias_update":
            msg["body"].update({k: (v(msg["body"]) if callable(v) else v) for k, v in self.changes.items()})
            return encode(msg)
        return reply


@pytest.mark.parametrize("changes", [
    {"theta_mean": lambda body: body["theta_mean"] + 1e300},
    pytest.param({"theta_var": lambda body: body["theta_var"] + 1e300}, marks=pytest.mark.slow),
    pytest.param({"baro_offset": 1e6}, marks=pytest.mark.slow),
    pytest.param({"variance_floor": 1e300}, marks=pytest.mark.slow),
])
def test_absurd_replies_are_refused_and_the_flight_flies_on(changes, caplog):
    """A reply that fits the schema's shapes with absurd values (uwb_ibe.protocol.limits' bounds) is
    dropped: the vehicle flies every lap on its last good θ (none: zeros) and says why."""
    sc = load_scenario("A")
    with serving_in_a_thread(AbsurdServer("tcp://127.0.0.1:*", changes=changes)) as srv:
        link = LinkClient(srv.endpoint, "absurd", hello_body(sc, "mc"), timeout_s=1.0)
        with caplog.at_level(logging.WARNING, logger="uwb_ibe.onboard.link"):
            res = fly(sc, "mc", 3, seed=0, link=link)
        link.close()
    assert len(res.iterations) == 3 and all(r.get("degraded") for r in res.iterations[1:])
    assert all(0 < r["mae_p"] < 1.0 for r in res.iterations), [r["mae_p"] for r in res.iterations]
    name = next(iter(changes))
    assert any("does not fit the protocol" in r.getMessage() and name in r.getMessage() for r in caplog.records)


class _ForgingServer(threading.Thread):
    """A bare ROUTER that answers hello with a welcome and each iteration_log first with a
    bias_update whose ``re`` matches no request (baro_offset 0.9), then ``flood`` heartbeats,
    then the real bias_update (baro_offset 0.5, ``re`` the lap's seq)."""

    def __init__(self, flood=20000, forge="re"):
        import zmq

        super().__init__(daemon=True)
        self.forge = forge
        self.sock = zmq.Context.instance().socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SNDHWM, 0)
        self.endpoint = f"tcp://127.0.0.1:{self.sock.bind_to_random_port('tcp://127.0.0.1')}"
        self.flood, self.stop = flood, threading.Event()

    def run(self):
        from tests.protocol_examples import examples

        update = examples()["bias_update"]["body"]
        while not self.stop.is_set():
            if not self.sock.poll(50):
                continue
            identity, frame = self.sock.recv_multipart()
            msg = decode(frame)
            if msg["type"] == "hello":
                body = {**examples()["welcome"]["body"], "session": "tok", "iteration": 0}
                self.sock.send_multipart([identity, encode(make_message("welcome", "server", 1, body, re=msg["seq"]))])
            elif msg["type"] == "iteration_log":
                j = msg["body"]["iteration"]
                forged = {**update, "iteration": j, "baro_offset": 0.9}
                if self.forge == "shape":   # answers the lap, with a θ of another basis size
                    n = int(update["n_basis"]) + 1
                    forged.update(n_basis=n, theta_mean=np.zeros((len(update["theta_mean"]), n)),
                                  theta_var=np.ones((len(update["theta_mean"]), n)))
                self.sock.send_multipart([identity, encode(make_message(
                    "bias_update", "server", 2, forged, re=msg["seq"] + (7 if self.forge == "re" else 0)))])
                beat = encode(make_message("heartbeat", "server", 3, {"time": 0.0}))
                for _ in range(self.flood):
                    self.sock.send_multipart([identity, beat])
                real = {**update, "iteration": j, "baro_offset": 0.5}
                self.sock.send_multipart([identity, encode(make_message("bias_update", "server", 4, real,
                                                                        re=msg["seq"]))])

    def close(self):
        self.stop.set()
        self.join(5)
        self.sock.close(0)


@pytest.mark.parametrize("mode, forge", [("lockstep", "re"), pytest.param("realtime", "re", marks=pytest.mark.slow),
                                         ("lockstep", "shape"), ("realtime", "shape")])
def test_a_reply_to_no_request_is_dropped_and_a_heartbeat_flood_stalls_no_period(mode, forge):
    """The server answers lap 1 with a bias_update whose ``re`` matches no request (or one that
    answers it with a θ of another basis size), then a flood of heartbeats (20,000 in realtime
    with the forged re, 200 otherwise), then the real update: the vehicle applies the real one
    only (counting the other as mismatched), and in realtime no single poll — one control
    period's look at the link — takes more than 50 ms however many messages wait."""

    import time

    from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body

    hello = {"framework": "mc", "anchors": ANCHORS, "waypoints": WAYPOINTS, "parametrization": "piecewise_linear",
             "n_basis": 3}
    server = _ForgingServer(forge=forge, flood=20000 if (mode, forge) == ("realtime", "re") else 200)
    server.start()
    link = LinkClient(server.endpoint, "v", hello, timeout_s=30.0, mode=mode)
    try:
        log = {k: v for k, v in _log_body().items() if k not in ("iteration", "baro_offset")}
        if mode == "lockstep":
            assert link.connect() is not None
            got = link.end_of_lap(1, log, 0.0)
        else:
            link.start()
            deadline, got, longest = time.monotonic() + 60, None, 0.0
            while link.welcome is None and time.monotonic() < deadline:
                link.poll(timeout_ms=10)
            link.end_of_lap(1, log, 0.0)
            while got is None and time.monotonic() < deadline:
                t0 = time.monotonic()
                got = link.poll()
                longest = max(longest, time.monotonic() - t0)
                time.sleep(0.005)   # a control period
            assert longest < 0.05, longest
        assert got is not None and got["baro_offset"] == 0.5, got
        assert link.counters["mismatched"] == 1
    finally:
        link.close()
        server.close()


def test_a_flight_lost_to_a_valid_but_absurd_theta_keeps_its_laps(tmp_path):
    """A θ within the protocol's bounds but absurd (a 4.99 m bias on every anchor) can lose the
    vehicle; the flight's metrics.json still holds the laps completed before, and the reason."""
    import json

    import numpy as np

    from uwb_ibe.flight import FlightDiverged, fly_to_dir

    sc = load_scenario("A")
    changes = {"theta_mean": lambda body: np.full_like(np.asarray(body["theta_mean"]), 4.99)}
    with serving_in_a_thread(AbsurdServer("tcp://127.0.0.1:*", changes=changes)) as srv:
        with pytest.raises(FlightDiverged) as info:
            fly_to_dir(sc, "mc", 4, 0, tmp_path / "out", server=srv.endpoint, timeout_s=10.0)
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert doc["diverged"] == str(info.value) and doc["framework"] == "mc"
    assert len(doc["iterations"]) >= 1 and doc["iterations"][0]["iteration"] == 1

import pytest
"""Strangers are kept out: ZeroMQ CURVE through pyzmq's authenticator."""
import json
import time
import subprocess

import zmq
import zmq.auth

from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.protocol.transport import ClientTransport, client_curve, generate_keys
from tests.protocol_examples import examples

from tests.util import EXE, start_server


def _serve(keys):
    proc = start_server("--bind", "tcp://127.0.0.1:*", "--curve-keys", keys)
    return proc, proc.endpoint


def _heartbeat_reply(transport, timeout_ms=3000):
    """Send a heartbeat as soon as a connection is up (a CURVE handshake that fails never brings
    one up) and wait for the reply; None if nothing comes back."""
    import time

    deadline = time.monotonic() + timeout_ms / 1000
    while not transport.send(encode(examples()["heartbeat"])):
        if time.monotonic() > deadline:
            return None
        time.sleep(0.02)
    return transport.recv(int(max(1, 1000 * (deadline - time.monotonic()))))


@pytest.mark.slow
def test_only_accepted_keys_get_replies(tmp_path):
    keys = tmp_path / "keys"
    generate_keys(keys)
    stranger = tmp_path / "stranger"
    generate_keys(stranger)  # a valid CURVE pair, but its vehicle key is not in keys/authorized
    proc, endpoint = _serve(keys)
    try:
        plain = ClientTransport(endpoint)  # no CURVE at all
        assert _heartbeat_reply(plain) is None
        plain.close()
        pub, sec, _ = client_curve(stranger)
        _, _, server_pub = client_curve(keys)
        other = ClientTransport(endpoint, curve=(pub, sec, server_pub))  # right server key, unknown vehicle
        assert _heartbeat_reply(other) is None
        other.close()
        for curve in (None, (pub, sec, server_pub)):  # a raw DEALER that queues regardless: still nothing
            raw = zmq.Context.instance().socket(zmq.DEALER)
            raw.setsockopt(zmq.LINGER, 0)
            if curve:
                raw.curve_publickey, raw.curve_secretkey, raw.curve_serverkey = curve
            raw.connect(endpoint)
            raw.send(encode(examples()["heartbeat"]))
            assert raw.poll(2000) == 0
            raw.close()
        good = ClientTransport(endpoint, curve=client_curve(keys))
        reply = _heartbeat_reply(good, 5000)
        assert reply is not None and decode(reply)["type"] == "heartbeat"
        good.close()
        # an authenticated vehicle flies (and learns)
        out = tmp_path / "out"
        res = subprocess.run([EXE, "onboard", "fly", "--framework", "mc", "--iterations", "2", "--server", endpoint,
                              "--curve-keys", str(keys), "--out", str(out), "--quiet"],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        rows = json.loads((out / "metrics.json").read_text())["iterations"]
        assert all(not r.get("degraded") and r["offboard"]["status"] == "updated" for r in rows)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.slow
def test_vehicle_with_wrong_server_key_gets_nothing(tmp_path):
    keys, other = tmp_path / "k", tmp_path / "o"
    generate_keys(keys)
    generate_keys(other)
    proc, endpoint = _serve(keys)
    try:
        res = subprocess.run([EXE, "onboard", "fly", "--framework", "mc", "--iterations", "1", "--server", endpoint,
                              "--curve-keys", str(other), "--timeout", "1", "--out", str(tmp_path / "out")],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0  # it flies on without θ
        assert "flying on with the last θ" in res.stderr
        rows = json.loads((tmp_path / "out" / "metrics.json").read_text())["iterations"]
        assert rows[0]["degraded"] is True
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_missing_key_files_are_a_clear_error(tmp_path):
    res = subprocess.run([EXE, "offboard", "serve", "--curve-keys", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "server.key_secret" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.slow
def test_public_bind_without_curve_warns(tmp_path):
    proc = subprocess.Popen([EXE, "offboard", "serve", "--bind", "tcp://0.0.0.0:*"], stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()
        assert "warning" in first and "not encrypted" in first
    finally:
        proc.terminate()
        proc.wait(timeout=10)


# ---------------------------------------------------------------- keys and their files
def test_keys_generate_refuses_a_directory_that_holds_keys(tmp_path):
    keys = tmp_path / "keys"
    first = subprocess.run([EXE, "keys", "generate", str(keys)], capture_output=True, text=True, timeout=60)
    assert first.returncode == 0, first.stderr
    before = (keys / "server.key_secret").read_bytes()
    again = subprocess.run([EXE, "keys", "generate", str(keys)], capture_output=True, text=True, timeout=60)
    assert again.returncode != 0 and "already holds" in again.stderr and "Traceback" not in again.stderr
    assert (keys / "server.key_secret").read_bytes() == before


def test_key_files_get_their_modes_whatever_the_umask(tmp_path):
    import os
    import stat

    old = os.umask(0)
    try:
        generate_keys(tmp_path / "keys")
    finally:
        os.umask(old)
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    keys = tmp_path / "keys"
    assert mode(keys) == 0o700 and mode(keys / "authorized") == 0o700
    assert mode(keys / "server.key_secret") == mode(keys / "vehicle.key_secret") == 0o600
    assert mode(keys / "server.key") == mode(keys / "authorized" / "vehicle.key") == 0o644


@pytest.mark.parametrize("spoil, needle", [
    (lambda k: (k / "authorized" / "junk.key").write_text("not a key"), "junk.key"),
    (lambda k: (k / "server.key_secret").chmod(0o644), "readable by others"),
    (lambda k: (k / "authorized" / "vehicle.key").unlink(), "holds no vehicle public key"),
])
def test_the_server_refuses_unusable_keys_at_start(tmp_path, spoil, needle):
    """One junk .key must not leave a server that says `listening` and accepts nobody; a 0644
    server secret is refused, not taken silently."""
    keys = tmp_path / "keys"
    generate_keys(keys)
    spoil(keys)
    res = subprocess.run([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*", "--curve-keys", str(keys)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and needle in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert "listening" not in res.stderr


@pytest.mark.slow
def test_a_refused_key_is_said_on_both_sides(tmp_path):
    """The server logs the refused key once; the vehicle says its key was refused, instead of
    looking at a dead server."""
    keys, stranger = tmp_path / "keys", tmp_path / "stranger"
    generate_keys(keys)
    generate_keys(stranger)
    (stranger / "server.key").write_bytes((keys / "server.key").read_bytes())  # the right server, an unknown vehicle
    proc, endpoint = _serve(keys)
    try:
        res = subprocess.run([EXE, "onboard", "fly", "--framework", "mc", "--iterations", "1", "--server", endpoint,
                              "--curve-keys", str(stranger), "--timeout", "1", "--out", str(tmp_path / "out")],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0 and "refused this vehicle's CURVE key" in res.stderr, res.stderr
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    refused = [line for line in proc.lines if "refused a client whose CURVE public key" in line]
    assert len(refused) == 1, proc.lines


def test_under_curve_a_session_belongs_to_the_key_that_opened_it(tmp_path):
    """No holder of an accepted key can use another vehicle's session. Two accepted
    keys; the second, with the first's vehicle id and token, gets no_session."""
    import threading

    from uwb_ibe.offboard.server import OffboardServer
    from uwb_ibe.protocol.messages import make_message, validate
    from uwb_ibe.protocol.transport import server_curve
    from tests.protocol_examples import _log_body

    keys, second = tmp_path / "keys", tmp_path / "second"
    generate_keys(keys)
    generate_keys(second)
    (keys / "authorized" / "second.key").write_bytes((second / "vehicle.key").read_bytes())
    (second / "server.key").write_bytes((keys / "server.key").read_bytes())
    auth, curve = server_curve(keys)
    srv = OffboardServer("tcp://127.0.0.1:*", curve=curve)
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    th.start()
    try:
        def ask(transport, msg):
            deadline = time.monotonic() + 5
            while not transport.send(encode(msg)) and time.monotonic() < deadline:
                time.sleep(0.02)
            return validate(decode(transport.recv(5000)))

        owner = ClientTransport(srv.endpoint, curve=client_curve(keys))
        other = ClientTransport(srv.endpoint, curve=client_curve(second))
        hello = examples()["hello"]
        token = ask(owner, hello)["body"]["session"]
        assert srv.sessions[token].owner == zmq.auth.load_certificate(keys / "vehicle.key")[0].decode()
        log = {**_log_body(), "iteration": 1, "session": token}
        stolen = ask(other, make_message("iteration_log", hello["vehicle"], 2, log))
        assert stolen["body"]["code"] == "no_session"
        resumed = ask(other, {**hello, "body": {**hello["body"], "resume": token}})["body"]
        assert resumed["session"] != token
        assert ask(owner, make_message("iteration_log", hello["vehicle"], 3, log))["body"]["status"] == "updated"
        owner.close()
        other.close()
    finally:
        stop.set()
        th.join(5)
        srv.close()
        auth.stop()


def _curve_server(keys):
    """An OffboardServer under CURVE with the keys in ``keys`` (bindings read as the CLI reads
    them), serving in a thread; returns (server, stop callable)."""
    import threading

    from uwb_ibe.offboard.server import OffboardServer
    from uwb_ibe.protocol.transport import server_curve, vehicle_key_bindings

    auth, curve = server_curve(keys)
    srv = OffboardServer("tcp://127.0.0.1:*", curve=curve, vehicle_keys=vehicle_key_bindings(keys))
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    th.start()

    def close():
        stop.set()
        th.join(5)
        srv.close()
        auth.stop()

    return srv, close


def _ask(transport, msg):
    from uwb_ibe.protocol.messages import validate

    deadline = time.monotonic() + 5
    while not transport.send(encode(msg)) and time.monotonic() < deadline:
        time.sleep(0.02)
    return validate(decode(transport.recv(5000)))


def test_a_key_bound_to_a_vehicle_alone_speaks_as_that_vehicle(tmp_path):
    """`keys generate --vehicle A`: the fleet key saying hello (or sending a lap) as A is
    refused ``forbidden``, so is A's key as B; A's key as A and the fleet key as an unbound id
    are welcome; A's own new flight replaces its earlier session."""
    from uwb_ibe.protocol.messages import make_message
    from uwb_ibe.protocol.transport import generate_vehicle_key
    from tests.protocol_examples import _log_body

    keys = tmp_path / "keys"
    generate_vehicle_key(keys, "A")
    srv, close = _curve_server(keys)
    try:
        fleet = ClientTransport(srv.endpoint, curve=client_curve(keys))
        own = ClientTransport(srv.endpoint, curve=client_curve(keys, "A"))
        hello = examples()["hello"]
        as_a = {**hello, "vehicle": "A"}
        refused = _ask(fleet, as_a)
        assert refused["type"] == "error" and refused["body"]["code"] == "forbidden", refused
        assert "bound to another CURVE key" in refused["body"]["reason"]
        wrong = _ask(own, {**hello, "vehicle": "B"})
        assert wrong["body"]["code"] == "forbidden" and "bound to vehicle 'A'" in wrong["body"]["reason"]
        token = _ask(own, as_a)["body"]["session"]
        log = {**_log_body(), "iteration": 1, "session": token}
        assert _ask(fleet, make_message("iteration_log", "A", 2, log))["body"]["code"] == "forbidden"
        assert _ask(own, make_message("iteration_log", "A", 3, log))["body"]["status"] == "updated"
        assert _ask(fleet, {**hello, "vehicle": "unbound"})["type"] == "welcome"
        again = _ask(own, as_a)["body"]["session"]   # A starts a new flight
        assert again != token and token not in srv.sessions and again in srv.sessions
        fleet.close()
        own.close()
    finally:
        close()


def test_two_flights_on_the_fleet_key_with_one_id_keep_their_own_sessions(tmp_path):
    """Two vehicles holding the one fleet key, flying with the same vehicle id: the second
    hello opens a second session and leaves the first alone (a fleet key proves membership, not
    which vehicle): each flight's laps are learned in its own session, no ping-pong of hellos."""
    from uwb_ibe.protocol.messages import make_message
    from tests.protocol_examples import _log_body

    keys = tmp_path / "keys"
    generate_keys(keys)
    srv, close = _curve_server(keys)
    try:
        one = ClientTransport(srv.endpoint, curve=client_curve(keys))
        two = ClientTransport(srv.endpoint, curve=client_curve(keys))
        hello = examples()["hello"]
        first = _ask(one, hello)["body"]["session"]
        second = _ask(two, hello)["body"]["session"]
        assert first != second and {first, second} <= set(srv.sessions)
        for j, (transport, token) in enumerate(((one, first), (two, second), (one, first)), start=1):
            log = {**_log_body(), "iteration": 1 + (j == 3), "session": token}
            reply = _ask(transport, make_message("iteration_log", hello["vehicle"], 10 + j, log))
            assert reply["type"] == "bias_update" and reply["body"]["status"] == "updated", reply
        assert srv.sessions[first].iteration == 2 and srv.sessions[second].iteration == 1
        one.close()
        two.close()
    finally:
        close()


def test_the_authenticator_waits_for_the_zap_endpoint_a_stopped_one_still_holds(tmp_path):
    """The ZAP endpoint is one per context: a server's authenticator started while the socket of
    one stopped a moment ago still holds it waits for it (up to ZAP_REBIND_S), instead of failing
    with EADDRINUSE; one that stays held is the error."""
    import threading

    from uwb_ibe.protocol import transport as tr

    keys = tmp_path / "keys"
    generate_keys(keys)
    ctx = zmq.Context()
    try:
        holder = ctx.socket(zmq.REP)
        holder.bind("inproc://zeromq.zap.01")
        threading.Timer(0.3, holder.close).start()
        t0 = time.monotonic()
        auth, _ = tr.server_curve(keys, context=ctx)
        assert 0.25 < time.monotonic() - t0 < tr.ZAP_REBIND_S
        auth.stop()
        time.sleep(0.2)
        holder = ctx.socket(zmq.REP)
        holder.bind("inproc://zeromq.zap.01")
        with pytest.raises(zmq.ZMQError):
            tr.server_curve(keys, context=ctx)
        holder.close()
    finally:
        ctx.term()

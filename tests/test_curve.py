import pytest
"""Strangers are kept out: ZeroMQ CURVE through pyzmq's authenticator."""
import json
import subprocess

import zmq
import zmq.auth

from protocol.codec import decode, encode
from protocol.transport import ClientTransport, client_curve, generate_keys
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


def test_public_bind_without_curve_warns(tmp_path):
    proc = subprocess.Popen([EXE, "offboard", "serve", "--bind", "tcp://0.0.0.0:*"], stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()
        assert "warning" in first and "not encrypted" in first
    finally:
        proc.terminate()
        proc.wait(timeout=10)

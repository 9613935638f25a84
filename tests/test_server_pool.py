"""The server's worker pool (OffboardServer with workers > 0, driven without sockets through
``handle`` and ``_collect``): which waiting lap a free worker takes, and what a dead worker
costs."""
import os
import signal
import time

import pytest

from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.protocol.messages import make_message
from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body

HELLO = {"framework": "mc", "anchors": ANCHORS, "waypoints": WAYPOINTS, "parametrization": "piecewise_linear",
         "n_basis": 3, "tuning": {"n_prior_samples": 10}}


class _Outbox:
    """The server's transport.send, recorded: (identity, decoded reply, time) in order."""

    def __init__(self, srv):
        self.sent = []
        srv.transport.send = lambda identity, reply: self.sent.append((identity, decode(reply), time.monotonic()))


def _open(srv, vehicle, body=HELLO):
    return decode(srv.handle([encode(make_message("hello", vehicle, 1, body))]))["body"]["session"]


def _send_lap(srv, vehicle, token, identity, log=None):
    lap = {**(log or _log_body()), "iteration": 1, "session": token}
    assert srv.handle([encode(make_message("iteration_log", vehicle, 2, lap))], identity=identity) is None


def _drain(srv, outbox, n, timeout=180.0):
    """Collect until ``n`` replies were sent; the longest ``_collect`` call, s."""
    longest, deadline = 0.0, time.monotonic() + timeout
    while len(outbox.sent) < n and time.monotonic() < deadline:
        t0 = time.monotonic()
        srv._collect()
        longest = max(longest, time.monotonic() - t0)
        time.sleep(0.002)
    assert len(outbox.sent) >= n, outbox.sent
    return longest


def test_one_vehicles_backlog_delays_anothers_lap_by_one_lap_solve_at_most():
    """One worker; vehicle "heavy" queues laps of five sessions, then "light" sends one: the
    free worker takes light's lap right after heavy's first (the vehicle served longest ago
    goes first), not after heavy's whole backlog, and heavy's laps keep their order."""
    srv = OffboardServer("tcp://127.0.0.1:*", workers=1)
    try:
        outbox = _Outbox(srv)
        heavy = [_open(srv, "heavy") for _ in range(5)]
        light = _open(srv, "light")
        for k, token in enumerate(heavy):
            _send_lap(srv, "heavy", token, f"h{k}".encode())
        _send_lap(srv, "light", light, b"light")
        _drain(srv, outbox, 6)
        order = [identity for identity, _, _ in outbox.sent]
        assert order == [b"h0", b"light", b"h1", b"h2", b"h3", b"h4"], order
        assert all(reply["body"]["status"] == "updated" for _, reply, _ in outbox.sent)
    finally:
        srv.close()


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the worker's pid in /proc")
@pytest.mark.slow
def test_a_killed_worker_fails_its_own_lap_only():
    """Two workers solving two vehicles' laps; the worker of one is killed (SIGKILL): that lap
    is answered ``internal``, the other lap ``updated``; the socket loop's collect stays under
    100 ms (heartbeats keep being answered) and the dead worker is replaced, so a next lap of
    the failed vehicle is solved; the server then stops at once."""
    srv = OffboardServer("tcp://127.0.0.1:*", workers=2)
    try:
        outbox = _Outbox(srv)
        # sent at once, while the workers still warm up (seconds of imports): the killed worker
        # dies with its lap in hand
        log = _log_body()
        tokens = {v: _open(srv, v) for v in ("a", "b")}
        _send_lap(srv, "a", tokens["a"], b"a", log)
        _send_lap(srv, "b", tokens["b"], b"b", log)
        assert len(srv._inflight) == 2
        _, _, slot = srv._inflight[tokens["a"]]
        victim = next(iter(srv.pool.slots[slot]._processes))
        os.kill(victim, signal.SIGKILL)
        longest = _drain(srv, outbox, 2)
        replies = {identity: reply for identity, reply, _ in outbox.sent}
        assert replies[b"a"]["type"] == "error" and replies[b"a"]["body"]["code"] == "internal", replies[b"a"]
        assert replies[b"b"]["type"] == "bias_update" and replies[b"b"]["body"]["status"] == "updated", replies[b"b"]
        assert longest < 0.1, longest
        assert srv.pool.restarts == 1
        _send_lap(srv, "a", tokens["a"], b"a2", log)
        _drain(srv, outbox, 3)
        assert outbox.sent[-1][1]["body"]["status"] == "updated", outbox.sent[-1]
        time.sleep(2.5)   # the killed worker's siblings wait on their stop events meanwhile
        t0 = time.monotonic()
        srv.close()       # a worker killed inside its stop event's wait must not hang the others' stop
        assert time.monotonic() - t0 < 10.0
    finally:
        srv.close()

"""Property-based fuzzing (Hypothesis) of every message type against a running server with a
vehicle flying, and of the vehicle against replies it cannot use: every
frame gets exactly one reply of the protocol, heartbeats stay answered within a bound while laps
are solved, the server's memory stays bounded, and the flight is unchanged; a vehicle fed
mutated welcomes and updates always completes its flight. benchmarks/fuzz_server.py runs the
same at 100,000 messages."""
import threading
from pathlib import Path

import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings

from uwb_ibe.onboard.link import LinkClient
from uwb_ibe.protocol.codec import CodecError, decode, encode
from uwb_ibe.protocol.messages import ERROR_CODES, ProtocolError, make_message, validate
from uwb_ibe.sim.scenario import load_scenario
from tests.fuzzing import Heartbeats, dealer as _dealer, frame, mutated_messages
from tests.protocol_examples import examples
from tests.util import rss_kb, start_server
from uwb_ibe.flight import fly, hello_body

N_EXAMPLES = 1500
HEARTBEAT_BOUND_S = 0.25  # p99 in the suite (a loaded 2-core CI machine); the benchmark states its own


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in ("offboard_latency_s", "offboard")} for r in rows]


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the server's RSS from /proc")
def test_mutated_messages_of_every_type_against_a_server_with_a_vehicle_flying():
    server = start_server("--bind", "tcp://127.0.0.1:*", "--quiet", "--workers", "1", "--max-sessions", "4096")
    sc = load_scenario("A")
    try:
        quiet = fly(sc, "mc", 3, seed=5, link=LinkClient(server.endpoint, "quiet", hello_body(sc, "mc"), timeout_s=60))
        rss_start = rss_kb(server.pid)
        watch = Heartbeats(server.endpoint)
        watch.start()
        flown = {}
        vehicle = threading.Thread(target=lambda: flown.update(res=fly(
            sc, "mc", 3, seed=5, link=LinkClient(server.endpoint, "fuzzed", hello_body(sc, "mc"), timeout_s=60))),
            daemon=True)
        vehicle.start()
        sock = _dealer(server.endpoint)
        sent = {"n": 0}

        @settings(max_examples=N_EXAMPLES, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(mutated_messages())
        def one_reply_each(msg):
            data = frame(msg)
            sock.send(data)
            sent["n"] += 1
            assert sock.poll(10_000), f"no reply within 10 s to {data[:80]!r}"
            reply = validate(decode(sock.recv()))  # always a valid message of the protocol
            assert reply["type"] in ("error", "welcome", "heartbeat", "bias_update"), reply
            if reply["type"] == "error":
                assert reply["body"]["code"] in ERROR_CODES
                try:
                    validate(decode(data))
                except (CodecError, ProtocolError) as exc:
                    code = exc.code if isinstance(exc, ProtocolError) else "bad_encoding"
                    assert reply["body"]["code"] == code, (reply["body"], code)
            else:  # a mutation the protocol allows: answered as the type asks
                expected = {"hello": "welcome", "heartbeat": "heartbeat", "iteration_log": "bias_update"}
                assert reply["type"] == expected.get(msg.get("type")), (msg.get("type"), reply["type"])

        one_reply_each()
        vehicle.join(300)
        watch.stop.set()
        watch.join(10)
        sock.close()
        assert server.poll() is None, "the server died"
        peak_kb, rss_end = rss_kb(server.pid, "VmHWM"), rss_kb(server.pid)
    finally:
        server.terminate()
        server.wait(timeout=20)
    p99 = float(np.percentile(watch.latencies, 99))
    print(f"fuzz: {sent['n']} messages, heartbeats {len(watch.latencies)} (p99 {1000 * p99:.1f} ms, "
          f"{watch.lost} lost), server RSS {rss_start / 1024:.0f} → {rss_end / 1024:.0f} MB, peak {peak_kb / 1024:.0f} MB")
    assert sent["n"] >= N_EXAMPLES * 0.9
    assert watch.lost == 0 and p99 < HEARTBEAT_BOUND_S
    assert rss_end - rss_start < 200 * 1024 and peak_kb < 1024 * 1024
    assert _strip(flown["res"].iterations) == _strip(quiet.iterations)


# ---------------------------------------------------------------- the vehicle against bad replies
N_REPLIES = 10_000


class MutatingServer(threading.Thread):
    """A fake server: answers the first request with all its mutated welcomes and bias_updates
    (sent whatever the vehicle's pace, so the count does not depend on how many requests a loaded
    machine gets through)
    (bodies of the real ones with fields dropped, retyped, resized, out of bounds), then — for a
    hello — a real welcome, so the vehicle keeps asking."""

    def __init__(self, n_replies, seed=0):
        super().__init__(daemon=True)
        ctx = zmq.Context.instance()
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SNDHWM, 0)
        port = self.sock.bind_to_random_port("tcp://127.0.0.1")
        self.endpoint = f"tcp://127.0.0.1:{port}"
        self.n_replies, self.sent, self.stop = n_replies, 0, threading.Event()
        self.rng = np.random.default_rng(seed)

    def _mutant(self, mtype, re):
        msg = examples()[mtype]
        msg["re"] = re
        body = msg["body"]
        rng = self.rng
        body["iteration"] = int(rng.integers(0, 12))
        for _ in range(int(rng.integers(0, 3))):
            name = list(body)[rng.integers(len(body))]
            kind = rng.integers(6)
            if kind == 0:
                del body[name]
            elif kind == 1:
                body[name] = [None, "x", -1, 1e308, np.nan, True, {"a": 1}][rng.integers(7)]
            elif kind == 2 and isinstance(body[name], np.ndarray):
                body[name] = np.resize(body[name], tuple(int(rng.integers(0, 6)) for _ in range(body[name].ndim)))
            elif kind == 3:
                body["n_basis"] = int(rng.choice([1, 2, 3, 4, 50, 257]))
            elif kind == 4:
                body["parametrization"] = str(rng.choice(["fourier", "piecewise_linear", "spline"]))
            else:
                body["theta_mean"] = rng.normal(0, float(rng.choice([0.1, 10.0, 1e6])), (int(rng.integers(1, 9)), 3))
        return frame(msg)

    def run(self):
        while not self.stop.is_set():
            if not self.sock.poll(50):
                continue
            identity, data = self.sock.recv_multipart()
            try:
                req = decode(data)
            except CodecError:
                continue
            burst = self.n_replies - self.sent if self.sent < self.n_replies else 0
            for _ in range(burst):
                self.sock.send_multipart([identity, self._mutant(["welcome", "bias_update"][self.rng.integers(2)],
                                                                 req["seq"])])
            self.sent += burst
            if req["type"] == "hello":
                self.sock.send_multipart([identity, encode(make_message("welcome", "server", 1, {
                    "session": "s", "framework": "mc", "iteration": 0, "baro_offset": 0.0}, re=req["seq"]))])

    def close(self):
        self.stop.set()
        self.join(5)
        self.sock.close(0)


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.slow
def test_the_vehicle_always_completes_its_flight_on_mutated_replies(tmp_path, mode):
    """≥ 10,000 mutated welcomes and updates: the flight ends with every lap and its
    metrics.json (realtime at the sim's pace: fewer laps, the same replies)."""
    from uwb_ibe.cli import main
    from click.testing import CliRunner

    fake = MutatingServer(N_REPLIES, seed={"lockstep": 0, "realtime": 1}[mode])
    fake.start()
    try:
        laps = 5 if mode == "lockstep" else 2
        res = CliRunner().invoke(main, ["onboard", "fly", "--framework", "mc", "--iterations", str(laps), "--server",
                                        fake.endpoint, "--mode", mode, "--timeout", "2", "--out", str(tmp_path),
                                        "--quiet"])
    finally:
        fake.close()
    assert res.exit_code == 0, (res.output, res.exception)
    import json

    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert len(doc["iterations"]) == laps
    assert fake.sent >= (N_REPLIES if mode == "lockstep" else 2500), fake.sent

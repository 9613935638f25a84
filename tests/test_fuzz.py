import pytest
"""Bad input at volume: ≥ 10,000 random and mutated messages while a vehicle flies."""
import threading

import msgpack
import numpy as np
import zmq

from uwb_ibe.onboard.link import LinkClient
from uwb_ibe.protocol.codec import encode
from uwb_ibe.protocol.messages import make_message
from uwb_ibe.sim.scenario import load_scenario
from tests.protocol_examples import examples
from uwb_ibe.flight import fly, hello_body

from tests.util import free_port as _free_port, rss_kb, start_server

N_MESSAGES = 10_000


def _mutations(rng):
    """Endless stream of bad frames: raw noise, truncations, and valid messages with fields
    removed, retyped, resized or NaN-filled (never the flying vehicle's id)."""
    valid = [encode(m) for m in examples().values()]
    base = examples()
    while True:
        kind = rng.integers(7)
        if kind == 0:
            yield rng.bytes(int(rng.integers(0, 300)))
        elif kind == 1:
            v = valid[rng.integers(len(valid))]
            yield v[: int(rng.integers(0, len(v)))]
        else:
            mtype = list(base)[rng.integers(len(base))]
            msg = examples()[mtype]
            msg["vehicle"] = f"fuzz-{rng.integers(1000)}"
            body = msg["body"]
            keys = list(body)
            k = keys[rng.integers(len(keys))] if keys else None
            if kind == 2 and k:
                del body[k]
            elif kind == 3 and k:
                body[k] = [None, "x", 1.5, -7, True, {"a": 1}, b"\x00"][rng.integers(7)]
            elif kind == 4 and k and isinstance(body[k], np.ndarray):
                body[k] = np.resize(body[k], tuple(int(rng.integers(0, 5)) for _ in range(body[k].ndim)))
            elif kind == 5 and k and isinstance(body[k], np.ndarray) and body[k].dtype.kind == "f":
                body[k] = np.full_like(body[k], np.nan)
            else:
                msg[["version", "type", "seq", "vehicle"][rng.integers(4)]] = [2, "gossip", -1, ""][rng.integers(4)]
            try:
                yield encode(msg)
            except Exception:  # noqa: BLE001 - an unencodable mutation: send its repr instead
                yield msgpack.packb(repr(msg))


def _first_hello(endpoint, hello):
    """One hello answered: the server has loaded its lap pipeline (it does so at its first hello,
    once), so that what its memory does afterwards is the fuzzing's."""
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    try:
        sock.send(encode(make_message("hello", "fuzz-warm-up", 1, hello)))
        assert sock.poll(60_000), "no welcome within 60 s"
        sock.recv()
    finally:
        sock.close()


@pytest.mark.slow
def test_fuzzing_while_a_vehicle_flies():
    """10,000 mutated frames while a vehicle flies: one reply each, the flight unchanged, and the
    server's memory bounded (its growth measured from a server that has answered a hello)."""
    sc = load_scenario("A")
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    server = start_server("--bind", endpoint, "--quiet", "--max-sessions", 64)
    _first_hello(endpoint, hello_body(sc, "mc"))
    assert server.endpoint == endpoint
    counts = {"sent": 0, "replies": 0}
    stop = threading.Event()

    def fuzz():
        rng = np.random.default_rng(12345)
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 100000)
        sock.connect(endpoint)
        frames = _mutations(rng)
        while not (counts["sent"] >= N_MESSAGES and stop.is_set()):
            for _ in range(20):  # bursts of 20, then their replies: the server's queue for us stays bounded
                sock.send(next(frames))
                counts["sent"] += 1
            while counts["replies"] < counts["sent"] and sock.poll(3000):
                sock.recv()
                counts["replies"] += 1
            if counts["replies"] < counts["sent"]:
                break  # a frame went unanswered for 3 s
        sock.close()

    try:
        rss_start = rss_kb(server.pid)
        fuzzer = threading.Thread(target=fuzz, daemon=True)
        fuzzer.start()
        link = LinkClient(endpoint, "A-mc-fuzzed", hello_body(sc, "mc"), timeout_s=60)
        fuzzed = fly(sc, "mc", 3, seed=5, link=link)
        link.close()
        stop.set()
        fuzzer.join(120)
        assert server.poll() is None, "the server died"
        peak_kb = rss_kb(server.pid, "VmHWM")
        rss_end = rss_kb(server.pid)
    finally:
        server.terminate()
        server.wait(timeout=10)
    print(f"fuzz: {counts['sent']} messages sent, {counts['replies']} replies, server RSS "
          f"{rss_start / 1024:.0f} MB at start, {rss_end / 1024:.0f} MB at the end, peak {peak_kb / 1024:.0f} MB")
    assert counts["sent"] >= N_MESSAGES
    assert counts["replies"] == counts["sent"]  # one reply per frame, each within 3 s
    assert peak_kb < 1024 * 1024 and rss_end - rss_start < 200 * 1024
    # the same flight without fuzzing
    endpoint2 = f"tcp://127.0.0.1:{_free_port()}"
    server2 = start_server("--bind", endpoint2, "--quiet")
    assert server2.endpoint == endpoint2
    try:
        link = LinkClient(endpoint2, "A-mc-fuzzed", hello_body(sc, "mc"), timeout_s=60)
        quiet = fly(sc, "mc", 3, seed=5, link=link)
        link.close()
    finally:
        server2.terminate()
        server2.wait(timeout=10)
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("offboard_latency_s", "offboard")} for r in rows]
    assert strip(fuzzed.iterations) == strip(quiet.iterations)

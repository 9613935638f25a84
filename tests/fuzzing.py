"""Hypothesis strategies for fuzzing the protocol (tests/test_fuzz_properties.py and
benchmarks/fuzz_server.py): valid envelopes of every message type whose bodies are mutated —
fields dropped, retyped, resized, set to boundary values (the limits of protocol/limits.py and
one past them, 0, −1, 2⁶³−1, NaN, ±inf), strings and maps over their bounds, type confusion —
and envelopes mutated the same way. Each frame is encoded with the protocol's codec when it can
be, else as raw msgpack."""
from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
from hypothesis import strategies as st

from uwb_ibe.protocol import limits
from uwb_ibe.protocol.codec import encode
from uwb_ibe.protocol.messages import SCHEMAS, make_message
from tests.protocol_examples import examples

INTS = [0, 1, -1, 2, limits.MAX_ANCHORS, limits.MAX_ANCHORS + 1, limits.MAX_N_BASIS, limits.MAX_N_BASIS + 1,
        limits.MAX_ITERATION, limits.MAX_ITERATION + 1, 2 ** 31, 2 ** 63 - 1, -2 ** 63, 2 ** 64 - 1]
FLOATS = [0.0, -0.0, 1e-300, -1.0, 1e308, float("nan"), float("inf"), float("-inf"), limits.MAX_LAP_DURATION_S + 1]
DTYPES = ["<f8", "<f4", "<i8", "<i4", "<u4", "|u1", "|b1"]

scalars = st.one_of(
    st.none(), st.booleans(), st.sampled_from(INTS), st.integers(-2 ** 63, 2 ** 64 - 1), st.sampled_from(FLOATS),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=40), st.binary(max_size=40),
    st.just("x" * (limits.MAX_STRING + 1)),
)


@st.composite
def arrays(draw):
    """Arrays of any allowed dtype and a small shape of up to 3 dimensions, sometimes empty,
    sometimes NaN-filled, sometimes with rows one past a limit."""
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    shape = tuple(draw(st.lists(st.sampled_from([0, 1, 2, 3, 4, 7, 17]), min_size=0, max_size=3)))
    if draw(st.booleans()) and shape:
        shape = (draw(st.sampled_from([limits.MAX_ANCHORS + 1, limits.MAX_N_BASIS + 1])),) + shape[1:]
    arr = np.zeros(shape, dtype=dtype)
    if dtype.kind == "f" and arr.size and draw(st.booleans()):
        with np.errstate(over="ignore"):  # 1e308 in a float32 array is inf: a boundary value too
            arr.flat[draw(st.integers(0, arr.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e308]))
    return arr


values = st.one_of(scalars, arrays(), st.lists(scalars, max_size=4),
                   st.dictionaries(st.text(max_size=8), scalars, max_size=4))


@st.composite
def mutated_messages(draw, types=tuple(SCHEMAS), vehicles=st.text(min_size=1, max_size=12).map(lambda v: "fuzz-" + v)):
    """A message dict: a valid example of one type with 1–3 mutations of its body or envelope."""
    mtype = draw(st.sampled_from(types))
    msg = examples()[mtype]
    msg["vehicle"] = draw(vehicles)
    body = msg["body"]
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.sampled_from(["drop", "set", "add", "resize", "envelope", "body"]))
        fields = sorted(body) or ["x"]
        name = draw(st.sampled_from(fields))
        if what == "drop":
            body.pop(name, None)
        elif what == "set":
            body[name] = draw(values)
        elif what == "add":
            body[draw(st.sampled_from(["extra", "", "x" * 200]))] = draw(scalars)
        elif what == "resize" and isinstance(body.get(name), np.ndarray):
            a = body[name]
            body[name] = np.resize(a, tuple(draw(st.integers(0, 6)) for _ in range(a.ndim)))
        elif what == "envelope":
            key = draw(st.sampled_from(["version", "type", "vehicle", "seq", "re", "body", "extra"]))
            msg[key] = draw(values) if key != "type" else draw(st.sampled_from([*SCHEMAS, "gossip", ""]))
        else:
            msg["body"] = body = draw(st.one_of(st.dictionaries(st.text(max_size=8), values, max_size=3), values))
            if not isinstance(body, dict):
                break
    return msg


def frame(msg) -> bytes:
    """The message's bytes: the codec's where it can encode it, else raw msgpack, else its repr."""
    try:
        return encode(msg)
    except Exception:  # noqa: BLE001 - unencodable by the codec (e.g. an int over 64 bits)
        try:
            return msgpack.packb(msg, use_bin_type=True, default=repr)
        except Exception:  # noqa: BLE001
            return msgpack.packb(repr(msg))


def valid_message(mtype: str, vehicle: str, seq: int, body: dict) -> bytes:
    return encode(make_message(mtype, vehicle, seq, body))


def dealer(endpoint):
    import zmq

    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    return sock


class Heartbeats(threading.Thread):
    """Sends a heartbeat every 20 ms on its own socket and records each round trip (s) in
    ``latencies`` and when it was sent (``time.time()``, s) in ``sent_at``; ``lost`` counts those
    unanswered for 2 s. ``stop``: a threading.Event, or any object with ``is_set()`` (a
    multiprocessing Event, to watch from another process)."""

    def __init__(self, endpoint, stop=None):
        super().__init__(daemon=True)
        self.endpoint, self.latencies, self.sent_at, self.lost = endpoint, [], [], 0
        self.stop = stop if stop is not None else threading.Event()

    def run(self):
        from uwb_ibe.protocol.codec import decode

        sock = dealer(self.endpoint)
        seq = 0
        while not self.stop.is_set():
            seq += 1
            t0 = time.perf_counter()
            wall = time.time()
            sock.send(encode(make_message("heartbeat", "watch", seq, {})))
            while True:
                if not sock.poll(2000):
                    self.lost += 1
                    break
                reply = decode(sock.recv())
                if reply.get("re") == seq:
                    self.latencies.append(time.perf_counter() - t0)
                    self.sent_at.append(wall)
                    break
            time.sleep(0.02)
        sock.close()


def hostile_frames() -> list:
    """Frames built to exhaust the decoder rather than the schema, (name, bytes): 990 nested
    arrays in 991 bytes, nested maps, 1.3 M empty arrays in one array (1.3 MB), 1 M empty maps,
    an array header claiming 2³² − 1 elements with none there, and a nest of an ext inside maps.
    Each must get one error reply, fast, from a server that goes on serving."""
    import struct

    flood = 1_300_000
    return [
        ("nested arrays", b"\x91" * 990 + b"\xc0"),
        ("nested maps", b"\x81\xa1k" * 600 + b"\xc0"),
        ("empty-array flood", b"\xdd" + struct.pack(">I", flood) + b"\x90" * flood),
        ("empty-map flood", b"\xdd" + struct.pack(">I", 1_000_000) + b"\x80" * 1_000_000),
        ("array header without elements", b"\xdd\xff\xff\xff\xff"),
        ("ext in nested maps", b"\x81\xa1k" * 20 + msgpack.packb(msgpack.ExtType(1, b"\x91" * 40 + b"\xc0"))),
    ]

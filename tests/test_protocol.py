"""Contract tests: both sides held to protocol/README.md (UWB-IBE/1)."""
import logging
import os
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.onboard.link import LinkClient
from uwb_ibe.protocol.codec import CodecError, decode, encode
from uwb_ibe.protocol.messages import ERROR_CODES, PROTOCOL_VERSION, SCHEMAS, ProtocolError, make_message, schema_table, validate
from tests.protocol_examples import ANCHORS, _log_body, examples
from tests.util import link_notices, serving_in_a_thread

GOLDEN = Path(__file__).parent / "golden"
README = Path(__file__).parent.parent / "protocol" / "README.md"


def _equal(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


# ---------------------------------------------------------------- the written spec
def test_readme_tables_match_the_schemas():
    text = README.read_text()
    for mtype in SCHEMAS:
        assert schema_table(mtype) in text, f"protocol/README.md table of {mtype} is stale"
    for code in ERROR_CODES:
        assert f"| `{code}` |" in text
    assert f'"version": {PROTOCOL_VERSION}' in text


def test_the_schemas_parametrizations_are_the_kinds_of_protocol_bias():
    from uwb_ibe.protocol.bias import KINDS
    from uwb_ibe.protocol.messages import PARAMETRIZATIONS

    assert PARAMETRIZATIONS == tuple(KINDS)


def test_every_type_has_an_example():
    assert set(examples()) == set(SCHEMAS)


# ---------------------------------------------------------------- codec
@pytest.mark.parametrize("mtype", sorted(SCHEMAS))
def test_round_trip(mtype):
    msg = examples()[mtype]
    back = decode(encode(msg))
    assert _equal(msg, back)
    validate(back)


@pytest.mark.parametrize("mtype", sorted(SCHEMAS))
def test_golden_encoding(mtype):
    """The wire format of each example is pinned: an accidental change of the encoding fails."""
    data = encode(examples()[mtype])
    path = GOLDEN / f"{mtype}.msgpack"
    if os.environ.get("UPDATE_GOLDEN"):
        path.write_bytes(data)
    golden = path.read_bytes()
    assert data == golden
    assert _equal(decode(golden), examples()[mtype])


def test_arrays_travel_as_typed_binary():
    raw = msgpack.unpackb(encode({"a": np.arange(3.0)}), raw=False, ext_hook=lambda c, d: (c, d))
    code, payload = raw["a"]
    assert code == 1
    dt, shape, data = msgpack.unpackb(payload, raw=False)
    assert (dt, shape, data) == ("<f8", [3], np.arange(3.0).tobytes())


@pytest.mark.parametrize("data, needle", [
    (b"\xc1", "not valid msgpack"),
    (msgpack.packb({"a": 1}) + b"\x00", "trailing"),
    (msgpack.packb({"a": msgpack.ExtType(7, b"x")}), "extension type 7"),
    (msgpack.packb({"a": msgpack.ExtType(1, msgpack.packb(["|O", [1], b"\x00" * 8]))}), "not allowed"),
    (msgpack.packb({"a": msgpack.ExtType(1, msgpack.packb(["<f8", [2], b"\x00" * 8]))}), "needs 16"),
    (msgpack.packb({"a": msgpack.ExtType(1, msgpack.packb(["<f8", [-1], b""]))}), "non-negative"),
    (msgpack.packb({1: 2}), "not valid msgpack"),
])
def test_codec_rejects(data, needle):
    with pytest.raises(CodecError, match=needle):
        decode(data)


@pytest.mark.parametrize("data, needle", [
    (b"\x91" * 990 + b"\xc0", "deeper than 32"),                        # 990 nested arrays in 991 bytes
    (b"\xdd" + (1_300_000).to_bytes(4, "big") + b"\x90" * 1_300_000, "more than 65536"),   # empty arrays
    (b"\xde" + (40_000).to_bytes(2, "big") + b"\xa0\x80" * 40_000, "more than 65536"),     # empty maps
    (msgpack.packb({"t": msgpack.Timestamp(1, 0)}), r"extension type -1 \(timestamp\)"),
    (msgpack.packb({"a": msgpack.ExtType(1, b"\x91" * 40 + b"\xc0")}), "deeper than 2"),
    (b"\xdd\xff\xff\xff\xff", "ends inside"),
])
def test_codec_refuses_structure_before_building_it(data, needle):
    with pytest.raises(CodecError, match=needle):
        decode(data)


def test_codec_takes_nesting_up_to_the_limit():
    from uwb_ibe.protocol.limits import MAX_DEPTH

    deep = None
    for _ in range(MAX_DEPTH):
        deep = [deep]
    assert decode(msgpack.packb(deep)) == deep
    with pytest.raises(CodecError, match="deeper"):
        decode(msgpack.packb([deep]))


def _count(obj, depth=0):
    """(objects, depth) of a decoded msgpack object, by recursion over it: the reference."""
    if isinstance(obj, dict):
        parts = [_count(x, depth + 1) for kv in obj.items() for x in kv]
    elif isinstance(obj, list):
        parts = [_count(x, depth + 1) for x in obj]
    else:
        return 1, depth
    return 1 + sum(p[0] for p in parts), max([depth + 1] + [p[1] for p in parts])


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2 ** 63, 2 ** 64 - 1), st.floats(allow_nan=False),
                     st.text(max_size=40), st.binary(max_size=300))
_objects = st.recursive(_scalars, lambda kids: st.one_of(st.lists(kids, max_size=20),
                                                         st.dictionaries(st.text(max_size=5), kids, max_size=20)),
                        max_leaves=200)


@given(_objects)
@settings(max_examples=60, deadline=None)
def test_structure_counts_what_msgpack_builds(obj):
    from uwb_ibe.protocol.codec import structure

    data = msgpack.packb(obj, use_bin_type=True)
    assert structure(data) == _count(msgpack.unpackb(data, raw=False, strict_map_key=False))


# ---------------------------------------------------------------- validation
def _with(mtype, **changes):
    msg = examples()[mtype]
    for key, value in changes.items():
        if value is None:
            del msg["body"][key]
        else:
            msg["body"][key] = value
    return msg


@pytest.mark.parametrize("msg, code, needle", [
    ({**examples()["heartbeat"], "version": 2}, "version_mismatch", "version 2"),
    ({**examples()["heartbeat"], "type": "gossip"}, "unknown_type", "gossip"),
    ({**examples()["heartbeat"], "seq": "1"}, "bad_envelope", "'seq'"),
    ({**examples()["heartbeat"], "seq": True}, "bad_envelope", "'seq'"),
    ({**examples()["heartbeat"], "extra": 1}, "bad_envelope", "extra"),
    ({k: v for k, v in examples()["heartbeat"].items() if k != "body"}, "bad_envelope", "'body'"),
    (_with("iteration_log", range=None), "bad_field", "iteration_log.range is missing"),
    (_with("iteration_log", range=[1.0, 2.0]), "bad_field", "iteration_log.range must be an array"),
    (_with("iteration_log", range=np.zeros(3)), "bad_field", "along 'Nr'"),
    (_with("iteration_log", range_anchor=np.zeros(4)), "bad_field", "array of int"),
    (_with("iteration_log", accel=np.zeros((10, 2))), "bad_field", "iteration_log.accel"),
    (_with("iteration_log", iteration=0), "bad_field", ">= 1"),
    (_with("iteration_log", iteration=2.0), "bad_field", "integer"),
    (_with("iteration_log", surprise=1), "bad_field", "unknown field"),
    (_with("hello", anchors=ANCHORS[:3]), "bad_field", "at least 4"),
    (_with("hello", framework="magic"), "bad_field", "must be one of"),
    (_with("bias_update", theta_mean=np.full((4, 3), np.nan)), "bad_field", "finite"),
    (_with("bias_update", baro_offset=float("inf")), "bad_field", "finite"),
    (_with("bias_update", baro_offset=1e6), "bad_field", "bias_update.baro_offset must be <= 10000"),
    (_with("bias_update", theta_mean=np.full((4, 3), 6.0)), "bad_field", "theta_mean must lie within ±5 m"),
    (_with("bias_update", theta_var=np.full((4, 3), 1e300)), "bad_field", "theta_var must lie within ±25 m^2"),
    (_with("bias_update", variance_floor=1e300), "bad_field", "variance_floor must be <= 25"),
    (_with("welcome", baro_offset=-1e6), "bad_field", "welcome.baro_offset must be >= -10000"),
])
def test_validation_names_the_problem(msg, code, needle):
    with pytest.raises(ProtocolError) as info:
        validate(msg)
    assert info.value.code == code
    assert needle in info.value.reason


def test_nan_in_a_log_is_structurally_valid():
    """NaN in a lap log is content, not structure: it passes validation and the server answers it
    with status kept (tested below)."""
    body = _log_body()
    body["range"][1] = np.nan
    validate(make_message("iteration_log", "v", 1, body))


# ---------------------------------------------------------------- the server over sockets
@pytest.fixture()
def server():
    srv = OffboardServer("tcp://127.0.0.1:*", max_message=1 << 20)
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    th.start()
    yield srv
    stop.set()
    th.join(5)
    srv.close()


def _raw_client(endpoint):
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    return sock


def _ask(sock, frames, timeout_s=3.0):
    sock.send_multipart(frames if isinstance(frames, list) else [frames])
    assert sock.poll(int(timeout_s * 1000)), "no reply within the timeout"
    return validate(decode(sock.recv()))


def _mc_log(iteration, seed, offset):
    """A synthetic lap with ground truth whose range errors are `offset` per anchor."""
    rng = np.random.default_rng(seed)
    n = 400
    t = np.arange(n) * 5e-3
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    p = np.column_stack([3.25 + 1.2 * np.cos(ang), 2.5 + 1.0 * np.sin(ang), np.full(n, 1.5)])
    anchor = (np.arange(n) % 4).astype(np.int32)
    ranges = np.linalg.norm(ANCHORS[anchor] - p, axis=1) + np.asarray(offset)[anchor] + 0.01 * rng.standard_normal(n)
    body = _log_body()
    body.update({"iteration": iteration, "imu_time": np.arange(5 * n) * 1e-3, "accel": np.zeros((5 * n, 3)),
                 "gyro": np.zeros((5 * n, 3)), "range_time": t, "range_anchor": anchor, "range": ranges,
                 "range_los": np.ones(n, bool), "est_time": t, "est_position": p, "true_position": p,
                 "est_velocity": np.zeros((n, 3)), "true_velocity": np.zeros((n, 3)),
                 "est_quaternion": np.tile([1.0, 0, 0, 0], (n, 1)), "true_quaternion": np.tile([1.0, 0, 0, 0], (n, 1)),
                 "est_eta": np.zeros(n)})
    return body


def _hello(vehicle, seq=1, **changes):
    msg = examples()["hello"]
    msg["vehicle"], msg["seq"] = vehicle, seq
    msg["body"] = {**msg["body"], **changes}
    return encode(msg)


@pytest.mark.parametrize("frames, code", [
    (b"\xc1\x00garbage", "bad_encoding"),
    ([b"one", b"two"], "bad_encoding"),
    (encode({**examples()["heartbeat"], "version": 99}), "version_mismatch"),
    (encode({**examples()["heartbeat"], "type": "gossip"}), "unknown_type"),
    (encode(_with("iteration_log", range="many")), "bad_field"),
    (encode(examples()["welcome"]), "unexpected_type"),
    (b"\x00" * (1 << 20) + b"\x00", "too_large"),
])
def test_server_answers_bad_input_with_error_and_keeps_serving(server, frames, code):
    bad = _raw_client(server.endpoint)
    reply = _ask(bad, frames)
    assert reply["type"] == "error" and reply["body"]["code"] == code
    assert reply["body"]["reason"]
    # another vehicle is served normally right after
    good = _raw_client(server.endpoint)
    welcome = _ask(good, _hello("good-vehicle"))
    assert welcome["type"] == "welcome" and welcome["re"] == 1
    log = {**_mc_log(1, 0, [0.1, 0, 0, 0]), "session": welcome["body"]["session"]}
    upd = _ask(good, encode(make_message("iteration_log", "good-vehicle", 2, log)))
    assert upd["type"] == "bias_update" and upd["body"]["status"] == "updated" and upd["re"] == 2
    bad.close()
    good.close()


def test_iteration_log_before_hello_is_no_session(server):
    sock = _raw_client(server.endpoint)
    reply = _ask(sock, encode(make_message("iteration_log", "stranger", 1, _mc_log(1, 0, [0, 0, 0, 0]))))
    assert reply["body"]["code"] == "no_session" and reply["re"] == 1


def test_heartbeat_is_answered(server):
    sock = _raw_client(server.endpoint)
    reply = _ask(sock, encode(examples()["heartbeat"]))
    assert reply["type"] == "heartbeat" and reply["re"] == examples()["heartbeat"]["seq"]


def test_bad_laps_keep_theta_and_say_why(server):
    sock = _raw_client(server.endpoint)
    token = _ask(sock, _hello("v"))["body"]["session"]
    first = _ask(sock, encode(make_message("iteration_log", "v", 2, {**_mc_log(1, 0, [0.2, 0, 0, 0]),
                                                                      "session": token})))["body"]
    cases = {
        "non-finite": lambda b: b["range"].__setitem__(3, np.nan),
        "outside 0..3": lambda b: b["range_anchor"].__setitem__(0, 9),
        "no range": lambda b: b.update(range=np.zeros(0), range_time=np.zeros(0), range_anchor=np.zeros(0, np.int32),
                                        range_los=np.zeros(0, bool)),
        "ground truth": lambda b: b.pop("true_position"),
    }
    for k, (needle, spoil) in enumerate(cases.items()):
        body = {**_mc_log(2 + k, 1, [0.5, 0.5, 0.5, 0.5]), "session": token}
        spoil(body)
        reply = _ask(sock, encode(make_message("iteration_log", "v", 10 + k, body)))
        assert reply["type"] == "bias_update"
        b = reply["body"]
        assert b["status"] == "kept" and needle in b["reason"], b.get("reason")
        assert np.array_equal(b["theta_mean"], first["theta_mean"])
        assert np.all(np.isfinite(b["theta_mean"])) and np.all(np.isfinite(b["theta_var"]))


def test_two_vehicles_get_independent_theta(server):
    a, b = _raw_client(server.endpoint), _raw_client(server.endpoint)
    ta = _ask(a, _hello("veh-a"))["body"]["session"]
    tb = _ask(b, _hello("veh-b"))["body"]["session"]
    # interleave the two vehicles' laps
    ua = ub = None
    for j in (1, 2):
        ua = _ask(a, encode(make_message("iteration_log", "veh-a", 1 + j,
                                         {**_mc_log(j, j, [0.3, 0.0, 0.0, 0.0]), "session": ta})))["body"]
        ub = _ask(b, encode(make_message("iteration_log", "veh-b", 1 + j,
                                         {**_mc_log(j, 10 + j, [0.0, 0.0, -0.2, 0.0]), "session": tb})))["body"]
    # each learned its own offsets: a constant error c gives θ ≈ s·c on every knot, with the same
    # shrinkage s < 1 towards the prior θ̄ = 0 for both (same amount of data per anchor)
    sa = ua["theta_mean"][0] / 0.3
    sb = ub["theta_mean"][2] / -0.2
    assert np.all(sa > 0.5) and np.allclose(sa, sb, rtol=0.1)
    assert np.abs(ua["theta_mean"][1:]).max() < 0.02 and np.abs(ub["theta_mean"][[0, 1, 3]]).max() < 0.02
    # and exactly what a server serving only that vehicle computes
    alone = OffboardServer("tcp://127.0.0.1:*")
    try:
        t = decode(alone.handle([_hello("veh-a")]))["body"]["session"]
        for j in (1, 2):
            ref = decode(alone.handle([encode(make_message("iteration_log", "veh-a", 1 + j,
                                                           {**_mc_log(j, j, [0.3, 0.0, 0.0, 0.0]), "session": t}))]))["body"]
        assert np.array_equal(ref["theta_mean"], ua["theta_mean"])
    finally:
        alone.close()


def test_resent_lap_is_answered_again_not_learned_twice(server):
    sock = _raw_client(server.endpoint)
    token = _ask(sock, _hello("r"))["body"]["session"]
    log = encode(make_message("iteration_log", "r", 2, {**_mc_log(1, 0, [0.1, 0.1, 0.1, 0.1]), "session": token}))
    first = _ask(sock, log)["body"]
    again = _ask(sock, log)["body"]
    assert np.array_equal(first["theta_mean"], again["theta_mean"]) and again["iteration"] == 1
    assert server.sessions[token].filter.iterations == 1


def test_hello_again_resumes_the_session(server):
    sock = _raw_client(server.endpoint)
    token = _ask(sock, _hello("again"))["body"]["session"]
    upd = _ask(sock, encode(make_message("iteration_log", "again", 2,
                                         {**_mc_log(1, 0, [0.1, 0, 0, 0]), "session": token})))["body"]
    welcome = _ask(sock, _hello("again", seq=3, resume=token))["body"]
    assert welcome["session"] == token
    assert welcome["iteration"] == 1 and np.array_equal(welcome["theta_mean"], upd["theta_mean"])
    # without resume, the same vehicle id starts a new session (a new flight), and the old one
    # is left as it was
    fresh = _ask(sock, _hello("again", seq=4))["body"]
    assert fresh["session"] != token and fresh["iteration"] == 0 and "theta_mean" not in fresh
    assert server.sessions[token].iteration == 1


def test_a_lap_needs_its_sessions_token(server):
    """A lap under another vehicle's id, or with a wrong token, is
    no_session and changes nothing (any peer could reset or freeze another vehicle's session)."""
    victim, spoofer = _raw_client(server.endpoint), _raw_client(server.endpoint)
    token = _ask(victim, _hello("victim"))["body"]["session"]
    _ask(victim, encode(make_message("iteration_log", "victim", 2, {**_mc_log(1, 0, [0.1, 0, 0, 0]), "session": token})))
    for spoof in ({}, {"session": "0" * 32}, {"session": token[:-1] + "x"}):
        log = {**_mc_log(10 ** 5, 1, [1.0, 1.0, 1.0, 1.0]), **spoof}
        reply = _ask(spoofer, encode(make_message("iteration_log", "victim", 2, log)))
        assert reply["body"]["code"] == "no_session", reply
    # a hello as the victim with other geometry opens the spoofer's own session
    other = _ask(spoofer, _hello("victim", anchors=ANCHORS + 1.0))["body"]
    assert other["session"] != token
    session = server.sessions[token]
    assert session.iteration == 1 and np.array_equal(session.anchors, ANCHORS)
    upd = _ask(victim, encode(make_message("iteration_log", "victim", 3, {**_mc_log(2, 2, [0.1, 0, 0, 0]), "session": token})))
    assert upd["body"]["status"] == "updated" and upd["body"]["iteration"] == 2


# ---------------------------------------------------------------- the vehicle's side
class DroppingServer(OffboardServer):
    """Loses the reply to the iteration_log of the given laps (a lost message on the link)."""

    def __init__(self, *args, drop=(1,), **kwargs):
        super().__init__(*args, **kwargs)
        self.drop = set(drop)

    def handle(self, frames, peer=None, identity=None):
        reply = super().handle(frames, peer, identity)
        msg = decode(reply)
        if msg["type"] == "bias_update" and msg["body"]["iteration"] in self.drop:
            self.drop.discard(msg["body"]["iteration"])
            return None
        return reply


def test_lost_reply_vehicle_flies_on(caplog):
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import fly, hello_body

    caplog.set_level(logging.INFO, logger="uwb_ibe.onboard.link")
    sc = load_scenario("A")
    with serving_in_a_thread(DroppingServer("tcp://127.0.0.1:*", drop=(1,))) as srv:
        link = LinkClient(srv.endpoint, "lossy", hello_body(sc, "mc"), timeout_s=1.0)
        t0 = time.monotonic()
        res = fly(sc, "mc", 3, seed=0, link=link)
        link.close()
    rows = res.iterations
    notices = link_notices(caplog)
    assert len(rows) == 3
    assert rows[0].get("degraded") is True and rows[0]["offboard_latency_s"] >= 1.0
    assert not rows[1].get("degraded") and not rows[2].get("degraded")
    assert sum("sent no θ" in n for n in notices) == 1  # said once
    assert any("answered again" in n for n in notices)
    assert time.monotonic() - t0 < 60
    # lap 2's θ (learned from laps 1 and 2 on the server) was applied: lap 3 flies better
    assert rows[2]["mae_p"] < rows[0]["mae_p"]


def test_vehicle_without_server_flies_on_and_says_so_once(caplog):
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import fly, hello_body

    sc = load_scenario("A")
    ctx = zmq.Context.instance()
    probe = ctx.socket(zmq.ROUTER)
    port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(0)  # a port nobody listens on
    caplog.set_level(logging.INFO, logger="uwb_ibe.onboard.link")
    link = LinkClient(f"tcp://127.0.0.1:{port}", "alone", hello_body(sc, "mc"), timeout_s=0.3)
    res = fly(sc, "mc", 2, seed=1, link=link)
    link.close()
    notices = link_notices(caplog)
    assert [r.get("degraded") for r in res.iterations] == [True, True]
    assert len(notices) == 1 and "flying on with the last θ" in notices[0]
    base = fly(sc, "base", 2, seed=1)
    assert [r["mae_p"] for r in res.iterations] == [r["mae_p"] for r in base.iterations]

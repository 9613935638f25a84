"""Laps the protocol allows that the pipeline must take, not answer as `internal`: a stream out of time order is sorted (the result equals the sorted lap's bit for bit),
a lap without IMU or barometer samples is kept with its reason."""
import numpy as np
import pytest

from uwb_ibe.offboard.session import Session, sorted_log
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body


@pytest.fixture(scope="module")
def lap():
    sc = load_scenario("A")
    log = fly(sc, "base", 1, seed=4, keep_logs=True).logs[0]
    return sc, {"iteration": 1, "baro_offset": 0.0, **log}


def _shuffled(log, rng):
    out = dict(log)
    for time_field, *fields in (("imu_time", "accel", "gyro"), ("baro_time", "baro_altitude"),
                                ("range_time", "range_anchor", "range", "range_los")):
        order = rng.permutation(log[time_field].size)
        for name in (time_field, *fields):
            out[name] = log[name][order]
    return out


def test_sorted_log_restores_the_order_of_every_stream(lap):
    _, log = lap
    again = sorted_log(_shuffled(log, np.random.default_rng(0)))
    for name, value in log.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(again[name], value, err_msg=name)


def test_a_lap_out_of_time_order_gives_the_sorted_laps_update(lap):
    sc, log = lap
    hello = hello_body(sc, "ribe")
    ordered = Session("v", hello).process(log)
    shuffled = Session("v", hello).process(_shuffled(log, np.random.default_rng(1)))
    assert ordered["status"] == shuffled["status"] == "updated", shuffled.get("reason")
    np.testing.assert_array_equal(shuffled["theta_mean"], ordered["theta_mean"])
    np.testing.assert_array_equal(shuffled["theta_var"], ordered["theta_var"])


@pytest.mark.parametrize("framework", ["ribe", "ibe"])
@pytest.mark.parametrize("stream, fields, why", [
    ("imu", ("imu_time", "accel", "gyro"), "IMU samples"),
    ("barometer", ("baro_time", "baro_altitude"), "no barometer samples"),
])
def test_a_lap_without_a_stream_the_map_needs_is_kept_with_the_reason(lap, framework, stream, fields, why):
    sc, log = lap
    empty = {**log, **{name: log[name][:0] for name in fields}}
    body = Session("v", hello_body(sc, framework)).process(empty)
    assert body["status"] == "kept" and why in body["reason"], body.get("reason")


# ---------------------------------------------------------------- items 19 and 20
def test_unknown_envelope_keys_of_mixed_types_are_bad_envelope():
    """msgpack allows bytes and str keys side by side; naming them in the reason must not sort
    them (a TypeError, answered `internal`)."""
    from uwb_ibe.protocol.codec import decode, encode
    from uwb_ibe.protocol.messages import ProtocolError, validate
    from tests.protocol_examples import examples

    msg = {**examples()["heartbeat"], b"x": 1, "y": 2}
    with pytest.raises(ProtocolError) as err:
        validate(decode(encode(msg)))
    assert err.value.code == "bad_envelope" and "b'x'" in err.value.reason and "'y'" in err.value.reason


def test_a_msgpack_timestamp_is_bad_encoding():
    """The spec allows extension type 1 alone; msgpack decodes its timestamp type (-1) by itself,
    which then reached validation as an unknown type (`bad_field`)."""
    import msgpack

    from uwb_ibe.protocol.codec import CodecError, decode
    from tests.protocol_examples import examples

    msg = examples()["heartbeat"]
    msg["body"] = {"time": msgpack.Timestamp(1, 0)}
    with pytest.raises(CodecError, match="extension type -1"):
        decode(msgpack.packb(msg, use_bin_type=True, datetime=False))


@pytest.mark.parametrize("junk", [b"\x92", b"\xdd\xff\xff\xff\xff", b"\xc1", b"\x81\xa1"])
def test_a_codec_error_always_says_why(junk):
    from uwb_ibe.protocol.codec import CodecError, decode

    with pytest.raises(CodecError) as err:
        decode(junk)
    assert not str(err.value).endswith(": "), str(err.value)


def test_local_endpoints_are_not_warned_about_and_ipv6_binds():
    from uwb_ibe.protocol.transport import ServerTransport, is_loopback_endpoint

    assert is_loopback_endpoint("ipc:///tmp/uwb.sock") and is_loopback_endpoint("inproc://x")
    assert not is_loopback_endpoint("tcp://0.0.0.0:5555")
    srv = ServerTransport("tcp://[::1]:*")  # "No such device" before the IPV6 option
    assert srv.endpoint.startswith("tcp://[::1]:")
    srv.close()


def test_a_scenario_file_with_a_byte_order_mark_loads(tmp_path):
    from uwb_ibe.sim.scenario import load_scenario, scenarios_dir

    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + (scenarios_dir() / "A.toml").read_bytes())
    assert load_scenario(path).n_anchors == load_scenario("A").n_anchors


def test_a_re_sent_lap_is_logged_as_re_sent(caplog):
    import logging

    from uwb_ibe.offboard.server import OffboardServer
    from uwb_ibe.protocol.codec import decode, encode
    from uwb_ibe.protocol.messages import make_message
    from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body

    srv = OffboardServer("tcp://127.0.0.1:*")
    caplog.set_level(logging.INFO, logger="uwb_ibe.offboard.server")
    try:
        hello = {"framework": "mc", "anchors": ANCHORS, "waypoints": WAYPOINTS, "parametrization": "piecewise_linear",
                 "n_basis": 3, "tuning": {"n_prior_samples": 10}}
        token = decode(srv.handle([encode(make_message("hello", "v", 1, hello))]))["body"]["session"]
        lap = encode(make_message("iteration_log", "v", 2, {**_log_body(), "iteration": 1, "session": token}))
        srv.handle([lap])
        srv.handle([lap])
    finally:
        srv.close()
    lines = [r.getMessage() for r in caplog.records if "lap 1" in r.getMessage()]
    assert len(lines) == 2 and "updated" in lines[0] and "re-sent" in lines[1], lines

"""Nothing learned is lost: session state on disk, a server killed mid-flight, corrupt state."""
import json
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.offboard.session import Session
from uwb_ibe.offboard.state import DATABASE, STATE_FORMAT, SessionStore, StateError
from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body

from tests.util import EXE, free_port as _free_port, start_server


def _serve(endpoint, state_dir):
    return start_server("--bind", endpoint, "--state-dir", state_dir)


def _strip(rows):
    drop = {"offboard_latency_s", "offboard"}
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


def test_session_state_round_trip(tmp_path):
    sc = load_scenario("A")
    logs = fly(sc, "base", 2, seed=3, keep_logs=True).logs
    a = Session("v", hello_body(sc, "mc"))
    a.process({"iteration": 1, "baro_offset": 0.0, **logs[0]})
    store = SessionStore(tmp_path)
    store.save(a.to_state())
    store.close()
    store = SessionStore(tmp_path)
    b = Session.from_state(store.load()[a.token])
    store.close()
    assert b.token == a.token and b.vehicle == "v"
    ua = a.process({"iteration": 2, "baro_offset": 0.0, **logs[1]})
    ub = b.process({"iteration": 2, "baro_offset": 0.0, **logs[1]})
    assert np.array_equal(ua["theta_mean"], ub["theta_mean"]) and np.array_equal(ua["theta_var"], ub["theta_var"])
    assert ua["baro_offset"] == ub["baro_offset"]


def _learned_state():
    session = Session("v", hello_body(load_scenario("A"), "mc"))
    session.iteration = 1
    session.last_update = {**session._kept(1, "test"), "status": "updated"}
    del session.last_update["reason"]
    return session.to_state()


def _write_row(directory, token, blob):
    import sqlite3

    store = SessionStore(directory)
    store.close()
    db = sqlite3.connect(directory / DATABASE)
    db.execute("INSERT INTO sessions VALUES (?, ?, ?, ?, ?)", (token, "v", None, time.time(), blob))
    db.commit()
    db.close()


def _state_blob(**changes):
    return encode({"format": STATE_FORMAT, "protocol_version": 1, **{**_learned_state(), "token": "t", **changes}})


@pytest.mark.parametrize("blob, needle", [
    (b"\xc1 garbage", "corrupt"),
    (encode({"format": "uwb-ibe/session-state/0", "protocol_version": 1, "vehicle": "v"}), "session-state/0"),
    (encode({"format": STATE_FORMAT, "protocol_version": 9, "vehicle": "v"}), "version"),
    (encode({"format": STATE_FORMAT, "protocol_version": 1, "vehicle": "v"}), "lacks"),
    (_state_blob(iteration=-5), "iteration must be an integer"),
    (_state_blob(baro_offset=float("nan")), "baro_offset must be a finite number"),
    (_state_blob(last_update="garbage"), "bias_update"),
    (_state_blob(hello={"framework": "mc"}), "hello"),
    (_state_blob(token="other"), "holds the state of session 'other'"),
])
@pytest.mark.slow
def test_a_bad_stored_session_is_refused_at_start(tmp_path, blob, needle):
    """A stored session is checked field by field (an iteration of -5, a NaN barometer offset or
    a last_update of "garbage" would load and then make the welcome protocol-invalid); the server
    and the CLI refuse it with one line."""
    _write_row(tmp_path, "t", blob)
    with pytest.raises(StateError, match=needle):
        OffboardServer("tcp://127.0.0.1:*", state_dir=tmp_path)
    res = subprocess.run([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*", "--state-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and needle in res.stderr and "Traceback" not in res.stderr, res.stderr


@pytest.mark.slow
def test_an_earlier_versions_state_files_are_refused_with_one_line(tmp_path):
    (tmp_path / "v.state").write_bytes(encode({"format": "uwb-ibe/session-state/1", "protocol_version": 1}))
    res = subprocess.run([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*", "--state-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "earlier version" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr


@pytest.mark.slow
def test_two_servers_on_one_state_dir(tmp_path):
    """The second server is refused at start (two would overwrite each other's sessions); once
    the first is gone the directory is free again."""
    first = start_server("--bind", "tcp://127.0.0.1:*", "--state-dir", tmp_path)
    try:
        assert first.endpoint is not None
        res = subprocess.run([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*", "--state-dir", str(tmp_path)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode != 0 and "in use by another server" in res.stderr and "Traceback" not in res.stderr
    finally:
        first.terminate()
        first.wait(timeout=10)
    OffboardServer("tcp://127.0.0.1:*", state_dir=tmp_path).close()


def test_a_state_dir_that_cannot_be_made_is_refused_at_start(tmp_path):
    """An uncreatable --state-dir is refused at start, not found when the first lap fails."""
    (tmp_path / "file").write_text("not a directory")
    res = subprocess.run([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*", "--state-dir",
                          str(tmp_path / "file" / "state")], capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "cannot open the state directory" in res.stderr and "Traceback" not in res.stderr


def test_only_sessions_that_learned_are_stored_and_idle_ones_expire(tmp_path):
    """A hello alone, or laps that were all kept, store nothing (squatted sessions, persisted,
    would make the server busy for new vehicles after a restart); a session idle past the expiry
    is forgotten, in memory and on disk."""
    from uwb_ibe.protocol.messages import make_message
    from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body

    hello = {"framework": "mc", "anchors": ANCHORS, "waypoints": WAYPOINTS, "parametrization": "piecewise_linear",
             "n_basis": 3, "tuning": {"n_prior_samples": 10}}
    srv = OffboardServer("tcp://127.0.0.1:*", state_dir=tmp_path, session_expiry_s=60.0)
    try:
        tokens = []
        for vid in ("squat", "kept", "learner"):
            welcome = decode(srv.handle([encode(make_message("hello", vid, 1, hello))]))
            tokens.append(welcome["body"]["session"])
        bad = {**_log_body(), "iteration": 1, "session": tokens[1]}
        bad["range"] = np.full(4, np.nan)
        assert decode(srv.handle([encode(make_message("iteration_log", "kept", 2, bad))]))["body"]["status"] == "kept"
        good = {**_log_body(), "iteration": 1, "session": tokens[2]}
        assert decode(srv.handle([encode(make_message("iteration_log", "learner", 2, good))]))["body"]["status"] == "updated"
        assert set(srv.store.load()) == {tokens[2]}
        srv.sessions[tokens[2]].last_seen -= 61.0
        srv._swept -= 2.0
        srv.handle([encode(make_message("heartbeat", "x", 1, {}))])
        assert tokens[2] not in srv.sessions and tokens[0] in srv.sessions
        assert srv.store.load() == {}
    finally:
        srv.close()


@pytest.mark.slow
def test_two_kills_during_a_ribe_flight_change_nothing(tmp_path):
    """10 laps of RIBE in lockstep; the server is SIGKILLed twice and restarted on the same
    state dir: the metrics equal an uninterrupted flight with the same seed."""
    sc = "A"
    port = _free_port()
    endpoint = f"tcp://127.0.0.1:{port}"
    state = tmp_path / "state"
    server = _serve(endpoint, state)
    out = tmp_path / "killed"
    vehicle = subprocess.Popen([EXE, "onboard", "fly", "--setup", sc, "--framework", "ribe", "--iterations", "10",
                                "--seed", "2", "--server", endpoint, "--timeout", "120", "--out", str(out)],
                               stderr=subprocess.PIPE, text=True)
    progress = []
    reader = threading.Thread(target=lambda: [progress.append(line) for line in vehicle.stderr], daemon=True)
    reader.start()
    restarted = []
    try:
        for kill_after in (3, 6):
            t0 = time.monotonic()
            while sum(" lap " in p or "/10" in p for p in progress) < kill_after and time.monotonic() - t0 < 300:
                time.sleep(0.05)
            server.send_signal(signal.SIGKILL)
            server.wait()
            time.sleep(1.0)
            server = _serve(endpoint, state)
            restarted.append(server)
        assert vehicle.wait(timeout=600) == 0
    finally:
        server.terminate()
        server.wait(timeout=10)
        if vehicle.poll() is None:
            vehicle.kill()
    killed = json.loads((out / "metrics.json").read_text())["iterations"]
    ref_port = _free_port()
    ref_server = _serve(f"tcp://127.0.0.1:{ref_port}", tmp_path / "ref-state")
    try:
        ref_out = tmp_path / "ref"
        subprocess.run([EXE, "onboard", "fly", "--setup", sc, "--framework", "ribe", "--iterations", "10", "--seed", "2",
                        "--server", f"tcp://127.0.0.1:{ref_port}", "--timeout", "120", "--out", str(ref_out), "--quiet"],
                       check=True, timeout=600)
    finally:
        ref_server.terminate()
        ref_server.wait(timeout=10)
    reference = json.loads((ref_out / "metrics.json").read_text())["iterations"]
    assert not any(r.get("degraded") for r in killed)
    # each restarted server resumed the session from disk, past the laps flown before the kill
    loaded = [[ln for ln in p.lines if "loaded from" in ln] for p in restarted]
    assert all(loaded), loaded
    iters = [int(ln[0].rsplit("iteration", 1)[1]) for ln in loaded]
    assert iters[0] >= 2 and iters[1] >= 5, iters
    assert _strip(killed) == _strip(reference)
    store = SessionStore(state)
    assert [s["vehicle"] for s in store.load().values()] == ["A-ribe-seed2"]
    store.close()


def test_ids_that_differ_only_outside_the_safe_characters_never_share_stored_state(tmp_path):
    """fleet/a, fleet_a, fleet a, drone-α, drone-β, Drone and drone: one stored session each,
    each loads back as itself (sessions are rows keyed by token)."""
    hello = hello_body(load_scenario("A"), "mc")
    ids = ["fleet/a", "fleet_a", "fleet a", "drone-α", "drone-β", "Drone", "drone"]
    store = SessionStore(tmp_path)
    for k, vid in enumerate(ids):
        session = Session(vid, hello)
        session.iteration = k + 1
        session.last_update = {**session._kept(k + 1, "test"), "status": "updated"}
        del session.last_update["reason"]
        store.save(session.to_state())
    loaded = store.load()
    store.close()
    assert {s["vehicle"]: s["iteration"] for s in loaded.values()} == {vid: k + 1 for k, vid in enumerate(ids)}


@pytest.mark.parametrize("workers", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_a_lap_whose_save_fails_is_never_answered_updated(tmp_path, workers):
    """The disk is full when lap 1 is saved: the vehicle gets ``internal``, and its re-send of
    lap 1 is solved and saved again (answered "updated" only once it is on disk), learned once —
    not answered "updated" from the memory of a lap that was never stored. With the worker pool
    (workers 1) and in the socket loop (0)."""
    from uwb_ibe.protocol.messages import make_message
    from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body

    hello = {"framework": "mc", "anchors": ANCHORS, "waypoints": WAYPOINTS, "parametrization": "piecewise_linear",
             "n_basis": 3, "tuning": {"n_prior_samples": 10}}
    srv = OffboardServer("tcp://127.0.0.1:*", state_dir=tmp_path, workers=workers)
    try:
        token = decode(srv.handle([encode(make_message("hello", "v", 1, hello))]))["body"]["session"]
        real_save, calls = srv.store.save, []

        def full_disk(state, last_seen=None):
            calls.append(state["iteration"])
            if len(calls) == 1:
                raise StateError("cannot write session: database or disk is full")
            real_save(state, last_seen)

        srv.store.save = full_disk
        lap = encode(make_message("iteration_log", "v", 2, {**_log_body(), "iteration": 1, "session": token}))

        def send():
            if workers == 0:
                return decode(srv.handle([lap]))
            sent = []
            srv.transport.send = lambda identity, reply: sent.append(reply)
            assert srv.handle([lap], identity=b"peer") is None
            deadline = time.monotonic() + 120
            while not sent and time.monotonic() < deadline:
                srv._collect()
                time.sleep(0.01)
            return decode(sent[0])

        first = send()
        assert first["type"] == "error" and first["body"]["code"] == "internal", first
        assert srv.sessions[token].iteration == 0 and srv.store.load() == {}
        again = send()
        assert again["type"] == "bias_update" and again["body"]["status"] == "updated", again
        assert calls == [1, 1] and srv.store.load()[token]["iteration"] == 1
        # learned once: the same θ as one session given the lap once
        once = Session("v", {**hello, "anchors": np.asarray(ANCHORS), "waypoints": np.asarray(WAYPOINTS)})
        want = once.process({**_log_body(), "iteration": 1})
        np.testing.assert_array_equal(again["body"]["theta_mean"], want["theta_mean"])
        np.testing.assert_array_equal(again["body"]["theta_var"], want["theta_var"])
    finally:
        srv.close()


def _random_bytes(directory):
    (directory / DATABASE).write_bytes(np.random.default_rng(5).bytes(5000))


def _truncated(directory):
    store = SessionStore(directory)
    store.save(_learned_state())
    store.close()
    data = (directory / DATABASE).read_bytes()
    (directory / DATABASE).write_bytes(data[:len(data) // 2])


def _text_last_seen(directory):
    import sqlite3

    store = SessionStore(directory)
    store.save(_learned_state())
    store.close()
    db = sqlite3.connect(directory / DATABASE)
    db.execute("UPDATE sessions SET last_seen = 'yesterday'")
    db.commit()
    db.close()


def _foreign_table(directory):
    import sqlite3

    db = sqlite3.connect(directory / DATABASE)
    db.execute("CREATE TABLE sessions (a INTEGER)")
    db.execute("INSERT INTO sessions VALUES (1)")
    db.commit()
    db.close()


@pytest.mark.parametrize("damage, needle", [
    (_random_bytes, "is not a usable session database"),
    (_truncated, "is not a usable session database"),
    (_text_last_seen, "last_seen must be a finite time"),
    (_foreign_table, "of another layout"),
])
def test_a_damaged_or_foreign_state_database_is_refused_with_one_line(tmp_path, damage, needle):
    """Random bytes or a truncated file in place of the database, a text last_seen, a table
    'sessions' of another layout: a StateError naming the problem (the CLI's one line), not a
    sqlite3 or ValueError traceback."""
    damage(tmp_path)
    with pytest.raises(StateError, match=needle):
        OffboardServer("tcp://127.0.0.1:*", state_dir=tmp_path)

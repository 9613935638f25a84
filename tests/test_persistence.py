"""Nothing learned is lost: session state on disk, a server killed mid-flight, corrupt state."""
import json
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from offboard.server import OffboardServer
from offboard.session import Session
from offboard.state import StateError, load_states, save_state, state_path
from protocol.codec import encode
from sim.scenario import load_scenario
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
    save_state(tmp_path, a.to_state())
    b = Session.from_state(load_states(tmp_path)["v"])
    ua = a.process({"iteration": 2, "baro_offset": 0.0, **logs[1]})
    ub = b.process({"iteration": 2, "baro_offset": 0.0, **logs[1]})
    assert np.array_equal(ua["theta_mean"], ub["theta_mean"]) and np.array_equal(ua["theta_var"], ub["theta_var"])
    assert ua["baro_offset"] == ub["baro_offset"]


@pytest.mark.parametrize("content, needle", [
    (b"\xc1 garbage", "corrupt"),
    (encode({"format": "uwb-ibe/session-state/0", "protocol_version": 1, "vehicle": "v"}), "session-state/0"),
    (encode({"format": "uwb-ibe/session-state/1", "protocol_version": 9, "vehicle": "v"}), "version"),
    (encode({"format": "uwb-ibe/session-state/1", "protocol_version": 1, "vehicle": "v"}), "lacks"),
])
def test_bad_state_file_is_refused(tmp_path, content, needle):
    (tmp_path / "v.state").write_bytes(content)
    with pytest.raises(StateError, match=needle):
        OffboardServer("tcp://127.0.0.1:*", state_dir=tmp_path)
    res = subprocess.run([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*", "--state-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and needle in res.stderr and "Traceback" not in res.stderr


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
    assert state_path(state, "A-ribe-seed2").exists()


def test_ids_that_differ_only_outside_the_safe_characters_never_share_a_state_file(tmp_path):
    """fleet/a, fleet_a, fleet a, drone-α, drone-β, Drone and drone: one file each, each loads
    back as itself; a safe lower-case id keeps its plain name; a file an earlier version named
    for an id is replaced by the new one; two files holding one vehicle are refused."""
    sc = load_scenario("A")
    hello = hello_body(sc, "mc")
    ids = ["fleet/a", "fleet_a", "fleet a", "drone-α", "drone-β", "Drone", "drone"]
    for k, vid in enumerate(ids):
        session = Session(vid, hello)
        session.iteration = k + 1
        save_state(tmp_path, session.to_state())
    paths = {state_path(tmp_path, vid) for vid in ids}
    assert len(paths) == len(ids) and len(list(tmp_path.glob("*.state"))) == len(ids)
    assert state_path(tmp_path, "drone") == tmp_path / "drone.state"
    loaded = load_states(tmp_path)
    assert {vid: loaded[vid]["iteration"] for vid in ids} == {vid: k + 1 for k, vid in enumerate(ids)}
    # an earlier version's file for "fleet/a" (fleet_a.state, now the plain id fleet_a's) is left alone
    # when it holds fleet_a; one named the old way for "fleet a" holding it is replaced on save
    legacy = tmp_path / "fleet_a_legacy"
    legacy.mkdir()
    old = Session("fleet a", hello)
    (legacy / "fleet_a.state").write_bytes(
        encode({"format": "uwb-ibe/session-state/1", "protocol_version": 1, **old.to_state()}))
    save_state(legacy, old.to_state())
    assert not (legacy / "fleet_a.state").exists() and state_path(legacy, "fleet a").exists()
    # two files that claim one vehicle: refused, naming both
    (legacy / "copy.state").write_bytes(state_path(legacy, "fleet a").read_bytes())
    with pytest.raises(StateError, match="both hold vehicle 'fleet a'"):
        load_states(legacy)

"""The server as users run it: `uwb-ibe offboard serve` in its own process."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from uwb_ibe.protocol.codec import decode
from uwb_ibe.protocol.messages import validate

EXE = str(Path(sys.executable).parent / "uwb-ibe")


def _start_server():
    proc = subprocess.Popen([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*"], stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    assert line.startswith("listening on "), line
    return proc, line.split("listening on ", 1)[1].strip()


@pytest.mark.slow
def test_malformed_frames_then_a_full_flight(tmp_path):
    proc, endpoint = _start_server()
    try:
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(endpoint)
        for frame in (b"\xc1 not msgpack", b"\x81\xa4type\xa5hello"):  # garbage; a map without an envelope
            t0 = time.monotonic()
            sock.send(frame)
            assert sock.poll(3000), "no reply within 3 s"
            reply = validate(decode(sock.recv()))
            assert time.monotonic() - t0 < 3.0
            assert reply["type"] == "error" and reply["body"]["code"] in ("bad_encoding", "bad_envelope")
        sock.close()
        out = tmp_path / "mc"
        fly = subprocess.run([EXE, "onboard", "fly", "--setup", "A", "--framework", "mc", "--iterations", "2",
                              "--seed", "0", "--server", endpoint, "--out", str(out), "--quiet"],
                             capture_output=True, text=True, timeout=300)
        assert fly.returncode == 0, fly.stderr
        doc = json.loads((out / "metrics.json").read_text())
        rows = doc["iterations"]
        assert len(rows) == 2 and all("offboard_latency_s" in r and not r.get("degraded") for r in rows)
        assert rows[1]["mae_p"] < rows[0]["mae_p"]  # θ(1) from the server was applied in lap 2
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "stopped (" in err and "2 updates" in err and "2 errors" in err


def test_a_heartbeat_is_answered_while_the_pipeline_still_imports():
    """The server answers a heartbeat sent at its ``listening on`` line within 1.5 s (the lap
    pipeline's imports, seconds of numba and scipy, run beside the socket loop, not before it)."""
    from uwb_ibe.protocol.codec import encode
    from uwb_ibe.protocol.messages import make_message

    proc, endpoint = _start_server()
    try:
        t0 = time.monotonic()
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(endpoint)
        sock.send(encode(make_message("heartbeat", "v", 1, {"time": 0.0})))
        assert sock.poll(10000), "no reply within 10 s"
        waited = time.monotonic() - t0
        assert validate(decode(sock.recv()))["type"] == "heartbeat"
        assert waited < 1.5, waited
        sock.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=10)


def test_fly_mc_without_server_option_is_a_clear_error():
    res = subprocess.run([EXE, "onboard", "fly", "--framework", "mc", "--iterations", "1"], capture_output=True, text=True)
    assert res.returncode != 0 and "--server" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.slow
def test_bind_failure_is_a_clear_error():
    proc, endpoint = _start_server()
    try:
        res = subprocess.run([EXE, "offboard", "serve", "--bind", endpoint], capture_output=True, text=True, timeout=30)
        assert res.returncode != 0 and "cannot bind" in res.stderr and "Traceback" not in res.stderr
    finally:
        proc.terminate()
        proc.communicate(timeout=10)


def _children(pid) -> list:
    """The pids of a process's children (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _serve_with_two_workers():
    """`offboard serve --workers 2` on a free port, once it says it listens (skips without /proc)."""
    if not Path("/proc/self/stat").exists():
        pytest.skip("needs /proc")
    proc = subprocess.Popen([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*", "--workers", "2"],
                            stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    if not line.startswith("listening on "):
        proc.kill()
        proc.wait()
        pytest.fail(f"the server did not start: {line}")
    proc.endpoint = line.split("listening on ", 1)[1].strip()
    return proc


def _lap_workers(proc) -> list:
    """The pids of the server's two lap worker processes."""
    workers = [c for c in _children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(workers) == 2
    return workers


@pytest.mark.slow
def test_a_killed_servers_lap_workers_exit():
    """SIGKILL leaves the server no chance to shut its pool down: its lap workers notice their
    parent is gone and exit (they would otherwise sleep for ever, holding their memory)."""
    proc = _serve_with_two_workers()
    try:
        workers = _lap_workers(proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 20
    alive = workers
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = [w for w in alive if Path(f"/proc/{w}").exists()
                 and Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    for w in alive:
        os.kill(w, signal.SIGKILL)
    assert not alive, f"lap workers {alive} outlived their server"


def test_a_server_stopped_while_its_workers_warm_up_exits_cleanly_and_takes_them_along():
    """The server listens before its lap workers are warm; SIGTERM in those first seconds stops
    it as later (exit 0, its counters), its workers with it."""
    proc = _serve_with_two_workers()
    try:
        workers = _lap_workers(proc)
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "stopped (0 frames" in err and "Traceback" not in err
    assert not [w for w in workers if Path(f"/proc/{w}").exists()
                and Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]


@pytest.mark.slow
def test_sigterm_with_laps_in_flight_answers_them_busy_within_the_grace():
    """SIGTERM while two vehicles' laps wait for or sit in the workers (sent as it starts, while
    the workers warm up): the server exits 0 within Docker's 10 s grace, and each lap is
    answered ``busy`` (the vehicle sends it again) — none is left unanswered."""
    from uwb_ibe.protocol.codec import encode
    from uwb_ibe.protocol.messages import make_message
    from tests.protocol_examples import ANCHORS, WAYPOINTS, _log_body

    hello = {"framework": "mc", "anchors": ANCHORS, "waypoints": WAYPOINTS, "parametrization": "piecewise_linear",
             "n_basis": 3, "tuning": {"n_prior_samples": 10}}
    proc = _serve_with_two_workers()
    socks = []
    try:
        for vid in ("a", "b"):
            sock = zmq.Context.instance().socket(zmq.DEALER)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(proc.endpoint)
            sock.send(encode(make_message("hello", vid, 1, hello)))
            assert sock.poll(20000), "no welcome"
            token = decode(sock.recv())["body"]["session"]
            sock.send(encode(make_message("iteration_log", vid, 2, {**_log_body(), "iteration": 1, "session": token})))
            socks.append(sock)
        t0 = time.monotonic()
        proc.terminate()
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and took < 10.0, (proc.returncode, took, err)
    for sock in socks:
        assert sock.poll(2000), "a lap in flight was left unanswered"
        reply = validate(decode(sock.recv()))
        assert reply["type"] == "error" and reply["body"]["code"] == "busy", reply
        sock.close()
    assert "2 lap(s) not solved, answered busy" in err

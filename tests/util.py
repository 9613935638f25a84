"""Helpers shared by the tests that run `uwb-ibe offboard serve` as a separate process or in a thread."""
import contextlib
import socket
import subprocess
import sys
import threading
from pathlib import Path

EXE = str(Path(sys.executable).parent / "uwb-ibe")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def start_server(*args):
    """Start `uwb-ibe offboard serve ARGS` (with ``--workers 1`` unless ARGS say), wait for its
    `listening on` line; returns the process
    with ``.endpoint`` and ``.lines`` (its stderr, collected by a thread from then on)."""
    args = [*map(str, args)]
    if "--workers" not in args:  # one lap worker (not one per core): the suite starts many servers
        args += ["--workers", "1"]
    proc = subprocess.Popen([EXE, "offboard", "serve", *args], stderr=subprocess.PIPE, text=True)
    proc.lines = []
    proc.endpoint = None
    for line in proc.stderr:
        proc.lines.append(line)
        if line.startswith("listening on "):
            proc.endpoint = line.split("listening on ", 1)[1].strip()
            break
    threading.Thread(target=lambda: [proc.lines.append(x) for x in proc.stderr], daemon=True).start()
    return proc


def link_notices(caplog) -> list:
    """The messages the vehicle's link logged (logger ``uwb_ibe.onboard.link``) during a test."""
    return [r.getMessage() for r in caplog.records if r.name == "uwb_ibe.onboard.link"]


def rss_kb(pid, field="VmRSS") -> int:
    """A process's resident memory (``VmRSS``) or its peak (``VmHWM``), kB, from /proc (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


@contextlib.contextmanager
def serving_in_a_thread(server):
    """``server`` (an OffboardServer) serving in a thread for the block, then stopped and closed."""
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        yield server
    finally:
        stop.set()
        thread.join(5)
        server.close()

"""A killed lap worker: what it costs the other vehicles and the heartbeats.

Starts ``uwb-ibe offboard serve --workers 2``; two vehicles (one session each) send one RIBE lap
of ``--lap-seconds`` (setup A) each, so both workers solve one; ``--after`` s later one worker
process is killed with SIGKILL. Meanwhile a heartbeat every 20 ms from another process.
Printed: each vehicle's reply (one ``internal``, for the lap of the killed worker; the other
``updated``), the heartbeats' latency p50 / p99 / max from the kill to 5 s after it, and whether
the failed vehicle's re-sent lap is then solved (the worker was started again). Linux only
(``/proc``). Not a test: it prints, with the machine it ran on.

    .venv/bin/python -m benchmarks.worker_kill [--lap-seconds 112] [--after 0.3]
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import signal
import time
from pathlib import Path

import numpy as np

from benchmarks.fuzz_server import _watch
from benchmarks.load import record
from uwb_ibe.api import single_threaded_blas


def _workers(pid: int) -> list:
    """The pids of the server's lap worker processes (its children running spawn_main)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and "spawn_main" in (stat.parent / "cmdline").read_text():
                out.append(int(stat.parent.name))
        except OSError:
            continue
    return out


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lap-seconds", type=float, default=112.0)
    ap.add_argument("--after", type=float, default=0.3, help="s after the laps were sent that a worker is killed")
    args = ap.parse_args(argv)
    from benchmarks.closed_loop import machine
    from uwb_ibe.protocol.codec import decode, encode
    from uwb_ibe.protocol.messages import make_message
    from tests.fuzzing import dealer
    from tests.util import start_server

    hello, logs = record(args.lap_seconds, 1, "ribe")
    server = start_server("--bind", "tcp://127.0.0.1:*", "--quiet", "--workers", "2")
    mp = multiprocessing.get_context("spawn")
    stop, (got, out) = mp.Event(), mp.Pipe(duplex=False)
    watcher = mp.Process(target=_watch, args=(server.endpoint, stop, out), daemon=True)
    try:
        time.sleep(5.0)   # the workers warm
        watcher.start()
        socks, tokens = {}, {}
        for v in ("a", "b"):
            socks[v] = dealer(server.endpoint)
            socks[v].send(encode(make_message("hello", v, 1, hello)))
            assert socks[v].poll(30000), "no welcome"
            tokens[v] = decode(socks[v].recv())["body"]["session"]
        lap = {**logs[0], "iteration": 1, "baro_offset": 0.0}
        for v in socks:
            socks[v].send(encode(make_message("iteration_log", v, 2, {**lap, "session": tokens[v]})))
        time.sleep(args.after)
        victim = _workers(server.pid)[0]
        killed_at = time.time()
        os.kill(victim, signal.SIGKILL)
        replies = {}
        for v, sock in socks.items():
            reply = decode(sock.recv()) if sock.poll(120000) else None
            replies[v] = None if reply is None else (reply["body"].get("code") or reply["body"].get("status"))
        failed = [v for v, r in replies.items() if r == "internal"]
        again = None
        if failed:
            v = failed[0]
            socks[v].send(encode(make_message("iteration_log", v, 3, {**lap, "session": tokens[v]})))
            again = decode(socks[v].recv())["body"].get("status") if socks[v].poll(120000) else None
        time.sleep(max(0.0, killed_at + 5.0 - time.time()))
        stop.set()
        latencies, sent_at, lost = got.recv()
        watcher.join(10)
    finally:
        server.terminate()
        server.wait(timeout=30)
    lat, at = 1000 * np.array(latencies), np.array(sent_at)
    window = lat[(at >= killed_at) & (at <= killed_at + 5.0)]
    print(f"machine: {machine()}")
    print(f"ribe laps of {args.lap_seconds:.0f} s (setup A), --workers 2; worker {victim} killed {args.after:.1f} s "
          f"after the laps were sent")
    print(f"  replies: {replies}; the failed vehicle's lap sent again: {again}")
    print(f"  heartbeats in the 5 s from the kill: {window.size}, {lost} lost overall; p50 {np.percentile(window, 50):.1f} "
          f"ms, p99 {np.percentile(window, 99):.1f} ms, max {window.max():.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

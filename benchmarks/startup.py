"""Benchmark: start-up of ``uwb-ibe offboard serve``, from the process's spawn to its
``listening on`` line on stderr, and on to the θ of a first lap sent at once.

Records one lap of setup A (base, seed 0) first. Then starts ``python -m uwb_ibe.cli offboard
serve --bind tcp://127.0.0.1:PORT --quiet`` (a free loopback port each time, the default
workers: the cores) ``--runs`` times one after another, each from the current directory's
checkout, and stops it with SIGTERM after its run; at its ``listening on`` line a vehicle
(``uwb_ibe.onboard.link.LinkClient``, lockstep) says hello and sends the recorded lap as lap 1 of a
``--framework`` session. Printed per run: seconds from the spawn to ``listening on``, to the
welcome and to the lap's ``bias_update``; then the median, min and max of each, and the
machine. One run before them is not counted: it fills numba's cache of a fresh checkout and the
operating system's file cache. Not a test: it asserts nothing.

    .venv/bin/python -m benchmarks.startup [--runs 5] [--workers N] [--framework ribe]
"""
from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time

from tests.util import free_port


def record(framework: str):
    """(hello body, lap log) of the first lap of a base flight of setup A, as a vehicle sends it."""
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import fly, hello_body

    sc = load_scenario("A")
    res = fly(sc, "base", 1, 0, keep_logs=True)
    log = {k: v for k, v in res.logs[0].items() if not k.startswith("true_") and k != "range_los"}
    return hello_body(sc, framework), log


def start_up(extra: list[str], hello: dict, log: dict, timeout_s: float = 120.0) -> tuple[float, float, float]:
    """Seconds from spawning one server to its ``listening on`` line, to the welcome of a hello
    sent then and to the bias_update of the lap sent after it; the server is stopped after."""
    from uwb_ibe.onboard.link import LinkClient

    endpoint = f"tcp://127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "uwb_ibe.cli", "offboard", "serve", "--bind", endpoint, "--quiet", *extra]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if line.startswith("listening on "):
                break
        else:
            raise RuntimeError(f"the server did not say it listens: {' '.join(cmd)}")
        listening = time.perf_counter() - t0
        link = LinkClient(endpoint, "startup", hello, timeout_s=timeout_s, resend_s=timeout_s)
        try:
            if link.connect() is None:
                raise RuntimeError("the server did not welcome the vehicle")
            welcome = time.perf_counter() - t0
            if link.end_of_lap(1, log, 0.0) is None:
                raise RuntimeError("the server sent no θ for lap 1")
            theta = time.perf_counter() - t0
        finally:
            link.close()
        return listening, welcome, theta
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--workers", type=int, default=None, help="the server's --workers [default: its own, the cores]")
    ap.add_argument("--framework", default="ribe", help="the framework of the first lap's session")
    args = ap.parse_args(argv)
    from benchmarks.closed_loop import machine

    extra = [] if args.workers is None else ["--workers", str(args.workers)]
    hello, log = record(args.framework)
    print(f"machine: {machine()}")
    print(f"offboard serve from {os.getcwd()}{' --workers ' + str(args.workers) if extra else ''}, "
          f"a {args.framework} lap 1 sent once it listens; s from the spawn, {args.runs} runs after one not counted")
    start_up(extra, hello, log)
    print(f"{'run':>3s} {'listening':>9s} {'welcome':>8s} {'lap 1 θ':>8s}")
    rows = []
    for k in range(args.runs):
        rows.append(start_up(extra, hello, log))
        print(f"{k + 1:3d} {rows[-1][0]:9.2f} {rows[-1][1]:8.2f} {rows[-1][2]:8.2f}", flush=True)
    for name, col in zip(("listening", "welcome", "lap 1 θ"), zip(*rows)):
        print(f"{name}: median {statistics.median(col):.2f} s, min {min(col):.2f} s, max {max(col):.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

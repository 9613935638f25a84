"""Fairness benchmark: one vehicle's θ latency, alone and beside another vehicle's backlog.

Records setup A laps of ``--lap-seconds`` (the light vehicle's) and one lap of
``--heavy-seconds`` (the heavy vehicle's). Then starts ``uwb-ibe offboard serve --workers W``
twice, one server per phase:

1. **alone**: the light vehicle (one session) sends ``--laps`` laps, one every ``--period`` s
   (or as soon as the last θ is back, if later), and records each lap's θ latency (lap sent →
   bias_update received);
2. **beside a backlog**: ``--sessions`` sessions of one vehicle id ("heavy"), each a thread with
   its own link, send heavy laps back to back (the next once the last θ is back) for as long as
   the light vehicle flies; 2 s after they start, the light vehicle flies as in 1.

Printed: the light vehicle's latency p50 / p95 / max in each phase (its first lap not counted: it
waits for the workers' warm-up), the server's solve time of a
heavy lap (the median of the heavy replies' ``timings.total``), and the bound the server's
scheduling is meant to keep: p95 beside the backlog ≤ 2 × p95 alone + one heavy solve. Not a
test: it prints, with the machine it ran on.

    .venv/bin/python -m benchmarks.fairness [--sessions 20] [--workers 2] [--laps 6] [--framework ribe]
"""
from __future__ import annotations

import argparse
import threading
import time

import numpy as np

from benchmarks.load import record
from uwb_ibe.api import single_threaded_blas


def light_vehicle(endpoint, hello, logs, period, laps, out):
    """Hello, then ``laps`` laps, one every ``period`` s; out: [(latency s | None)]."""
    from uwb_ibe.onboard.link import LinkClient

    link = LinkClient(endpoint, "light", hello, timeout_s=600.0, resend_s=600.0)
    try:
        link.connect(timeout_s=60.0, refuse=False)
        t0 = time.perf_counter()
        for j in range(1, laps + 1):
            wait = t0 + (j - 1) * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            sent = time.perf_counter()
            reply = link.end_of_lap(j, logs[(j - 1) % len(logs)], 0.0)
            out.append(time.perf_counter() - sent if reply is not None else None)
    finally:
        link.close()


def heavy_session(endpoint, hello, log, stop, solves):
    """One session of the heavy vehicle: its lap again and again until ``stop``; solves: the
    server's ``timings.total`` of each reply."""
    from uwb_ibe.onboard.link import LinkClient

    link = LinkClient(endpoint, "heavy", hello, timeout_s=600.0, resend_s=600.0)
    try:
        link.connect(timeout_s=60.0, refuse=False)
        j = 0
        while not stop.is_set():
            j += 1
            reply = link.end_of_lap(j, log, 0.0)
            if reply is not None and "timings" in reply:
                solves.append(float(reply["timings"]["total"]))
    finally:
        link.close()


def phase(workers, light, heavy=None, sessions=0, period=5.0, laps=7):
    """The light vehicle's latencies, s, against a fresh server; with ``sessions`` heavy
    sessions flooding it meanwhile. Returns (latencies, heavy solves)."""
    from tests.util import start_server

    server = start_server("--bind", "tcp://127.0.0.1:*", "--quiet", "--workers", str(workers))
    out, solves, stop = [], [], threading.Event()
    threads = []
    try:
        for _ in range(sessions):
            threads.append(threading.Thread(target=heavy_session, args=(server.endpoint, heavy[0], heavy[1][0], stop,
                                                                        solves), daemon=True))
            threads[-1].start()
        if sessions:
            time.sleep(2.0)
        light_vehicle(server.endpoint, light[0], light[1], period, laps, out)
    finally:
        stop.set()   # the heavy threads are daemons: their last laps are not waited for
        server.kill()
        server.wait(timeout=60)
    return np.array([x for x in out[1:] if x is not None]), solves


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=20, help="sessions of the heavy vehicle")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--laps", type=int, default=7, help="laps the light vehicle sends per phase (the first not counted)")
    ap.add_argument("--period", type=float, default=5.0, help="s between the light vehicle's laps")
    ap.add_argument("--lap-seconds", type=float, default=15.0, help="the light vehicle's lap, s")
    ap.add_argument("--heavy-seconds", type=float, default=112.0, help="the heavy vehicle's lap, s")
    ap.add_argument("--framework", default="ribe")
    args = ap.parse_args(argv)
    from benchmarks.closed_loop import machine

    light = record(args.lap_seconds, 3, args.framework)
    heavy = record(args.heavy_seconds, 1, args.framework)
    print(f"machine: {machine()}")
    print(f"{args.framework}, setup A; light: {args.laps} laps of {args.lap_seconds:.0f} s every {args.period:.0f} s; "
          f"heavy: {args.sessions} sessions of one vehicle id, laps of {args.heavy_seconds:.0f} s back to back; "
          f"--workers {args.workers}")
    alone, _ = phase(args.workers, light, period=args.period, laps=args.laps)
    loaded, solves = phase(args.workers, light, heavy, args.sessions, args.period, args.laps)

    def row(name, lat):
        print(f"  {name:20s} laps {lat.size:3d}  p50 {np.percentile(lat, 50):6.2f} s  p95 {np.percentile(lat, 95):6.2f} s"
              f"  max {lat.max():6.2f} s")

    row("alone", alone)
    row("beside the backlog", loaded)
    solve = float(np.median(solves)) if solves else float("nan")
    bound = 2 * np.percentile(alone, 95) + solve
    print(f"  heavy lap solve (median of {len(solves)}): {solve:.2f} s; bound 2 × p95 alone + one solve = {bound:.2f} s; "
          f"p95 beside the backlog {'within' if np.percentile(loaded, 95) <= bound else 'OVER'} it")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Load benchmark: K simulated vehicles against one ``uwb-ibe offboard serve``.

Records a few laps of setup A flown at the speed that makes a lap last ``--lap-seconds`` (the
thesis's 15 s), then, for every K of ``--vehicles`` and every W of ``--workers``, starts a server
with ``--workers W`` and K vehicles, each a thread with its own link (``uwb_ibe.onboard.link.LinkClient``,
lockstep, its own session). Vehicle k says hello, then sends one recorded lap every lap period
(cycling through the recording, iteration 1, 2, ...), its first at a phase of k/K of a period, as
K vehicles flying laps of their own would; a lap is sent late only while the vehicle still waits
for the θ of its previous one. Printed per (K, W): laps answered per second, θ latency (lap sent →
bias_update received) p50 / p95 / max, the share of laps answered within one lap period, and laps
refused or unanswered.

    .venv/bin/python -m benchmarks.load [--vehicles 1,4,16,64] [--workers 1,2] [--laps 3] [--framework ribe]

Not a test: it prints (the default grid takes ~10 minutes on 2 cores).
"""
from __future__ import annotations

import argparse
import dataclasses
import threading
import time

import numpy as np
from uwb_ibe.api import single_threaded_blas


def record(lap_seconds: float, laps: int, framework: str):
    """(hello body, [lap logs]) of a base flight of setup A with laps of ``lap_seconds``."""
    from uwb_ibe.protocol.path import ReferencePath
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import fly, hello_body

    sc = load_scenario("A")
    sc = dataclasses.replace(sc, reference_speed=ReferencePath(sc.waypoints).length / lap_seconds)
    res = fly(sc, "base", laps, 0, keep_logs=True)
    logs = [{k: v for k, v in log.items() if not k.startswith("true_") and k != "range_los"} for log in res.logs]
    return hello_body(sc, framework), logs


def vehicle(k, K, endpoint, hello, logs, period, laps, t0, out):
    """One vehicle's flight: hello, then ``laps`` laps sent on its schedule; (latency s | None) per lap into out[k]."""
    from uwb_ibe.onboard.link import LinkClient

    # patient: a saturated server answers late, and a re-sent lap would only add load
    link = LinkClient(endpoint, f"load-{K}-{k}", hello, timeout_s=40 * period, resend_s=40 * period)
    rows = out[k] = []
    try:
        link.connect(timeout_s=10 * period, refuse=False)
        for j in range(1, laps + 1):
            due = t0 + (k / K + j) * period  # the end of lap j of this vehicle
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            sent = time.perf_counter()
            reply = link.end_of_lap(j, logs[(j - 1) % len(logs)], 0.0)
            rows.append((sent, time.perf_counter() - sent if reply is not None else None,
                         None if reply is None else reply.get("status")))
    finally:
        link.close()


def run(K, W, hello, logs, period, laps):
    from tests.util import start_server

    server = start_server("--bind", "tcp://127.0.0.1:*", "--quiet", "--workers", str(W),
                          "--max-sessions", str(max(256, 2 * K)))
    out = {}
    try:
        t0 = time.perf_counter() + 2.0  # the hellos first
        threads = [threading.Thread(target=vehicle, args=(k, K, server.endpoint, hello, logs, period, laps, t0, out),
                                    daemon=True) for k in range(K)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        server.terminate()
        server.wait(timeout=30)
    rows = [r for k in out for r in out[k]]
    lat = np.array([r[1] for r in rows if r[1] is not None])
    answered = [r for r in rows if r[1] is not None]
    span = max(r[0] + r[1] for r in answered) - min(r[0] for r in rows) if answered else float("nan")
    updated = sum(1 for r in answered if r[2] == "updated")
    return {"K": K, "W": W, "laps": len(rows), "answered": len(answered), "updated": updated,
            "laps_per_s": len(answered) / span if answered else 0.0,
            "p50": np.percentile(lat, 50) if lat.size else np.nan, "p95": np.percentile(lat, 95) if lat.size else np.nan,
            "max": lat.max() if lat.size else np.nan, "within": float(np.mean(lat < period)) if lat.size else 0.0}


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", default="1,4,16,64")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--laps", type=int, default=3, help="laps each vehicle sends")
    ap.add_argument("--lap-seconds", type=float, default=15.0)
    ap.add_argument("--framework", default="ribe")
    args = ap.parse_args(argv)
    from benchmarks.closed_loop import machine

    hello, logs = record(args.lap_seconds, 3, args.framework)
    print(f"machine: {machine()}")
    print(f"{args.framework} laps of {args.lap_seconds:.0f} s (setup A), {args.laps} laps per vehicle, one server per row")
    print(f"{'vehicles':>8s} {'workers':>7s} {'laps':>5s} {'answered':>8s} {'laps/s':>7s} {'p50 s':>6s} {'p95 s':>6s} "
          f"{'max s':>6s} {'< 1 lap':>7s}")
    for K in (int(x) for x in args.vehicles.split(",")):
        for W in (int(x) for x in args.workers.split(",")):
            r = run(K, W, hello, logs, args.lap_seconds, args.laps)
            print(f"{K:8d} {W:7d} {r['laps']:5d} {r['answered']:8d} {r['laps_per_s']:7.2f} {r['p50']:6.2f} "
                  f"{r['p95']:6.2f} {r['max']:6.2f} {100 * r['within']:6.0f}%", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: the offboard update of one lap, each stage timed (classifier, MAP, errors, RLS).

Flies setup A with the reference speed lowered so that one lap lasts 15 s (the thesis's lap),
records a few laps, and runs the RIBE pipeline of a server session over them, printing per lap the
wall time of every stage, the ratio lap duration / update time, and the accuracy diagnostics.
Before lap 1 it runs the warm-up a server's workers run at start (``uwb_ibe.offboard.frameworks.warm_up``),
so lap 1 is what a vehicle's first lap costs; it is reported apart from the median, because it
does more work (it reclassifies with its own MAP). Not a test.

    .venv/bin/python -m benchmarks.offboard [--laps 4] [--lap-seconds 15] [--framework ribe]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from benchmarks.closed_loop import machine, python_speed
from uwb_ibe.offboard.frameworks import warm_up
from uwb_ibe.offboard.session import Session
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body
from uwb_ibe.api import single_threaded_blas


def main(argv=None):
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=int, default=4)
    ap.add_argument("--lap-seconds", type=float, default=15.0)
    ap.add_argument("--framework", default="ribe")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sc = load_scenario("A")
    length = ReferencePath(sc.waypoints).length
    sc = dataclasses.replace(sc, reference_speed=length / args.lap_seconds)
    print(f"machine: {machine()}; a 10M-step Python loop takes {python_speed():.2f} s")
    print(f"setup A at {sc.reference_speed:.3f} m/s (a {args.lap_seconds:.0f} s lap), framework {args.framework}, "
          f"{args.laps} laps")
    res = fly(sc, "base", args.laps, args.seed, keep_logs=True)
    # what a server's worker does at start (offboard/workers.py), so lap 1 is the first lap a
    # vehicle sees after the server started
    warm0 = time.perf_counter()
    warm_up()
    print(f"warm-up at server start: {time.perf_counter() - warm0:.2f} s")
    session = Session("bench", hello_body(sc, args.framework))
    stages = ("classifier", "map", "errors", "rls", "total")
    print(f"{'lap':>3s} {'dur s':>6s} " + " ".join(f"{s:>10s}" for s in stages) + "  lap/update  MAP err  precision recall")
    totals = []
    for j, (row, log) in enumerate(zip(res.iterations, res.logs), 1):
        upd = session.process({"iteration": j, "baro_offset": 0.0, **log})
        t = upd.get("timings", {})
        d = upd.get("diagnostics", {})
        if j > 1:
            totals.append(t.get("total", np.nan))
        print(f"{j:3d} {row['duration_s']:6.2f} " + " ".join(f"{t.get(s, float('nan')):10.3f}" for s in stages)
              + f"  {row['duration_s'] / t.get('total', np.nan):9.1f}x  {d.get('map_position_error_median', np.nan):6.3f}"
              + f"  {d.get('reliable_precision', np.nan):9.3f} {d.get('reliable_recall', np.nan):6.3f}"
              + ("  (the first lap after the warm-up)" if j == 1 else "") + (f"  {upd['status']}: {upd.get('reason')}" if upd['status'] != "updated" else ""))
    if totals:
        print(f"laps 2..{args.laps}: offboard update median {np.median(totals):.3f} s, "
              f"max {np.max(totals):.3f} s; lap duration per update {args.lap_seconds / np.median(totals):.1f}x")


if __name__ == "__main__":
    sys.exit(main())

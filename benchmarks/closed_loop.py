"""Benchmark: closed-loop simulation speed (simulated seconds per wall second).

Flies setup A with the local frameworks, each twice in the same sitting: with the Python periods
(``SimulatorSource.compiled = False``: the simulator's ``next_step`` and the runner's ``step``,
the reference; and the SBE's numpy steps, ``SequentialBiasEstimator.compiled = False``) and with
the compiled closed loop (``uwb_ibe.fast_loop``) and SBE kernels (the defaults), and prints
the real-time ratio of each, the speed-up, and the share of wall time spent in the dynamics +
sensors (sim), the online estimator, the controller, the lap log and the compiled blocks, plus the
machine it ran on. Not a test: it asserts nothing.

    .venv/bin/python -m benchmarks.closed_loop [--laps 10] [--setup A] [--frameworks base,oracle,truth]
"""
from __future__ import annotations

import argparse
import os
import platform
import sys

from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly
from uwb_ibe.onboard.sbe import SequentialBiasEstimator
from uwb_ibe.sim_source import SimulatorSource
from uwb_ibe.api import single_threaded_blas


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical cores, Python {platform.python_version()}, {platform.system()}"


def python_speed() -> float:
    """Seconds this machine takes for a fixed pure-Python loop (10 million additions), best of
    3: the same code's ratio moves with it, so runs of different sittings or machines compare
    only through it (a shared host may run several times slower than on another day)."""
    import time

    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        s = 0
        for i in range(10_000_000):
            s += i
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None):
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=int, default=10)
    ap.add_argument("--setup", default="A")
    ap.add_argument("--frameworks", default="base,oracle,truth")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    scenario = load_scenario(args.setup)
    print(f"machine: {machine()}; a 10M-step Python loop takes {python_speed():.2f} s")
    print(f"setup {args.setup}, {args.laps} laps, seed {args.seed}, one process (one core)")
    for fw in args.frameworks.split(","):  # warm-up: the compiled kernels built (first run) or loaded from cache
        fly(scenario, fw, 1, args.seed)
    print(f"{'framework':10s} {'periods':9s} {'sim s':>7s} {'wall s':>7s} {'ratio':>7s}   "
          "share: sim  estimator  controller  logger  compiled  other")
    for fw in args.frameworks.split(","):
        ratios = []
        for compiled in (False, True):
            SimulatorSource.compiled = SequentialBiasEstimator.compiled = compiled
            r = fly(scenario, fw, args.laps, args.seed)
            t = r.timing
            parts = [t["dynamics_and_sensors"], t["estimator"], t["controller"], t["logger"], t.get("compiled", 0.0)]
            share = parts + [r.wall_time_s - sum(parts)]
            ratios.append(r.sim_time_s / r.wall_time_s)
            print(f"{fw:10s} {'compiled' if compiled else 'python':9s} {r.sim_time_s:7.1f} {r.wall_time_s:7.2f} "
                  f"{ratios[-1]:6.1f}x   " + "  ".join(f"{100 * x / r.wall_time_s:4.0f}%" for x in share), flush=True)
        print(f"{fw:10s} python -> compiled: {ratios[0]:.1f}x -> {ratios[1]:.1f}x real time "
              f"({ratios[1] / ratios[0]:.1f} times faster)", flush=True)
    SimulatorSource.compiled = SequentialBiasEstimator.compiled = True

if __name__ == "__main__":
    sys.exit(main())

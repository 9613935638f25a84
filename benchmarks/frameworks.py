"""Accuracy benchmark of the local frameworks (truth, base, oracle) on the shipped setups.

Prints a markdown table: per setup and framework, the mean over seeds of the lap MAEs
(p, v, ξ, ξ̇) over laps 2..N, the worst lap's MAE ξ (divergence check), the lap duration, and the
oracle's reduction of MAE p against base. Runs the flights in parallel over the machine's cores.

    .venv/bin/python benchmarks/frameworks.py [--laps 20] [--seeds 3] [--setups A,B]
"""
from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from uwb_ibe.api import single_threaded_blas

FRAMEWORKS = ("truth", "base", "oracle")


def _run(job):
    setup, fw, seed, laps = job
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import fly

    return job, fly(load_scenario(setup), fw, laps, seed).iterations


def main(argv=None):
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--setups", default="A,B")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    jobs = [(s, fw, seed, args.laps) for s in args.setups.split(",") for fw in FRAMEWORKS for seed in range(args.seeds)]
    results = {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for (setup, fw, seed, _), rows in pool.map(_run, jobs):
            results[(setup, fw, seed)] = rows
            print(f"done {setup} {fw} seed {seed}", file=sys.stderr, flush=True)
    print(f"{args.laps} laps, seeds 0..{args.seeds - 1}; means over laps 2..{args.laps} and seeds\n")
    print("| setup | framework | MAE p (m) | MAE v (m/s) | MAE ξ (m) | MAE ξ̇ (m/s) | worst lap ξ (m) | lap (s) |")
    print("|---|---|---|---|---|---|---|---|")
    summary = {}
    for setup in args.setups.split(","):
        for fw in FRAMEWORKS:
            rows = [r for seed in range(args.seeds) for r in results[(setup, fw, seed)][1:]]
            m = {k: float(np.mean([r[k] for r in rows])) for k in ("mae_p", "mae_v", "mae_xi", "mae_xi_dot", "duration_s")}
            worst = max(r["mae_xi"] for r in rows)
            summary[(setup, fw)] = m
            print(f"| {setup} | {fw} | {m['mae_p']:.3f} | {m['mae_v']:.3f} | {m['mae_xi']:.3f} | "
                  f"{m['mae_xi_dot']:.3f} | {worst:.3f} | {m['duration_s']:.2f} |")
    print()
    for setup in args.setups.split(","):
        b, o = summary[(setup, "base")], summary[(setup, "oracle")]
        print(f"setup {setup}: oracle vs base: MAE p {100 * (1 - o['mae_p'] / b['mae_p']):.0f} % lower, "
              f"MAE ξ {100 * (1 - o['mae_xi'] / b['mae_xi']):.0f} % lower")


if __name__ == "__main__":
    sys.exit(main())

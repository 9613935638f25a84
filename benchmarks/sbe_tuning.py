"""The SBE tuned per run family, as the thesis did ("in simulation Σbias and P̃0 are tuned
accordingly", 4-1-1).

For each family of SBE runs on the results page (the SBE experiments of
``uwb_ibe.experiments.experiments``: match, mismatch and real on A, real on B, N_b 11 and 3, the
constant-bias runs), a grid of √P̃0 (``initial_bias_std``) × √Σbias (``bias_process_std``) is flown
with the family's setup, variant and lap count on a tuning seed the page does not use (100; the
page flies 0..2). The criterion: the lowest mean MAE p over all laps of the run — a run that
diverges late pays for it, one that lost the vehicle ranks last. Prints every run's score, the
chosen pair per family and whether ``uwb_ibe.experiments.SBE_FAMILY_TUNING`` (what the page flies)
holds them. Not a test.

    .venv/bin/python -m benchmarks.sbe_tuning [--seed 100] [--workers 2]
"""
from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from benchmarks.closed_loop import machine
from uwb_ibe.campaign import cluster_client, run_jobs
from uwb_ibe.experiments import SBE_FAMILY_TUNING, Experiment, _run, experiments
from uwb_ibe.api import single_threaded_blas

#: the grid, m: √P̃0 (the thesis's real-flight value 0.001, one below it, larger ones) × √Σbias per step
INITIAL_BIAS_STD = (0.0003, 0.001, 0.01, 0.05, 0.2)
BIAS_PROCESS_STD = (0.0, 1e-6, 1e-5, 1e-4)


def score(doc) -> float:
    """Mean MAE p over the run's laps; inf for a run that lost the vehicle."""
    if "diverged" in doc or not doc["iterations"]:
        return float("inf")
    return float(np.mean([r["mae_p"] for r in doc["iterations"]]))


def main(argv=None):
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    families = [e for e in experiments() if e.label in SBE_FAMILY_TUNING]
    jobs = []
    for exp, (p0, q) in itertools.product(families, itertools.product(INITIAL_BIAS_STD, BIAS_PROCESS_STD)):
        tuned = Experiment(exp.label, exp.setup, exp.framework, exp.laps, exp.variant,
                           (("initial_bias_std", p0), ("bias_process_std", q)))
        jobs.append((tuned, args.seed, None))
    print(f"machine: {machine()}; {len(families)} families × {len(INITIAL_BIAS_STD) * len(BIAS_PROCESS_STD)} "
          f"settings, seed {args.seed}: {len(jobs)} runs")
    scores = {}
    t0 = time.perf_counter()

    def arrived(job, doc):
        exp = job[0]
        scores[(exp.label, exp.tuning)] = score(doc)
        print(f"[{len(scores)}/{len(jobs)}] {exp.label} P0 {exp.tuning[0][1]:g} Q {exp.tuning[1][1]:g}: "
              f"mean MAE p {scores[(exp.label, exp.tuning)]:.4f} m", flush=True)

    with cluster_client(None, args.workers) as client:
        run_jobs(client, _run, jobs, arrived)
    print(f"{time.perf_counter() - t0:.0f} s")
    print("\n| family | laps | " + " | ".join(f"P̃0 {p0:g}²" for p0 in INITIAL_BIAS_STD) + " | chosen (√P̃0, √Σbias) | "
          "SBE_FAMILY_TUNING |")
    print("|---|---|" + "---|" * len(INITIAL_BIAS_STD) + "---|---|")
    ok = True
    for exp in families:
        cells = []
        for p0 in INITIAL_BIAS_STD:
            vals = [scores[(exp.label, (("initial_bias_std", p0), ("bias_process_std", q)))] for q in BIAS_PROCESS_STD]
            cells.append(" / ".join("lost" if not np.isfinite(v) else f"{v:.3f}" for v in vals))
        best = min(itertools.product(INITIAL_BIAS_STD, BIAS_PROCESS_STD),
                   key=lambda pq: scores[(exp.label, (("initial_bias_std", pq[0]), ("bias_process_std", pq[1])))])
        held = SBE_FAMILY_TUNING[exp.label]
        same = (held["initial_bias_std"], held["bias_process_std"]) == best
        ok &= same
        print(f"| {exp.label} | {exp.laps} | " + " | ".join(cells) + f" | ({best[0]:g}, {best[1]:g}) | "
              f"{'the same' if same else 'differs: ' + str(held)} |")
    print("\ncells: mean MAE p (m) for √Σbias = " + " / ".join(f"{q:g}" for q in BIAS_PROCESS_STD))
    print("SBE_FAMILY_TUNING holds the chosen settings" if ok else "SBE_FAMILY_TUNING differs from the search")


if __name__ == "__main__":
    main()

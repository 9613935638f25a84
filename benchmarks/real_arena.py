"""The realistic-arena acceptance figures: base, robust and ribe on A-real and B-real, 3 seeds ×
30 laps (sim/scenarios). Runs that are missing under ``--runs`` are flown
first (``uwb_ibe.compare.run_one``, one process per ``--workers``), then it prints, per setup:

* MAE ξ over laps 10–30 against base (pooled over the seeds, and per seed);
* the worst 5-lap average of MAE ξ after lap 3 against base's same laps, per seed;
* RIBE's learned antenna offsets (the last lap's MAP, ``diagnostics.antenna_offset_a``) against
  the scenario's constant offsets (drawn + antenna offset + the LOS excess mean), rms over all
  anchors and over the anchors in line of sight on at least 30 % of their ranges (an anchor that
  is obstructed everywhere has no offset separate from its NLOS bias);
* how often laps were kept, and the held-out check's verdicts.

    .venv/bin/python -m benchmarks.real_arena --runs real-arena-runs [--workers 2] [--laps 30]

Not a test: it prints (flying all 18 runs takes under a minute on 2 cores).
"""
from __future__ import annotations

import argparse
import json
import platform
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from uwb_ibe.api import single_threaded_blas

SETUPS = ("A-real", "B-real")
FRAMEWORKS = ("base", "robust", "ribe")
SEEDS = (0, 1, 2)


def _metrics(runs: Path, framework: str, setup: str, seed: int) -> Path:
    return runs / f"{framework}_{setup}" / f"seed{seed}" / "metrics.json"


def _fly(args):
    from uwb_ibe.compare import run_one

    runs, framework, setup, seed, laps = args
    run_one(setup, framework, seed, laps, out=str(_metrics(Path(runs), framework, setup, seed).parent), timeout_s=300)
    return args


def true_offsets(setup: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(A,) the scenario's constant range offset per anchor for ``seed`` (m), and (A,) the share of
    a base lap's ranges of each anchor that are in line of sight."""
    from uwb_ibe.protocol.path import ReferencePath
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.sim.world import World
    from uwb_ibe.flight import fly

    sc = load_scenario(setup)
    world = World(sc, ReferencePath(sc.waypoints), seed)
    log = fly(sc, "base", 1, seed, keep_logs=True).logs[0]
    los_share = np.array([log["range_los"][log["range_anchor"] == a].mean() for a in range(sc.n_anchors)])
    return world.range_offsets + sc.sensors.uwb.los_excess_mean, los_share


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=Path, required=True, help="directory of the runs (reused where present)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--laps", type=int, default=30)
    args = ap.parse_args(argv)
    todo = [(str(args.runs), fw, s, k, args.laps) for s in SETUPS for fw in FRAMEWORKS for k in SEEDS
            if not _metrics(args.runs, fw, s, k).exists()]
    if todo:
        print(f"flying {len(todo)} runs with {args.workers} worker(s)", flush=True)
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            for _, fw, s, k, _ in pool.map(_fly, todo):
                print(f"  done {fw} {s} seed {k}", flush=True)
    print(f"machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}")
    for s in SETUPS:
        docs = {fw: [json.loads(_metrics(args.runs, fw, s, k).read_text()) for k in SEEDS] for fw in FRAMEWORKS}
        xi = {fw: [np.array([r["mae_xi"] for r in d["iterations"]]) for d in docs[fw]] for fw in FRAMEWORKS}
        base = xi["base"]
        print(f"{s}: MAE ξ laps 10-{args.laps}, base {np.mean([b[9:].mean() for b in base]):.3f} m")
        for fw in ("robust", "ribe"):
            lost = [d.get("diverged") for d in docs[fw]]
            if any(lost):
                print(f"  {fw:6s} lost the vehicle: " + "; ".join(f"seed {k}: {m}" for k, m in zip(SEEDS, lost) if m))
                continue
            pooled = 1 - np.mean([x[9:].mean() for x in xi[fw]]) / np.mean([b[9:].mean() for b in base])
            per = [1 - x[9:].mean() / b[9:].mean() for x, b in zip(xi[fw], base)]
            worst = [max(x[k:k + 5].mean() / b[k:k + 5].mean() for k in range(3, len(x) - 4)) for x, b in zip(xi[fw], base)]
            print(f"  {fw:6s} {np.mean([x[9:].mean() for x in xi[fw]]):.3f} m, {100 * pooled:.1f} % below base "
                  f"(seeds {', '.join(f'{100 * p:.1f} %' for p in per)}); worst 5-lap average after lap 3 / base's: "
                  + ", ".join(f"{w:.2f}" for w in worst))
        rms_all, rms_seen = [], []
        for k, d in zip(SEEDS, docs["ribe"]):
            truth, los_share = true_offsets(s, k)
            seen = los_share >= 0.3
            o = d["iterations"][-1]["offboard"]
            miss = np.array([o[f"antenna_offset_{a}"] for a in range(truth.size)]) - truth
            rms_all.append(np.sqrt(np.mean(miss ** 2)))
            rms_seen.append(np.sqrt(np.mean(miss[seen] ** 2)))
            print(f"  ribe seed {k}: offsets − truth (m) " + " ".join(f"{m:+.3f}{'' if v else '*'}" for m, v in zip(miss, seen)))
        print("  (* in line of sight on " + ", ".join(f"anchor {a}: {100 * los_share[a]:.0f} %" for a in np.flatnonzero(~seen))
              + " of its ranges)")
        print(f"  ribe offsets rms: all anchors {', '.join(f'{r:.3f}' for r in rms_all)} m; "
              f"anchors in line of sight {', '.join(f'{r:.3f}' for r in rms_seen)} m")
        rows = [r.get("offboard", {}) for d in docs["ribe"] for r in d["iterations"]]
        count = lambda key: {v: sum(1 for r in rows if str(r.get(key)) == v) for v in sorted({str(r.get(key)) for r in rows})}  # noqa: E731
        print(f"  ribe laps: {count('status')}; held-out verdicts: {count('holdout_verdict')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

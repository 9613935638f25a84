"""Real flights as test cases (``uwb_ibe.real_flights``): every flight under FLIGHTS imported and
replayed with base, ribe, ribe-free (ribe without the profile's hardware keys), ribe-thesis,
ribe-const, mc and robust, and the truth's constant θ beside them. Per flight it prints:

* MAE p on laps ≥ 3 (m) and its change against base, and the worst 3-lap window after lap 2
  against base's same laps (< 1: better);
* the MAP's median position error on laps ≥ 3, the lap's mean error (a shift of the lap, the
  median over those laps) and the median error less that shift;
* the learned antenna offsets (the last lap's) against the truth's constant offsets (each anchor's
  median true range error): the common part's error, the per-anchor rms, and the size of the
  shift of the lap that explains them (``real_flights.offset_shift``);
* the classifier's precision and recall against labels from the truth (``importing.los_labels``);
* the learned offsets against the truth's delays (each anchor's median error over the ranges
  near the flight's common offset: ``truth_offsets``' ``delay``): the common part's error and
  the per-anchor rms;
* with the truth alone: the shift of the lap that the line-of-sight ranges prefer under the MAP's
  deviation prior (``real_flights.shift_under_deviation_prior``) and the ranges' time offset against
  the truth (``real_flights.range_time_offset``).

    .venv/bin/python -m benchmarks.real_flights FLIGHTS --runs real-flight-runs \\
        [--tuning profiles/crazyflie-loco-flowdeck.toml] [--gate X,Y,Z] [--workers 2]

FLIGHTS: a folder of flights in the CSV layout of docs/importing.md (each with its ground truth),
or one flight. Each flight is cut at ``--gate`` (default: where it took off, at its median flying
height) within ``--gate-radius`` and above ``--airborne-above``. One tuning (a vehicle profile, and
``--set KEY=VALUE``) serves every framework: its noise model is the vehicle's for base as for the
learners. Imports and replays already under ``--runs`` are reused (delete them to redo). The
summary (``--runs``/summary.json) is what ``uwb-ibe results --real-flights FILE`` puts on the
results page. Not a test: it prints (its time: docs/benchmarks.md).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from uwb_ibe import real_flights as rf
from uwb_ibe.api import single_threaded_blas

DEFAULT_TUNING = Path(__file__).resolve().parent.parent / "profiles" / "crazyflie-loco-flowdeck.toml"


def _machine() -> str:
    """The CPU's model name and core count (Linux), else the architecture."""
    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.machine()
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _pct(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:+.0f} %"


def _f(x, fmt=".3f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


def _shift(v) -> str:
    return "-" if v is None else " ".join(f"{x:+.3f}" for x in v)


def print_report(rep: dict) -> None:
    print(f"\n{rep['flight']}: truth's constant offsets (m) " + " ".join(f"{c:+.3f}" for c in rep["truth_constant_offsets"])
          + f"; mean range error {rep['truth_mean_error']:+.3f} m; line-of-sight share per anchor "
          + " ".join(f"{x:.2f}" for x in rep.get("los_share", [])))
    if "truth_shift" in rep:
        print("  with the truth: the shift of the lap its line-of-sight ranges prefer under the deviation prior "
              + "; ".join(f"σ_d {sd}: {_shift(d)} m" for sd, d in rep["truth_shift"].items())
              + f"; the ranges' time offset against the truth {1000 * rep['truth_time_offset_s']:+.0f} ms")
    print("  framework     MAE p≥3  vs base  worst3/base  MAP err  common off  dev rms  as shift  precision  recall  MAP shift (x, y, z)   less shift  delay off  dev rms  θ level off  θ rms")
    for fw, row in rep["frameworks"].items():
        if "error" in row:
            print(f"  {fw:12s}  failed: {row['error']}")
            continue
        print(f"  {fw:12s}  {_f(row.get('mae_p'))}  {_pct(row.get('vs_base')):>7s}  {_f(row.get('worst_window_vs_base'), '.2f'):>10s}"
              f"  {_f(row.get('map_error_median')):>7s}  {_f(row.get('common_offset_error'), '+.3f'):>10s}"
              f"  {_f(row.get('deviation_rms')):>7s}  {_f(row.get('offset_shift')):>8s}  {_f(row.get('precision'), '.2f'):>9s}"
              f"  {_f(row.get('recall'), '.2f'):>6s}  {_shift(row.get('map_shift')):>19s}  {_f(row.get('map_error_unshifted')):>10s}"
              f"  {_f(row.get('common_delay_error'), '+.3f'):>9s}  {_f(row.get('delay_deviation_rms')):>7s}"
              f"  {_f(row.get('level_common_error'), '+.3f'):>11s}  {_f(row.get('level_rms')):>5s}")


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("flights", type=Path, help="a folder of CSV flights (or one flight)")
    ap.add_argument("--runs", type=Path, required=True, help="working folder: imports, replays, summary.json")
    ap.add_argument("--tuning", type=Path, default=DEFAULT_TUNING, help="vehicle profile for every framework")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--frameworks", default=",".join(rf.FRAMEWORKS))
    ap.add_argument("--gate", default=None, metavar="X,Y,Z", help="lap gate (default: the take-off point, auto)")
    ap.add_argument("--gate-radius", type=float, default=rf.ImportOptions.gate_radius)
    ap.add_argument("--airborne-above", type=float, default=rf.ImportOptions.airborne_above)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    from uwb_ibe.onboard.estimator import EstimatorConfig, config_with_tuning
    from uwb_ibe.protocol.tuning import HARDWARE_KEYS

    flights = rf.find_flights(args.flights)
    if not flights:
        ap.error(f"{args.flights}: no flight (a folder with uwb.csv, imu.csv and groundtruth.csv)")
    from uwb_ibe.tuning_files import tuning_overrides   # as the CLI reads --tuning FILE and --set KEY=VALUE

    tuning = tuning_overrides(args.tuning, args.settings)
    frameworks = tuple(args.frameworks.split(","))
    options = rf.ImportOptions(gate=tuple(float(x) for x in args.gate.split(",")) if args.gate else None,
                               gate_radius=args.gate_radius, airborne_above=args.airborne_above)
    config = config_with_tuning(EstimatorConfig(), {k: v for k, v in tuning.items() if k not in HARDWARE_KEYS})
    print(f"machine: {_machine()}; {len(flights)} flight(s); tuning {args.tuning.name if args.tuning else '-'} "
          f"{args.settings or ''}")
    reports = []
    for src in flights:
        name = src.name
        work = args.runs / name
        logs = work / "logs"
        t0 = time.perf_counter()
        if not (logs / "hello.msgpack").exists():
            summary = rf.import_flight(src, logs, options, config,
                                       {k: v for k, v in tuning.items() if k in HARDWARE_KEYS})
            print(f"{name}: imported {summary['laps']} laps (gate {np.round(summary['gate'], 2).tolist()})", flush=True)
        runs = {}
        todo = [fw for fw in frameworks if not (work / f"{fw}.json").exists()]
        if todo:
            for fw, doc in rf.replay_all(logs, tuning, todo, workers=args.workers).items():
                (work / f"{fw}.json").write_text(json.dumps(doc, default=float))
        for fw in frameworks:
            runs[fw] = json.loads((work / f"{fw}.json").read_text())
        truth = {**rf.truth_offsets(logs), **rf.truth_geometry(logs)}
        if not (work / "const-truth.json").exists():
            (work / "const-truth.json").write_text(json.dumps(rf.const_reference(logs, tuning, truth), default=float))
        runs["const-truth"] = json.loads((work / "const-truth.json").read_text())
        rep = rf.flight_report(name, runs, truth)
        reports.append(rep)
        print_report(rep)
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    # the command as the page shows it: the folders by their roles, not this machine's paths
    given = list(argv if argv is not None else sys.argv[1:])
    shown = ["FLIGHTS" if a == str(args.flights) else "RUNS" if a == str(args.runs) else a for a in given]
    rf.write_summary(reports, args.runs / "summary.json",
                     {"command": "python -m benchmarks.real_flights " + " ".join(shown), "tuning": tuning,
                      "machine": _machine()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

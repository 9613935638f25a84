"""Real TDOA flights as test cases: every Crazyflie event log of a folder imported (``uwb-ibe
import crazyflie``'s path, ``uwb_ibe.crazyflie``), replayed with base, ribe, ribe-const, mc and robust
(``uwb_ibe.real_flights.replay_all``: the recorded sensors re-estimated with θ(j − 1), one vehicle
profile for every framework), and judged against the flight's motion capture. Per flight it prints
each framework's MAE of the position per lap (every flight imported without its height sensor, as
the profile has none), its mean over laps ≥ ``real_flights.FIRST_SCORED_LAP`` (θ from at least two laps
before) and its change against base's same laps, and ribe's reduction as a share of mc's.

    .venv/bin/python -m benchmarks.real_tdoa FLIGHTS --runs real-tdoa-runs \\
        [--tuning profiles/crazyflie-loco-tdoa.toml] [--gate 1.5,0,1.5] [--workers 2]

FLIGHTS: a folder with the logs and an ``anchors.csv`` (id,x_m,y_m,z_m), e.g. the UTIL dataset's
sd-card flights (W. Zhao et al., IJRR 2024; GitHub utiasDSL/util-uwb-dataset). Imports and replays
already under ``--runs`` are reused (delete them to redo). The summary (``--runs``/summary.json) is
what ``uwb-ibe results`` puts on the results page's TDOA section. Not a test: it prints.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.real_flights import _machine
from uwb_ibe import real_flights as rf
from uwb_ibe.api import single_threaded_blas

DEFAULT_TUNING = Path(__file__).resolve().parent.parent / "profiles" / "crazyflie-loco-tdoa.toml"
FRAMEWORKS = ("base", "ribe", "ribe-const", "mc", "robust")


def flight_logs(folder: Path) -> list[Path]:
    """The event logs of ``folder``: its files whose first byte is the event log's magic."""
    from uwb_ibe.crazyflie import MAGIC

    return sorted(p for p in folder.iterdir() if p.is_file() and p.read_bytes()[:1] == bytes([MAGIC]))


def scored(doc) -> list:
    """MAE p (m) of the laps of a replay, in order."""
    return [float(r["mae_p"]) for r in doc.get("iterations", []) if "mae_p" in r]


def tdoa_report(name: str, runs: dict, n_laps: int) -> dict:
    """Per framework: MAE p per lap (the imported laps only), its mean on laps ≥ FIRST_SCORED_LAP and
    its change against base's same laps; ribe's and ribe-const's share of mc's reduction."""
    k0 = rf.FIRST_SCORED_LAP - 1
    rows = {}
    for fw, doc in runs.items():
        if "error" in doc:
            rows[fw] = {"error": doc["error"]}
            continue
        mae = scored(doc)[:n_laps]
        rows[fw] = {"mae_p_laps": [round(x, 4) for x in mae]}
        if len(mae) > k0:
            rows[fw]["mae_p"] = float(np.mean(mae[k0:]))
    base = rows.get("base", {}).get("mae_p")
    for row in rows.values():
        if base and "mae_p" in row:
            row["vs_base"] = 1.0 - row["mae_p"] / base
    mc = rows.get("mc", {}).get("vs_base")
    for fw in ("ribe", "ribe-const"):
        if mc and "vs_base" in rows.get(fw, {}):
            rows[fw]["share_of_mc"] = rows[fw]["vs_base"] / mc
    return {"flight": name, "laps": n_laps, "frameworks": rows}


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("flights", type=Path, help="a folder of Crazyflie event logs with anchors.csv")
    ap.add_argument("--runs", type=Path, required=True, help="working folder: imports, replays, summary.json")
    ap.add_argument("--tuning", type=Path, default=DEFAULT_TUNING, help="vehicle profile for every framework")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--frameworks", default=",".join(FRAMEWORKS))
    ap.add_argument("--gate", default="1.5,0,1.5", metavar="X,Y,Z", help="lap gate, m (default: where the UTIL "
                    "flights' circles start)")
    ap.add_argument("--gate-radius", type=float, default=0.7)
    ap.add_argument("--airborne-above", type=float, default=0.3)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    from uwb_ibe.crazyflie import read_crazyflie_logs
    from uwb_ibe.importing import import_recording
    from uwb_ibe.onboard.estimator import EstimatorConfig, config_with_tuning
    from uwb_ibe.protocol.tuning import HARDWARE_KEYS
    from uwb_ibe.tuning_files import tuning_overrides

    anchors = args.flights / "anchors.csv"
    logs_found = flight_logs(args.flights) if args.flights.is_dir() else []
    if not logs_found or not anchors.exists():
        ap.error(f"{args.flights}: needs Crazyflie event logs and an anchors.csv")
    tuning = tuning_overrides(args.tuning, args.settings)
    frameworks = tuple(args.frameworks.split(","))
    config = config_with_tuning(EstimatorConfig(), {k: v for k, v in tuning.items() if k not in HARDWARE_KEYS})
    gate = np.array([float(x) for x in args.gate.split(",")])
    print(f"machine: {_machine()}; {len(logs_found)} flight(s); tuning {args.tuning.name} {args.settings or ''}")
    reports = []
    for src in logs_found:
        work = args.runs / src.name
        logs = work / "logs"
        t0 = time.perf_counter()
        if not (logs / "hello.msgpack").exists():
            # without a height sensor, as the profile: every flight judged alike (the one UTIL flight
            # with a barometer has it read metres off in the air, from the propellers' wash)
            rec = dataclasses.replace(read_crazyflie_logs([src], anchors), baro_time=np.zeros(0),
                                      baro_altitude=np.zeros(0))
            summary = import_recording(rec, logs, gate=gate, gate_radius=args.gate_radius,
                                       airborne_above=args.airborne_above, config=config)
            (work / "import.json").write_text(json.dumps({"laps": summary["laps"]}))
        n_laps = json.loads((work / "import.json").read_text())["laps"]
        todo = [fw for fw in frameworks if not (work / f"{fw}.json").exists()]
        if todo:
            for fw, doc in rf.replay_all(logs, tuning, todo, workers=args.workers).items():
                (work / f"{fw}.json").write_text(json.dumps(doc, default=float))
        runs = {fw: json.loads((work / f"{fw}.json").read_text()) for fw in frameworks}
        rep = tdoa_report(src.name, runs, n_laps)
        reports.append(rep)
        print(f"\n{src.name}: {n_laps} laps ({time.perf_counter() - t0:.0f} s)")
        print(f"  framework    MAE p per lap (m)                  laps ≥ {rf.FIRST_SCORED_LAP}   vs base   share of mc")
        for fw, row in rep["frameworks"].items():
            if "error" in row:
                print(f"  {fw:<12} {row['error']}")
                continue
            laps = " ".join(f"{x:.3f}" for x in row["mae_p_laps"])
            share = f"{100 * row['share_of_mc']:.0f} %" if "share_of_mc" in row else "-"
            print(f"  {fw:<12} {laps:<34} {row.get('mae_p', float('nan')):.3f}   "
                  f"{100 * row.get('vs_base', float('nan')):+5.0f} %   {share}")
    given = list(argv if argv is not None else sys.argv[1:])
    shown = ["FLIGHTS" if a == str(args.flights) else "RUNS" if a == str(args.runs) else a for a in given]
    rf.write_summary(reports, args.runs / "summary.json",
                     {"command": "python -m benchmarks.real_tdoa " + " ".join(shown), "tuning": tuning,
                      "machine": _machine()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

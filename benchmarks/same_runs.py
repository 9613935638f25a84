"""Are two `uwb-ibe results` (or compare) output directories the same campaign? Compares every
runs/*/seed*/metrics.json (or */seed*/metrics.json) apart from its wall-clock fields
(``wall_time_s``, ``offboard_latency_s``, the offboard ``time_*`` timings), and results.md apart
from the directory named in its command line — e.g. a local run against one through
``--scheduler`` (docs/benchmarks.md, "Campaigns on Dask"), or the runs of two versions of the code.
For runs that differ it prints the largest relative difference of a lap's MAE.

    .venv/bin/python -m benchmarks.same_runs DIR_A DIR_B
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

CLOCK = {"wall_time_s", "offboard_latency_s"}
MAE = ("mae_p", "mae_v", "mae_xi", "mae_xi_dot")


def deterministic(doc: dict) -> dict:
    """A metrics document without what the wall clock decides."""
    rows = [{k: ({a: b for a, b in v.items() if not a.startswith("time_")} if k == "offboard" else v)
             for k, v in r.items() if k not in CLOCK} for r in doc["iterations"]]
    return {**{k: v for k, v in doc.items() if k not in CLOCK and k != "iterations"}, "iterations": rows}


def main(argv=None) -> int:
    a, b = (Path(x) for x in (argv if argv is not None else sys.argv[1:]))
    pattern = "runs/*/seed*/metrics.json" if (a / "runs").is_dir() else "*/seed*/metrics.json"
    fa = sorted(p.relative_to(a) for p in a.glob(pattern))
    fb = sorted(p.relative_to(b) for p in b.glob(pattern))
    differ = [str(f) for f in fa if f in fb and deterministic(json.loads((a / f).read_text()))
              != deterministic(json.loads((b / f).read_text()))]
    print(f"{len(fa)} runs in {a}, {len(fb)} in {b}; the same runs: {fa == fb}")
    print("runs whose metrics differ (apart from wall-clock fields):", ", ".join(differ) or "none")
    for f in differ:  # by how much: the largest relative difference of a lap's MAE
        ra, rb = (json.loads((d / f).read_text())["iterations"] for d in (a, b))
        worst = max((abs(x[k] - y[k]) / max(abs(x[k]), 1e-300) for x, y in zip(ra, rb) for k in MAE
                     if k in x and k in y), default=float("nan"))
        print(f"  {f}: laps {len(ra)} / {len(rb)}, largest relative difference of a lap's MAE "
              f"({', '.join(MAE)}): {worst:.2e}")
    same_page = None
    if (a / "results.md").exists() and (b / "results.md").exists():
        same_page = (a / "results.md").read_text().replace(str(a), "OUT") == (b / "results.md").read_text().replace(str(b), "OUT")
        print("results.md equal apart from the output directory:", same_page)
    return 0 if fa == fb and not differ and same_page is not False else 1


if __name__ == "__main__":
    raise SystemExit(main())

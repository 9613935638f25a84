"""Reads a `uwb-ibe compare` output directory and prints the acceptance figures of the learning
frameworks: MAE ξ and ξ̇ over two lap windows against base and mc, the drift between the windows
(divergence check), and the offboard diagnostics recorded per lap (reliable precision and recall,
MAP position error, update time). Not a test: it prints.

    .venv/bin/python -m benchmarks.acceptance compare-out [--early 10:15] [--late 40:50]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from uwb_ibe.api import single_threaded_blas


def _window(text):
    lo, hi = (int(x) for x in text.split(":"))
    return lo, hi


def main(argv=None):
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("directory", type=Path)
    ap.add_argument("--early", type=_window, default=(10, 15))
    ap.add_argument("--late", type=_window, default=None)
    args = ap.parse_args(argv)
    runs = {}
    for f in sorted(args.directory.glob("*/seed*/metrics.json")):
        doc = json.loads(f.read_text())
        runs.setdefault(doc["framework"], []).append(doc)
    if not runs:
        print(f"no runs under {args.directory}", file=sys.stderr)
        return 2

    def mean(fw, key, window):
        lo, hi = window
        return float(np.mean([np.mean([r[key] for r in d["iterations"][lo - 1:hi]]) for d in runs[fw]]))

    windows = [args.early] + ([args.late] if args.late else [])
    for w in windows:
        print(f"laps {w[0]}-{w[1]}:")
        for fw in runs:
            xi, xid = mean(fw, "mae_xi", w), mean(fw, "mae_xi_dot", w)
            line = f"  {fw:10s} MAE ξ {xi:.4f} m  MAE ξ̇ {xid:.4f} m/s  MAE p {mean(fw, 'mae_p', w):.4f} m"
            if "base" in runs and fw != "base":
                line += f"  | ξ {100 * (1 - xi / mean('base', 'mae_xi', w)):.1f} % below base"
            if "mc" in runs and fw not in ("mc", "base"):
                line += f"  | ξ̇ {100 * (xid / mean('mc', 'mae_xi_dot', w) - 1):+.1f} % vs mc"
            print(line)
    if args.late:
        print(f"drift laps {args.late[0]}-{args.late[1]} vs {args.early[0]}-{args.early[1]} (MAE ξ, per seed):")
        for fw in runs:
            per = [np.mean([r["mae_xi"] for r in d["iterations"][args.late[0] - 1:args.late[1]]])
                   / np.mean([r["mae_xi"] for r in d["iterations"][args.early[0] - 1:args.early[1]]]) - 1 for d in runs[fw]]
            print(f"  {fw:10s} " + "  ".join(f"{100 * p:+.1f} %" for p in per))
    print("offboard diagnostics (all laps, all seeds):")
    for fw, docs in runs.items():
        rows = [r.get("offboard", {}) for d in docs for r in d["iterations"]]
        keys = ("reliable_precision", "reliable_recall", "classifier_precision", "classifier_recall",
                "map_position_error_median", "time_total")
        vals = {k: [r[k] for r in rows if isinstance(r.get(k), (int, float))] for k in keys}
        if not any(vals.values()):
            continue
        kept = sum(r.get("status") == "kept" for r in rows)
        print(f"  {fw:10s} " + "  ".join(f"{k} median {np.median(v):.3f} (min {np.min(v):.3f}, max {np.max(v):.3f})"
                                          for k, v in vals.items() if v) + f"  kept {kept}/{len(rows)}")


if __name__ == "__main__":
    sys.exit(main())

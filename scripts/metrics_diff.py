"""Compare runs' metrics.json in every field but wall times and latencies (a refactor check).

    python scripts/metrics_diff.py BEFORE_DIR AFTER_DIR NAME [NAME ...]

compares BEFORE_DIR/NAME/metrics.json with AFTER_DIR/NAME/metrics.json for each NAME, ignoring
``wall_time_s``, each lap's ``offboard_latency_s`` and the offboard ``time_*`` stage timings;
prints one line per run and every differing field; exit 1 if any run differs.
"""
from __future__ import annotations

import json
import sys


def comparable(doc: dict) -> dict:
    """The document without the fields that measure the machine rather than the flight."""
    doc = {k: v for k, v in doc.items() if k != "wall_time_s"}
    rows = []
    for row in doc["iterations"]:
        row = {k: v for k, v in row.items() if k != "offboard_latency_s"}
        if "offboard" in row:
            row["offboard"] = {k: v for k, v in row["offboard"].items() if not k.startswith("time_")}
        rows.append(row)
    doc["iterations"] = rows
    return doc


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    before, after, names = argv[0], argv[1], argv[2:]
    same_all = True
    for name in names:
        a = comparable(json.load(open(f"{before}/{name}/metrics.json")))
        b = comparable(json.load(open(f"{after}/{name}/metrics.json")))
        fields = sum(len(r) + len(r.get("offboard", {})) for r in a["iterations"])
        same = a == b
        same_all &= same
        print(f"{name}: {'equal' if same else 'DIFFERENT'} ({len(a['iterations'])} laps, {fields} fields compared)")
        for j, (ra, rb) in enumerate(zip(a["iterations"], b["iterations"]), 1):
            for key in sorted(set(ra) | set(rb)):
                if ra.get(key) != rb.get(key):
                    print(f"  lap {j} {key}: {ra.get(key)!r} → {rb.get(key)!r}")
        if len(a["iterations"]) != len(b["iterations"]):
            print(f"  laps: {len(a['iterations'])} → {len(b['iterations'])}")
        for key in sorted((set(a) | set(b)) - {"iterations"}):
            if a.get(key) != b.get(key):
                print(f"  {key}: {a.get(key)!r} → {b.get(key)!r}")
    return 0 if same_all else 1


if __name__ == "__main__":
    sys.exit(main())

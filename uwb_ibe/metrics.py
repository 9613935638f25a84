"""``metrics.json`` (the README, "Each run writes metrics.json"): the per-lap evaluation of one run."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

SCHEMA = "uwb-ibe/metrics/1"

__all__ = ["SCHEMA", "metrics_document", "write_json_atomic"]


def metrics_document(framework: str, setup: str, seed: int, result) -> dict:
    """The metrics document of a FlightResult: schema, framework, setup, seed, iterations
    (one row per lap, counted from 1), sim_time_s and wall_time_s."""
    doc = {
        "schema": SCHEMA,
        "framework": framework,
        "setup": setup,
        "seed": int(seed),
        "iterations": result.iterations,
        "sim_time_s": round(float(result.sim_time_s), 6),
        "wall_time_s": round(float(result.wall_time_s), 3),
    }
    worst = getattr(result, "timing", {}).get("worst_step_interval")
    if worst is not None:  # realtime runs: the largest wall-clock gap between control steps
        doc["worst_step_interval_s"] = round(float(worst), 6)
    return doc


def write_json_atomic(path, doc: dict) -> None:
    """Write ``doc`` as JSON to ``path`` via a temporary file and a rename, so a crash never
    leaves a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh, indent=1)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise

"""The calibration benchmark: fly a scenario, compute the real-arena table from its logs.

``calibrate(scenario, laps, seed)`` flies ``base`` and keeps its lap logs, computes every error
statistic of ``uwb_ibe.sim.calibration`` from them, then flies the two behaviour rows on the same seed:
``robust`` (Geman–McClure with the thesis's settings) against ``base``, and ``base`` with the
true constant offsets and variances applied (each anchor's mean range error and its variance
above the estimator's own σ_uwb², measured against the truth on the base flight, flown as the
``oracle`` framework's θ), plus the means alone for reference. Every flight flies the thesis's
nine-state filter (no gyro-bias state), as the real flight's numbers were measured. ``format_table`` prints it beside
the real column and the accepted band (``uwb-ibe calibrate``).
"""
from __future__ import annotations

import numpy as np

from uwb_ibe.protocol.bias import BiasProfiles, PiecewiseLinear
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.sim.calibration import REAL_ARENA, check, flight_statistics, range_error_sample, rows
from uwb_ibe.flight import FlightDiverged, estimator_config_for, fly

__all__ = ["calibrate", "calibration_refusal", "recorded_report", "recorded_flight_report", "constant_truth",
           "format_table", "report_document", "all_rows_hold"]


def constant_truth(logs, scenario, with_variance: bool = True) -> BiasProfiles:
    """Constant per-anchor profiles from lap logs with truth: mean = the anchor's mean range
    error (m), variance = its error variance minus the estimator's σ_uwb² (m², >= 0; zero with
    ``with_variance=False``), on a piece-wise linear parametrization with N_b = 1 knot value
    repeated (a constant function)."""
    sample = range_error_sample(logs, scenario.anchor_positions)
    A = scenario.n_anchors
    own = estimator_config_for(scenario).uwb_std ** 2
    mean = np.array([sample.error[sample.anchor == a].mean() for a in range(A)])
    var = np.array([max(sample.error[sample.anchor == a].var() - own, 0.0) for a in range(A)])
    param = PiecewiseLinear(4, ReferencePath(scenario.waypoints).length)
    ones = np.ones((1, param.n_basis))
    return BiasProfiles(param, mean[:, None] * ones, (var if with_variance else 0 * var)[:, None] * ones)


def _mae_p(result) -> float:
    return float(np.mean([row["mae_p"] for row in result.iterations]))


def _fly_mae(scenario, framework, laps, seed, notes, label, **kw) -> float:
    """MAE p of a flight; +inf (and a note) if the vehicle was lost (FlightDiverged)."""
    try:
        return _mae_p(fly(scenario, framework, laps, seed, **kw))
    except FlightDiverged as exc:
        notes.append(f"{label}: the vehicle was lost ({exc})")
        return float("inf")


def calibration_refusal(scenario) -> str | None:
    """The one line refusing to calibrate ``scenario``, or None: the statistics are those of two-way
    ranges to each anchor, which a TDOA scenario does not measure."""
    if scenario.sensors.tdoa:
        return (f"scenario {scenario.name} measures TDOA range differences; the calibration's statistics are of "
                "two-way ranges (calibrate its two-way twin, sensors.uwb_mode = \"twr\")")
    return None


def calibrate(scenario, laps: int = 20, seed: int = 0, progress=None) -> dict:
    """The calibration report of ``scenario`` (see module doc): {"stats", "values", "checks",
    "mae_p"} with checks {row: (values, holds)} for every row of uwb_ibe.sim.calibration.REAL_ARENA.
    ValueError for a scenario ``calibration_refusal`` refuses."""
    if refusal := calibration_refusal(scenario):
        raise ValueError(refusal)
    say = progress or (lambda text: None)
    # the real flight's behaviour rows were measured with the thesis's nine-state filter re-run
    # over its recorded sensors: the simulated ones fly the same filter
    nine = {"estimator_config": estimator_config_for(scenario, gyro_bias=False)}
    say(f"flying base, {laps} laps")
    base = fly(scenario, "base", laps, seed, keep_logs=True, **nine)
    stats = flight_statistics(base.logs, scenario.anchor_positions)
    values = rows(stats)
    mae, notes = {"base": _mae_p(base)}, []
    say("flying robust")
    mae["robust"] = _fly_mae(scenario, "robust", laps, seed, notes, "robust", **nine)
    say("flying base with the true constant offsets and variances")
    mae["constant"] = _fly_mae(scenario, "oracle", laps, seed, notes, "constant offsets and variances",
                               initial_bias=constant_truth(base.logs, scenario), **nine)
    say("flying base with the true constant offsets alone")
    mae["constant_mean"] = _fly_mae(scenario, "oracle", laps, seed, notes, "constant offsets alone",
                                    initial_bias=constant_truth(base.logs, scenario, with_variance=False), **nine)
    values["robust_vs_base"] = [100.0 * (mae["robust"] / mae["base"] - 1.0)]
    values["const_vs_base"] = [100.0 * (mae["constant"] / mae["base"] - 1.0)]
    return {"stats": stats, "values": values, "checks": check(values), "mae_p": mae, "notes": notes,
            "laps": laps, "seed": seed, "setup": scenario.name}


def recorded_report(logs, anchor_positions, name: str) -> dict:
    """The error rows of the calibration table for a recorded flight (lap logs with
    ``true_position``, e.g. a real flight with motion capture, written in the on-disk format):
    the same statistics as ``calibrate``, no behaviour rows (nothing is flown)."""
    stats = flight_statistics(logs, anchor_positions)
    values = rows(stats)
    return {"stats": stats, "values": values, "checks": check(values), "mae_p": None, "notes": [],
            "laps": len(logs), "seed": None, "setup": name}


def recorded_flight_report(directory) -> dict:
    """``recorded_report`` of the recorded flight in ``directory`` (the on-disk format:
    hello.msgpack with the anchors, lap_NNNN.msgpack with ``true_position``), named by the
    directory. ValueError or KeyError for a recording that cannot be read or has no ground truth."""
    from uwb_ibe.onboard.sources import read_recorded_flight

    hello, logs = read_recorded_flight(directory)
    if hello.get("ranging") == "tdoa":
        raise ValueError(f"{directory}: a recording of TDOA range differences; the calibration's statistics are "
                         "of two-way ranges to each anchor")
    return recorded_report(logs, np.asarray(hello["anchors"], dtype=np.float64), str(directory))


def _fmt(values, percent: bool) -> str:
    if not values:
        return "— (no such anchor)"
    if any(np.isnan(v) for v in values):
        return "n/a (the flight is too short or has no such samples)"
    f = (lambda x: (f"{x:+.0f} %" if np.isfinite(x) else "lost the vehicle")) if percent else (lambda x: f"{x:.3g}")
    if len(values) == 1:
        return f(values[0])
    return f"{f(min(values))} … {f(max(values))} ({len(values)})"


def format_table(report: dict) -> str:
    """The report as a Markdown table: row, real flight, accepted band, simulated, holds."""
    flown = report["seed"] is not None
    head = (f"base flight of {report['laps']} laps, seed {report['seed']}" if flown
            else f"recorded flight, {report['laps']} laps")
    lines = [f"Calibration of {report['setup']}: {head}",
             "", "| statistic | real flight | accepted | simulated | holds |", "|---|---|---|---|---|"]
    for key, (values, holds) in report["checks"].items():
        band = REAL_ARENA[key]
        percent = key.endswith("_vs_base")
        hi = "∞" if not np.isfinite(band.high) else f"{band.high:g}"
        lines.append(f"| {band.row} | {band.real} | [{band.low:g}, {hi}] | {_fmt(values, percent)} | "
                     f"{'yes' if holds else '**no**'} |")
    if report["mae_p"] is not None:
        m = {k: (f"{v:.3f} m" if np.isfinite(v) else "lost the vehicle") for k, v in report["mae_p"].items()}
        alone = report["mae_p"]["constant_mean"] / report["mae_p"]["base"] - 1.0
        lines += ["", f"Onboard position error (MAE p over the laps): base {m['base']}, robust {m['robust']}, "
                      f"true constant offsets and variances {m['constant']}, offsets alone {m['constant_mean']} "
                      f"({100 * alone:+.0f} % against base; real flight: +9 %)."]
    lines += [f"Note: {n}." for n in report["notes"]]
    n_ok = sum(h for _, h in report["checks"].values())
    lines.append(f"{n_ok} of {len(report['checks'])} rows inside the accepted bands.")
    return "\n".join(lines)


def report_document(report: dict, laps: int, seed: int) -> dict:
    """The report as a JSON document: setup, the ``laps`` and ``seed`` asked for, mae_p, notes,
    every statistic, and per row its values and whether it holds."""
    return {"setup": report["setup"], "laps": laps, "seed": seed, "mae_p": report["mae_p"], "notes": report["notes"],
            "stats": report["stats"], "rows": {k: {"values": v, "holds": h} for k, (v, h) in report["checks"].items()}}


def all_rows_hold(report: dict) -> bool:
    """Whether every row of the report is inside its accepted band."""
    return all(h for _, h in report["checks"].values())

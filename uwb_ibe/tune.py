"""``uwb-ibe tune``: the noise settings of the onboard estimator learned from a recorded flight.

The onboard estimator (``uwb_ibe.onboard.estimator.OnlineEstimator``, the ``base`` framework: no θ) is
re-run over the recorded sensors of the first ``laps`` laps of a flight (the on-disk lap logs,
protocol/README.md §8), exactly as ``uwb-ibe onboard replay`` runs it, for candidate noise settings
``accel_std``, ``gyro_std``, ``uwb_std`` and ``baro_std``. Each candidate is scored by the Gaussian
log-likelihood of the filter's innovations — the prediction-error decomposition of the
measurements' likelihood,

    ℓ = Σ_k log N(ν_k; 0, S_k),   ν_k = z_k − ẑ_k,   S_k = H P⁻ Hᵀ + R

over every range (the unscented update's ν and P_y, (3-7)) and every barometer reading (ν and
P_zz + σ_bar²) of those laps — and the settings that maximise it are found by Nelder–Mead over the
logarithms of the settings, inside ``BOUNDS``. The laps after the fitted ones check the result:
their innovation log-likelihood per range and per barometer reading, and, where the recording has
ground truth (in the logs or in an import's ``groundtruth.npz``), the median position error of the
``base`` replay (``uwb_ibe.onboard_replay.replay_flight``), each with the starting settings (the
recording's own tuning, or ``start``) and the tuned ones.

The same four keys are the noise model of the offboard spline MAP (``uwb_ibe.protocol.tuning.MapTuning``:
``ribe``, ``ribe-var``, ``ribe-const``, ``ibe``), so the file ``write_tuning_file`` writes serves
both sides: ``uwb-ibe onboard replay --tuning FILE`` (the vehicle's model and, through the
session's hello, the MAP's) and ``uwb-ibe offboard replay --tuning FILE`` for those frameworks.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uwb_ibe.onboard.estimator import OnlineEstimator, unscented_range_update
from uwb_ibe.onboard.sources import RecordedSource, read_recorded_flight
from uwb_ibe.protocol.path import ReferencePath

__all__ = ["TUNED_KEYS", "BOUNDS", "TuneError", "RecordedSteps", "innovation_likelihood", "check_start", "tune_flight",
           "format_report", "tuning_file_text", "write_tuning_file"]

#: the keys tune fits: the vehicle's noise model (uwb_ibe.protocol.tuning.MapTuning, onboard EstimatorConfig)
TUNED_KEYS = ("accel_std", "gyro_std", "uwb_std", "baro_std")

#: the search's bounds per key (unit of the key): a factor of ~100 either side of any real sensor's
BOUNDS = {"accel_std": (0.01, 50.0), "gyro_std": (1e-4, 5.0), "uwb_std": (1e-3, 2.0), "baro_std": (1e-3, 10.0)}

_UNITS = {"accel_std": "m/s²", "gyro_std": "rad/s", "uwb_std": "m", "baro_std": "m"}
_LOG_2PI = math.log(2.0 * math.pi)


class TuneError(ValueError):
    """A recording tune cannot work on (too few laps, nothing to fit, the start diverges)."""


def check_start(start: dict) -> dict:
    """``start`` checked as the noise settings a tune starts from: TUNED_KEYS only, each within
    ``uwb_ibe.protocol.tuning.MapTuning``'s bounds. TuneError for another key, TuningError for a value
    out of bounds (both name the key)."""
    from uwb_ibe.protocol.tuning import MapTuning, parse_tuning

    other = sorted(set(start) - set(TUNED_KEYS))
    if other:
        raise TuneError(f"tuning.{other[0]} is not a noise setting tune starts from (allowed: {', '.join(TUNED_KEYS)})")
    parse_tuning(MapTuning, start)
    return dict(start)


class _ScoredEstimator(OnlineEstimator):
    """The online estimator that adds each update's innovation log-likelihood log N(ν; 0, S) to
    the current lap's sums (``lap`` is set by the caller)."""

    def __init__(self, *args, n_laps: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.lap = 0
        self.range_ll = np.zeros(n_laps)
        self.range_n = np.zeros(n_laps, dtype=np.int64)
        self.baro_ll = np.zeros(n_laps)
        self.baro_n = np.zeros(n_laps, dtype=np.int64)
        self.range_nis = np.zeros(n_laps)

    def update_range(self, anchor: int, z: float) -> float:
        # OnlineEstimator.update_range without a bias profile (base: no θ), keeping P_y
        dx, self.P, innovation, s = unscented_range_update(self.p, self.P, self.anchors[anchor], z,
                                                           self._uwb_var, None)
        self._apply(dx)
        nis = innovation * innovation / s
        self.range_ll[self.lap] -= 0.5 * (_LOG_2PI + math.log(s) + nis)
        self.range_nis[self.lap] += nis
        self.range_n[self.lap] += 1
        return innovation

    def update_baro(self, altitude: float):
        innovation = altitude - self.baro_offset - self.p[2]
        s = self.P[2, 2] + self._baro_var
        super().update_baro(altitude)
        self.baro_ll[self.lap] -= 0.5 * (_LOG_2PI + math.log(s) + innovation * innovation / s)
        self.baro_n[self.lap] += 1


class RecordedSteps:
    """A recorded flight cut into estimator periods once (``uwb_ibe.onboard.sources.RecordedSource``) and
    reduced to what the estimator uses, as the vehicle runner reduces it (``VehicleRunner.step``):
    the period's mean IMU reading (the last good one where a period has none or a non-finite
    sample), its finite barometer readings and its finite ranges of known anchors.

    hello, logs: the recording (``uwb_ibe.onboard.sources.read_recorded_flight``)."""

    def __init__(self, hello: dict, logs: list):
        self.hello, self.logs = hello, logs
        self.path = ReferencePath(np.asarray(hello["waypoints"], dtype=np.float64))
        self.anchors = np.asarray(hello["anchors"], dtype=np.float64)
        self.lap_steps = [int(np.asarray(g["est_time"]).size) for g in logs]
        source = RecordedSource(logs)
        n_anchors = self.anchors.shape[0]
        steps = []
        last = (np.zeros(3), np.zeros(3))
        while (s := source.next_step(None)) is not None:
            n = s.accel.shape[0]
            if n:
                acc, gyr = np.add.reduce(s.accel, 0) / n, np.add.reduce(s.gyro, 0) / n
                if np.isfinite(acc).all() and np.isfinite(gyr).all():
                    last = (acc, gyr)
            baro = [a for _, a in s.baro if math.isfinite(a)]
            ranges = [(r[1], r[2]) for r in s.ranges if math.isfinite(r[2]) and 0 <= r[1] < n_anchors]
            steps.append((s.dt, last[0], last[1], baro, ranges))
        self.steps = steps
        self.start_position = np.asarray(logs[0]["est_position"][0], dtype=np.float64)
        self.baro_offset = float(logs[0].get("baro_offset", 0.0))


def innovation_likelihood(steps: RecordedSteps, settings: dict, laps: int | None = None) -> dict | None:
    """Run the base estimator over the first ``laps`` laps of ``steps`` (None: all) with the noise
    ``settings`` (TUNED_KEYS over the recording's hello tuning) and return per lap the sums and
    counts of the innovation log-likelihoods and the ranges' normalised innovations squared ν²/S:
    {range_ll, range_nis, range_n, baro_ll, baro_n} (arrays, one entry per lap) and the final
    estimate ``position`` (3,) m, or None where the estimate diverged (a covariance that is no longer positive
    definite, a non-finite estimate or one 100 m out)."""
    from uwb_ibe.onboard_replay import estimator_config_from_hello

    hello = {**steps.hello, "tuning": {**(steps.hello.get("tuning") or {}), **settings}}
    config = estimator_config_from_hello(hello, steps.logs)
    n_laps = len(steps.lap_steps) if laps is None else int(laps)
    est = _ScoredEstimator(steps.path, steps.anchors, config, position=steps.start_position, n_laps=n_laps)
    est.baro_offset = steps.baro_offset
    k = 0
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            for lap in range(n_laps):
                est.lap = lap
                for dt, acc, gyr, baro, ranges in steps.steps[k:k + steps.lap_steps[lap]]:
                    est.predict(acc, gyr, dt)
                    for altitude in baro:
                        est.update_baro(altitude)
                    for anchor, z in ranges:
                        est.update_range(anchor, z)
                k += steps.lap_steps[lap]
                if not (np.isfinite(est.p).all() and float(np.abs(est.p).max()) < 100.0):
                    return None
    except (np.linalg.LinAlgError, FloatingPointError, ValueError):
        return None
    return {"range_ll": est.range_ll, "range_nis": est.range_nis, "range_n": est.range_n, "baro_ll": est.baro_ll,
            "baro_n": est.baro_n, "position": est.p.copy()}


def _recording_settings(hello: dict) -> dict:
    """The recording's noise model: its hello tuning, the estimator's defaults where absent."""
    from uwb_ibe.onboard.estimator import EstimatorConfig

    d = EstimatorConfig()
    tuning = hello.get("tuning") or {}
    return {k: float(tuning.get(k, getattr(d, k))) for k in TUNED_KEYS}


@dataclass
class TuneResult:
    """What ``tune_flight`` found (see its doc)."""

    directory: str
    setup: str | None
    laps_fitted: int
    laps_total: int
    keys: tuple
    before: dict
    after: dict
    evaluations: int
    wall_time_s: float
    fit: dict = field(default_factory=dict)          # per range/baro log-likelihood on the fitted laps
    later: list = field(default_factory=list)        # per later lap: before/after numbers
    summary: dict = field(default_factory=dict)      # over the later laps


def _per_unit(ll: dict, laps) -> tuple:
    r = float(ll["range_ll"][laps].sum()) / max(1, int(ll["range_n"][laps].sum()))
    b = float(ll["baro_ll"][laps].sum()) / max(1, int(ll["baro_n"][laps].sum()))
    return r, b


def tune_flight(directory, *, laps: int = 2, keys=TUNED_KEYS, start: dict | None = None, max_evals: int = 200,
                progress=None, evaluate_errors: bool = True) -> TuneResult:
    """Fit ``keys`` (a subset of TUNED_KEYS) on the first ``laps`` laps of the recorded flight in
    ``directory`` and check them on the laps after (see the module doc).

    start: settings that replace the recording's own (the starting point and the "before" of the
    report). max_evals: most likelihood evaluations of the search. progress(text): called with a
    line for each better point found and each stage. evaluate_errors: also replay ``base`` with
    both settings for the later laps' position errors (where the recording has ground truth).

    ValueError (``read_recorded_flight``) for a directory that is not a recording; TuneError for
    too few laps, an unknown key, or start settings under which the estimator diverges.
    """
    from scipy.optimize import minimize

    t0 = _time.perf_counter()
    say = progress or (lambda text: None)
    keys = tuple(keys)
    bad = [k for k in keys if k not in TUNED_KEYS]
    if bad or not keys:
        raise TuneError(f"cannot tune {', '.join(bad) or 'nothing'}: tune fits {', '.join(TUNED_KEYS)}")
    hello, logs = read_recorded_flight(directory)
    if laps < 1 or len(logs) <= laps:
        raise TuneError(f"{directory}: {len(logs)} recorded lap(s); tune fits on the first --laps {laps} and "
                        f"checks on the laps after them, so it needs at least {max(laps, 1) + 1}")
    before = _recording_settings(hello)
    for k, v in (start or {}).items():
        if k in before:
            before[k] = float(v)
    for k in keys:
        lo, hi = BOUNDS[k]
        if not lo <= before[k] <= hi:
            raise TuneError(f"{k} = {before[k]:g} {_UNITS[k]} to start from is outside tune's bounds [{lo:g}, {hi:g}]")
    steps = RecordedSteps(hello, logs)
    say(f"{directory}: {len(logs)} laps; fitting {', '.join(keys)} on laps 1–{laps}")

    def settings_of(x) -> dict:
        s = dict(before)
        s.update({k: float(math.exp(v)) for k, v in zip(keys, x)})
        return s

    state = {"evals": 0, "best": math.inf}

    def objective(x) -> float:
        state["evals"] += 1
        ll = innovation_likelihood(steps, settings_of(x), laps)
        if ll is None:
            return 1e300
        value = -float(ll["range_ll"].sum() + ll["baro_ll"].sum())
        if value < state["best"]:
            state["best"] = value
            r, b = _per_unit(ll, slice(None))
            say(f"  eval {state['evals']:3d}  " + "  ".join(f"{k} {settings_of(x)[k]:.4g}" for k in keys)
                + f"  log-likelihood per range {r:+.3f}, per baro {b:+.3f}")
        return value

    x0 = np.log([before[k] for k in keys])
    f0 = objective(x0)
    if f0 >= 1e300:
        raise TuneError(f"{directory}: the estimator diverges on laps 1–{laps} with the starting settings "
                        + ", ".join(f"{k} = {before[k]:g}" for k in keys))
    # the first simplex: each setting a factor of 3 up (a wrong start is typically several times off)
    simplex = np.vstack([x0] + [x0 + math.log(3.0) * np.eye(len(keys))[i] for i in range(len(keys))])
    bounds = [(math.log(BOUNDS[k][0]), math.log(BOUNDS[k][1])) for k in keys]
    simplex = np.clip(simplex, [b[0] for b in bounds], [b[1] for b in bounds])
    res = minimize(objective, x0, method="Nelder-Mead", bounds=bounds,
                   options={"initial_simplex": simplex, "maxfev": int(max_evals), "xatol": 0.02, "fatol": 0.05})
    x_best = res.x if res.fun <= f0 else x0
    after = settings_of(x_best)
    say(f"  {state['evals']} evaluations: " + ", ".join(f"{k} {before[k]:.4g} → {after[k]:.4g} {_UNITS[k]}" for k in keys))

    # the check: every lap with both settings, from the start (the state runs on across the laps)
    say(f"checking on laps {laps + 1}–{len(logs)}")
    ll_b, ll_a = innovation_likelihood(steps, before), innovation_likelihood(steps, after)
    fitted, later_laps = slice(0, laps), slice(laps, None)
    result = TuneResult(str(directory), hello.get("setup"), laps, len(logs), keys, before, after, state["evals"], 0.0)
    for name, ll in (("before", ll_b), ("after", ll_a)):
        if ll is not None:
            result.fit[name] = dict(zip(("range_ll", "baro_ll"), _per_unit(ll, fitted)))
    errors = {}
    if evaluate_errors:
        from uwb_ibe.onboard_replay import replay_flight

        for name, s in (("before", before), ("after", after)):
            try:
                rows = replay_flight(directory, "base", tuning=s)["iterations"]
            except Exception as exc:  # noqa: BLE001 - a diverged replay is a result, reported as such
                say(f"  the base replay with the {name} settings failed: {' '.join(str(exc).split())}")
                rows = []
            errors[name] = {r["iteration"]: r for r in rows}
    for j in range(laps, len(logs)):
        row = {"lap": j + 1}
        for name, ll in (("before", ll_b), ("after", ll_a)):
            if ll is not None:
                row[f"range_ll_{name}"] = float(ll["range_ll"][j] / max(1, ll["range_n"][j]))
                row[f"baro_ll_{name}"] = float(ll["baro_ll"][j] / max(1, ll["baro_n"][j]))
                row[f"range_nis_{name}"] = float(ll["range_nis"][j] / max(1, ll["range_n"][j]))
            e = errors.get(name, {}).get(j + 1)
            if e is not None and "median_p" in e:
                row[f"median_p_{name}"] = e["median_p"]
                row[f"mae_p_{name}"] = e["mae_p"]
        result.later.append(row)
    for name, ll in (("before", ll_b), ("after", ll_a)):
        if ll is not None:
            r, b = _per_unit(ll, later_laps)
            result.summary[f"range_ll_{name}"], result.summary[f"baro_ll_{name}"] = r, b
            result.summary[f"range_nis_{name}"] = (float(ll["range_nis"][later_laps].sum())
                                                   / max(1, int(ll["range_n"][later_laps].sum())))
        med = [row[f"median_p_{name}"] for row in result.later if f"median_p_{name}" in row]
        if med and len(med) == len(result.later):
            result.summary[f"median_p_{name}"] = float(np.median(med))
    result.wall_time_s = _time.perf_counter() - t0
    return result


def _laps_text(result: TuneResult, later: bool) -> str:
    a, b = (result.laps_fitted + 1, result.laps_total) if later else (1, result.laps_fitted)
    return f"lap {a}" if a == b else f"laps {a}–{b}"


def format_report(result: TuneResult) -> str:
    """The report as text: the settings before and after, and the later laps' table."""
    lines = [f"tuned on {_laps_text(result, False)} of {result.directory} ({result.evaluations} evaluations, "
             f"{result.wall_time_s:.1f} s)", "", "| key | unit | before | after |", "|---|---|---|---|"]
    for k in TUNED_KEYS:
        lines.append(f"| {k} | {_UNITS[k]} | {result.before[k]:.4g} | {result.after[k]:.4g}"
                     + ("" if k in result.keys else " (not fitted)") + " |")
    s = result.summary
    have_p = "median_p_before" in s and "median_p_after" in s
    lines += ["", f"Checked on {_laps_text(result, True)} (not used for the fit): innovation log-likelihood per "
              "range and per barometer reading, the ranges' mean ν²/S (1 for a consistent filter)"
              + (", median position error of the base replay" if have_p else "") + ", before → after:", ""]
    head = ("| lap | log-lik. per range | per baro reading | ν²/S per range |"
            + (" median position error, m |" if have_p else ""))
    lines += [head, "|---|---|---|---|" + ("---|" if have_p else "")]

    def pair(row, key, fmt):
        b, a = row.get(f"{key}_before"), row.get(f"{key}_after")
        return f"{'-' if b is None else format(b, fmt)} → {'-' if a is None else format(a, fmt)}"

    for row in result.later:
        lines.append(f"| {row['lap']} | {pair(row, 'range_ll', '+.3f')} | {pair(row, 'baro_ll', '+.3f')} | "
                     f"{pair(row, 'range_nis', '.3g')} |" + (f" {pair(row, 'median_p', '.3f')} |" if have_p else ""))
    lines.append(f"| all | {pair(s, 'range_ll', '+.3f')} | {pair(s, 'baro_ll', '+.3f')} | {pair(s, 'range_nis', '.3g')} |"
                 + (f" {pair(s, 'median_p', '.3f')} (median of the laps') |" if have_p else ""))
    return "\n".join(lines)


def tuning_file_text(result: TuneResult) -> str:
    """The tuning file (TOML KEY = VALUE lines, as ``--tuning FILE`` reads) with a comment header
    saying how the values were chosen and what they changed."""
    s = result.summary
    fitted = ", ".join(result.keys)
    head = [
        f"# uwb-ibe tune: noise settings learned from the recorded flight {result.directory}"
        + (f" (setup {result.setup})" if result.setup else "") + f", {result.laps_total} laps.",
        f"# Chosen ({fitted}): the maximum of the Gaussian log-likelihood of the onboard",
        f"# estimator's (base, no θ) range and barometer innovations over {_laps_text(result, False)}, by Nelder–Mead over",
        f"# the settings' logarithms ({result.evaluations} evaluations), from "
        + ", ".join(f"{k} = {result.before[k]:.6g}" for k in TUNED_KEYS) + ".",
    ]
    if "range_ll_before" in s and "range_ll_after" in s:
        head.append(f"# {_laps_text(result, True).capitalize()} (not fitted), before -> after: log-likelihood per range "
                    f"{s['range_ll_before']:+.3f} -> {s['range_ll_after']:+.3f},")
        head.append(f"# per barometer reading {s['baro_ll_before']:+.3f} -> {s['baro_ll_after']:+.3f}"
                    + (f"; median position error {s['median_p_before']:.3f} -> {s['median_p_after']:.3f} m."
                       if "median_p_before" in s and "median_p_after" in s else "."))
    head += ["# The vehicle's noise model and the offboard MAP's (uwb_ibe.protocol.tuning.MapTuning): give it to",
             "# `uwb-ibe onboard replay --tuning FILE` or `uwb-ibe offboard replay --tuning FILE` (ribe, ibe)."]
    if "uwb_std" in result.keys:
        head += ["# uwb_std takes in the range errors base does not learn (offsets, NLOS); a framework that learns",
                 f"# them (ribe, ibe, ...) may do better with the line-of-sight value: add --set uwb_std={result.before['uwb_std']:.6g}."]
    body = [f"{k} = {result.after[k]:.6g}   # {_UNITS[k]}" for k in TUNED_KEYS]
    return "\n".join(head + body) + "\n"


def write_tuning_file(path, result: TuneResult) -> None:
    """Write ``tuning_file_text(result)`` to ``path`` (through a temporary file renamed at the end)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(tuning_file_text(result), encoding="utf-8")
    tmp.replace(path)

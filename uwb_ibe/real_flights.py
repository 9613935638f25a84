"""Real flights as test cases: import each flight of a directory, replay it with every framework,
and measure what learning gave against the flight's ground truth.

For each flight (a folder in the CSV layout of docs/importing.md, with ``groundtruth.csv``):

1. ``import_flight``: ``uwb_ibe.importing`` with the ground truth and its line-of-sight labels in
   the lap logs (``los_labels``: only the classifier's precision and recall read them), laps cut
   at a gate (given, or ``auto_gate``);
2. ``replay_flight`` of each framework (``uwb_ibe.onboard_replay``: the recorded sensors
   re-estimated with θ(j − 1), each lap's log to an in-process session), with one tuning — a
   vehicle profile (``profiles/``) — for every framework;
3. ``flight_report``: per framework the MAE of the position error on laps ≥ ``FIRST_SCORED_LAP``
   and its change against base, the worst 3-lap window after lap 2 against base's same laps, and
   for the frameworks with a MAP its position error (the median; the median of the laps' mean
   error, a shift of the lap; the median error less that shift), its learned antenna offsets (the last lap's)
   against the truth's constant offsets (their common part, the rms of the rest, and how much of
   it is a shift of the lap: ``offset_shift``), and the classifier's precision and recall against
   the labels; ``ribe-free`` (ribe without the profile's hardware keys: free offsets, a free height
   offset) beside ribe; ``const_reference`` beside them all: the θ a
   constant bias per anchor from the truth would give (the mean range error and its variance per
   anchor, applied from lap 1), so that the gap between it, mc and ribe is visible.

``python -m benchmarks.real_flights DIR`` prints it and writes the summary that ``uwb-ibe
results`` turns into the results page's "Real flights" section.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FRAMEWORKS", "VARIANTS", "offset_shift", "FIRST_SCORED_LAP", "find_flights", "auto_gate", "import_flight", "replay_all",
           "flight_report", "truth_offsets", "theta_level", "truth_geometry", "shift_under_deviation_prior", "range_time_offset", "const_reference", "ConstantThetaLink", "ImportOptions", "write_summary"]

#: the frameworks replayed on every flight (base first: the others are judged against it);
#: "ribe-free" is ribe without what the profile says of the hardware (VARIANTS)
FRAMEWORKS = ("base", "ribe", "ribe-free", "ribe-thesis", "ribe-const", "mc", "robust")
#: a replay that is a framework with some tuning keys set: name → (framework, keys)
VARIANTS = {"ribe-free": ("ribe", {"offset_deviation_std": 0.0, "baro_offset_prior_std": 0.0})}
#: laps from this one on are scored (θ from at least two laps before)
FIRST_SCORED_LAP = 3
WINDOW = 3                      # laps in the worst-window measure


@dataclass(frozen=True)
class ImportOptions:
    """How each flight is cut into laps: ``gate`` (3,) m or None (``auto_gate``), ``gate_radius``
    m, ``airborne_above`` m (only the time above it)."""

    gate: tuple | None = None
    gate_radius: float = 0.7
    airborne_above: float = 0.3


def find_flights(root) -> list[Path]:
    """The flights under ``root``: every folder (``root`` itself included) with a ``uwb.csv``, an
    ``imu.csv`` and a ``groundtruth.csv``, sorted by path."""
    import os

    found = [Path(d) for d, _, files in os.walk(root, followlinks=True)
             if {"uwb.csv", "imu.csv", "groundtruth.csv"} <= set(files)]
    return sorted(set(found))


def auto_gate(truth_time, truth_position, airborne_above: float) -> np.ndarray:
    """A gate (3,) m for a flight that takes off where its laps start: the take-off point's x, y
    (the truth's position when it first rises above ``airborne_above``) at the median height of
    the airborne flight."""
    up = truth_position[:, 2] > airborne_above
    if not up.any():
        raise ValueError(f"the ground truth is never above {airborne_above} m")
    first = int(np.argmax(up))
    return np.array([*truth_position[first, :2], float(np.median(truth_position[up, 2]))])


def import_flight(source, out, options: ImportOptions = ImportOptions(), config=None, hardware=None) -> dict:
    """Import the CSV flight ``source`` into ``out`` (new) with its ground truth and labels in the
    lap logs, the vehicle's noise model ``config`` and ``hardware`` keys in its hello; returns the
    import's summary with the ``gate`` used."""
    from uwb_ibe.importing import import_recording
    from uwb_ibe.recording import read_csv_flight

    rec = read_csv_flight(source)
    gate = (np.asarray(options.gate, dtype=np.float64) if options.gate is not None
            else auto_gate(rec.truth[0], rec.truth[1], options.airborne_above))
    summary = import_recording(rec, out, gate=gate, gate_radius=options.gate_radius,
                               airborne_above=options.airborne_above, truth_in_logs=True, config=config,
                               hardware=hardware)
    return {**summary, "gate": gate}


def _vehicle_keys(tuning: dict) -> dict:
    """The keys of ``tuning`` that describe the vehicle and the hardware, which every framework's
    replay accepts (``onboard_replay.VEHICLE_KEYS``, ``uwb_ibe.protocol.tuning.HARDWARE_KEYS``)."""
    from uwb_ibe.protocol.tuning import HARDWARE_KEYS
    from uwb_ibe.onboard_replay import VEHICLE_KEYS

    return {k: v for k, v in tuning.items() if k in VEHICLE_KEYS or k in HARDWARE_KEYS}


def _replay(job):
    """(name, the replay's metrics document), or (name, {"error": ...}) where it fails: a
    framework that fails is a finding, not the end of the run."""
    from uwb_ibe.onboard_replay import replay_flight

    directory, name, tuning = job
    try:
        return name, replay_flight(directory, VARIANTS.get(name, (name,))[0], tuning=tuning)
    except Exception as exc:
        return name, {"error": f"{type(exc).__name__}: {exc}"}


def replay_all(directory, tuning: dict, frameworks=FRAMEWORKS, workers: int = 1) -> dict:
    """{framework: replay metrics document} of the recorded flight ``directory``, each replayed
    with ``tuning`` (the keys each framework takes: ``uwb_ibe.protocol.tuning.keys_taken``; the vehicle's
    and the hardware's for every one). A framework whose replay fails is reported with its error."""
    from uwb_ibe.protocol.frameworks import get_framework
    from uwb_ibe.protocol.tuning import keys_taken

    jobs = []
    for name in frameworks:
        fw, extra = VARIANTS.get(name, (name, {}))
        cls = get_framework(fw).tuning
        own = keys_taken(cls, tuning) if cls is not None else {}
        jobs.append((str(directory), name, {**_vehicle_keys(tuning), **own, **extra}))
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as pool:
            return dict(pool.map(_replay, jobs))
    return dict(map(_replay, jobs))


class ConstantThetaLink:
    """The runner's lockstep link that answers every lap with one fixed θ: per anchor a constant
    mean and variance (``theta_mean``/``theta_var`` (A,) m, m²) in the recording's
    parametrization (whose basis functions sum to one along the path, so equal coefficients are
    that constant), the barometer offset left as the vehicle has it."""

    mode = "lockstep"

    def __init__(self, hello: dict, mean, var):
        n = int(hello["n_basis"])
        self.body = {"status": "updated", "parametrization": hello["parametrization"], "n_basis": n,
                     "theta_mean": np.repeat(np.asarray(mean, dtype=np.float64)[:, None], n, axis=1),
                     "theta_var": np.repeat(np.asarray(var, dtype=np.float64)[:, None], n, axis=1)}

    def connect(self):
        return None

    def end_of_lap(self, iteration: int, log: dict, baro_offset: float):
        return {**self.body, "iteration": int(iteration), "baro_offset": float(baro_offset)}

    def close(self):
        pass


def const_reference(directory, tuning: dict, truth: dict) -> dict:
    """The replay of ``directory`` with the truth's constant θ (``truth_offsets``: each anchor's
    mean true range error and its variance, from the first lap's end on) — what a constant bias
    per anchor can give at best, beside mc's profiles learned from the true errors."""
    from uwb_ibe.onboard.sources import read_recorded_flight
    from uwb_ibe.onboard_replay import replay_flight

    hello, _ = read_recorded_flight(directory)
    link = ConstantThetaLink(hello, truth["mean"], truth["var"])
    return replay_flight(directory, "mc", link=link, tuning=_vehicle_keys(tuning))


def truth_offsets(directory) -> dict:
    """From a flight imported with its truth in the lap logs: the truth's constant offset per
    anchor (``importing.los_labels``: the median true range error, m), the mean true range error
    over all ranges, the delay per anchor (``delay``: its median error over the ranges within
    ``LOS_LABEL_TOLERANCE`` of the flight's median error — the antenna delay, NLOS excess left
    out), per anchor the mean and variance of the true errors (the constant θ a truth-learned
    constant bias would give), and each range's anchor and path variable (``range_anchor``,
    ``range_eta``: the truth's position projected on the path) at which ``theta_level`` reads a
    learned θ."""
    from uwb_ibe.offboard.lap_map import positions_at, range_errors
    from uwb_ibe.offboard.map_problem import anchor_directions
    from uwb_ibe.onboard.sources import read_recorded_flight
    from uwb_ibe.protocol.path import ReferencePath
    from uwb_ibe.importing import LOS_LABEL_TOLERANCE, los_labels

    anchors, a, t, r, t_truth, true_p, _ = _truth_ranges(directory)
    p = positions_at(t, t_truth, true_p)
    los, c = los_labels(anchors, a, r, p)
    e = range_errors(anchors, a, r, p)
    A = anchors.shape[0]
    # the delay the hardware has: each anchor's median over the ranges near the flight's common
    # offset (the median of every error), NLOS excess left out
    near = np.abs(e - np.median(e)) <= LOS_LABEL_TOLERANCE
    delay = np.array([np.median(e[near & (a == k)]) if np.any(near & (a == k)) else np.nan for k in range(A)])
    hello, _ = read_recorded_flight(directory)
    path = ReferencePath(np.asarray(hello["waypoints"], dtype=np.float64))
    return {"constant": c, "mean_error": float(e.mean()), "delay": delay,
            "range_anchor": a, "range_eta": path.closest(p).eta, "path_length": path.length,
            "mean": np.array([e[a == k].mean() for k in range(A)]), "var": np.array([e[a == k].var() for k in range(A)]),
            "los_share": np.array([los[a == k].mean() for k in range(A)]),
            "directions": anchor_directions(anchors, true_p.mean(axis=0))}


def _truth_ranges(directory):
    """The ranges of a flight imported with its truth: anchors (A, 3), range_anchor (Nr,),
    range_time (Nr,) s, ranges (Nr,) m, and the truth's samples (time (Nt,) s, position (Nt, 3) m)."""
    from uwb_ibe.onboard.sources import read_recorded_flight

    hello, laps = read_recorded_flight(directory)
    cat = lambda k: np.concatenate([lap[k] for lap in laps])  # noqa: E731
    return (np.asarray(hello["anchors"], dtype=np.float64), cat("range_anchor").astype(np.int64), cat("range_time"),
            cat("range"), cat("est_time"), cat("true_position"), len(laps))


def shift_under_deviation_prior(anchors, range_anchor, ranges, true_position, deviation_std: float, n_laps: int,
                                uwb_std: float = 0.05):
    """The rigid shift δ (3,) m of the true positions and the antenna offsets o (A,) m that explain
    line-of-sight ranges best under RIBE's offset model (a free common delay, per-anchor deviations
    of scale σ_d = ``deviation_std``): the least-squares minimum of
    Σ_k ((z_k − ‖p_k + δ − p_a‖ − o_a)/σ_uwb)² + n_laps ‖(I − 11ᵀ/A) o‖²/σ_d²
    (the MAP applies its deviation prior once per lap: ``n_laps`` laps of ranges). ranges (Nr,) m
    of anchors range_anchor (Nr,), true_position (Nr, 3) m. A δ far from 0 is a shift of the lap
    that the ranges themselves prefer, even from the true trajectory: the MAP of a lap lands there
    whatever its classifier. Returns (δ, o)."""
    from scipy.optimize import least_squares

    A = anchors.shape[0]
    a = np.asarray(range_anchor)
    z = np.asarray(ranges, dtype=np.float64)
    p = np.asarray(true_position, dtype=np.float64)
    project = np.eye(A) - 1.0 / A

    def residuals(x):
        d = p + x[:3] - anchors[a]
        return np.concatenate([(z - np.linalg.norm(d, axis=1) - x[3 + a]) / uwb_std,
                               np.sqrt(n_laps) * (project @ x[3:]) / deviation_std])

    def jacobian(x):
        d = p + x[:3] - anchors[a]
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        J = np.zeros((z.size + A, 3 + A))
        J[:z.size, :3] = -u / uwb_std
        J[np.arange(z.size), 3 + a] = -1.0 / uwb_std
        J[z.size:, 3:] = np.sqrt(n_laps) * project / deviation_std
        return J

    start = np.concatenate([np.zeros(3), np.full(A, np.median(z - np.linalg.norm(p - anchors[a], axis=1)))])
    x = least_squares(residuals, start, jac=jacobian, method="lm").x
    return x[:3], x[3:]


def range_time_offset(anchors, range_anchor, range_time, ranges, truth_time, truth_position,
                      offsets=np.arange(-0.15, 0.1501, 0.005)) -> float:
    """The time offset τ (s) of the ranges against the ground truth: the τ of ``offsets`` at which
    the true range errors z_k − ‖p_true(t_k + τ) − p_a‖ are tightest (the median over anchors of
    their median absolute deviation). τ < 0: a range is stamped later than the truth's sample
    it agrees with; on a lap at speed v it puts v·|τ| of along-track error between the two clocks
    that no estimator without the truth can remove."""
    from uwb_ibe.offboard.lap_map import positions_at, range_errors

    a = np.asarray(range_anchor)
    spread = []
    for tau in offsets:
        e = range_errors(anchors, a, ranges, positions_at(range_time + tau, truth_time, truth_position))
        spread.append(np.median([np.median(np.abs(e[a == k] - np.median(e[a == k]))) for k in np.unique(a)]))
    return float(offsets[int(np.argmin(spread))])


def truth_geometry(directory, deviation_stds=(0.03, 0.01)) -> dict:
    """What the ground truth of a flight imported with it says of a shift of the lap and of its
    clocks: ``shift`` {σ_d: δ (3,) m} (``shift_under_deviation_prior`` on the ranges within
    ``importing.LOS_LABEL_TOLERANCE`` of the flight's common offset, the median true range error)
    and ``time_offset_s`` (``range_time_offset``)."""
    from uwb_ibe.offboard.lap_map import positions_at, range_errors
    from uwb_ibe.importing import LOS_LABEL_TOLERANCE

    anchors, a, t, r, t_truth, p_truth, n_laps = _truth_ranges(directory)
    order = np.argsort(t_truth, kind="stable")
    t_truth, p_truth = t_truth[order], p_truth[order]
    p = positions_at(t, t_truth, p_truth)
    e = range_errors(anchors, a, r, p)
    common = np.abs(e - np.median(e)) <= LOS_LABEL_TOLERANCE
    shift = {float(sd): shift_under_deviation_prior(anchors, a[common], r[common], p[common], sd, n_laps)[0]
             for sd in deviation_stds}
    return {"shift": shift, "time_offset_s": range_time_offset(anchors, a, t, r, t_truth, p_truth)}


def offset_shift(offset_error, directions):
    """The learned offsets' error (A,) m as a common part c, a shift δ (3,) m of the trajectory and
    the rest: the least-squares fit offset_error ≈ c + u_a·δ, u_a (A, 3) the unit vectors from the
    anchors to the flight's centre (∂‖p − p_a‖/∂p). A MAP whose lap is shifted by δ has offsets
    that are off by u_a·δ (o_a + u_a·δ fits its ranges as well): a δ that explains most of the
    error says the offsets took a shift of the lap. Returns (c, δ, rms of the rest)."""
    X = np.hstack([np.ones((len(offset_error), 1)), np.asarray(directions)])
    sol, *_ = np.linalg.lstsq(X, np.asarray(offset_error), rcond=None)
    return float(sol[0]), sol[1:], float(np.sqrt(np.mean((offset_error - X @ sol) ** 2)))


def theta_level(final_theta: dict, path_length: float, range_anchor, range_eta):
    """What a learned θ says the mean range error is: its mean profile (2-8) b̄_a(η) at each
    range's anchor and path variable (range_anchor (M,) int, range_eta (M,) m), averaged per
    anchor (A,) m (NaN for an anchor without ranges) and over all M ranges (m). final_theta: a
    replay's ``final_theta`` (parametrization, n_basis, theta_mean (A, N_b) m). Compared with
    the truth's mean errors (``truth_offsets``), it judges θ as a whole — offset and NLOS profile
    together — where the offsets alone leave an anchor's NLOS excess to its profile."""
    from uwb_ibe.protocol.bias import make_parametrization

    param = make_parametrization(final_theta["parametrization"], int(final_theta["n_basis"]), path_length)
    theta = np.asarray(final_theta["theta_mean"], dtype=np.float64)
    a = np.asarray(range_anchor, dtype=np.int64)
    level = param.evaluate_at(np.asarray(range_eta, dtype=np.float64), theta[a])
    per_anchor = np.array([level[a == k].mean() if np.any(a == k) else np.nan for k in range(theta.shape[0])])
    return per_anchor, float(level.mean())


def _scored(doc) -> np.ndarray:
    return np.array([r["mae_p"] for r in doc["iterations"] if "mae_p" in r])


def flight_report(name: str, runs: dict, truth: dict) -> dict:
    """The measures of one flight (see the module doc) from its replays ``runs`` ({framework:
    metrics document}) and ``truth`` (``truth_offsets``, with ``truth_geometry``'s entries where
    given)."""
    k0 = FIRST_SCORED_LAP - 1
    base = _scored(runs["base"]) if "error" not in runs.get("base", {"error": 1}) else None
    rows = {}
    for fw, doc in runs.items():
        if "error" in doc:
            rows[fw] = {"error": doc["error"]}
            continue
        mae = _scored(doc)
        row = {"laps": int(mae.size), "mae_p_laps": [round(float(x), 4) for x in mae]}
        if mae.size > k0:
            row["mae_p"] = float(mae[k0:].mean())
            if base is not None and base.size > k0:
                n = min(mae.size, base.size)
                row["vs_base"] = 1.0 - row["mae_p"] / float(base[k0:n].mean())
                windows = [mae[k:k + WINDOW].mean() / base[k:k + WINDOW].mean() for k in range(k0, n - WINDOW + 1)]
                row["worst_window_vs_base"] = float(max(windows)) if windows else float("nan")
        laps = [r.get("offboard", {}) for r in doc["iterations"]]
        scored = [o for r, o in zip(doc["iterations"], laps) if r["iteration"] >= FIRST_SCORED_LAP]
        map_err = [o["map_position_error_median"] for o in scored if "map_position_error_median" in o]
        if map_err:
            row["map_error_median"] = float(np.median(map_err))
        with_shift = [o for o in scored if "map_shift_x" in o]
        if with_shift:
            row["map_shift"] = [round(float(x), 4) for x in np.median([[o[f"map_shift_{c}"] for c in "xyz"]
                                                                        for o in with_shift], axis=0)]
            row["map_error_unshifted"] = float(np.median([o["map_position_error_unshifted_median"]
                                                          for o in with_shift]))
        with_offsets = [o for o in laps if "antenna_offset_0" in o]
        if with_offsets:
            c = truth["constant"]
            learned = np.array([with_offsets[-1][f"antenna_offset_{a}"] for a in range(c.size)])
            row["offsets"] = [round(float(x), 4) for x in learned]
            row["common_offset_error"] = float(learned.mean() - c.mean())
            row["deviation_rms"] = float(np.sqrt(np.mean(((learned - learned.mean()) - (c - c.mean())) ** 2)))
            row["offset_rms"] = float(np.sqrt(np.mean((learned - c) ** 2)))
            if "delay" in truth and np.all(np.isfinite(truth["delay"])):
                d = truth["delay"]
                row["common_delay_error"] = float(learned.mean() - d.mean())
                row["delay_deviation_rms"] = float(np.sqrt(np.mean(((learned - learned.mean()) - (d - d.mean())) ** 2)))
            if "directions" in truth:
                _, delta, rest = offset_shift(learned - c, truth["directions"])
                row["offset_shift"] = float(np.linalg.norm(delta))
                row["offset_rest_rms"] = rest
        if "final_theta" in doc and "range_eta" in truth:
            level, overall = theta_level(doc["final_theta"], truth["path_length"], truth["range_anchor"],
                                         truth["range_eta"])
            row["theta_level"] = [round(float(x), 4) for x in level]
            row["level_common_error"] = overall - truth["mean_error"]
            row["level_rms"] = float(np.sqrt(np.nanmean((level - truth["mean"]) ** 2)))
        prec = [o["reliable_precision"] for o in laps if "reliable_precision" in o]
        rec = [o["reliable_recall"] for o in laps if "reliable_recall" in o]
        if prec:
            row["precision"], row["recall"] = float(np.mean(prec)), float(np.nanmean(rec))
        statuses = [o.get("status") for o in laps if o]
        if statuses:
            row["laps_updated"] = sum(s == "updated" for s in statuses)
        rows[fw] = row
    return {"flight": name, "frameworks": rows, "truth_constant_offsets": [round(float(x), 4) for x in truth["constant"]],
            **({"truth_delays": [round(float(x), 4) for x in truth["delay"]]} if "delay" in truth else {}),
            "truth_mean_error": truth["mean_error"],
            **({"los_share": [round(float(x), 3) for x in truth["los_share"]]} if "los_share" in truth else {}),
            **({"truth_shift": {f"{sd:g}": [round(float(x), 4) for x in d] for sd, d in truth["shift"].items()},
                "truth_time_offset_s": truth["time_offset_s"]} if "shift" in truth else {})}


def write_summary(reports: list, path, meta: dict) -> None:
    """The benchmark's summary (JSON) that the results page reads."""
    Path(path).write_text(json.dumps({**meta, "flights": reports}, indent=1, default=float))

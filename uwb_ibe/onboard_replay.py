"""``uwb-ibe onboard replay``: what learning would have given on a recorded flight.

The real-flight analogue of the closed loop. The vehicle runner (``uwb_ibe.onboard.runner``) re-estimates
a recorded flight (the on-disk lap logs, protocol/README.md §8) from its recorded sensors, open
loop (``uwb_ibe.onboard.sources.RecordedSource``: the recorded vehicle flew where it flew). At each lap's
end the lap's log goes to the offboard pipeline — in-process (``InProcessLink`` over an
``uwb_ibe.offboard.session.Session``) or a server (``uwb_ibe.onboard.link.LinkClient``) — and the θ(j) that comes
back is applied to the estimate of lap j + 1, exactly as on the vehicle. With ground truth in the
logs (``true_position``, ``true_velocity``: a simulated flight, or motion capture written into the
logs) or in an import's side file ``groundtruth.npz``, every lap gets the MAE and the median of its position error and the MAE of its velocity.

The estimator starts from the recording's first onboard estimate and its barometer offset, with
the noise model of the recording's hello (its tuning: ``uwb_ibe.protocol.tuning.VEHICLE_TUNING_KEYS``,
the four noise keys and the gyro-bias state's) — nothing from the truth.
"""
from __future__ import annotations

import dataclasses
import logging
import zipfile
from pathlib import Path

import numpy as np

from uwb_ibe.onboard.controller import ControllerConfig, PathFollowingController
from uwb_ibe.onboard.estimator import EstimatorConfig, config_with_tuning
from uwb_ibe.onboard.estimators import make_estimator
from uwb_ibe.onboard.runner import VehicleRunner
from uwb_ibe.onboard.sources import RecordedSource, read_recorded_flight
from uwb_ibe.protocol.frameworks import get_framework, tdoa_refusal
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.protocol.tuning import VEHICLE_TUNING_KEYS, keys_taken

GROUNDTRUTH_FILE = "groundtruth.npz"   # the side file of an import (uwb_ibe.importing)

__all__ = ["InProcessLink", "replay_flight", "replay_with_server", "replay_hello", "check_tuning",
           "estimator_config_from_hello", "REPLAY_SCHEMA"]

logger = logging.getLogger(__name__)

REPLAY_SCHEMA = "uwb-ibe/replay/1"


class InProcessLink:
    """The runner's lockstep link over an in-process offboard session: each lap's log goes to
    ``session.process`` and its bias_update comes back (no socket, no serialisation)."""

    mode = "lockstep"

    def __init__(self, session):
        self.session = session

    def connect(self):
        return None

    def end_of_lap(self, iteration: int, log: dict, baro_offset: float):
        return self.session.process({"iteration": int(iteration), "baro_offset": float(baro_offset), **log})

    def close(self):
        pass


def estimator_config_from_hello(hello: dict, logs) -> EstimatorConfig:
    """The estimator's noise model from a recording's hello tuning (``uwb_ibe.onboard.estimator.
    config_with_tuning``; defaults where a key is absent) and the IMU samples per estimator period
    counted in its first lap."""
    d = EstimatorConfig()
    first = logs[0]
    est_t, imu_t = np.asarray(first["est_time"]), np.asarray(first["imu_time"])
    per_period = np.diff(np.searchsorted(imu_t, est_t, side="right"))
    n = int(round(float(np.median(per_period)))) if per_period.size else d.imu_samples_per_step
    return config_with_tuning(dataclasses.replace(d, imu_samples_per_step=max(1, n)), hello.get("tuning") or {})


def _lap_errors(row, log):
    """MAE / median of the position error and MAE of the velocity error of a lap with truth."""
    if "true_position" not in log or len(log["true_position"]) != len(log["est_position"]):
        return
    e = np.linalg.norm(log["est_position"] - log["true_position"], axis=1)
    row["mae_p"] = float(e.mean())
    row["median_p"] = float(np.median(e))
    if "true_velocity" in log:
        row["mae_v"] = float(np.mean(np.linalg.norm(log["est_velocity"] - log["true_velocity"], axis=1)))


def _attach_side_truth(directory, logs) -> None:
    """Give laps without ``true_*`` the ground truth of the side file ``groundtruth.npz`` (an
    import's; time, position, velocity, quaternion), interpolated at their est_time. Returns
    False where that truth has positions only (the file's ``attitude``; its quaternion is then
    a placeholder), else True."""
    f = Path(directory) / GROUNDTRUTH_FILE
    if not f.exists():
        return True
    try:
        with np.load(f) as gt:
            attitude = bool(gt["attitude"]) if "attitude" in gt.files else True
            if all("true_position" in g for g in logs):   # the laps carry it (--truth-in-logs)
                return attitude
            t, p, v, q = (np.asarray(gt[k], dtype=np.float64) for k in ("time", "position", "velocity", "quaternion"))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:   # not an npz, a cut one, a key missing
        raise ValueError(f"{f}: not a ground-truth file of an import ({type(exc).__name__}: {exc})") from None
    n = t.shape[0] if t.ndim == 1 else -1
    if n < 2 or p.shape != (n, 3) or v.shape != (n, 3) or q.shape != (n, 4):
        raise ValueError(f"{f}: time (N,), position (N, 3), velocity (N, 3) and quaternion (N, 4) with N ≥ 2 "
                         f"expected, got {t.shape}, {p.shape}, {v.shape}, {q.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(q))):
        raise ValueError(f"{f}: holds values that are not finite")
    if np.any(np.diff(t) <= 0):
        raise ValueError(f"{f}: its time is not strictly increasing")
    if np.any(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-6):
        raise ValueError(f"{f}: a quaternion is not of norm 1")
    for log in logs:
        if "true_position" in log:
            continue
        te = np.asarray(log["est_time"])
        if te.size == 0 or te[0] < t[0] - 1e-6 or te[-1] > t[-1] + 1e-6:
            continue  # the side file does not cover this lap
        log["true_position"] = np.stack([np.interp(te, t, p[:, k]) for k in range(3)], axis=1)
        log["true_velocity"] = np.stack([np.interp(te, t, v[:, k]) for k in range(3)], axis=1)
        log["true_quaternion"] = q[np.clip(np.searchsorted(t, te - 1e-9), 0, t.size - 1)]
    return attitude


def replay_hello(hello: dict, framework: str) -> dict:
    """The hello of a recording, for replaying it with ``framework``: the recorded tuning keys
    that describe the vehicle and that the framework takes (uwb_ibe.protocol.tuning.keys_taken)."""
    return {**hello, "framework": framework, "tuning": keys_taken(get_framework(framework).tuning, hello.get("tuning"))}


#: the tuning keys that describe the vehicle itself (its estimator's noise model), taken by every framework
VEHICLE_KEYS = (*VEHICLE_TUNING_KEYS, "n_prior_samples")


def check_tuning(framework: str, overrides: dict) -> dict:
    """``overrides`` validated for replaying with ``framework``: the vehicle's keys (VEHICLE_KEYS),
    the hardware's (uwb_ibe.protocol.tuning.HARDWARE_KEYS: every framework accepts them) and the
    framework's own (uwb_ibe.protocol.tuning), each against its one declaration; TuningError (one line,
    naming the key) otherwise."""
    from uwb_ibe.protocol.tuning import HARDWARE_KEYS, RibeTuning, TuningError, parse_tuning, tuning_keys

    cls = get_framework(framework).tuning
    allowed = set(VEHICLE_KEYS) | set(HARDWARE_KEYS) | (set(tuning_keys(cls)) if cls is not None else set())
    unknown = sorted(set(overrides) - allowed)
    if unknown:
        raise TuningError(f"tuning.{unknown[0]} is not a key of {framework} (allowed: {', '.join(sorted(allowed))})")
    config_with_tuning(EstimatorConfig(), overrides)
    parse_tuning(RibeTuning, {k: v for k, v in overrides.items() if k in (*HARDWARE_KEYS, "n_prior_samples")})
    if cls is not None:
        parse_tuning(cls, keys_taken(cls, overrides))
    return dict(overrides)


def replay_flight(directory, framework: str, *, link=None, vehicle_id: str | None = None, on_lap=None,
                  tuning: dict | None = None) -> dict:
    """Replay the recorded flight in ``directory`` with ``framework`` (see the module doc) and
    return its metrics document (schema ``uwb-ibe/replay/1``: framework, recording, iterations,
    and ``final_theta`` — the θ the vehicle flew with at the end (parametrization, n_basis,
    theta_mean (A, N_b) m, theta_var (A, N_b) m²) — where it had one).

    link: None (the frameworks that learn offboard get an in-process session) or a link with the
    runner's lockstep interface (``LinkClient`` to a server). tuning: keys that replace the
    recording's hello tuning (check_tuning), e.g. the vehicle's noise model. ValueError for a recording that
    cannot be read or a framework that needs what a recording does not have (the oracle's true
    profile).
    """
    from uwb_ibe.offboard.session import Session

    hello, logs = read_recorded_flight(directory)
    if tuning:
        hello = {**hello, "tuning": {**(hello.get("tuning") or {}), **check_tuning(framework, tuning)}}
    attitude = _attach_side_truth(directory, logs)
    entry = get_framework(framework)
    if hello.get("ranging") == "tdoa" and (refusal := tdoa_refusal(framework)):
        raise ValueError(f"{directory}: the recording holds TDOA range differences, and {refusal}")
    if entry.ground_truth == "bias":
        raise ValueError(f"framework {framework} needs the simulator's true bias profile; a recording has none")
    if entry.ground_truth == "state" and "true_position" not in logs[0]:
        raise ValueError(f"framework {framework} controls on the true state: the recording has no ground truth")
    if entry.ground_truth == "state" and not attitude:
        raise ValueError(f"framework {framework} controls on the true state: the recording's ground truth has "
                         "positions only (no attitude)")
    path = ReferencePath(np.asarray(hello["waypoints"], dtype=np.float64))
    anchors = np.asarray(hello["anchors"], dtype=np.float64)
    config = estimator_config_from_hello(hello, logs)
    estimator = make_estimator(framework, path, anchors, config, np.asarray(logs[0]["est_position"][0]))
    estimator.baro_offset = float(logs[0].get("baro_offset", 0.0))
    own_link = None
    if entry.needs_server and link is None:
        own_link = link = InProcessLink(Session(vehicle_id or "replay", replay_hello(hello, framework)))
    est_t = np.asarray(logs[0]["est_time"])
    period = float(np.median(np.diff(est_t))) if est_t.size > 1 else 0.005
    # the recording's own speed along the path (its first lap), for the runner's lap timeout
    speed = path.length / max(float(est_t[-1] - est_t[0]), period) if len(logs) > 1 else 1.5
    controller = PathFollowingController(path, ControllerConfig(reference_speed=speed), eta=estimator.eta)
    runner = VehicleRunner(path, estimator, controller, framework=framework,
                           link=link if entry.needs_server else None, control_period=period)
    source = RecordedSource(logs)
    try:
        run = runner.run(source, 10 ** 9, on_lap=on_lap, on_lap_log=_lap_errors)
    finally:
        if own_link is not None:
            own_link.close()
    doc = {"schema": REPLAY_SCHEMA, "framework": framework, "recording": str(directory),
           "setup": hello.get("setup"), "recorded_framework": hello.get("framework"),
           "iterations": run.iterations, "replayed_s": round(float(run.sim_time_s), 6),
           "wall_time_s": round(float(run.wall_time_s), 3)}
    if estimator.bias is not None:   # the θ the vehicle flew with at the end, as it applied it
        bias = estimator.bias
        doc["final_theta"] = {"parametrization": bias.parametrization.kind, "n_basis": bias.parametrization.n_basis,
                              "theta_mean": bias.theta_mean.tolist(), "theta_var": bias.theta_var.tolist()}
    return doc


def replay_with_server(directory, framework: str, *, server: str | None = None, timeout_s: float = 30.0,
                       vehicle_id: str | None = None, tuning: dict | None = None, on_lap=None) -> dict:
    """``replay_flight`` of the recorded flight in ``directory`` with ``framework``, against the
    server at ``server`` (a ZeroMQ endpoint; ``timeout_s``: the seconds each lap waits for θ)
    where one is given and the framework learns offboard, else in-process; returns its metrics
    document.

    vehicle_id: the session's vehicle id [default: replay-FRAMEWORK]; tuning: keys over the
    recording's hello tuning, checked first (``check_tuning``: TuningError); on_lap(row): each
    replayed lap's row. ValueError or KeyError for a recording that cannot be replayed so
    (``replay_flight``); ``uwb_ibe.onboard.runner.FlightDiverged`` when the estimate diverges.
    """
    tuning = tuning or {}
    check_tuning(framework, tuning)
    vid = vehicle_id or f"replay-{framework}"
    link = None
    try:
        if server is not None and get_framework(framework).needs_server:
            from uwb_ibe.onboard.link import LinkClient

            hello, _ = read_recorded_flight(directory)
            hello = {**hello, "tuning": {**(hello.get("tuning") or {}), **tuning}}
            link = LinkClient(server, vid, replay_hello(hello, framework), timeout_s=timeout_s)
        return replay_flight(directory, framework, link=link, vehicle_id=vid, on_lap=on_lap, tuning=tuning)
    finally:
        if link is not None:
            link.close()

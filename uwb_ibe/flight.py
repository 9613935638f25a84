"""Closed-loop flight in the simulator: the wiring of ``sim`` to the vehicle runner (``onboard``).

``fly(scenario, framework, iterations, seed)`` builds the simulated world, the estimator of the
framework (``uwb_ibe.onboard.estimators``), the controller and an ``uwb_ibe.onboard.runner.VehicleRunner``, runs
it on a ``SimulatorSource`` and evaluates every lap against the simulator's truth (MAE of p, v,
ξ, ξ̇; ``uwb_ibe.sim.evaluation``). The frameworks are those of the registry (``uwb_ibe.protocol.frameworks``);
the simulator-specific parts live here: the oracle's true profile, the SBE's simulation tuning
and the estimator's noise model taken from the scenario.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uwb_ibe.onboard.controller import ControllerConfig, PathFollowingController
from uwb_ibe.onboard.estimator import EstimatorConfig
from uwb_ibe.onboard.estimators import make_estimator
from uwb_ibe.onboard.runner import FlightDiverged, RunResult, VehicleRunner
from uwb_ibe.onboard.sbe import SBE_FRAMEWORKS
from uwb_ibe.protocol.frameworks import get_framework, tdoa_refusal
from uwb_ibe.protocol.logfiles import LapLogWriter
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.protocol.tuning import ABSOLUTE_HEIGHT_OFFSET_STD, SENSOR_NOISE_KEYS, VEHICLE_FILTER_KEYS, keys_taken
from uwb_ibe.sim.bias_field import true_profiles
from uwb_ibe.sim.evaluation import lap_metrics
from uwb_ibe.sim.sensor_errors import los_noise_std
from uwb_ibe.sim.world import CONTROL_RATE, World
from uwb_ibe.metrics import metrics_document, write_json_atomic
from uwb_ibe.sim_source import SimulatorSource

__all__ = ["FlightResult", "fly", "fly_to_dir", "hello_body", "FlightDiverged", "estimator_config_for",
           "sbe_options", "SBE_TUNING_KEYS"]

# The thesis's SBE values Σbias = (4e-6)², P̃0 = 0.001² are for its real flights; "in simulation
# Σbias and P̃0 are tuned accordingly" (4-1-1). Here:
SBE_SIM_TUNING = {"initial_bias_std": 0.05,    # m, √P̃0 of the bias parameters
                  "bias_process_std": 1e-5}    # m per √step, √Σbias
ORACLE_N_BASIS = 50                            # N_b of the oracle's piece-wise linear true profile


@dataclass
class FlightResult:
    """Per-lap metrics (list of dicts as in metrics.json), simulated and wall time (s), wall
    seconds per part, the lap logs if they were kept, and the BiasProfiles the vehicle flew the
    last lap with (None: none)."""

    iterations: list = field(default_factory=list)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    logs: list = field(default_factory=list)
    timing: dict = field(default_factory=dict)
    bias: object = None


BARO_ZERO_SAMPLES = 10                         # readings a vehicle with zero_barometer averages (0.2 s at 50 Hz)


def estimator_config_for(scenario, gyro_bias: bool = True) -> EstimatorConfig:
    """The estimator's noise model from the scenario's sensor model: the IMU's per-sample white
    noise (from its density where given), the barometer's noise and the LOS range noise std
    √(σ_uwb² + τ²) (appendix C values in A and B; a TDOA difference carries two anchors' noise, √2
    times it), and the barometer's drift. The barometer offset
    stays the thesis's: fixed onboard, learned offboard. The realistic model's range biases, outliers and NLOS errors are
    what the frameworks are there to learn; they are not given to the estimator. The gyroscope's
    turn-on bias std and walk become the estimator's gyro-bias state (none where the scenario has
    no bias, as A and B); gyro_bias=False: the thesis's nine-state filter whatever the scenario."""
    s = scenario.sensors
    return EstimatorConfig(accel_std=s.accel_noise, gyro_std=s.gyro_noise,
                           imu_samples_per_step=int(round(s.imu_rate / CONTROL_RATE)),
                           baro_std=s.baro_noise, uwb_std=los_noise_std(s) * (math.sqrt(2.0) if s.tdoa else 1.0),
                           baro_drift=s.baro_drift,
                           gyro_bias_std=s.imu.gyro_bias_std if gyro_bias else 0.0,
                           gyro_bias_walk=s.imu.gyro_bias_walk if gyro_bias else 0.0)


def hello_body(scenario, framework: str, n_basis: int = 50, parametrization: str = "piecewise_linear") -> dict:
    """The ``hello`` body for a scenario: geometry, parametrization (piece-wise linear, N_b = 50,
    thesis 5-1-1) and the tuning keys the framework takes (uwb_ibe.protocol.tuning) that describe this
    vehicle: N_sub = expected ranges per anchor per lap (a TDOA difference counted for both its
    anchors) and the sensor noise. A framework without
    server tuning (onboard) records them all. A scenario whose tag measures TDOA range
    differences (``sensors.uwb_mode``) says ``ranging: "tdoa"``."""
    path_length = ReferencePath(scenario.waypoints).length
    lap_time = path_length / scenario.reference_speed
    s = scenario.sensors
    # a TDOA difference takes part for both its anchors (as the import counts it)
    ranges_per_s = s.uwb_rate * (1.0 - s.uwb.drop_probability) / scenario.n_anchors * (2 if s.tdoa else 1)
    config = estimator_config_for(scenario, gyro_bias=False)
    vehicle = {"n_prior_samples": max(1, int(round(lap_time * ranges_per_s))),
               **{k: getattr(config, k) for k in SENSOR_NOISE_KEYS}}
    # what the vehicle's profile says of the hardware (uwb_ibe.protocol.tuning.HARDWARE_KEYS)
    if scenario.vehicle.anchor_offset_deviation > 0:
        vehicle["offset_deviation_std"] = scenario.vehicle.anchor_offset_deviation
    if scenario.vehicle.absolute_height:
        vehicle["baro_offset_prior_std"] = ABSOLUTE_HEIGHT_OFFSET_STD
    tuning = keys_taken(get_framework(framework).tuning, vehicle)
    body = {"framework": framework, "setup": scenario.name,
            "anchors": np.array(scenario.anchor_positions), "waypoints": np.array(scenario.waypoints),
            "parametrization": parametrization, "n_basis": int(n_basis), "tuning": tuning}
    if s.tdoa:  # a two-way vehicle's hello has no such field
        body["ranging"] = "tdoa"
    return body


#: the SBE's settings a run may change (``fly``'s ``sbe_tuning``; the thesis tunes both per simulation)
SBE_TUNING_KEYS = tuple(SBE_SIM_TUNING)


def sbe_options(framework: str, sbe_tuning=None) -> dict:
    """The SBE options of a flight: ``SBE_SIM_TUNING`` with ``sbe_tuning``'s (key → value)
    replacements; {} for a framework that is not an SBE. ValueError naming a key it does not take
    or a value that is not a positive number (0 allowed for ``bias_process_std``)."""
    sbe_tuning = dict(sbe_tuning or {})
    if framework not in SBE_FRAMEWORKS:
        if sbe_tuning:
            raise ValueError(f"framework {framework} takes no onboard tuning (got {', '.join(sbe_tuning)}); "
                             f"the SBE frameworks take {', '.join(SBE_TUNING_KEYS)}")
        return {}
    for key, value in sbe_tuning.items():
        if key not in SBE_TUNING_KEYS:
            raise ValueError(f"SBE tuning key {key!r} is not taken (it takes: {', '.join(SBE_TUNING_KEYS)})")
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value) or value < 0 \
                or (value == 0 and key == "initial_bias_std"):
            raise ValueError(f"SBE tuning {key} must be a {'positive' if key == 'initial_bias_std' else 'non-negative'} "
                             f"number, got {value!r}")
    return {**SBE_SIM_TUNING, **{k: float(v) for k, v in sbe_tuning.items()}}


def fly(scenario, framework: str, iterations: int, seed: int, *, link=None, on_lap=None,
        keep_logs: bool = False, save_logs=None, initial_bias=None, sbe_tuning=None,
        estimator_config: EstimatorConfig | None = None) -> FlightResult:
    """Fly ``iterations`` laps of ``scenario`` with ``framework`` in the simulator.

    link: an ``uwb_ibe.onboard.link.LinkClient`` for the frameworks that learn offboard (``lockstep``:
        each lap's end waits for θ(j); ``realtime``: the simulation is paced to the wall clock
        and θ is applied when it arrives).
    on_lap: optional callable(metrics_row) for progress (in realtime mode the MAE fields are
        added after the flight: evaluating against the truth is not the vehicle's job).
    keep_logs: keep every lap's log in ``FlightResult.logs``.
    save_logs: a directory for hello.msgpack, lap_NNNN.msgpack and update_NNNN.msgpack (the
        on-disk format, uwb_ibe.protocol.logfiles, that ``uwb-ibe offboard replay`` reads).
    initial_bias: BiasProfiles to fly with from the start instead of the oracle's true profile
        (applied as the framework applies profiles: give it to ``oracle`` to fly a chosen θ).
    sbe_tuning: the SBE's P̃0 and Σbias for this flight (``sbe_options``), else ``SBE_SIM_TUNING``.
    estimator_config: the vehicle's EstimatorConfig instead of ``estimator_config_for(scenario)``.
    A TDOA scenario (``sensors.uwb_mode``) with a framework that does not fly range differences:
    ValueError, one line naming those that do (``uwb_ibe.protocol.frameworks.tdoa_refusal``).
    """
    entry = get_framework(framework)
    if scenario.sensors.tdoa and (refusal := tdoa_refusal(framework)):
        raise ValueError(f"scenario {scenario.name} measures TDOA range differences: {refusal}")
    options = sbe_options(framework, sbe_tuning)
    path = ReferencePath(scenario.waypoints)
    world = World(scenario, path, seed)
    config = estimator_config if estimator_config is not None else estimator_config_for(scenario)
    estimator = make_estimator(framework, path, scenario.anchor_positions, config, world.position, **options)
    controller = PathFollowingController(path, ControllerConfig(reference_speed=scenario.reference_speed),
                                         eta=estimator.eta)
    writer = None
    if save_logs is not None:
        writer = LapLogWriter(save_logs)
        # the recording's hello also keeps the vehicle's keys that no server takes (its
        # gyro-bias state), so that a replay flies the filter that flew
        body = hello_body(scenario, framework)
        body["tuning"].update({k: getattr(estimator.config, k) for k in VEHICLE_FILTER_KEYS})
        writer.hello(body)
    if initial_bias is None and entry.ground_truth == "bias":
        initial_bias = true_profiles(scenario, path, ORACLE_N_BASIS, offsets=world.range_offsets)
    runner = VehicleRunner(path, estimator, controller, framework=framework, link=link, writer=writer,
                           control_period=world.control_period, initial_bias=initial_bias,
                           baro_zero_samples=BARO_ZERO_SAMPLES if scenario.vehicle.zero_barometer else 0)
    realtime = runner.realtime
    result = FlightResult()
    deferred = []

    def evaluate(row, log):
        states = (log["est_position"], log["est_velocity"], log["true_position"], log["true_velocity"])
        if realtime:
            deferred.append((row, states))  # not in the paced loop: after the flight
        else:
            row.update(lap_metrics(path, *states))
        if keep_logs:
            result.logs.append(log)

    source = SimulatorSource(world, realtime=realtime, truth_rotation=runner.control_on_truth)
    run = runner.run(source, iterations, on_lap=on_lap, on_lap_log=evaluate)
    for row, states in deferred:
        row.update(lap_metrics(path, *states))
    result.iterations, result.sim_time_s, result.wall_time_s, result.bias = (
        run.iterations, world.time, run.wall_time_s, run.bias)
    result.timing = {"dynamics_and_sensors": run.timing["source"],
                     **{k: v for k, v in run.timing.items() if k != "source"}}
    return result


def vehicle_link(scenario, framework: str, seed: int, server: str, *, mode: str = "lockstep",
                 timeout_s: float = 30.0, vehicle_id: str | None = None, curve_keys=None):
    """The ``uwb_ibe.onboard.link.LinkClient`` of a flight of ``framework`` on ``scenario`` to the server
    at ``server``, as ``vehicle_id`` [default: SETUP-FRAMEWORK-seedSEED], over CURVE with the keys
    in ``curve_keys`` where given; None for a framework that learns onboard."""
    if not get_framework(framework).needs_server:
        return None
    from uwb_ibe.onboard.link import LinkClient
    from uwb_ibe.protocol.transport import client_curve

    vid = vehicle_id or f"{scenario.name}-{framework}-seed{seed}"
    curve = client_curve(curve_keys, vid) if curve_keys is not None else None
    return LinkClient(server, vid, hello_body(scenario, framework), timeout_s=timeout_s, mode=mode, curve=curve)


def fly_to_dir(scenario, framework: str, iterations: int, seed: int, out=None, *, server: str | None = None,
               mode: str = "lockstep", timeout_s: float = 30.0, vehicle_id: str | None = None, save_logs=None,
               curve_keys=None, on_lap=None) -> dict:
    """Fly ``iterations`` laps of ``scenario`` with ``framework`` (``fly``) and return the run's
    metrics document (``uwb_ibe.metrics.metrics_document``), also written to OUT/metrics.json
    where ``out`` is given (the directory is made if missing).

    A framework that learns offboard talks to the server at ``server`` (a ZeroMQ endpoint; the
    caller checks that there is one) as ``vehicle_id`` [default: SETUP-FRAMEWORK-seedSEED], in
    ``mode`` (lockstep or realtime; ``timeout_s``: the seconds a lap's end waits for θ and the
    hello for the welcome), over CURVE with the vehicle key pair and the server's public key in
    the directory ``curve_keys`` (``uwb_ibe.protocol.transport.generate_keys``) where given.
    on_lap(row) gets each lap's metrics row as it ends; save_logs: as ``fly``.
    ``uwb_ibe.protocol.transport.CurveKeyError`` for keys that cannot be used; ``FlightDiverged`` when
    the vehicle is lost — OUT/metrics.json then holds the laps completed before it and
    ``diverged``, the reason.
    """
    link = vehicle_link(scenario, framework, seed, server, mode=mode, timeout_s=timeout_s, vehicle_id=vehicle_id,
                        curve_keys=curve_keys)
    try:
        result = fly(scenario, framework, iterations, seed, on_lap=on_lap, link=link, save_logs=save_logs)
    except FlightDiverged as exc:
        # nothing flown is lost: the laps completed before, and why the flight ended
        if out is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            partial = metrics_document(framework, scenario.name, seed, RunResult(iterations=list(exc.iterations)))
            write_json_atomic(Path(out) / "metrics.json", {**partial, "diverged": str(exc)})
        raise
    finally:
        if link is not None:
            link.close()
    doc = metrics_document(framework, scenario.name, seed, result)
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(out) / "metrics.json", doc)
    return doc

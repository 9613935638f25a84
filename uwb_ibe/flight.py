"""Closed-loop flight: the simulator (``sim``) wired to the vehicle's flight stack (``onboard``).

``fly(...)`` flies N laps of a scenario with one framework and returns per-lap metrics. For the
frameworks that learn offboard, a ``LinkClient`` sends each lap's log to the server and hands the
vehicle the new bias profiles θ. Frameworks:

* ``truth``  — the controller is fed the true state (appendix D's flight on motion-capture data);
* ``base``   — no bias estimation (the thesis's base case);
* ``oracle`` — the estimator uses the true along-path bias profile (mean and variance,
  piece-wise linear, N_b = 50): the upper bound learning can approach;
* ``sbe``, ``sbe-3``, ``sbe-const``, ``sbe-const-md`` — chapter 4's sequential bias estimator
  (Fourier N_b = 11, 3, 1, and 1 with Mahalanobis gating), onboard, no server;
* ``robust`` — the online estimator with a Geman–McClure M-estimation range update (common
  practice instead of learning);
* ``mc``     — the server learns θ from the true range errors (the thesis's best case);
* ``ribe``   — the server classifies the ranges, fits the lap's trajectory and learns θ from the
  inferred errors (chapter 6); ``ribe-var`` uses only the variance onboard (F-3),
  ``ribe-const`` a constant mean per anchor (F-4).
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import numpy as np

from onboard.estimator import EstimatorConfig
from onboard.flight_stack import FlightStack
from onboard.link import profiles_from_update
from onboard.robust import make_robust
from onboard.sbe import SBE_FRAMEWORKS, make_sbe
from protocol.path import ReferencePath
from sim.bias_field import true_profiles
from sim.evaluation import lap_metrics
from sim.world import CONTROL_RATE, World

__all__ = ["LOCAL_FRAMEWORKS", "SERVER_FRAMEWORKS", "FlightResult", "fly", "hello_body", "FlightDiverged"]

LOCAL_FRAMEWORKS = ("truth", "base", "oracle", "sbe", "sbe-3", "sbe-const", "sbe-const-md", "robust")
SBE_SIM_INITIAL_BIAS_STD = 0.05   # m, P̃0 of the bias parameters in simulation
SBE_SIM_BIAS_PROCESS_STD = 1e-5   # m per step, Σbias in simulation
SERVER_FRAMEWORKS = ("mc", "ribe", "ribe-var", "ribe-const", "ibe")


class FlightDiverged(RuntimeError):
    """The vehicle left the arena or the estimate became non-finite."""


@dataclass
class FlightResult:
    """Per-lap metrics (list of dicts as in metrics.json), simulated and wall time (s), and
    the lap logs if they were kept."""

    iterations: list = field(default_factory=list)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    logs: list = field(default_factory=list)
    timing: dict = field(default_factory=dict)
    bias: object = None  # the BiasProfiles the vehicle flew the last lap with (None: none)


def estimator_config_for(scenario) -> EstimatorConfig:
    """The estimator's noise model from the scenario's sensor settings (appendix C values)."""
    s = scenario.sensors
    return EstimatorConfig(
        accel_noise=s.accel_noise, gyro_noise=s.gyro_noise,
        imu_samples_per_step=int(round(s.imu_rate / CONTROL_RATE)),
        baro_noise=s.baro_noise, uwb_noise=s.uwb_noise)


def hello_body(scenario, framework: str, n_basis: int = 50, parametrization: str = "piecewise_linear") -> dict:
    """The ``hello`` body for a scenario: geometry, parametrization (piece-wise linear, N_b = 50,
    thesis 5-1-1) and tuning with N_sub = expected ranges per anchor per lap."""
    path_length = ReferencePath(scenario.waypoints).length
    lap_time = path_length / scenario.reference_speed
    n_sub = max(1, int(round(lap_time * scenario.sensors.uwb_rate / scenario.n_anchors)))
    return {"framework": framework, "setup": scenario.name,
            "anchors": np.array(scenario.anchor_positions), "waypoints": np.array(scenario.waypoints),
            "parametrization": parametrization, "n_basis": int(n_basis),
            "tuning": {"n_prior_samples": n_sub, "accel_std": scenario.sensors.accel_noise,
                       "gyro_std": scenario.sensors.gyro_noise, "uwb_std": scenario.sensors.uwb_noise,
                       "baro_std": scenario.sensors.baro_noise}}


def _write_message(path, mtype: str, body: dict, seq: int) -> None:
    """One UWB-IBE/1 message in a file (the on-disk lap-log format), written atomically."""
    import os

    from protocol.codec import encode
    from protocol.messages import make_message, validate

    msg = validate(make_message(mtype, "vehicle", seq, body))
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as fh:
        fh.write(encode(msg))
    os.replace(tmp, path)


def fly(scenario, framework: str, iterations: int, seed: int, *, link=None, on_lap=None,
        keep_logs: bool = False, save_logs=None, max_lap_factor: float = 3.0) -> FlightResult:
    """Fly ``iterations`` laps of ``scenario`` with ``framework``.

    link: an ``onboard.link.LinkClient`` for the frameworks that learn offboard. In its
        ``lockstep`` mode each lap's end waits for θ(j) (or its timeout); in ``realtime`` mode
        the simulation is paced to the wall clock and θ is applied when it arrives.
    on_lap: optional callable(metrics_row) for progress (in realtime mode the MAE fields are
        filled in after the flight: evaluating against the truth is not the vehicle's job).
    save_logs: a directory to write hello.msgpack and lap_NNNN.msgpack into (the on-disk
        lap-log format that ``uwb-ibe offboard replay`` reads).
    max_lap_factor: a lap that lasts longer than this × (L / η̇_ref) is ended (and marked
        ``"completed": false``) so a lost vehicle cannot hang the run.
    """
    if framework not in LOCAL_FRAMEWORKS and link is None:
        raise ValueError(f"framework {framework!r} needs an offboard link; local ones are {', '.join(LOCAL_FRAMEWORKS)}")
    path = ReferencePath(scenario.waypoints)
    world = World(scenario, path, seed)
    stack = FlightStack(path, scenario.anchor_positions, world.control_period,
                        estimator_config_for(scenario), _controller_config(scenario),
                        initial_position=world.position)
    if framework in SBE_FRAMEWORKS:  # chapter 4: the bias in the state, learned onboard
        # the thesis's Σbias = (4e-6)², P̃0 = 0.001² are its real-flight values; "in simulation Σbias
        # and P̃0 are tuned accordingly" (4-1-1): here P̃0 = 0.05², Σbias = (1e-5)² per step
        stack.estimator = make_sbe(framework, path, scenario.anchor_positions, estimator_config_for(scenario),
                                   world.position, initial_bias_std=SBE_SIM_INITIAL_BIAS_STD,
                                   bias_process_std=SBE_SIM_BIAS_PROCESS_STD)
    elif framework == "robust":  # the common practice: M-estimation of the range update
        stack.estimator = make_robust(path, scenario.anchor_positions, estimator_config_for(scenario), world.position)
    stack.estimator.use_bias_mean = framework != "ribe-var"        # F-3: variance only
    stack.estimator.use_bias_variance = framework != "ribe-const"  # F-4: constant mean only
    if framework == "oracle":
        stack.bias = true_profiles(scenario, path)
    result = FlightResult()
    realtime = link is not None and link.mode == "realtime"

    applied = [0]  # iteration of the θ the vehicle flies with (0: none)

    def apply(body) -> bool:
        if body is None or body.get("status") != "updated":
            return False
        stack.bias = profiles_from_update(body, path.length)
        stack.estimator.baro_offset = float(body["baro_offset"])
        applied[0] = int(body["iteration"])
        return True

    def offboard_summary(body) -> dict:
        return {"status": body["status"], **({"reason": body["reason"]} if "reason" in body else {}),
                **{k: v for k, v in body.get("diagnostics", {}).items() if isinstance(v, (int, float, str, bool))},
                **{f"time_{k}": v for k, v in body.get("timings", {}).items()}}

    if save_logs is not None:
        from pathlib import Path

        save_logs = Path(save_logs)
        save_logs.mkdir(parents=True, exist_ok=True)
        _write_message(save_logs / "hello.msgpack", "hello", hello_body(scenario, framework), 0)
    if link is not None and not realtime:
        welcome = link.connect()
        if welcome is not None and "theta_mean" in welcome:
            apply({**welcome, "status": "updated"})
    elif link is not None:
        link.start()  # never wait for the network in realtime
    wall0 = _time.perf_counter()
    max_lap_time = max_lap_factor * path.length / scenario.reference_speed
    lap_start = 0.0
    vehicle = world.vehicle
    control_truth = framework == "truth"
    thrust, rate = 9.81, np.zeros(3)
    sim_wall = 0.0
    steps = 0
    sent_at = {}  # realtime: wall time each lap's log was handed to the link
    deferred = []  # realtime: (row, states) whose MAE is computed after the flight
    worst_step = lap_worst = 0.0
    last_wall = _time.perf_counter()
    while len(result.iterations) < iterations:
        if realtime:
            # pace the loop to the wall clock; θ is applied whenever it arrives
            ahead = wall0 + world.time - _time.perf_counter()
            if ahead > 0:
                _time.sleep(ahead)
            now = _time.perf_counter()
            lap_worst = max(lap_worst, now - last_wall)
            last_wall = now
            got = link.poll()
            if got is not None:
                j = int(got["iteration"])
                if 1 <= j <= len(result.iterations):
                    result.iterations[j - 1]["offboard_latency_s"] = round(_time.perf_counter() - sent_at.get(j, now), 6)
                    result.iterations[j - 1]["offboard"] = offboard_summary(got)
                apply(got)
        t_sim = _time.perf_counter()
        meas = world.step(thrust, rate)
        sim_wall += _time.perf_counter() - t_sim
        r = meas.range
        rng = (r.time, r.anchor, r.range, r.los) if r is not None else None
        p_true, v_true, q_true = vehicle.p, vehicle.v, vehicle.q
        state = (p_true, v_true, vehicle.R) if control_truth else None
        cmd, finished = stack.step(world.time, meas.imu_time, meas.accel, meas.gyro, meas.baro, rng, state)
        stack.logger.add_truth(p_true, v_true, q_true)
        thrust, rate = cmd.thrust, cmd.body_rate
        steps += 1
        if steps % 20 == 0:
            est_p = stack.estimator.p
            if not (math.isfinite(float(est_p.sum())) and float(np.abs(p_true).max()) < 100.0):
                raise FlightDiverged(f"lap {len(result.iterations) + 1} at t = {world.time:.2f} s: true position "
                                     f"{np.round(p_true, 2).tolist()}, estimate {np.round(est_p, 2).tolist()}")
        timed_out = world.time - lap_start > max_lap_time
        if finished or timed_out:
            log = stack.logger.finish()
            row = {"iteration": len(result.iterations) + 1,
                   "duration_s": round(world.time - lap_start, 6),
                   "n_range": int(log["range"].size)}
            states = (log["est_position"], log["est_velocity"], log["true_position"], log["true_velocity"])
            if realtime:
                deferred.append((row, states))  # evaluation is not the vehicle's job: after the flight
            else:
                row.update(lap_metrics(path, *states))
            if timed_out and not finished:
                row["completed"] = False
            result.iterations.append(row)
            if keep_logs:
                result.logs.append(log)
            if save_logs is not None:
                _write_message(save_logs / f"lap_{row['iteration']:04d}.msgpack", "iteration_log",
                               {"iteration": row["iteration"], "baro_offset": float(stack.estimator.baro_offset), **log},
                               row["iteration"])
            if link is not None and realtime:
                # a lap is degraded if it was flown without the θ of the lap before it
                row["theta_from_lap"] = applied[0]
                row["worst_step_interval_s"] = round(lap_worst, 6)
                worst_step = max(worst_step, lap_worst)
                lap_worst = 0.0
                if row["iteration"] > 1 and applied[0] < row["iteration"] - 1:
                    row["degraded"] = True
                sent_at[row["iteration"]] = _time.perf_counter()
                link.end_of_lap(row["iteration"], log, stack.estimator.baro_offset)
            elif link is not None:
                t0 = _time.perf_counter()
                body = link.end_of_lap(row["iteration"], log, stack.estimator.baro_offset)
                row["offboard_latency_s"] = round(_time.perf_counter() - t0, 6)
                if not apply(body):
                    row["degraded"] = True
                if body is not None:
                    row["offboard"] = offboard_summary(body)
            if on_lap is not None:
                on_lap(row)
            lap_start = world.time
    result.sim_time_s = world.time
    result.wall_time_s = _time.perf_counter() - wall0
    for row, states in deferred:
        row.update(lap_metrics(path, *states))
    result.bias = stack.bias
    result.timing = {"dynamics_and_sensors": sim_wall, **stack.timing}
    if realtime:
        result.timing["worst_step_interval"] = max(worst_step, lap_worst)
    return result


def _controller_config(scenario):
    from onboard.controller import ControllerConfig
    return ControllerConfig(reference_speed=scenario.reference_speed)

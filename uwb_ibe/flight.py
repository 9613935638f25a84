"""Closed-loop flight: the simulator (``sim``) wired to the vehicle's flight stack (``onboard``).

``fly(...)`` flies N laps of a scenario with one framework and returns per-lap metrics. Between
laps a ``bias_update`` callback (the link to the offboard server, in later frameworks) may hand
the vehicle new bias profiles θ; here the frameworks are:

* ``truth``  — the controller is fed the true state (appendix D's flight on motion-capture data);
* ``base``   — no bias estimation (the thesis's base case);
* ``oracle`` — the estimator uses the true along-path bias profile (mean and variance,
  piece-wise linear, N_b = 50): the upper bound learning can approach.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import numpy as np

from onboard.estimator import EstimatorConfig
from onboard.flight_stack import FlightStack
from protocol.path import ReferencePath
from protocol.rotation import quat_from_matrix
from sim.bias_field import true_profiles
from sim.evaluation import lap_metrics
from sim.world import CONTROL_RATE, World

__all__ = ["LOCAL_FRAMEWORKS", "FlightResult", "fly", "FlightDiverged"]

LOCAL_FRAMEWORKS = ("truth", "base", "oracle")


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


def estimator_config_for(scenario) -> EstimatorConfig:
    """The estimator's noise model from the scenario's sensor settings (appendix C values)."""
    s = scenario.sensors
    return EstimatorConfig(
        accel_noise=s.accel_noise, gyro_noise=s.gyro_noise,
        imu_samples_per_step=int(round(s.imu_rate / CONTROL_RATE)),
        baro_noise=s.baro_noise, uwb_noise=s.uwb_noise)


def fly(scenario, framework: str, iterations: int, seed: int, *, bias_update=None, on_lap=None,
        keep_logs: bool = False, max_lap_factor: float = 3.0) -> FlightResult:
    """Fly ``iterations`` laps of ``scenario`` with ``framework``.

    bias_update: optional callable(lap_index, lap_log) → BiasProfiles | None, called at each
        lap's end; a returned profile is used from the next lap on.
    on_lap: optional callable(metrics_row) for progress.
    max_lap_factor: a lap that lasts longer than this × (L / η̇_ref) is ended (and marked
        ``"completed": false``) so a lost vehicle cannot hang the run.
    """
    if framework not in LOCAL_FRAMEWORKS and bias_update is None:
        raise ValueError(f"framework {framework!r} needs an offboard link; local ones are {', '.join(LOCAL_FRAMEWORKS)}")
    path = ReferencePath(scenario.waypoints)
    world = World(scenario, path, seed)
    stack = FlightStack(path, scenario.anchor_positions, world.control_period,
                        estimator_config_for(scenario), _controller_config(scenario),
                        initial_position=world.position)
    if framework == "oracle":
        stack.bias = true_profiles(scenario, path)
    result = FlightResult()
    wall0 = _time.perf_counter()
    max_lap_time = max_lap_factor * path.length / scenario.reference_speed
    lap_start = 0.0
    vehicle = world.vehicle
    control_truth = framework == "truth"
    cmd = None
    thrust, rate = 9.81, np.zeros(3)
    sim_wall = 0.0
    steps = 0
    while len(result.iterations) < iterations:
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
            row.update(lap_metrics(path, log["est_position"], log["est_velocity"],
                                   log["true_position"], log["true_velocity"]))
            if timed_out and not finished:
                row["completed"] = False
            result.iterations.append(row)
            if keep_logs:
                result.logs.append(log)
            if bias_update is not None:
                t0 = _time.perf_counter()
                new = bias_update(row["iteration"], log)
                row["offboard_latency_s"] = _time.perf_counter() - t0
                if new is not None:
                    stack.bias = new
            if on_lap is not None:
                on_lap(row)
            lap_start = world.time
    result.sim_time_s = world.time
    result.wall_time_s = _time.perf_counter() - wall0
    result.timing = {"dynamics_and_sensors": sim_wall, **stack.timing}
    return result


def _controller_config(scenario):
    from onboard.controller import ControllerConfig
    return ControllerConfig(reference_speed=scenario.reference_speed)



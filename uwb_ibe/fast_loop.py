"""The simulated closed loop compiled end to end: the plant, the sensors, the estimator, the
controller and the lap log of many control periods in one numba call.

``SimulatorSource.next_step`` + ``VehicleRunner.step`` spend most of a period in the Python
around the compiled kernels (calling them, building the SensorStep and the lap log's rows).
``advance_block`` runs up to ``max_steps`` periods by chaining the owners' own period kernels —
``uwb_ibe.sim.world.world_period`` (the plant, the IMU and UWB models, the bias field),
``uwb_ibe.onboard.runner_kernels.runner_period`` (which chains the estimator's ``online_predict``,
``filter_height_update``, ``online_range_update`` or the SBE's ``sbe_predict`` and
``sbe_range_update`` of ``uwb_ibe.onboard.sbe_kernels``, and the controller's ``command_into``) — and
writes the lap log; the owners' state goes in and comes back through their ``compiled_arrays`` /
``load_compiled_arrays`` (``World``, ``OnlineEstimator`` and ``SequentialBiasEstimator``,
``PathFollowingController``, ``VehicleRunner``), so the Python periods and the compiled ones can
alternate period by period and a flight is the same bit for bit (``tests/test_fast_loop.py``
flies both).

It is the wiring's (it knows both the simulator and the vehicle), reached through the runner's
source contract: ``SimulatorSource.advance`` (``uwb_ibe.onboard.runner``). ``supported`` says when it
applies: the online estimator of section 3-1 (with or without θ, with or without its gyro-bias
state) or the SBE of chapter 4 (its compiled steps), the path-following controller, a lockstep
or no link, one path object for the world and the vehicle; any bias mode (the field of
obstacles, the thesis's match/mismatch profiles), the realistic error models of
``uwb_ibe.sim.sensor_errors`` (A-real, B-real) and TDOA range differences (A-tdoa, each row's
reference anchor logged). Anything else flies the Python periods: the robust
estimator, the SBE's numpy reference, realtime pacing, and — while they last — obstacles still
to move and a barometer being zeroed.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from uwb_ibe.onboard.controller import ControlCommand, PathFollowingController
from uwb_ibe.onboard.estimator import OnlineEstimator, not_positive_definite
from uwb_ibe.onboard.runner_kernels import (LAP_FINISHED, LAP_TIMED_OUT, NOT_POSITIVE_DEFINITE, NOT_SANE, PERIOD_DONE,
                                    runner_period)
from uwb_ibe.onboard.sbe import SequentialBiasEstimator
from uwb_ibe.sim.world import sensor_output, world_period

__all__ = ["supported", "static_reason", "dynamic_reason", "advance_block", "FastLoop", "LapLog", "BLOCK_STEPS",
           "STEPS_DONE", "LAP_FINISHED", "LAP_TIMED_OUT", "SOURCE_ENDED", "NOT_POSITIVE_DEFINITE", "NOT_SANE"]

# status of a block: the runner's (uwb_ibe.onboard.runner_kernels.runner_period), and the source's end
STEPS_DONE, SOURCE_ENDED = PERIOD_DONE, 3
BLOCK_STEPS = 2000  # periods at most in one call (10 s at 200 Hz)


def supported(world, runner) -> str:
    """"" if ``advance_block`` can fly this world and runner now, else why not (for the log)."""
    return static_reason(world, runner) or dynamic_reason(world, runner)


def dynamic_reason(world, runner) -> str:
    """The part of ``supported`` that changes during a flight: obstacles still to move, a
    barometer still being zeroed."""
    if world.changes_pending:
        return "moving obstacles"
    if runner.zeroing_barometer:
        return "the barometer is being zeroed"
    return ""


def static_reason(world, runner) -> str:
    """The part of ``supported`` fixed for a flight: the paths, estimator, controller, pacing."""
    if world.path is not runner.path:
        return "the world's and the vehicle's paths are two objects"
    est = runner.estimator
    if type(est) is SequentialBiasEstimator:
        if not est.compiled:
            return "the SBE's numpy reference steps"
    elif type(est) is not OnlineEstimator:
        return f"estimator {type(est).__name__}"
    if type(runner.controller) is not PathFollowingController:
        return f"controller {type(runner.controller).__name__}"
    if runner.realtime:
        return "realtime pacing"
    return ""


class LapLog(NamedTuple):
    """The lap log of a block (``lap_log``), one row per period (k at most, n IMU samples each),
    barometer and range rows as they come: imu_t (k n,) s, acc (k n, 3) m/s², gyr (k n, 3) rad/s;
    baro (k, 2) [time s, altitude m]; ranges (k, 3) [time s, range m, line of sight (1/0)],
    range_anchor (k,), range_reference (k,) (a TDOA range difference's reference anchor, −1: a
    two-way range); est (k, 17) [time s, p (3,) m, v (3,) m/s, R (row major), η m]; truth (k, 10)
    [p, v, q]; counts (4,) ← [periods flown, barometer rows, range rows, status]."""

    imu_t: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    baro: np.ndarray
    ranges: np.ndarray
    range_anchor: np.ndarray
    range_reference: np.ndarray
    est: np.ndarray
    truth: np.ndarray
    counts: np.ndarray


def lap_log(k: int, n: int) -> LapLog:
    """A fresh ``LapLog`` for k periods of n IMU samples."""
    return LapLog(np.empty(k * n), np.empty((k * n, 3)), np.empty((k * n, 3)), np.empty((k, 2)), np.empty((k, 3)),
                  np.empty(k, dtype=np.int64), np.empty(k, dtype=np.int64), np.empty((k, 17)), np.empty((k, 10)),
                  np.zeros(4, dtype=np.int64))


@njit(cache=True)
def advance_block(max_steps, duration, world, uwb_rng, imu_rng, runner, est, ctl, sensors, log):
    """Up to ``max_steps`` control periods of ``world_period`` + ``runner_period`` (see the module
    doc) on the owners' arrays (updated in place), stopping after a period that finishes or
    times out a lap or fails the runner's sanity check, in one whose range update fails
    (``NOT_POSITIVE_DEFINITE``), or before one the source would not give (its duration s
    reached). sensors: the world's ``SensorOutput``; log: ``LapLog`` (its counts written)."""
    # the leaves read every period taken out of the tuples once (each read of a tuple's field
    # counts references to the arrays it holds)
    n = world.tables.imu_per_step
    x = world.vehicle.x
    time_ = world.state.f
    path = world.path
    cmd = runner.cmd
    imu_time, accel, gyro, o = sensors.imu_time, sensors.accel, sensors.gyro, sensors.f
    log_imu_t, log_acc, log_gyr, log_baro, log_ranges = log.imu_t, log.acc, log.gyr, log.baro, log.ranges
    log_anchor, log_reference, log_est, log_truth = log.range_anchor, log.range_reference, log.est, log.truth
    p, v, R = est.p, est.v, est.R
    n_baro = 0
    n_range = 0
    status = STEPS_DONE
    k = 0
    while k < max_steps:
        if time_[0] >= duration:
            status = SOURCE_ENDED
            break
        world_period(world, uwb_rng, imu_rng, (cmd[0], cmd[1], cmd[2], cmd[3]), sensors)
        t = time_[0]
        for i in range(n):
            log_imu_t[k * n + i] = imu_time[i]
            for c in range(3):
                log_acc[k * n + i, c] = accel[i, c]
                log_gyr[k * n + i, c] = gyro[i, c]
        status = runner_period(runner, est, ctl, path, sensors, x, t)
        if status == NOT_POSITIVE_DEFINITE:
            break
        if o[0] != 0.0:
            log_baro[n_baro, 0] = t
            log_baro[n_baro, 1] = o[1]
            n_baro += 1
        if o[2] != 0.0:
            log_ranges[n_range, 0] = t
            log_ranges[n_range, 1] = o[4]
            log_ranges[n_range, 2] = o[5]
            log_anchor[n_range] = int(o[3])
            log_reference[n_range] = int(o[7])
            n_range += 1
        log_est[k, 0] = t
        for c in range(3):
            log_est[k, 1 + c] = p[c]
            log_est[k, 4 + c] = v[c]
        for i in range(3):
            for j in range(3):
                log_est[k, 7 + 3 * i + j] = R[i, j]
        log_est[k, 16] = cmd[4]
        for c in range(10):
            log_truth[k, c] = x[c]
        k += 1
        if status != PERIOD_DONE:
            break
    log.counts[0] = k
    log.counts[1] = n_baro
    log.counts[2] = n_range
    log.counts[3] = status


class FastLoop:
    """``advance_block`` wired to one World and one VehicleRunner: the world's constant tables
    taken once, the owners' state taken from them and given back around each block (so the
    Python periods and the compiled ones can alternate)."""

    def __init__(self, world, runner):
        self.world, self.runner = world, runner
        #: why the flight can never be flown compiled ("" : it can, where ``dynamic_reason`` allows)
        self.static_reason = static_reason(world, runner)
        self._tables = world.compiled_tables()
        n = self._tables.imu_per_step
        self._normals_per_period = world.normals_per_period
        self._sensors = sensor_output(n, world.bias_field.compiled_tables().lower.shape[0])

    def advance(self, command, steps: int, lap_start: float, duration_s, max_steps: int = BLOCK_STEPS):
        """Fly up to max_steps periods (see ``advance_block``) after the runner's ``steps``;
        returns (periods, time s, ControlCommand of the last, status, truth (p, v, q) of the
        last); None if the runner or world cannot be flown compiled now (``supported``)."""
        w, runner = self.world, self.runner
        if self.static_reason or dynamic_reason(w, runner):
            return None
        est, ctl = runner.estimator, runner.controller
        world, uwb_rng, imu_rng = w.compiled_arrays(self._tables, self._normals_per_period * max_steps)
        filt = est.compiled_arrays(runner.dt, world.path)
        ctl_arrays = ctl.compiled_arrays()
        run = runner.compiled_arrays(command, steps, lap_start)
        log = lap_log(max_steps, self._tables.imu_per_step)
        advance_block(max_steps, math.inf if duration_s is None else float(duration_s), world, uwb_rng, imu_rng, run,
                      filt, ctl_arrays, self._sensors, log)
        steps, n_baro, n_range, status = (int(x) for x in log.counts)
        if status == NOT_POSITIVE_DEFINITE:
            raise np.linalg.LinAlgError("P̃_ss of a range's anchor is not positive definite") if filt.sbe \
                else not_positive_definite(filt.P)
        # the state back into the objects
        w.load_compiled_arrays(world)
        est.load_compiled_arrays(filt)
        ctl.load_compiled_arrays(ctl_arrays)
        if steps == 0:
            runner.load_compiled_arrays(run, 0, 0.0)
            return steps, w.time, command, status, None
        t = float(log.est[steps - 1, 0])
        runner.load_compiled_arrays(run, steps, t)
        n = self._tables.imu_per_step
        runner.logger.add_block(log.imu_t[:steps * n], log.acc[:steps * n], log.gyr[:steps * n], log.baro[:n_baro],
                                log.ranges[:n_range], log.range_anchor[:n_range], log.est[:steps], log.truth[:steps],
                                range_reference=log.range_reference[:n_range])
        cmd = run.cmd
        last = cmd.tolist()
        command = ControlCommand(thrust=last[0], body_rate=cmd[1:4].copy(), eta=last[4], eta_dot=last[5],
                                 xi=(last[6], last[7]), xi_dot=(last[8], last[9]))
        tr = log.truth[steps - 1]
        return steps, t, command, status, (tr[0:3], tr[3:6], tr[6:10], None)

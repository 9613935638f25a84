"""The vehicle runner's period compiled: the numba kernels ``uwb_ibe.onboard.runner.VehicleRunner`` shares
with the simulator's compiled closed loop.

``runner_period`` is ``VehicleRunner.step`` of one period and the checks ``VehicleRunner.run``
makes after it, on ``RunnerArrays`` (the runner's state as ``VehicleRunner.compiled_arrays``
exports it and ``load_compiled_arrays`` takes it back); it chains the estimator's and the SBE's
filter kernels and the controller's ``command_into``, and ``uwb_ibe.fast_loop`` chains it with
the world's period. ``imu_mean`` (the period's IMU mean), ``lap_step`` (lap detection on the
unwrapped path variable η, m) and ``sanity_code`` (the divergence check) are the same kernels in
the runner's Python periods. The sanity check's thresholds and the codes a period or a check
returns are here, with the kernels they are compiled into.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from uwb_ibe.onboard.controller import command_into
from uwb_ibe.onboard.estimator import filter_height_update, online_difference_update, online_predict, online_range_update
from uwb_ibe.onboard.sbe_kernels import sbe_predict, sbe_range_update
from uwb_ibe.protocol.path import position_one, track_one
from uwb_ibe.protocol.rotation import quaternion_matrix_into

__all__ = ["RunnerArrays", "runner_period", "imu_mean", "lap_step", "sanity_code"]

DIVERGENCE_CHECK_STEPS = 20            # periods between checks that the flight is still sane
MAX_PATH_DEVIATION_M = 3.0             # m: an estimate this far from the reference path has run away
INNOVATION_WINDOW = 50                 # the last ranges whose innovations the consistency check looks at
INNOVATION_LIMIT_M = 1.0               # m: an innovation beyond this disagrees with the estimate
INNOVATION_FAR_SHARE = 0.9             # share of the window's ranges that disagree: the estimate is lost
MAX_DISTANCE_M = 100.0                 # m from the origin: a vehicle (or estimate) further out has left the arena

# what ``runner_period`` says of a period
PERIOD_DONE, LAP_FINISHED, LAP_TIMED_OUT, NOT_POSITIVE_DEFINITE, NOT_SANE = 0, 1, 2, 4, 5
# ``sanity_code``: sane, the estimate or the truth out of the arena, the estimate off the path, the ranges disagree
SANE, OUT_OF_ARENA, OFF_PATH, RANGES_DISAGREE = 0, 1, 2, 3


class RunnerArrays(NamedTuple):
    """The runner as ``runner_period`` takes it (``VehicleRunner.compiled_arrays``): f (5,) [η of
    the last period m, its unwrapped value m, period s, lap start s, lap timeout s]; i (7,) int64
    [laps completed, skipped samples, anchors, control on the truth (1/0), periods flown, ranges
    in far_ring, its next slot]; far_ring (INNOVATION_WINDOW,) int8 the last ranges whose
    innovation was beyond INNOVATION_LIMIT_M (a ring); last_acc, last_gyr (3,) the last good IMU
    mean; cmd (10,) the last command (``command_into``); half: the samples of the estimator η's
    ±0.5 m search; acc, gyr, pos, vel (3,), rot (3, 3), track, track_truth (7,): scratch."""

    f: np.ndarray
    i: np.ndarray
    far_ring: np.ndarray
    last_acc: np.ndarray
    last_gyr: np.ndarray
    cmd: np.ndarray
    half: int
    acc: np.ndarray
    gyr: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    rot: np.ndarray
    track: np.ndarray
    track_truth: np.ndarray


@njit(cache=True)
def imu_mean(accel, gyro, acc, gyr):
    """The mean of the rows of accel (n, 3) and gyro (n, 3), n ≥ 1, summed in row order (as
    numpy's mean over axis 0) into acc (3,) and gyr (3,). Returns whether all six are finite."""
    n = accel.shape[0]
    for k in range(3):
        a, g = accel[0, k], gyro[0, k]
        for i in range(1, n):
            a += accel[i, k]
            g += gyro[i, k]
        acc[k] = a / n
        gyr[k] = g / n
    total = acc[0] + acc[1] + acc[2] + gyr[0] + gyr[1] + gyr[2]
    return math.isfinite(total)


@njit(cache=True, inline="always")
def lap_step(eta_prev, eta_unwrapped, laps, eta, length):
    """Lap detection on the unwrapped controller η: the step from eta_prev to eta (m) wrapped into
    [−L/2, L/2) added to eta_unwrapped; a lap is finished when ⌊η_unwrapped / L⌋ passes laps.
    Returns (η, η unwrapped, laps, finished)."""
    d = (eta - eta_prev + 0.5 * length) % length - 0.5 * length
    eta_unwrapped += d
    finished = math.floor(eta_unwrapped / length) > laps
    if finished:
        laps += 1
    return eta, eta_unwrapped, laps, finished


@njit(cache=True, inline="always")
def sanity_code(p, truth, has_truth, eta, far, n_far, path):
    """The runner's sanity check: ``OUT_OF_ARENA`` if the estimate p (3,) m is non-finite or
    beyond MAX_DISTANCE_M, or the truth (3,) m (has_truth) is beyond it; ``OFF_PATH`` if p is
    more than MAX_PATH_DEVIATION_M from σ(η) (``PathTables`` path); ``RANGES_DISAGREE`` if the
    INNOVATION_WINDOW last ranges are all in (n_far of them in far (W,) int8) and at least
    INNOVATION_FAR_SHARE of them disagreed; else ``SANE``. Returns (code, the distance from the
    path m, the ranges that disagreed)."""
    if not math.isfinite(p[0] + p[1] + p[2]) or max(abs(p[0]), abs(p[1]), abs(p[2])) > MAX_DISTANCE_M:
        return OUT_OF_ARENA, 0.0, 0
    if has_truth:
        tx, ty, tz = abs(truth[0]), abs(truth[1]), abs(truth[2])
        if not (math.isnan(tx) or math.isnan(ty) or math.isnan(tz)) and max(tx, ty, tz) > MAX_DISTANCE_M:
            return OUT_OF_ARENA, 0.0, 0
    foot = np.empty(3)
    position_one(path.ueta_coef, path.ueta_x, path.coef, path.breaks, path.u_period, path.length, eta, foot)
    dx, dy, dz = p[0] - foot[0], p[1] - foot[1], p[2] - foot[2]
    off_path = math.sqrt(dx * dx + dy * dy + dz * dz)
    if off_path > MAX_PATH_DEVIATION_M:
        return OFF_PATH, off_path, 0
    total = 0
    for k in range(n_far):
        total += far[k]
    if n_far == INNOVATION_WINDOW and total >= INNOVATION_FAR_SHARE * INNOVATION_WINDOW:
        return RANGES_DISAGREE, off_path, total
    return SANE, off_path, total


@njit(cache=True, inline="always")
def runner_period(runner, est, ctl, path, sensors, truth, t):
    """``VehicleRunner.step`` of one period compiled, and the checks ``run`` makes after it, on
    ``RunnerArrays`` runner, the estimator's ``FilterArrays`` est, the controller's
    ``ControllerArrays`` ctl (all updated in place), the path's tables: the IMU mean (or the last
    good one), the prediction, the barometer and range updates of the period's samples
    (``world.SensorOutput``: sensors.f), η of the estimate, the command on the estimate or on
    the truth (14,) (the plant's state), the ring of disagreeing ranges, lap detection at time
    t s, the sanity check at every DIVERGENCE_CHECK_STEPS-th period, the lap's timeout. Returns
    ``PERIOD_DONE``, ``LAP_FINISHED``, ``LAP_TIMED_OUT``, ``NOT_SANE`` (the period flown) or
    ``NOT_POSITIVE_DEFINITE`` (a range update failed: the period not finished)."""
    # the fields taken out first and the tuples not read again (see uwb_ibe.sim.world.world_period), the
    # estimator's apart: its kernels take it
    rf, ri, far_ring, last_acc, last_gyr, cmd, half = (runner.f, runner.i, runner.far_ring, runner.last_acc,
                                                       runner.last_gyr, runner.cmd, runner.half)
    acc, gyr, pos, vel, rot, track, track_truth = (runner.acc, runner.gyr, runner.pos, runner.vel, runner.rot,
                                                   runner.track, runner.track_truth)
    accel, gyro, o = sensors.accel, sensors.gyro, sensors.f
    p, v, R, ef, sbe = est.p, est.v, est.R, est.f, est.sbe
    table, padded_points, padded_sq, pad, step, length = (path.table, path.padded_points, path.padded_sq, path.pad,
                                                          path.step, path.length)
    if imu_mean(accel, gyro, acc, gyr):
        for c in range(3):
            last_acc[c] = acc[c]
            last_gyr[c] = gyr[c]
    else:
        ri[1] += 1
        for c in range(3):
            acc[c] = last_acc[c]
            gyr[c] = last_gyr[c]
    dt = rf[2]
    if sbe:  # (3-2) on the 9 × 9 block, then (4-1)'s augmented part
        sbe_predict(est, acc, gyr, dt)
    else:
        online_predict(est, acc, gyr, dt)
    if o[0] != 0.0:
        if not math.isfinite(o[1]):
            ri[1] += 1
        else:
            filter_height_update(est, o[1])
    far = -1
    if o[2] != 0.0:
        a, z, ref = int(o[3]), o[4], int(o[7])
        if math.isfinite(z) and 0 <= a < ri[2] and ref < ri[2] and ref != a:
            if ref >= 0:  # a TDOA range difference (the SBE does not fly them: refused before the flight)
                ok, innovation = online_difference_update(est, a, ref, z)
                if not ok:
                    return NOT_POSITIVE_DEFINITE
                far = 1 if abs(innovation) > INNOVATION_LIMIT_M else 0
            elif sbe:
                status, innovation = sbe_range_update(est, a, z)
                if status == 2:
                    return NOT_POSITIVE_DEFINITE
                far = 0 if status == 1 else (1 if abs(innovation) > INNOVATION_LIMIT_M else 0)  # rejected: NaN
            else:
                ok, innovation = online_range_update(est, a, z)
                if not ok:
                    return NOT_POSITIVE_DEFINITE
                far = 1 if abs(innovation) > INNOVATION_LIMIT_M else 0
        else:
            ri[1] += 1
    track_one(table, padded_points, padded_sq, pad, half, step, length, p[0], p[1], p[2], ef[0], track)
    ef[0] = track[0]
    if ri[3]:
        quaternion_matrix_into(truth[6], truth[7], truth[8], truth[9], rot)
        for c in range(3):
            pos[c] = truth[c]
            vel[c] = truth[3 + c]
        command_into(ctl, path, pos, vel, rot, dt, track_truth, False, cmd)
    else:
        command_into(ctl, path, p, v, R, dt, track, True, cmd)
    if far >= 0:
        far_ring[ri[6]] = far
        ri[6] = (ri[6] + 1) % INNOVATION_WINDOW
        ri[5] = min(ri[5] + 1, INNOVATION_WINDOW)
    ri[4] += 1
    rf[0], rf[1], ri[0], finished = lap_step(rf[0], rf[1], ri[0], cmd[4], length)
    if ri[4] % DIVERGENCE_CHECK_STEPS == 0:
        for c in range(3):
            pos[c] = truth[c]
        if sanity_code(p, pos, True, ef[0], far_ring, ri[5], path)[0] != SANE:
            return NOT_SANE
    if finished:
        return LAP_FINISHED
    if t - rf[3] > rf[4]:
        return LAP_TIMED_OUT
    return PERIOD_DONE

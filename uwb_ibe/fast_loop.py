"""The simulated closed loop compiled end to end: the plant, the sensors, the estimator, the
controller and the lap log of many control periods in one numba call.

``SimulatorSource.next_step`` + ``VehicleRunner.step`` cost ~200 µs of Python a period (the
numbers each part computes are already compiled kernels, but calling them, building the
SensorStep and the lap log's rows is not): a 200 Hz flight then runs at ~25× real time.
``advance_block`` runs up to ``max_steps`` periods of exactly that arithmetic — the same compiled
kernels of ``sim`` (``quadcopter.integrate``, ``nlos.field_bias_and_std_one``), ``onboard``
(``estimator.predict_state``, ``linear_height_update``, ``sigma_positions``,
``unscented_update_from``, the SBE's ``augmented_predict`` and ``augmented_range_update``,
``controller.control_law``, ``runner.imu_mean``) and ``protocol``
(``path.track_local``, ``path.local_path_variable``, ``bias.profile_mean_and_variance``), called
in the same order on the same numbers — and writes the state back into the Python objects, so
the two paths can alternate period by period and a flight is the same bit for bit
(``tests/test_fast_loop.py`` flies both).

It is the wiring's (it knows both the simulator and the vehicle), reached through the runner's
source contract: ``SimulatorSource.advance`` (``onboard.runner``). ``supported`` says when it
applies: none of the realistic error models of ``sim.sensor_errors``, the online estimator of section 3-1 (with or
without θ) or the SBE of chapter 4 (its compiled steps), the path-following controller, a
lockstep or no link, a barometer not being zeroed; the field of obstacles or the thesis's
match/mismatch profiles. Anything else (robust, the SBE's numpy reference, moving obstacles,
A-real's error models, realtime pacing) flies the Python periods.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from onboard.controller import ControlCommand, PathFollowingController, control_law
from onboard.estimator import (OnlineEstimator, _not_positive_definite, apply_correction, linear_height_update,
                               predict_state, sigma_positions, unscented_update_from)
from onboard.sbe import SequentialBiasEstimator, augmented_predict, augmented_range_update
from onboard.runner import (DIVERGENCE_CHECK_STEPS, INNOVATION_FAR_SHARE, INNOVATION_LIMIT_M, INNOVATION_WINDOW,
                            MAX_DISTANCE_M, MAX_PATH_DEVIATION_M, imu_mean)
from protocol.bias import PiecewiseLinear, profile_mean_and_variance
from protocol.path import closest_local_one, local_path_variable, position_one, track_one
from protocol.rotation import quaternion_matrix_rows
from sim.bias_field import along_path_terms, field_terms_one
from sim.nlos import field_bias_and_std_one
from sim.quadcopter import integrate
from sim.sensor_errors import imu_errors_apply, loss_step, realistic_range_error

__all__ = ["supported", "static_reason", "dynamic_reason", "advance_block", "FastLoop", "NORMALS_PER_PERIOD"]

NORMALS_PER_PERIOD = 33  # at most: 6 per IMU sample (5), 2 for the barometer, 1 for the range
_NO_BIAS = np.zeros(7)
_quat_rows = njit(cache=True)(quaternion_matrix_rows)

# status of a block
STEPS_DONE, LAP_FINISHED, LAP_TIMED_OUT, SOURCE_ENDED, NOT_POSITIVE_DEFINITE, NOT_SANE = 0, 1, 2, 3, 4, 5
BLOCK_STEPS = 2000  # periods at most in one call (10 s at 200 Hz)


def supported(world, runner) -> str:
    """"" if ``advance_block`` can fly this world and runner now, else why not (for the log)."""
    return static_reason(world, runner) or dynamic_reason(world, runner)


def dynamic_reason(world, runner) -> str:
    """The part of ``supported`` that changes during a flight: obstacles still to move, a
    barometer still being zeroed."""
    if world._changes:
        return "moving obstacles"
    if runner._baro_zero_left:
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


@njit(cache=True)
def _correct(p, v, R, theta, dx, augmented, p_new, v_new, R_new):
    """The estimator's x ⊕ dx in place (``OnlineEstimator._apply``; augmented: also the state
    after the first nine, θ += dx[9:] of ``SequentialBiasEstimator._apply`` or the gyro bias
    b_g += dx[9:12] of ``OnlineEstimator._apply``)."""
    apply_correction(p, v, R, dx, p_new, v_new, R_new)
    p[:] = p_new
    v[:] = v_new
    R[:, :] = R_new
    if augmented:
        for i in range(theta.shape[0]):
            theta[i] += dx[9 + i]


@njit(cache=True)
def _sane(p, state, eta, far_ring, far_len, path_pieces, u_period, length, scratch):
    """``VehicleRunner._check_sane`` passes: the estimate p finite and within MAX_DISTANCE_M,
    the truth (state[0:3]) too, p within MAX_PATH_DEVIATION_M of σ(η), and fewer than
    INNOVATION_FAR_SHARE of a full window of ranges beyond INNOVATION_LIMIT_M."""
    if not math.isfinite(p[0] + p[1] + p[2]):
        return False
    if max(abs(p[0]), abs(p[1]), abs(p[2])) > MAX_DISTANCE_M:
        return False
    tx, ty, tz = abs(state[0]), abs(state[1]), abs(state[2])
    if not (math.isnan(tx) or math.isnan(ty) or math.isnan(tz)) and max(tx, ty, tz) > MAX_DISTANCE_M:
        return False
    ueta_coef, ueta_x, coef, breaks = path_pieces
    position_one(ueta_coef, ueta_x, coef, breaks, u_period, length, eta, scratch)
    dx, dy, dz = p[0] - scratch[0], p[1] - scratch[1], p[2] - scratch[2]
    if math.sqrt(dx * dx + dy * dy + dz * dz) > MAX_PATH_DEVIATION_M:
        return False
    if far_len == INNOVATION_WINDOW:
        n_far = 0
        for i in range(INNOVATION_WINDOW):
            n_far += far_ring[i]
        if n_far >= INNOVATION_FAR_SHARE * INNOVATION_WINDOW:
            return False
    return True


@njit(cache=True)
def advance_block(max_steps, ws, wi, state, normals, anchors, imu_dt, field_anchors, lower, upper, kb, kn, offsets,
                  profile_theta, profile_kind, profile_scale, profile_omega, profile_std, profile_los,
                  random_per_m, uwb_flags, uwb_rng, uwb_constants, uwb_offsets, nlos_state, last_position, has_last,
                  shapes, orientation_axis, imu_flags, imu_rng, imu_constants, imu_biases, filter_state,
                  filter_started,
                  rs, ri, p, v, R, P, Q, F, est_anchors, last_acc, last_gyr, theta, omega, sbe_f, sbe_i, sbe_theta,
                  sigma_t, sigma_w, sbe_omega, sbe_is_cos, gyro_bias,
                  table, padded_points, padded_sq, frames, path_pieces, gains, integrators, cmd, far_ring,
                  log_imu_t, log_acc, log_gyr, log_baro, log_range, log_range_anchor,
                  log_est, log_truth, counts):
    """Up to ``max_steps`` control periods of World.step + SimulatorSource + VehicleRunner.step
    (see the module doc), stopping after a period that finishes or times out a lap or fails the
    runner's sanity check (``_sane``, at every DIVERGENCE_CHECK_STEPS-th period of the runner),
    or before one the source would not give (its duration reached). The state arrays are updated in place.

    World: ws (float64) = [time s, control period s, IMU period s, drag 1/s, a_ω, a_T, next
    barometer time s, barometer period s, next range time s, range period s, barometer offset m,
    its walk m per sample, σ_bar m, σ_uwb m, σ_acc, σ_gyr, vehicle time s, source duration s,
    true η m, its unwrapped value m]; wi (int64) = [step index, IMU samples per period, next
    anchor, anchors, noise on, index of the next normal, true laps]; state (14,) the plant
    (``sim.quadcopter.integrate``); normals (K,) the thesis's stream; anchors (A, 3) m (the true
    ranges'); imu_dt (n,) s; field_anchors (A, 3), lower, upper (B, 3) m, kb, kn (B,) the field's;
    offsets (A,) m; profile_* the ``match``/``mismatch`` profiles at the true η
    (``sim.bias_field.along_path_terms``; profile_kind −1: the field of obstacles, and the true η
    is not tracked — ``World._track_true_eta``).

    Runner and estimator: rs = [η_prev, η unwrapped, estimator η, estimator barometer offset,
    Σuwb m², Σbar m², period s, controller η, lap start s, lap timeout s, L m, sample spacing m,
    variance floor m², piece-wise linear scale 1/m, chord parameter period]; ri = [laps
    completed, skipped samples, anchors, control on truth, bias kind (−1: no θ, 0: piece-wise
    linear, 1: Fourier), pad, half window, the runner's periods flown, length and next slot of
    far_ring]; far_ring (INNOVATION_WINDOW,) int8 the runner's deque of ranges whose innovation
    was beyond INNOVATION_LIMIT_M, as a ring; p, v, R, P, Q, F, est_anchors the estimator's (P
    (n, n): n > 9 is the SBE's augmented state, with sbe_f = [Σuwb m², gate (0: off), Σbias m²,
    last innovation m, its variance m²], sbe_i = [N_b, half window, range updates, rejections,
    last rejected], sbe_theta (A·N_b,) its θ (updated in place), sigma_t (k + 1, k), sigma_w
    (k + 1,) its unit sigma set, sbe_omega, sbe_is_cos (N_b,) its regressors; P (12, 12) without
    the SBE: the online estimator with its gyro-bias state, gyro_bias (3,) rad/s, updated in
    place); last_acc, last_gyr
    (3,) the last good IMU reading; theta (A, 2, N_b), omega (N_b,); the path's tables (path_pieces: the
    u(η) and σ(u) pieces of ``position_one``); the controller's gains and integrators; cmd (10,) ← [thrust, ω_cmd (3), η, η̇, ξ₁, ξ₂, ξ̇₁, ξ̇₂]
    of the last period (read as the command of the first).

    Log (one row per period, barometer and range rows as they come): log_imu_t (k n,),
    log_acc, log_gyr (k n, 3); log_baro (k, 2) time, altitude; log_range (k, 3) time, range,
    line of sight; log_range_anchor (k,);
    log_est (k, 17) time, p, v, R (row major), η; log_truth (k, 10) p, v, q.
    counts ← [periods flown, barometer rows, range rows, status]."""
    n_imu = wi[1]
    noise = wi[4] != 0
    along_path = profile_kind >= 0
    # the realistic error models (sim.sensor_errors): uwb_flags = [on, its noise, random NLOS
    # parts, orientation bias, losing now, loss chain on]; imu_flags = [on, walk, low-pass]
    uwb_on, uwb_noise, random_parts, orientation = uwb_flags[0] != 0, uwb_flags[1] != 0, uwb_flags[2] != 0, \
        uwb_flags[3] != 0
    imu_on = imu_flags[0] != 0
    parts = np.empty(lower.shape[0])
    forces_out = np.empty((n_imu, 3))
    rates_out = np.empty((n_imu, 3))
    n_anchor_world = wi[3]
    control_period = ws[1]
    length = rs[10]
    step_eta = rs[11]
    kind = ri[4]
    dt = rs[6]
    acc_std = ws[14] if noise else 0.0
    gyr_std = ws[15] if noise else 0.0
    forces = np.empty((n_imu, 3))
    rates = np.empty((n_imu, 3))
    acc = np.empty(3)
    gyr = np.empty(3)
    n_state = P.shape[0]
    sbe = sbe_i[0] > 0  # N_b: 0 without the SBE
    has_gyro_bias = not sbe and n_state == 12
    extra = sbe_theta if sbe else gyro_bias  # the state after the first nine (``_correct``)
    augmented = sbe or has_gyro_bias
    rate = np.empty(3)
    p_new, v_new, R_new, P_new = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((n_state, n_state))
    P9, P9_new = np.empty((9, 9)), np.empty((9, 9))
    dx = np.empty(n_state)
    pos = np.empty(3)
    pts = np.empty((7, 3))
    chol = np.empty(6)
    eta7 = np.empty(7)
    b_mean, b_var = np.empty(7), np.empty(7)
    trk = np.empty(7)
    trk_truth = np.empty(7)
    out = np.empty(6)
    body_rate = np.empty(3)
    offset = np.empty(3)
    Rt = np.empty((3, 3))
    n_baro = 0
    n_range = 0
    status = STEPS_DONE
    k = 0
    while k < max_steps:
        if ws[0] >= ws[17]:
            status = SOURCE_ENDED
            break
        # ---------------------------------------------------------------- World.step
        start = -1
        if noise:
            start = wi[5]
            wi[5] = start + 6 * n_imu
        integrate(state, cmd[0], cmd[1], cmd[2], cmd[3], n_imu, ws[2], ws[3], ws[4], ws[5], forces, rates,
                  normals, start, acc_std, gyr_std)
        ws[16] += n_imu * ws[2]
        t0 = ws[0]
        wi[0] += 1
        t = wi[0] * control_period
        ws[0] = t
        if imu_on:
            imu_errors_apply(imu_rng, imu_flags[1] != 0, imu_flags[2] != 0, imu_constants, control_period, imu_biases,
                             filter_state, filter_started, forces, rates, forces_out, rates_out)
            forces[:, :] = forces_out
            rates[:, :] = rates_out
        for i in range(n_imu):
            log_imu_t[k * n_imu + i] = t0 + imu_dt[i]
            for c in range(3):
                log_acc[k * n_imu + i, c] = forces[i, c]
                log_gyr[k * n_imu + i, c] = rates[i, c]
        has_baro = False
        z_baro = 0.0
        if t + 1e-9 >= ws[6]:
            ws[6] += ws[7]
            if noise:
                i = wi[5]
                wi[5] = i + 2
                ws[10] += ws[11] * normals[i]
                z_baro = state[2] + ws[10] + ws[12] * normals[i + 1]
            else:
                z_baro = state[2] + ws[10]
            has_baro = True
        has_range = False
        r_anchor = 0
        r_value = 0.0
        r_los = False
        if t + 1e-9 >= ws[8]:
            ws[8] += ws[9]
            a = wi[2]
            wi[2] = (a + 1) % n_anchor_world
            pos[0], pos[1], pos[2] = state[0], state[1], state[2]
            if along_path:  # World._track_true_eta: the true η, its laps
                closest_local_one(padded_points, padded_sq, table, ri[5], ri[6], step_eta, length, pos[0], pos[1],
                                  pos[2], ws[18], trk_truth)
                ws[19] += (trk_truth[0] - ws[18] + 0.5 * length) % length - 0.5 * length
                ws[18] = trk_truth[0]
                wi[6] = max(wi[6], int(math.floor(ws[19] / length)))
            white = 0.0
            if noise:
                i = wi[5]
                wi[5] = i + 1
                white = normals[i]
            dropped = False
            if uwb_on and uwb_noise and uwb_flags[5] != 0:  # UwbErrors.dropped
                dropped = loss_step(uwb_rng, uwb_flags[4] != 0, uwb_constants[6], uwb_constants[7])
                uwb_flags[4] = 1 if dropped else 0
            if not dropped:
                if along_path:
                    bias, std, r_los = along_path_terms(profile_theta, profile_kind, profile_scale, profile_omega,
                                                        profile_std, profile_los, length, a, ws[18])
                elif random_parts:
                    bias, std, r_los = field_terms_one(field_anchors[a], pos, lower, upper, kb, kn, random_per_m,
                                                       parts)
                else:
                    bias, std = field_bias_and_std_one(field_anchors[a], pos, lower, upper, kb, kn)
                    r_los = std == 0.0 and bias == 0.0
                bias = bias + offsets[a]
                dx0, dy0, dz0 = anchors[a, 0] - state[0], anchors[a, 1] - state[1], anchors[a, 2] - state[2]
                true_range = math.sqrt(dx0 * dx0 + dy0 * dy0 + dz0 * dz0)
                err = bias
                if noise:
                    err += math.hypot(ws[13], std) * white
                if uwb_on:
                    if orientation:
                        rows = _quat_rows(state[6], state[7], state[8], state[9])
                        for i in range(3):
                            for j in range(3):
                                Rt[i, j] = rows[i][j]
                    err += realistic_range_error(uwb_rng, a, pos[0], pos[1], pos[2], Rt, parts, random_parts,
                                                 uwb_noise, uwb_constants, uwb_offsets, nlos_state, last_position,
                                                 has_last, shapes, orientation_axis, anchors)
                r_anchor = a
                r_value = true_range + err
                has_range = True
        # ---------------------------------------------------------------- VehicleRunner.step
        if imu_mean(forces, rates, acc, gyr):
            for c in range(3):
                last_acc[c] = acc[c]
                last_gyr[c] = gyr[c]
        else:
            ri[1] += 1
            for c in range(3):
                acc[c] = last_acc[c]
                gyr[c] = last_gyr[c]
        if sbe:  # (3-2) on the 9 × 9 block, then (4-1)'s augmented part
            P9[:, :] = P[:9, :9]
            predict_state(p, v, R, P9, acc, gyr, dt, Q, F, p_new, v_new, R_new, P9_new)
            augmented_predict(P, P9_new, F, sbe_f[2])
        else:
            for c in range(3):
                rate[c] = gyr[c] - gyro_bias[c] if has_gyro_bias else gyr[c]
            predict_state(p, v, R, P, acc, rate, dt, Q, F, p_new, v_new, R_new, P_new)
            P[:, :] = P_new
        p[:] = p_new
        v[:] = v_new
        R[:, :] = R_new
        if has_baro:
            if not math.isfinite(z_baro):
                ri[1] += 1
            else:
                linear_height_update(P, z_baro - rs[3] - p[2], rs[5], dx, P_new)
                _correct(p, v, R, extra, dx, augmented, p_new, v_new, R_new)
                P[:, :] = P_new
        far = -1
        if has_range and sbe:
            if math.isfinite(r_value) and 0 <= r_anchor < ri[2]:
                nb = sbe_i[0]
                status_u, innovation, P_y = augmented_range_update(
                    P, p, sbe_theta, r_anchor, nb, sigma_t, sigma_w, est_anchors[r_anchor], r_value, sbe_f[0],
                    sbe_f[1], sbe_omega, sbe_is_cos, padded_points, padded_sq, table, ri[5], sbe_i[1], step_eta,
                    length, rs[2], dx)
                if status_u == 2:
                    status = NOT_POSITIVE_DEFINITE
                    break
                sbe_f[3] = innovation
                sbe_f[4] = P_y
                if status_u == 1:  # rejected by the gate: the runner sees NaN
                    sbe_i[4] = 1
                    sbe_i[3] += 1
                    far = 0
                else:
                    sbe_i[4] = 0
                    sbe_i[2] += 1
                    _correct(p, v, R, extra, dx, augmented, p_new, v_new, R_new)
                    far = 1 if abs(innovation) > INNOVATION_LIMIT_M else 0
            else:
                ri[1] += 1
        elif has_range:
            if math.isfinite(r_value) and 0 <= r_anchor < ri[2]:
                if not sigma_positions(p, P, pts, chol):
                    status = NOT_POSITIVE_DEFINITE
                    break
                if kind >= 0:
                    local_path_variable(padded_points, padded_sq, table, ri[5], ri[6], step_eta, length, pts,
                                        rs[2], eta7)
                    profile_mean_and_variance(kind, theta[r_anchor], eta7, length, rs[13], omega, rs[12],
                                              b_mean, b_var)
                    innovation, _ = unscented_update_from(P, pts, chol, est_anchors[r_anchor],
                                                          r_value, rs[4], b_mean, b_var, True, dx, P_new)
                else:
                    innovation, _ = unscented_update_from(P, pts, chol, est_anchors[r_anchor],
                                                          r_value, rs[4], _NO_BIAS, _NO_BIAS, False, dx, P_new)
                _correct(p, v, R, extra, dx, augmented, p_new, v_new, R_new)
                P[:, :] = P_new
                far = 1 if abs(innovation) > INNOVATION_LIMIT_M else 0
            else:
                ri[1] += 1
        track_one(table, padded_points, padded_sq, ri[5], ri[6], step_eta, length, p[0], p[1], p[2], rs[2], trk)
        rs[2] = trk[0]
        # the controller
        if ri[3]:
            rows = _quat_rows(state[6], state[7], state[8], state[9])
            for i in range(3):
                for j in range(3):
                    Rt[i, j] = rows[i][j]
            track_one(table, padded_points, padded_sq, ri[5], ri[6], step_eta, length, state[0], state[1], state[2],
                   rs[7], trk_truth)
            eta_c = trk_truth[0]
            offset[0], offset[1], offset[2] = trk_truth[1], trk_truth[2], trk_truth[3]
            pos[0], pos[1], pos[2] = state[3], state[4], state[5]
            control_law(gains, integrators, eta_c, offset, pos, Rt, frames, step_eta, length, dt, out, body_rate)
        else:
            eta_c = trk[0]
            offset[0], offset[1], offset[2] = trk[1], trk[2], trk[3]
            control_law(gains, integrators, eta_c, offset, v, R, frames, step_eta, length, dt, out, body_rate)
        rs[7] = eta_c
        cmd[0] = out[0]
        cmd[1], cmd[2], cmd[3] = body_rate[0], body_rate[1], body_rate[2]
        cmd[4] = eta_c
        cmd[5], cmd[6], cmd[7], cmd[8], cmd[9] = out[1], out[2], out[3], out[4], out[5]
        # the lap log
        if has_baro:
            log_baro[n_baro, 0] = t
            log_baro[n_baro, 1] = z_baro
            n_baro += 1
        if has_range:
            log_range[n_range, 0] = t
            log_range[n_range, 1] = r_value
            log_range[n_range, 2] = 1.0 if r_los else 0.0
            log_range_anchor[n_range] = r_anchor
            n_range += 1
        log_est[k, 0] = t
        for c in range(3):
            log_est[k, 1 + c] = p[c]
            log_est[k, 4 + c] = v[c]
        for i in range(3):
            for j in range(3):
                log_est[k, 7 + 3 * i + j] = R[i, j]
        log_est[k, 16] = eta_c
        for c in range(10):
            log_truth[k, c] = state[c]
        if far >= 0:  # the runner's deque of the last INNOVATION_WINDOW ranges
            far_ring[ri[9]] = far
            ri[9] = (ri[9] + 1) % INNOVATION_WINDOW
            ri[8] = min(ri[8] + 1, INNOVATION_WINDOW)
        k += 1
        ri[7] += 1
        # lap detection on the unwrapped controller η
        d = (eta_c - rs[0] + 0.5 * length) % length - 0.5 * length
        rs[0] = eta_c
        rs[1] += d
        finished = math.floor(rs[1] / length) > ri[0]
        if finished:
            ri[0] += 1
        if ri[7] % DIVERGENCE_CHECK_STEPS == 0 and not _sane(p, state, rs[2], far_ring, ri[8], path_pieces, rs[14],
                                                              length, pos):
            status = NOT_SANE
            break
        if finished:
            status = LAP_FINISHED
            break
        if t - rs[8] > rs[9]:
            status = LAP_TIMED_OUT
            break
    counts[0] = k
    counts[1] = n_baro
    counts[2] = n_range
    counts[3] = status


_NO_THETA = np.zeros((0, 2, 0))
_NO_RNG = np.random.default_rng(0)  # stands for an error model's generator where there is none (never drawn)
_NO_UWB = (_NO_RNG, np.zeros(8), np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.bool_),
           np.zeros((0, 4)), np.zeros(3))
_NO_IMU = (_NO_RNG, np.zeros(5), np.zeros(6), np.zeros(6), np.zeros(1, dtype=np.bool_))
_NO_PROFILE = (np.zeros((0, 2, 0)), -1, 0.0, np.zeros(0), np.zeros((0, 0)), np.zeros((0, 0), dtype=np.bool_))
_NO_SBE = (np.zeros(5), np.zeros(5, dtype=np.int64),
           (np.zeros(0), np.zeros((0, 0)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.bool_)))
_NO_OMEGA = np.zeros(0)


class FastLoop:
    """``advance_block`` wired to one World and one VehicleRunner: the constant tables taken
    once, the state read from and written back to the objects around each block (so the Python
    periods and the compiled ones can alternate)."""

    def __init__(self, world, runner):
        self.world, self.runner = world, runner
        path = runner.path
        bf = world.bias_field
        est = runner.estimator
        self._anchors = np.ascontiguousarray(world.scenario.anchor_positions, dtype=np.float64)
        self._field = (np.ascontiguousarray(bf.anchors, dtype=np.float64), bf._lower, bf._upper, bf._kb, bf._kn,
                       np.asarray(bf._offset_list, dtype=np.float64))
        self._est_anchors = np.ascontiguousarray(est.anchors, dtype=np.float64)
        # match/mismatch: the fitted profiles at the true η (``sim.bias_field.along_path_terms``)
        self._profile = bf.profile_tables[:6] if bf.mode != "field" else _NO_PROFILE
        self._half = path._half_window(0.5)
        self._path = (path._grid_table, path._padded_points, path._padded_sq, path._grid_frames)
        self._pieces = (path._ueta_coef, path._ueta_x, path._coef, path._u_breaks)
        veh = world.vehicle
        s = world.scenario.sensors
        #: why the flight can never be flown compiled ("" : it can, where ``dynamic_reason`` allows)
        self.static_reason = static_reason(world, runner)
        self._world_constants = (world.control_period, veh.dt, veh.drag, veh._a_w, veh._a_t, world._baro_period,
                                 world._uwb_period, world._baro_walk, s.baro_noise, s.uwb_noise, world._acc_std,
                                 world._gyr_std)

    def _ensure_normals(self, k: int) -> None:
        """At least k normals of the thesis's stream left in the world's buffer (``World._normals``
        draws the same stream, whatever the blocks)."""
        w = self.world
        if w._buffer.shape[0] - w._buffer_next < k:
            w._normals(k)
            w._buffer_next -= k  # _normals took them: give them back, the kernel takes them

    def advance(self, command, steps: int, lap_start: float, duration_s, max_steps: int = BLOCK_STEPS):
        """Fly up to max_steps periods (see ``advance_block``) after the runner's ``steps``;
        returns (periods, time s, ControlCommand of the last, status, truth (p, v, q) of the
        last); None if the runner or world cannot be flown compiled now (``supported``)."""
        w, runner = self.world, self.runner
        if self.static_reason or dynamic_reason(w, runner):
            return None
        est, ctl = runner.estimator, runner.controller
        if w.noise:
            self._ensure_normals(NORMALS_PER_PERIOD * max_steps)
        (period, veh_dt, drag, a_w, a_t, baro_period, uwb_period, baro_walk, baro_noise, uwb_noise, acc_std,
         gyr_std) = self._world_constants
        veh = w.vehicle
        ws = np.array([w.time, period, veh_dt, drag, a_w, a_t, w._next_baro, baro_period, w._next_uwb, uwb_period,
                       w.baro_offset, baro_walk, baro_noise, uwb_noise, acc_std, gyr_std, veh.time,
                       math.inf if duration_s is None else float(duration_s), w._eta, w._eta_unwrapped])
        wi = np.array([w._step_index, w.imu_per_step, w._next_anchor, w.scenario.n_anchors, int(w.noise),
                       w._buffer_next, w.true_laps], dtype=np.int64)
        sbe = type(est) is SequentialBiasEstimator
        bias = None if sbe else est.bias
        if bias is None:
            kind, theta, omega, floor, scale = -1, _NO_THETA, _NO_OMEGA, 0.0, 0.0
        else:
            par = bias.parametrization
            theta, floor = bias._theta, float(bias.variance_floor)
            if par.kind == PiecewiseLinear.kind:
                kind, omega, scale = 0, _NO_OMEGA, float(par._scale)
            else:
                kind, omega, scale = 1, np.ascontiguousarray(par._omega, dtype=np.float64), 0.0
        path = runner.path
        rs = np.array([runner._eta_prev, runner._eta_unwrapped, est.eta, est.baro_offset, est._uwb_var,
                       est._baro_var, runner.dt, ctl.eta, lap_start, runner.lap_timeout_s, path.length,
                       path._grid_step_eta, floor, scale, path._u_period])
        far = runner._far
        far_ring = np.zeros(INNOVATION_WINDOW, dtype=np.int8)
        far_ring[:len(far)] = list(far)
        ri = np.array([runner.laps_completed, runner.skipped_samples, runner._n_anchors, int(runner.control_on_truth),
                       kind, path._pad, self._half, steps, len(far), len(far) % INNOVATION_WINDOW], dtype=np.int64)
        # fresh arrays: the lap log keeps references to the estimator's old ones
        p, v, R, P = est.p.copy(), est.v.copy(), est.R.copy(), est.P.copy()
        gyro_bias = est.gyro_bias.copy()
        Q = est._process_noise(runner.dt)
        last_acc, last_gyr = runner._last_imu[0].copy(), runner._last_imu[1].copy()
        cmd = np.empty(10)
        cmd[0] = command.thrust
        cmd[1:4] = command.body_rate
        n = w.imu_per_step
        k = max_steps
        log_imu_t, log_acc, log_gyr = np.empty(k * n), np.empty((k * n, 3)), np.empty((k * n, 3))
        log_baro, log_range = np.empty((k, 2)), np.empty((k, 3))
        log_range_anchor = np.empty(k, dtype=np.int64)
        log_est, log_truth = np.empty((k, 17)), np.empty((k, 10))
        counts = np.zeros(4, dtype=np.int64)
        if sbe:
            sbe_f = np.array([est.uwb_noise ** 2, 0.0 if est.mahalanobis_gate is None else est.mahalanobis_gate,
                              est.bias_process_std ** 2, est.last_innovation, est.last_innovation_var])
            sbe_i = np.array([est.n_basis, est._half, est.n_range_updates, est.n_rejected, int(est.last_rejected)],
                             dtype=np.int64)
            sbe_arrays = (est.theta, est._Zt, est._w, est.parametrization._omega, est._is_cos)
        else:
            sbe_f, sbe_i, sbe_arrays = _NO_SBE
        table, padded_points, padded_sq, frames = self._path
        field_anchors, lower, upper, kb, kn, offsets = self._field
        bf = w.bias_field
        errors, imu = w.uwb_errors, w.imu_errors
        if errors is not None:
            uwb_flags = np.array([1, int(errors.noise), int(bf.has_random), int(w._orientation), int(errors.losing),
                                  int(errors.loss_transitions[0] > 0)], dtype=np.int64)
            uwb = (errors.rng, np.concatenate([errors.constants, errors.loss_transitions]), errors.offsets,
                   errors.nlos_state, errors.last_position, errors.has_last, errors._shapes.table, errors._axis)
        else:
            uwb_flags = np.array([0, 0, int(bf.has_random), 0, 0, 0], dtype=np.int64)
            uwb = _NO_UWB
        if imu is not None:
            imu_flags = np.array([1, int(imu.walk), int(imu.lowpass)], dtype=np.int64)
            biases = np.concatenate([imu.accel_bias, imu.gyro_bias])
            imu_args = (imu.rng, imu.constants, biases, imu.filter_state, imu.filter_started)
        else:
            imu_flags = np.zeros(3, dtype=np.int64)
            imu_args = _NO_IMU
        advance_block(max_steps, ws, wi, veh._state, w._buffer, self._anchors, w._imu_dt, field_anchors, lower, upper,
                      kb, kn, offsets, *self._profile, bf._kr, uwb_flags, *uwb, imu_flags, *imu_args,
                      rs, ri, p, v, R, P, Q, est._F, self._est_anchors, last_acc, last_gyr, theta, omega,
                      sbe_f, sbe_i, *sbe_arrays, gyro_bias, table, padded_points, padded_sq, frames, self._pieces,
                      ctl._gains, ctl._integrators, cmd, far_ring,
                      log_imu_t, log_acc, log_gyr, log_baro, log_range, log_range_anchor, log_est, log_truth, counts)
        steps, n_baro, n_range, status = (int(x) for x in counts)
        if status == NOT_POSITIVE_DEFINITE:
            raise np.linalg.LinAlgError("P̃_ss of a range's anchor is not positive definite") if sbe \
                else _not_positive_definite(P)
        if sbe:
            est.last_innovation, est.last_innovation_var = float(sbe_f[3]), float(sbe_f[4])
            est.n_range_updates, est.n_rejected, est.last_rejected = int(sbe_i[2]), int(sbe_i[3]), bool(sbe_i[4])
        # the state back into the objects
        w.time, w._next_baro, w._next_uwb, w.baro_offset, veh.time = (float(ws[0]), float(ws[6]), float(ws[8]),
                                                                      float(ws[10]), float(ws[16]))
        w._step_index, w._next_anchor, w._buffer_next, w.true_laps = int(wi[0]), int(wi[2]), int(wi[5]), int(wi[6])
        w._eta, w._eta_unwrapped = float(ws[18]), float(ws[19])
        if errors is not None:
            errors.losing = bool(uwb_flags[4])
        if imu is not None:
            imu.accel_bias, imu.gyro_bias = biases[:3].copy(), biases[3:].copy()
        runner._eta_prev, runner._eta_unwrapped, est.eta, ctl.eta = (float(rs[0]), float(rs[1]), float(rs[2]),
                                                                      float(rs[7]))
        runner.laps_completed, runner.skipped_samples = int(ri[0]), int(ri[1])
        est.p, est.v, est.R, est.P = p, v, R, P
        if not sbe:
            est.gyro_bias = gyro_bias
        runner._last_imu = (last_acc, last_gyr)
        if steps == 0:
            return steps, w.time, command, status, None
        t = float(log_est[steps - 1, 0])
        runner._now = t
        n_far, head = int(ri[8]), int(ri[9])
        far.clear()
        far.extend((far_ring[:n_far] if n_far < INNOVATION_WINDOW else np.roll(far_ring, -head)).astype(bool).tolist())
        runner.logger.add_block(log_imu_t[:steps * n], log_acc[:steps * n], log_gyr[:steps * n], log_baro[:n_baro],
                                log_range[:n_range], log_range_anchor[:n_range], log_est[:steps], log_truth[:steps])
        last = cmd.tolist()
        command = ControlCommand(thrust=last[0], body_rate=cmd[1:4].copy(), eta=last[4], eta_dot=last[5],
                                 xi=(last[6], last[7]), xi_dot=(last[8], last[9]))
        tr = log_truth[steps - 1]
        return steps, t, command, status, (tr[0:3], tr[3:6], tr[6:10], None)

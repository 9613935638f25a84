"""One lap's spline MAP as the offboard pipelines solve it, and RIBE's refinement of its range set.

The range errors (2-2) of ranges against a trajectory (``range_errors``, ``positions_at``); the
lap MAP (6-9)/(5-9) from the session's tuning on a chosen set of ranges (``_solve_lap_map``, on
the IMU averaged by ``_lap_imu``); the additions of ribe that judge the reliable set by the MAP
and solve it again from its solution (``refine_reliable``, ``drop_outlier_anchors``); and the
antenna offsets a session learns from a lap's MAP (``identified_offsets``). The pipelines that
use them are in ``uwb_ibe.offboard.frameworks``.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from uwb_ibe.protocol.ranging import model_distance

__all__ = ["positions_at", "range_errors", "identified_offsets", "refine_reliable", "drop_outlier_anchors",
           "MAP_MAX_ITERATIONS"]


def positions_at(times, sample_times, positions) -> np.ndarray:
    """Positions (M, 3) at ``times`` (M,) by linear interpolation of a trajectory sampled at
    ``sample_times`` (S,) (increasing) with ``positions`` (S, 3)."""
    return np.column_stack([np.interp(times, sample_times, positions[:, i]) for i in range(3)])


def range_errors(anchors, anchor_index, ranges, positions, reference=None) -> np.ndarray:
    """(2-2): e_k = z_k − ‖p_{a_k} − p_k‖ for ranges (M,), anchor_index (M,), positions (M, 3);
    with ``reference`` (M,) (``uwb_ibe.protocol.ranging``: TDOA rows ≥ 0) a TDOA row's error is
    e_k = z_k − (‖p_B − p_k‖ − ‖p_A − p_k‖), the difference of its anchors' errors."""
    if reference is not None and np.any(reference >= 0):
        return ranges - model_distance(anchors, anchor_index, reference, positions)
    d = anchors[anchor_index] - positions
    return ranges - np.sqrt((d * d).sum(1))


#: Levenberg–Marquardt iterations of every lap MAP solve: IRLS converges linearly where many
#: ranges sit on the Huber loss's linear part, and without the attitude prior (ribe-thesis) the
#: least-squares MAP needs more than with it; most laps converge in a few, and the limit costs
#: only the laps that need it.
MAP_MAX_ITERATIONS = 30
#: passes of the strict refinement and of the anchor outlier test (RibeTuning's
#: strict_refine_threshold, offset_outlier_threshold): each pass solves the MAP again, and most
#: laps settle in one or two
STRICT_REFINE_PASSES = 3
#: σ_uwb: a range of an outlier anchor is kept where the common delay explains it within this
ANCHOR_OUTLIER_TOLERANCE = 2.0
#: m, the std of the prior that holds the antenna offsets of a TDOA lap's MAP at zero. Differences
#: see only o_B − o_A, and over a small loop a pattern of offsets o_a = u_a·δ (u_a the direction
#: from anchor a to the loop) is hardly told from a shift δ of the whole lap: free offsets let the
#: MAP shift the lap by several times their own size. Held at zero, the anchors' constant biases
#: pull the MAP as their NLOS biases do, and the session learns them in the profiles.
TDOA_OFFSET_STD = 0.001


def _solve_lap_map(session, log, selected, imu, start=None, baro_offset=None, bias_control_points=0):
    """The spline MAP (6-9)/(5-9) of one lap on the ranges ``selected`` (bool (Nr,)), from the
    onboard estimates (or ``start`` = (time, position, quaternion)); imu = average_imu(...).
    RIBE (bias_control_points 0): the antenna offsets held by a prior of std ``offset_prior_std``
    on the session's learned offsets once it has some, the Huber loss ``huber_scale``, and the
    hardware's offset model (``offset_deviation_std``, ``offset_shift_std`` about the directions to
    the onboard estimate's mean position)."""
    from uwb_ibe.offboard.map_problem import MapProblem, anchor_directions
    from uwb_ibe.offboard.spline_map import solve_map

    tun = session.tuning
    t_imu, acc, gyr, count = imu
    tdoa = bool(getattr(session, "tdoa", False))
    if bias_control_points:
        prior_std, prior_mean = float(tun.bias_prior_std), None
    else:
        learned = getattr(session, "antenna_offset", None)
        prior_std = float(tun.offset_prior_std) if learned is not None else 0.0
        # without the prior the offsets start at zero every lap, as (6-9)'s initial guess
        prior_mean = learned if prior_std > 0 else None
        if tdoa:   # the offsets of differences held at zero (TDOA_OFFSET_STD)
            prior_std, prior_mean = TDOA_OFFSET_STD, None
    # the shift gauge belongs to the common-delay model of two-way ranges (arrow_prior_rows: only with σ_d)
    shift_std = (float(tun.offset_shift_std) if not bias_control_points and tun.offset_deviation_std > 0 and not tdoa
                 else 0.0)
    problem = MapProblem(t_imu, acc, gyr, count, log["range_time"][selected], log["range_anchor"][selected],
                         log["range"][selected], log["baro_time"], log["baro_altitude"], session.anchors,
                         accel_std=tun.accel_std, gyro_std=tun.gyro_std, uwb_std=tun.uwb_std,
                         baro_std=tun.baro_std, attitude_prior_std=tun.attitude_prior_std,
                         bias_control_points=bias_control_points, range_bias_prior_std=prior_std,
                         range_bias_prior_mean=prior_mean,
                         robust_scale=0.0 if bias_control_points else float(tun.huber_scale),
                         offset_deviation_std=0.0 if bias_control_points else float(tun.offset_deviation_std),
                         baro_offset_prior_std=0.0 if bias_control_points else float(tun.baro_offset_prior_std),
                         offset_shift_std=shift_std,
                         offset_shift_directions=anchor_directions(session.anchors, log["est_position"].mean(axis=0))
                         if shift_std > 0 else None,
                         range_reference=log["range_reference"][selected] if tdoa else None)
    t, p, q = start if start is not None else (log["est_time"], log["est_position"], log["est_quaternion"])
    o_bar = session.baro_offset if baro_offset is None else baro_offset
    if problem.robust_scale > 0:
        # least squares first, then the Huber loss from its solution: started far from the
        # optimum (offsets of 6 σ_uwb, a barometer offset still to find) the Huber loss treats
        # whole anchors as outliers and settles on a shifted trajectory
        first = solve_map(dataclasses.replace(problem, robust_scale=0.0), p, q, t, baro_offset=o_bar,
                          knot_spacing=tun.knot_spacing, max_iterations=MAP_MAX_ITERATIONS, conditioning=False)
        t = log["est_time"]
        p, q, o_bar = first.position(t), first.quaternion(t), first.baro_offset
        initial = first.antenna_offset if not bias_control_points else first.bias_control.ravel()
        return solve_map(problem, p, q, t, baro_offset=o_bar, initial_bias=initial, knot_spacing=tun.knot_spacing,
                         max_iterations=MAP_MAX_ITERATIONS)
    return solve_map(problem, p, q, t, baro_offset=o_bar, knot_spacing=tun.knot_spacing,
                     max_iterations=MAP_MAX_ITERATIONS)


def _lap_imu(session, log):
    from uwb_ibe.offboard.spline_map import average_imu

    period = float(session.tuning.imu_period)
    if period <= 0:
        period = float(np.median(np.diff(log["est_time"])))
    return average_imu(log["imu_time"], log["accel"], log["gyro"], period)


def identified_offsets(offsets, n_reliable, min_ranges: int, learned=None, common: bool = False) -> np.ndarray:
    """The antenna offsets (A,) m a session learns from a lap's MAP ``offsets`` (A,) m: an anchor
    with fewer than ``min_ranges`` reliable ranges (``n_reliable`` (A,)) has no offset the lap
    determines (one range fits any offset exactly) and keeps its ``learned`` one, or without one
    the median of the identified anchors' offsets (anchors of one kind share most of their delay).
    ``common``: the offsets are a common delay plus small deviations (``offset_deviation_std``),
    so an unidentified anchor always takes this lap's median of the identified ones — never a
    stale learned offset, which would make the anchor look inconsistent to the next classifier and
    keep it unidentified lap after lap. No anchor identified: the ``learned`` offsets, or without
    them ``offsets``; min_ranges 0: ``offsets`` unchanged."""
    offsets = np.asarray(offsets, dtype=np.float64)
    weak = np.asarray(n_reliable) < min_ranges
    if not weak.any():
        return offsets.copy()
    if weak.all():
        return offsets.copy() if learned is None else np.asarray(learned, dtype=np.float64).copy()
    out = offsets.copy()
    if learned is not None and not common:
        out[weak] = np.asarray(learned, dtype=np.float64)[weak]
    else:
        out[weak] = float(np.median(offsets[~weak]))
    return out


def _solve_again(session, log, imu, selected, result):
    """The lap MAP on the ranges ``selected``, started from ``result``'s trajectory."""
    t_est = log["est_time"]
    return _solve_lap_map(session, log, selected, imu, start=(t_est, result.position(t_est), result.quaternion(t_est)),
                          baro_offset=result.baro_offset)


def _map_residuals(session, log, result, offsets) -> np.ndarray:
    """(Nr,) m: each range less its distance to the MAP trajectory and its anchor's ``offsets`` (A,)
    (a TDOA range difference: less its model and o_B − o_A)."""
    reference = log["range_reference"] if getattr(session, "tdoa", False) else None
    e = (range_errors(session.anchors, log["range_anchor"], log["range"], result.position(log["range_time"]), reference)
         - offsets[log["range_anchor"]])
    return e if reference is None else e + offsets[reference]


def refine_reliable(session, log, imu, classified, reliable, result, threshold: float, passes: int):
    """The refinement (an addition of ribe): of the ``classified`` ranges (bool (Nr,)), those that
    the MAP trajectory — which the IMU and the height sensor also support — contradicts by more
    than ``threshold`` σ_uwb (its own antenna offsets taken off) leave the reliable set, and the MAP
    is solved again from its solution; each of up to ``passes`` passes judges the classified
    ranges again. threshold 0 or an unconverged ``result``: unchanged. Returns (reliable, result)."""
    for _ in range(passes if threshold > 0 else 0):
        if not result.converged:
            break
        keep = classified & (np.abs(_map_residuals(session, log, result, result.antenna_offset))
                             <= threshold * session.tuning.uwb_std)
        if keep.sum() < 4 or np.array_equal(keep, reliable):
            break
        reliable = keep
        result = _solve_again(session, log, imu, reliable, result)
    return reliable, result


def drop_outlier_anchors(session, log, imu, reliable, result, threshold: float):
    """Anchors of one kind (``offset_deviation_std`` σ_d): an anchor whose MAP offset lies more than
    ``threshold`` σ_d from the median anchor's fits its reliable ranges with an NLOS excess, not a
    delay; those of its ranges the common delay (that median) does not explain within
    ANCHOR_OUTLIER_TOLERANCE σ_uwb leave the reliable set and the MAP is solved again, up to
    STRICT_REFINE_PASSES times. threshold 0: unchanged. Returns (reliable, result, the most anchors
    found so in one pass)."""
    found = 0
    for _ in range(STRICT_REFINE_PASSES if threshold > 0 else 0):
        if not result.converged:
            break
        o = result.antenna_offset
        c = float(np.median(o))
        far = np.abs(o - c) > threshold * float(session.tuning.offset_deviation_std)
        off_common = np.abs(_map_residuals(session, log, result, np.full(o.size, c))) > (
            ANCHOR_OUTLIER_TOLERANCE * session.tuning.uwb_std)
        keep = reliable & ~(far[log["range_anchor"]] & off_common)
        if keep.sum() < 4 or np.array_equal(keep, reliable):
            break
        found = max(found, int(far.sum()))
        reliable = keep
        result = _solve_again(session, log, imu, reliable, result)
    return reliable, result, found

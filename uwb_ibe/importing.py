"""Importing recorded flights into the on-disk lap-log format (protocol/README.md §8).

A flight recorded by a real vehicle (or any logger) becomes a directory that ``uwb-ibe offboard
replay``, ``uwb-ibe onboard replay`` and ``uwb-ibe calibrate --logs`` read:

1. its raw samples as a ``Recording`` (``uwb_ibe.recording.read_csv_flight``; the layout in
   docs/importing.md);
2. the ground truth, if any, moved from the body to the tag (``--tag-offset``);
3. the accelerometer's scale, as a Crazyflie's firmware sets it: the body z axis scaled so that
   its mean reading at rest (before take-off, after landing) is g (``accelerometer_scale``);
4. the onboard estimate, where the log holds none: the vehicle runner (``uwb_ibe.onboard.runner``, the
   ``base`` estimator) over the recorded sensors, started without ground truth — the position by
   multilateration of the first ranges (``multilaterate``; TDOA differences, which hold gross
   outliers, ``robust_multilaterate``), roll and pitch from the accelerometer, yaw 0;
5. the laps: split where the vehicle passes ``gate`` in the direction of its first pass, or at
   given lap times; the waypoints given, or the average loop of the flight (ground truth where
   there is one, else a multilateration track, its running median over about a second);
6. the files: ``hello.msgpack``, one ``lap_NNNN.msgpack`` per lap, and the ground truth in a side
   file ``groundtruth.npz`` (time, position, velocity, quaternion at the estimator times) that the
   lap logs carry only with ``truth_in_logs``. A TDOA recording (``Recording.tdoa``) writes the
   hello with ``ranging`` "tdoa" and each lap's ``range_reference``.

Every problem raises ``RecordingError`` with one line naming the file and what is wrong.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from uwb_ibe.onboard.estimator import EstimatorConfig
from uwb_ibe.onboard.estimators import make_estimator
from uwb_ibe.onboard.runner import VehicleRunner
from uwb_ibe.onboard.sources import RecordedSource
from uwb_ibe.protocol.logfiles import LapLogWriter
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.protocol.ranging import TWR, model_distance, model_gradient, within_baseline
from uwb_ibe.protocol.rotation import STANDARD_GRAVITY
from uwb_ibe.protocol.tuning import ABSOLUTE_HEIGHT_OFFSET_STD, VEHICLE_TUNING_KEYS
from uwb_ibe.onboard_replay import GROUNDTRUTH_FILE
from uwb_ibe.recording import Recording, RecordingError

__all__ = ["multilaterate", "attitude_from_accel", "gate_passes", "average_loop", "read_waypoints", "import_recording",
           "GROUNDTRUTH_FILE", "ABSOLUTE_HEIGHT_OFFSET_STD", "los_labels", "LOS_LABEL_TOLERANCE",
           "ranges_per_anchor", "robust_multilaterate", "truth_velocity", "running_median", "rest_samples",
           "accelerometer_scale"]

logger = logging.getLogger(__name__)

ESTIMATOR_RATE = 200.0       # Hz, the estimator steps written as est_time
N_WAYPOINTS = 16             # waypoints of a derived average loop


# ------------------------------------------------------------------------------ geometry
def multilaterate(anchors, anchor_index, ranges, start=None, iterations: int = 30, reference=None) -> np.ndarray:
    """Least-squares position (3,) m from measurements (M,) m of anchors[anchor_index]: Gauss–Newton
    on Σ (h_k(p) − z_k)², h the measurement model (``uwb_ibe.protocol.ranging.model_distance``:
    ‖p − p_B‖ for a two-way range, ‖p − p_B‖ − ‖p − p_A‖ for a TDOA difference, A = ``reference``
    (M,), None: every row two-way), started at the centroid of the rows' anchors raised by 1 m, or
    ``start``. A step that does not lower the sum is damped (Levenberg–Marquardt: JᵀJ + λI, λ
    raised tenfold until it does): differences from few anchor pairs, far from the anchors'
    hull, would otherwise send a plain Gauss–Newton step off to infinity."""
    anchors = np.asarray(anchors, dtype=np.float64)
    b = np.asarray(anchor_index, dtype=np.int64)
    ref = np.full(b.shape, TWR, dtype=np.int64) if reference is None else np.asarray(reference, dtype=np.int64)
    z = np.asarray(ranges, dtype=np.float64)
    used = np.concatenate([b, ref[ref >= 0]])   # the centroid of the rows' anchors
    p = np.asarray(start, dtype=np.float64) if start is not None else anchors[used].mean(0) + [0.0, 0.0, 1.0]

    def residual(q):
        return z - model_distance(anchors, b, ref, np.broadcast_to(q, (b.size, 3)))

    r = residual(p)
    cost, lam = r @ r, 0.0
    for _ in range(iterations):
        J = model_gradient(anchors, b, ref, np.broadcast_to(p, (b.size, 3)))
        JtJ, Jtr = J.T @ J, J.T @ r
        while True:
            step = (np.linalg.lstsq(J, r, rcond=None)[0] if lam == 0.0
                    else np.linalg.solve(JtJ + lam * np.eye(3), Jtr))
            r_new = residual(p + step)
            if r_new @ r_new <= cost or lam > 1e12:
                break
            lam = 10.0 * lam if lam else 1e-3 * max(np.trace(JtJ) / 3.0, 1e-12)
        if r_new @ r_new > cost:        # no step lowers the sum: a minimum
            break
        p, r, cost = p + step, r_new, r_new @ r_new
        lam = lam / 10.0 if lam > 1e-9 else 0.0      # back towards plain Gauss–Newton
        if np.linalg.norm(step) < 1e-9:
            break
    return p


#: rounds of ``robust_multilaterate``'s rejection, and its scale: a row is dropped where its
#: residual exceeds this many robust standard deviations (1.4826 · MAD), and at least the floor, m
ROBUST_ROUNDS = 3
ROBUST_THRESHOLD = 3.0
ROBUST_FLOOR_M = 0.3


def robust_multilaterate(anchors, anchor_index, ranges, start=None, reference=None) -> np.ndarray:
    """``multilaterate`` (3,) m of the rows a tag could have measured
    (``uwb_ibe.protocol.ranging.within_baseline``), less gross
    outliers: after each solve the rows whose residual exceeds ROBUST_THRESHOLD robust standard
    deviations (and ROBUST_FLOOR_M) are dropped and it is solved again, ROBUST_ROUNDS times at
    most. Real range differences (a metal obstacle, a lost clock) hold metres-off rows that would
    pull a plain least-squares fix far away."""
    anchors = np.asarray(anchors, dtype=np.float64)
    b = np.asarray(anchor_index, dtype=np.int64)
    ref = np.full(b.shape, TWR, dtype=np.int64) if reference is None else np.asarray(reference, dtype=np.int64)
    z = np.asarray(ranges, dtype=np.float64)
    keep = within_baseline(anchors, b, ref, z)
    if keep.sum() < 4:
        keep[:] = True
    p = multilaterate(anchors, b[keep], z[keep], start, reference=ref[keep])
    for _ in range(ROBUST_ROUNDS):
        r = np.abs(z - model_distance(anchors, b, ref, np.broadcast_to(p, (b.size, 3))))
        scale = 1.4826 * np.median(r[keep])
        inliers = keep & (r <= max(ROBUST_THRESHOLD * scale, ROBUST_FLOOR_M))
        if inliers.sum() < 4 or np.array_equal(inliers, keep):
            break
        keep = inliers
        p = multilaterate(anchors, b[keep], z[keep], p, reference=ref[keep])
    return p


#: samples (0.1 s apart) of the running median of a multilateration track
TRACK_MEDIAN_SAMPLES = 11


def running_median(x, n: int = TRACK_MEDIAN_SAMPLES) -> np.ndarray:
    """(N, D) the median of each sample's window of ``n`` (odd) samples centred on it, of x (N, D);
    the ends padded with their first and last sample."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] == 0:
        return x
    half = n // 2
    padded = np.concatenate([np.repeat(x[:1], half, axis=0), x, np.repeat(x[-1:], half, axis=0)])
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, n, axis=0), axis=-1)


def attitude_from_accel(accel) -> np.ndarray:
    """R (3, 3) body → world from the mean specific force (3,) m/s² at rest: roll and pitch from
    the gravity direction, yaw 0."""
    f = np.asarray(accel, dtype=np.float64)
    z = f / np.linalg.norm(f)                      # the body's view of world up
    roll, pitch = np.arctan2(z[1], z[2]), np.arctan2(-z[0], np.hypot(z[1], z[2]))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


GATE_RADIUS = 1.0            # m: a pass of the gate comes within this distance of it


def gate_passes(time, position, gate, radius: float = GATE_RADIUS) -> np.ndarray:
    """Times (s) at which the trajectory (Nt,) s, (Nt, 3) m passes closest to ``gate`` (3,) m within
    ``radius`` m, in the direction most passes take (a pass's direction: the displacement over
    ±0.25 s around it). A trajectory that starts inside the radius starts its first lap there."""
    t, p = np.asarray(time), np.asarray(position)
    dist = np.linalg.norm(p - np.asarray(gate, dtype=np.float64), axis=1)
    near = np.concatenate([[False], dist < radius, [False]])
    edges = np.flatnonzero(np.diff(near.astype(np.int8)))   # entry, exit pairs
    candidates, directions = [], []
    for k, j in zip(edges[0::2], edges[1::2]):
        m = k + int(np.argmin(dist[k:j]))
        lo, hi = np.searchsorted(t, [t[m] - 0.25, t[m] + 0.25])
        d = p[min(hi, t.size - 1)] - p[max(lo, 0)]
        candidates.append(m)
        directions.append(d / max(np.linalg.norm(d), 1e-12))
    if not candidates:
        return np.zeros(0)
    main = np.sum(directions, axis=0)
    passes = [t[m] for m, d in zip(candidates, directions) if d @ main > 0]
    if dist[0] < radius and (not passes or passes[0] > t[0] + 1.0):
        passes.insert(0, t[0])
    return np.array(passes)


def read_waypoints(path) -> np.ndarray:
    """A path's waypoints, (W, 3) m, from the CSV file ``path`` of x,y,z rows ('#' starts a comment):
    RecordingError unless it has 3 columns; ValueError or OSError where it cannot be read."""
    wp = np.loadtxt(path, delimiter=",", ndmin=2, comments="#")
    if wp.shape[1] != 3:
        raise RecordingError(f"{path}: waypoints must have 3 columns x,y,z")
    return wp


def average_loop(time, position, boundaries, n: int = N_WAYPOINTS) -> np.ndarray:
    """The flight's average loop: each lap between consecutive ``boundaries`` (s) resampled at n
    equal arc-length fractions, averaged over the laps; (n, 3) waypoints, m."""
    loops = []
    for t0, t1 in zip(boundaries[:-1], boundaries[1:]):
        m = (time >= t0) & (time < t1)
        q = position[m]
        if q.shape[0] < n:
            continue
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
        f = np.arange(n) / n * s[-1]
        loops.append(np.stack([np.interp(f, s, q[:, k]) for k in range(3)], axis=1))
    if not loops:
        raise RecordingError("no complete lap to derive the waypoints from (give --waypoints)")
    return np.mean(loops, axis=0)


#: m: a range is labelled line of sight (``los_labels``) when its true error is within this of its
#: anchor's (a TDOA difference: its anchor pair's) constant offset (2 σ_uwb of a line-of-sight range)
LOS_LABEL_TOLERANCE = 0.1


def los_labels(anchors, range_anchor, ranges, true_position, range_reference=None):
    """Line-of-sight labels of real ranges from the ground truth, and the constant offsets they
    are judged by: e_k = z_k − h_k(p_true(t_k)) (2-2; h ``uwb_ibe.protocol.ranging.model_distance``);
    the constant offset of a group is the median of its e_k, and range k is labelled line of
    sight where |e_k − c| ≤ LOS_LABEL_TOLERANCE, √2 times that for a difference (its noise the
    sum of two anchors' variances). A two-way range's group is its anchor a (c_a: its
    antenna delay and line-of-sight excess); a TDOA difference's is its pair (B, A) (c_BA: the
    difference of the two anchors' offsets, and the clock offsets of that pair). anchors (A, 3) m,
    range_anchor (Nr,), ranges (Nr,) m, true_position (Nr, 3) m, range_reference (Nr,) or None
    (every range two-way) → (labels (Nr,) bool, c m: (A,) for two-way ranges, (A, A) c[B, A] for
    TDOA differences; nan for a group without ranges)."""
    anchors = np.asarray(anchors, dtype=np.float64)
    b = np.asarray(range_anchor, dtype=np.int64)
    n = anchors.shape[0]
    ref = (np.full(b.shape, TWR, dtype=np.int64) if range_reference is None
           else np.asarray(range_reference, dtype=np.int64))
    e = np.asarray(ranges, dtype=np.float64) - model_distance(anchors, b, ref, true_position)
    tdoa = bool(np.any(ref >= 0))
    group = b * (n + 1) + (ref + 1)          # the anchor, or the pair (B, A)
    c = np.full(n * (n + 1), np.nan)
    for g in np.unique(group):
        c[g] = np.median(e[group == g])
    labels = np.abs(e - c[group]) <= LOS_LABEL_TOLERANCE * np.where(ref >= 0, np.sqrt(2.0), 1.0)
    c = c.reshape(n, n + 1)
    return labels, (c[:, 1:] if tdoa else c[:, 0])


def ranges_per_anchor(range_anchor, range_reference, n_anchors: int) -> np.ndarray:
    """(A,) the measurements each anchor takes part in: a two-way range counts for its anchor, a
    TDOA difference for both its anchors B and A (each bias enters it). range_anchor (Nr,),
    range_reference (Nr,) A or TWR."""
    ref = np.asarray(range_reference, dtype=np.int64)
    return np.bincount(np.concatenate([np.asarray(range_anchor, dtype=np.int64), ref[ref >= 0]]), minlength=n_anchors)


# ------------------------------------------------------------------------------ the import
def _flight_log(rec: Recording, t0: float, t1: float) -> dict:
    """One iteration_log-like dict of all samples in (t0, t1], est_time on the estimator grid."""
    def sel(t):
        return (t > t0) & (t <= t1)

    mi, mz, mr = sel(rec.imu_time), sel(rec.baro_time), sel(rec.range_time)
    est_t = t0 + np.arange(1, int(np.floor((t1 - t0) * ESTIMATOR_RATE + 1e-9)) + 1) / ESTIMATOR_RATE
    n = est_t.size
    return {"imu_time": rec.imu_time[mi], "accel": rec.accel[mi], "gyro": rec.gyro[mi],
            "baro_time": rec.baro_time[mz], "baro_altitude": rec.baro_altitude[mz],
            "range_time": rec.range_time[mr], "range_anchor": rec.range_anchor[mr].astype(np.int32),
            "range": rec.range[mr],
            **({"range_reference": rec.range_reference[mr].astype(np.int32)} if rec.tdoa else {}),
            "est_time": est_t, "est_position": np.zeros((n, 3)),
            "est_velocity": np.zeros((n, 3)), "est_quaternion": np.tile([1.0, 0, 0, 0], (n, 1)),
            "est_eta": np.zeros(n)}


#: s: the ground truth's velocity is the difference of its positions this far either side — a
#: motion-capture pose streamed to the vehicle and logged on arrival comes in bursts (steps from
#: microseconds to tens of milliseconds), where differences of neighbouring mm-quantised
#: positions would be noise
TRUTH_VELOCITY_HALF_SPAN = 0.05


def truth_velocity(time, position, half_span: float = TRUTH_VELOCITY_HALF_SPAN) -> np.ndarray:
    """(Nt, 3) m/s: the ground truth's velocity at its own times (Nt,) s, from its positions
    (Nt, 3) m: (p(t + h) − p(t − h)) / 2h, p linearly interpolated, h = ``half_span`` s (the span
    cut at the recording's ends)."""
    t = np.asarray(time, dtype=np.float64)
    p = np.asarray(position, dtype=np.float64)
    lo, hi = np.maximum(t - half_span, t[0]), np.minimum(t + half_span, t[-1])
    dp = np.stack([np.interp(hi, t, p[:, k]) - np.interp(lo, t, p[:, k]) for k in range(3)], axis=1)
    span = (hi - lo)[:, None]
    return np.divide(dp, span, out=np.zeros_like(dp), where=span > 0)


def _truth_at(rec: Recording, t, velocity):
    """(position, velocity, quaternion) of the ground truth at times t (linear interpolation);
    ``velocity`` (Nt, 3) m/s: the truth's velocity at its own times (``truth_velocity``, once)."""
    tt, p, q = rec.truth
    pos = np.stack([np.interp(t, tt, p[:, k]) for k in range(3)], axis=1)
    vel = np.stack([np.interp(t, tt, velocity[:, k]) for k in range(3)], axis=1)
    idx = np.clip(np.searchsorted(tt, t), 0, tt.size - 1)
    return pos, vel, q[idx]


#: s: the windows in which the accelerometer is judged at rest (``rest_samples``)
REST_WINDOW_S = 0.25
#: rad/s: a window at rest has a mean angular rate below this
REST_GYRO_RADPS = 0.03
#: m/s²: and its accelerometer magnitude's standard deviation below this (a hovering vehicle's
#: vibration is several times larger)
REST_ACCEL_STD = 0.1
#: the cosine of the largest tilt of a vehicle at rest upright (10°)
REST_UPRIGHT_COS = float(np.cos(np.radians(10.0)))
#: samples a window needs to be judged at rest
REST_WINDOW_MIN_SAMPLES = 5
#: accelerometer samples at rest that a calibration needs (fewer: the scale is left at 1)
REST_MIN_SAMPLES = 50
#: the most the reading at rest may differ from g and be taken for a scale error
MAX_ACCEL_SCALE_ERROR = 0.05


def _rest_windows(imu_time, accel, gyro):
    """The IMU samples' windows of ``REST_WINDOW_S``: (window (Ni,) of each sample, samples (W,),
    at rest (W,) bool, mean reading (W, 3) m/s²); see ``rest_samples``."""
    t = np.asarray(imu_time, dtype=np.float64)
    f = np.asarray(accel, dtype=np.float64)
    w = np.floor((t - t[0]) / REST_WINDOW_S).astype(np.int64) if t.size else np.zeros(0, np.int64)
    n = np.bincount(w).astype(np.float64)

    def per(x):
        return np.bincount(w, weights=x, minlength=n.size) / np.maximum(n, 1.0)

    rate = per(np.linalg.norm(np.asarray(gyro, dtype=np.float64), axis=1))
    magnitude = np.linalg.norm(f, axis=1)
    spread = np.sqrt(np.maximum(per(magnitude ** 2) - per(magnitude) ** 2, 0.0))
    mean = np.stack([per(f[:, k]) for k in range(3)], axis=1).reshape(-1, 3)
    upright = mean[:, 2] > REST_UPRIGHT_COS * np.linalg.norm(mean, axis=1)
    still = (n >= REST_WINDOW_MIN_SAMPLES) & (rate < REST_GYRO_RADPS) & (spread < REST_ACCEL_STD) & upright
    return w, n, still, mean


def rest_samples(imu_time, accel, gyro) -> np.ndarray:
    """(Ni,) bool: the IMU samples in windows of ``REST_WINDOW_S`` in which the vehicle stands still
    and upright — the mean rate below ``REST_GYRO_RADPS``, the accelerometer's magnitude steady within
    ``REST_ACCEL_STD`` and its mean within 10° of the body z axis (before take-off, after landing).
    imu_time (Ni,) s, accel (Ni, 3) m/s², gyro (Ni, 3) rad/s."""
    w, _, still, _ = _rest_windows(imu_time, accel, gyro)
    return still[w]


def accelerometer_scale(imu_time, accel, gyro) -> tuple[float, int]:
    """The scale g/‖f̄‖ of the accelerometer's body z axis (g = STANDARD_GRAVITY, the models'
    value), ‖f̄‖ its reading at rest (``rest_samples``): per window the magnitude of the mean
    reading (its noise averaged out), then their mean over the samples — rests apart (before
    take-off, after landing) may tilt the vehicle differently. Upright at rest the specific force
    is g along body z, and a Crazyflie's firmware divides its readings by their magnitude at rest.
    imu_time (Ni,) s, accel (Ni, 3) m/s², gyro (Ni, 3) rad/s → (scale, the samples it took); (1.0,
    0) with fewer than ``REST_MIN_SAMPLES`` at rest, or where ‖f̄‖ is more than
    ``MAX_ACCEL_SCALE_ERROR`` from g (not a scale error: units, an axis; a warning says so)."""
    _, count, still, mean = _rest_windows(imu_time, accel, gyro)
    n = int(count[still].sum())
    if n < REST_MIN_SAMPLES:
        return 1.0, 0
    magnitude = float(np.sum(np.linalg.norm(mean[still], axis=1) * count[still]) / n)
    if abs(magnitude / STANDARD_GRAVITY - 1.0) > MAX_ACCEL_SCALE_ERROR:
        logger.warning("the accelerometer reads %.3f m/s² at rest (%d samples), %.0f %% from g: kept as logged "
                       "(a unit or an axis?)", magnitude, n, 100 * abs(magnitude / STANDARD_GRAVITY - 1.0))
        return 1.0, 0
    return STANDARD_GRAVITY / magnitude, n


def import_recording(rec: Recording, out, *, gate=None, lap_times=None, waypoints=None,
                     airborne_above: float | None = None, truth_in_logs: bool = False,
                     config: EstimatorConfig | None = None, n_basis: int = 50,
                     gate_radius: float = GATE_RADIUS, start_position=None, hardware: dict | None = None,
                     raw_accel: bool = False) -> dict:
    """Write ``rec`` as a recorded flight in ``out`` (see the module doc); returns a summary
    {laps, waypoints, boundaries, initial_position}. Laps by ``gate`` (3,) m (passes within
    ``gate_radius`` m) or ``lap_times`` (K,) s (boundaries). ``config``: the vehicle's noise model
    (EstimatorConfig; default the thesis's), used for the onboard estimate and written into the
    hello's tuning (``uwb_ibe.protocol.tuning.VEHICLE_TUNING_KEYS``) for the commands that read it.
    ``start_position`` (3,) m: where the vehicle stood when the estimate starts (a take-off pad),
    instead of the multilateration of the first ranges — which the ranges' own offsets bias, and
    with it the barometer's zero (the first readings minus the start height). ``hardware``: keys of
    ``uwb_ibe.protocol.tuning.HARDWARE_KEYS`` the vehicle's profile gives (e.g. ``offset_deviation_std``),
    written into the hello's tuning with the noise model. The accelerometer's z axis is scaled to
    read g at rest (``accelerometer_scale``; the summary's ``accel_scale``, 1 where the recording has
    no rest to calibrate on), unless ``raw_accel``."""
    config = config or EstimatorConfig()
    scale, n_rest = (1.0, 0) if raw_accel else accelerometer_scale(rec.imu_time, rec.accel, rec.gyro)
    if n_rest:
        rec = dataclasses.replace(rec, accel=rec.accel * np.array([1.0, 1.0, scale]))
        logger.info("accelerometer z scaled by %.5f (its reading at rest, %d samples)", scale, n_rest)
    if gate is None and lap_times is None:
        raise RecordingError("give the lap boundaries: a gate point (--gate x,y,z) or lap times (--lap-times)")
    t_start = max(rec.imu_time[0], rec.range_time[0])
    t_end = min(rec.imu_time[-1], rec.range_time[-1])
    if airborne_above is not None:
        if rec.truth is None:
            if rec.baro_time.size == 0:
                raise RecordingError("--airborne-above needs ground truth or a height sensor (the flight has neither)")
            base = 0.0 if rec.height_absolute else np.median(rec.baro_altitude[rec.baro_time < rec.baro_time[0] + 1.0])
            up = rec.baro_time[rec.baro_altitude - base > airborne_above]
        else:
            up = rec.truth[0][rec.truth[1][:, 2] > airborne_above]
        if up.size == 0:
            raise RecordingError(f"the vehicle is never above {airborne_above} m")
        t_start, t_end = max(t_start, up[0]), min(t_end, up[-1])
    # the position fix of a window of ranges: TDOA differences hold gross outliers (robust_multilaterate)
    fix = robust_multilaterate if rec.tdoa else multilaterate
    # a track to split and average: the ground truth, else multilateration in 0.2 s windows every
    # 0.1 s, its running median over TRACK_MEDIAN_SAMPLES (a noisy track crosses the gate's radius
    # back and forth: one pass counted twice)
    if rec.truth is not None:
        track_t, track_p = rec.truth[0], rec.truth[1]
    else:
        track_t = np.arange(t_start + 0.1, t_end, 0.1)
        windows = (np.abs(rec.range_time - tc) <= 0.1 for tc in track_t)
        track_p = running_median(np.array([fix(rec.anchors, rec.range_anchor[m], rec.range[m],
                                                reference=rec.range_reference[m]) for m in windows]))
    keep = (track_t >= t_start) & (track_t <= t_end)
    track_t, track_p = track_t[keep], track_p[keep]
    bounds = gate_passes(track_t, track_p, gate, gate_radius) if gate is not None else np.sort(np.asarray(lap_times, dtype=np.float64))
    if bounds.size < 2:
        raise RecordingError(f"fewer than 2 lap boundaries ({bounds.size} gate passes): no complete lap")
    wp = np.asarray(waypoints, dtype=np.float64) if waypoints is not None else average_loop(track_t, track_p, bounds)
    path = ReferencePath(wp)
    # the onboard estimate: the base estimator over the sensors from the first boundary on
    # (from 1 s before the first lap, so that the filter has settled when it starts)
    # on the estimator's time grid (multiples of its period), from the first IMU sample at the earliest
    t0 = np.floor(max(bounds[0] - 1.0, rec.imu_time[0] - 1e-9) * ESTIMATOR_RATE) / ESTIMATOR_RATE
    flight = _flight_log(rec, t0, bounds[-1])
    first = (rec.range_time > flight["est_time"][0] - 1.0) & (rec.range_time <= flight["est_time"][0] + 0.5)
    p0 = (np.asarray(start_position, dtype=np.float64) if start_position is not None
          else fix(rec.anchors, rec.range_anchor[first], rec.range[first], reference=rec.range_reference[first]))
    f0 = rec.accel[(rec.imu_time <= flight["est_time"][0] + 0.05)][-50:].mean(0)
    est = make_estimator("base", path, rec.anchors, config, p0)
    est.R = attitude_from_accel(f0)
    zb = flight["baro_altitude"][:10]
    # a barometer's offset: its first readings less the start height; an absolute height has none
    est.baro_offset = float(zb.mean() - p0[2]) if zb.size and not rec.height_absolute else 0.0
    runner = VehicleRunner(path, est, framework="base", control_period=1.0 / ESTIMATOR_RATE)
    pieces = []
    runner.run(RecordedSource([flight]), 10 ** 9, on_lap_log=lambda row, log: pieces.append(log))
    est_t = np.concatenate([g["est_time"] for g in pieces])
    est_p = np.concatenate([g["est_position"] for g in pieces])
    est_v = np.concatenate([g["est_velocity"] for g in pieces])
    est_q = np.concatenate([g["est_quaternion"] for g in pieces])
    est_eta = np.concatenate([g["est_eta"] for g in pieces])
    final = Path(out)
    if final.exists() and (not final.is_dir() or any(final.iterdir())):
        raise RecordingError(f"{final}: exists and is not an empty directory (nothing was written)")
    final.parent.mkdir(parents=True, exist_ok=True)
    out = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))  # renamed when complete
    try:
        summary = _write(rec, out, bounds, wp, n_basis, config, est, est_t, est_p, est_v, est_q, est_eta, truth_in_logs,
                         dict(hardware or {}))
        if final.exists():
            final.rmdir()
        os.replace(out, final)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return {**summary, "waypoints": wp, "boundaries": bounds, "initial_position": p0, "accel_scale": scale,
            "accel_rest_samples": n_rest}


def _write(rec, out, bounds, wp, n_basis, config, est, est_t, est_p, est_v, est_q, est_eta, truth_in_logs,
           hardware) -> dict:
    """The files of an import (see import_recording), into the directory ``out``."""
    writer = LapLogWriter(out)
    lap1 = (rec.range_time > bounds[0]) & (rec.range_time <= bounds[1])
    per_anchor = ranges_per_anchor(rec.range_anchor[lap1], rec.range_reference[lap1], rec.anchors.shape[0])
    writer.hello({"framework": "base", "anchors": rec.anchors, "waypoints": wp, "parametrization": "piecewise_linear",
                  "n_basis": int(n_basis), **({"ranging": "tdoa"} if rec.tdoa else {}),
                  "tuning": {"n_prior_samples": max(1, int(np.median(per_anchor))),
                             **({"baro_offset_prior_std": ABSOLUTE_HEIGHT_OFFSET_STD} if rec.height_absolute else {}),
                             **hardware,
                             **{key: getattr(config, key) for key in VEHICLE_TUNING_KEYS}}})
    truth_t, truth_p, truth_v, truth_q = [], [], [], []
    velocity = truth_velocity(rec.truth[0], rec.truth[1]) if rec.truth is not None else None
    in_laps = (rec.range_time > bounds[0]) & (rec.range_time <= bounds[-1])
    los = (los_labels(rec.anchors, rec.range_anchor[in_laps], rec.range[in_laps],
                      _truth_at(rec, rec.range_time[in_laps], velocity)[0], rec.range_reference[in_laps])[0]
           if rec.truth is not None and truth_in_logs else None)
    for j, (t0, t1) in enumerate(zip(bounds[:-1], bounds[1:]), 1):
        lap = _flight_log(rec, t0, t1)
        m = (est_t > t0) & (est_t <= t1)
        lap.update(est_time=est_t[m], est_position=est_p[m], est_velocity=est_v[m], est_quaternion=est_q[m],
                   est_eta=est_eta[m])
        if rec.truth is not None:
            p, v, q = _truth_at(rec, est_t[m], velocity)
            truth_t.append(est_t[m]), truth_p.append(p), truth_v.append(v), truth_q.append(q)
            if truth_in_logs:
                lap.update(true_position=p, true_velocity=v, true_quaternion=q,
                           range_los=los[(rec.range_time[in_laps] > t0) & (rec.range_time[in_laps] <= t1)])
        writer.lap({"iteration": j, "baro_offset": float(est.baro_offset), **lap})
    if rec.truth is not None:
        np.savez(out / GROUNDTRUTH_FILE, time=np.concatenate(truth_t), position=np.concatenate(truth_p),
                 velocity=np.concatenate(truth_v), quaternion=np.concatenate(truth_q),
                 attitude=np.array(bool(rec.truth_attitude)))
    return {"laps": int(bounds.size - 1)}

"""Importing recorded flights into the on-disk lap-log format (protocol/README.md §8).

A flight recorded by a real vehicle (or any logger) becomes a directory that ``uwb-ibe offboard
replay``, ``uwb-ibe onboard replay`` and ``uwb-ibe calibrate --logs`` read:

1. its raw samples as a ``Recording`` (``read_csv_flight``; the layout in docs/importing.md);
2. the ground truth, if any, moved from the body to the tag (``--tag-offset``);
3. the onboard estimate, where the log holds none: the vehicle runner (``onboard.runner``, the
   ``base`` estimator) over the recorded sensors, started without ground truth — the position by
   multilateration of the first ranges, roll and pitch from the accelerometer, yaw 0;
4. the laps: split where the vehicle passes ``gate`` in the direction of its first pass, or at
   given lap times; the waypoints given, or the average loop of the flight (ground truth where
   there is one, else a multilateration track);
5. the files: ``hello.msgpack``, one ``lap_NNNN.msgpack`` per lap, and the ground truth in a side
   file ``groundtruth.npz`` (time, position, velocity, quaternion at the estimator times) that the
   lap logs carry only with ``truth_in_logs``.

Every problem raises ``RecordingError`` with one line naming the file and what is wrong.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard.estimator import EstimatorConfig
from onboard.estimators import make_estimator
from onboard.runner import VehicleRunner
from onboard.sources import RecordedSource
from protocol.logfiles import LapLogWriter
from protocol.path import ReferencePath
from protocol.rotation import matrix_from_quat
from protocol.tuning import ABSOLUTE_HEIGHT_OFFSET_STD, VEHICLE_TUNING_KEYS
from uwb_ibe.onboard_replay import GROUNDTRUTH_FILE

__all__ = ["Recording", "RecordingError", "read_csv_flight", "with_tag_offset", "check_anchor_ids", "multilaterate", "attitude_from_accel",
           "gate_passes", "average_loop", "read_waypoints", "import_recording", "GROUNDTRUTH_FILE", "CSV_COLUMNS",
           "drop_repeats", "without_repeats", "ABSOLUTE_HEIGHT_OFFSET_STD", "los_labels", "LOS_LABEL_TOLERANCE"]

logger = logging.getLogger(__name__)

ESTIMATOR_RATE = 200.0       # Hz, the estimator steps written as est_time
N_WAYPOINTS = 16             # waypoints of a derived average loop

#: the CSV layout: file → its columns, in order, with the unit in each name
CSV_COLUMNS = {
    "imu.csv": ("time_s", "ax_mps2", "ay_mps2", "az_mps2", "gx_radps", "gy_radps", "gz_radps"),
    "uwb.csv": ("time_s", "anchor_id", "range_m"),
    "baro.csv": ("time_s", "altitude_m"),
    "height.csv": ("time_s", "height_m"),
    "flowdeck.csv": ("time_s", "flow_x", "flow_y", "zrange_m"),
    "groundtruth.csv": ("time_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"),
    "anchors.csv": ("id", "x_m", "y_m", "z_m"),
}


#: physical bounds of the CSV columns: name → (low, high, unit); a range must be above its low
#: bound (a distance), the others within both; ids are whole numbers
COLUMN_BOUNDS = {
    "range_m": (0.0, 1000.0, "m"), "altitude_m": (-1e4, 1e4, "m"), "height_m": (-10.0, 100.0, "m"),
    "zrange_m": (-10.0, 100.0, "m"), "x_m": (-1e4, 1e4, "m"), "y_m": (-1e4, 1e4, "m"), "z_m": (-1e4, 1e4, "m"),
    **{f"a{c}_mps2": (-2000.0, 2000.0, "m/s²") for c in "xyz"}, **{f"g{c}_radps": (-100.0, 100.0, "rad/s") for c in "xyz"},
}
ID_COLUMNS = ("anchor_id", "id")


def _check_bounds(path: Path, cols: tuple, data: np.ndarray) -> None:
    """RecordingError naming the first line (of the file) whose value lies outside its column's
    COLUMN_BOUNDS, or whose id is not a whole number from 0 to 2³¹ − 1."""
    for k, name in enumerate(cols):
        col = data[:, k]
        if name in ID_COLUMNS:
            bad = (col != np.round(col)) | (col < 0) | (col > 2 ** 31 - 1)
            what = "is not a whole number from 0 to 2147483647"
        elif name in COLUMN_BOUNDS:
            low, high, unit = COLUMN_BOUNDS[name]
            bad = (col <= low) | (col > high) if name == "range_m" else (col < low) | (col > high)
            what = (f"is not a distance in (0, {high:g}] {unit}" if name == "range_m"
                    else f"is outside [{low:g}, {high:g}] {unit}")
        else:
            continue
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise RecordingError(f"{path}: line {row + 2}: {name} {col[row]:g} {what}")


class RecordingError(ValueError):
    """A recorded flight that cannot be imported; the message is one line naming the file."""


@dataclass
class Recording:
    """A flight's samples. imu_time (Ni,) s, accel (Ni, 3) m/s² (specific force, body), gyro
    (Ni, 3) rad/s; baro_time (Nz,) s, baro_altitude (Nz,) m; range_time (Nr,) s, range_anchor
    (Nr,) index into ``anchors`` (A, 3) m, range (Nr,) m; anchor_ids (A,) the ids the log used;
    truth: None or (time (Nt,) s, tag position (Nt, 3) m, quaternion (Nt, 4) body → world)."""

    imu_time: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    baro_time: np.ndarray
    baro_altitude: np.ndarray
    range_time: np.ndarray
    range_anchor: np.ndarray
    range: np.ndarray
    anchors: np.ndarray
    anchor_ids: np.ndarray
    truth: tuple | None = None
    height_absolute: bool = False
    truth_attitude: bool = True


#: s: a time stamp this far before the one above it in a CSV file is a clock reset, not a log's
#: reordering of nearly simultaneous samples (those are sorted)
CLOCK_RESET_S = 0.5


def _read_table(path: Path, required: bool = True, layout: str | None = None, alternatives: dict | None = None):
    """The columns of a CSV file with the documented header of ``layout`` (default: the file's
    name), as float64 arrays (None if absent and not required); sorted by time when the first
    column is time_s, and refused where it goes back by more than CLOCK_RESET_S. ``alternatives``: {name: columns} of other headers the file may have; the
    columns read are then returned with the header's name, (name, data)."""
    cols = CSV_COLUMNS[layout or path.name]
    if not path.exists():
        if required:
            raise RecordingError(f"{path}: missing (a CSV flight needs imu.csv and uwb.csv)")
        return None
    try:
        with open(path, encoding="utf-8-sig") as fh:
            header = fh.readline().strip()
        got = tuple(h.strip() for h in header.split(","))
        which = None
        if alternatives and got in alternatives.values():
            which = next(k for k, v in alternatives.items() if v == got)
            cols = got
        if got != cols:
            also = "".join(f" or {','.join(v)}" for v in (alternatives or {}).values())
            raise RecordingError(f"{path}: header must be {','.join(cols)}{also}, got {header[:80]!r}")
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64, encoding="utf-8-sig")
    except RecordingError:
        raise
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: cannot read: {' '.join(str(exc).split())[:160]}") from None
    if data.size == 0:
        data = np.zeros((0, len(cols)))
    if data.shape[1] != len(cols):
        raise RecordingError(f"{path}: {data.shape[1]} columns, the header names {len(cols)}")
    if not np.all(np.isfinite(data)):
        row = int(np.flatnonzero(~np.all(np.isfinite(data), axis=1))[0]) + 2
        raise RecordingError(f"{path}: line {row} holds a non-finite value (NaN or inf)")
    _check_bounds(path, cols, data)
    if cols[0] == "time_s" and data.shape[0]:
        back = np.flatnonzero(np.diff(data[:, 0]) < -CLOCK_RESET_S)
        if back.size:
            k = int(back[0])
            raise RecordingError(f"{path}: line {k + 3}: time_s goes back from {data[k, 0]:.6g} to {data[k + 1, 0]:.6g} s "
                                 "(a clock reset?): cut the recording there, or fix its time stamps")
        data = data[np.argsort(data[:, 0], kind="stable")]
    return (which, data) if alternatives else data


#: ground truth with positions only: groundtruth.csv may have just these columns
POSITION_ONLY_TRUTH = ("time_s", "x_m", "y_m", "z_m")


def drop_repeats(values, key=None) -> np.ndarray:
    """(N,) bool: the samples to keep of a logged stream, values (N, D) in time order — False for
    a sample equal in every column to the stream's previous one (a logger that writes at a fixed
    rate repeats its last sample until a new one arrives: a stale copy, not a measurement).
    ``key`` (N,) splits the stream (e.g. ranges per anchor: a repeat is one of the same anchor)."""
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(v.shape[0], -1) if v.size else np.zeros((v.shape[0], 1))
    keep = np.ones(v.shape[0], dtype=bool)
    if key is None:
        keep[1:] = np.any(v[1:] != v[:-1], axis=1)
        return keep
    key = np.asarray(key)
    for k in np.unique(key):
        idx = np.flatnonzero(key == k)
        keep[idx[1:]] = np.any(v[idx[1:]] != v[idx[:-1]], axis=1)
    return keep


def read_csv_flight(directory, anchors_csv=None, tag_offset=(0.0, 0.0, 0.0)) -> Recording:
    """A Recording from the CSV layout in ``directory`` (``CSV_COLUMNS``; anchors from
    ``anchors_csv`` or ``directory/anchors.csv``); ``tag_offset`` (3,) m: the tag in the body frame,
    added to the ground-truth position as R·offset.

    The height channel: ``height.csv`` or ``flowdeck.csv`` (its ``zrange_m``), an absolute height
    above the floor, where the flight has one, else ``baro.csv``, else none. Stale log samples are
    dropped (``without_repeats``). ``groundtruth.csv`` may have positions only (``time_s,x_m,y_m,
    z_m``), and a quaternion column that is the identity throughout is taken as no attitude."""
    d = Path(directory)
    if not d.is_dir():
        raise RecordingError(f"{d}: not a directory")
    imu = _read_table(d / "imu.csv")
    uwb = _read_table(d / "uwb.csv")
    baro = _read_table(d / "baro.csv", required=False)
    height = _read_table(d / "height.csv", required=False)
    flow = _read_table(d / "flowdeck.csv", required=False)
    apath = Path(anchors_csv) if anchors_csv is not None else d / "anchors.csv"
    anchors = _read_table(apath, layout="anchors.csv")
    truth = _read_table(d / "groundtruth.csv", required=False,
                        alternatives={"full": CSV_COLUMNS["groundtruth.csv"], "position": POSITION_ONLY_TRUTH})
    if uwb.shape[0] == 0:
        raise RecordingError(f"{d / 'uwb.csv'}: no ranges")
    if imu.shape[0] < 2:
        raise RecordingError(f"{d / 'imu.csv'}: fewer than 2 IMU samples")
    ids = check_anchor_ids(anchors[:, 0], apath)
    index = {int(i): k for k, i in enumerate(ids)}
    unknown = sorted(set(uwb[:, 1].astype(np.int64).tolist()) - set(index))
    if unknown:
        raise RecordingError(f"{d / 'uwb.csv'}: anchor id {unknown[0]} is not in {apath}"
                             + (f" (nor {len(unknown) - 1} more)" if len(unknown) > 1 else ""))
    absolute = height is not None or flow is not None
    if height is not None:
        z = height
    elif flow is not None:
        z = flow[:, [0, 3]]
    else:
        z = baro if baro is not None else np.zeros((0, 2))
    tr, attitude = None, True
    if truth is not None and truth[1].shape[0] >= 2:
        which, truth = truth
        if which == "position":
            q = np.tile([1.0, 0.0, 0.0, 0.0], (truth.shape[0], 1))
        else:
            q = truth[:, 4:8]
            norm = np.linalg.norm(q, axis=1, keepdims=True)
            if not np.all(norm > 0.5):
                row = int(np.flatnonzero(norm[:, 0] <= 0.5)[0]) + 2
                raise RecordingError(f"{d / 'groundtruth.csv'}: line {row}: the quaternion qw,qx,qy,qz is not a "
                                     f"rotation (norm {norm[row - 2, 0]:.3g})")
            q = q / norm
        # a quaternion column that is exactly the identity throughout is a placeholder: no attitude
        attitude = which == "full" and not np.all(q == [1.0, 0.0, 0.0, 0.0])
        tr = (truth[:, 0], truth[:, 1:4], q)
    if not attitude and np.any(np.asarray(tag_offset, dtype=np.float64) != 0):
        raise RecordingError(f"{d / 'groundtruth.csv'}: positions only (no attitude), so a --tag-offset in the "
                             "body frame cannot be applied")
    rec = Recording(imu[:, 0], imu[:, 1:4], imu[:, 4:7], z[:, 0], z[:, 1], uwb[:, 0],
                    np.array([index[int(i)] for i in uwb[:, 1]], dtype=np.int64), uwb[:, 2],
                    anchors[:, 1:4], ids, tr, height_absolute=absolute, truth_attitude=attitude)
    return with_tag_offset(without_repeats(rec), tag_offset)


def without_repeats(rec: Recording) -> Recording:
    """``rec`` without its stale log samples (``drop_repeats``: IMU samples, ranges per anchor,
    heights), and without an absolute height's readings ≤ 0 (a rangefinder's "no return")."""
    imu = drop_repeats(np.hstack([rec.accel, rec.gyro]))
    rng = drop_repeats(rec.range, key=rec.range_anchor)
    z = drop_repeats(rec.baro_altitude)
    if rec.height_absolute:
        z &= rec.baro_altitude > 0.0
    dropped = int((~imu).sum() + (~rng).sum() + (~z).sum())
    if dropped:
        logger.info("dropped %d repeated or invalid log samples (IMU %d, ranges %d, height %d)", dropped,
                    int((~imu).sum()), int((~rng).sum()), int((~z).sum()))
    return dataclasses.replace(rec, imu_time=rec.imu_time[imu], accel=rec.accel[imu], gyro=rec.gyro[imu],
                               baro_time=rec.baro_time[z], baro_altitude=rec.baro_altitude[z],
                               range_time=rec.range_time[rng], range_anchor=rec.range_anchor[rng],
                               range=rec.range[rng])


def check_anchor_ids(ids, where) -> np.ndarray:
    """The anchor ids (A,) as integers; RecordingError if one repeats or fewer than 4."""
    ids = np.asarray(ids).astype(np.int64)
    if len(set(ids.tolist())) != ids.size:
        raise RecordingError(f"{where}: an anchor id appears twice")
    if ids.size < 4:
        raise RecordingError(f"{where}: {ids.size} anchors, at least 4 are needed")
    return ids


def with_tag_offset(rec: Recording, tag_offset) -> Recording:
    """``rec`` with its ground truth moved from the body to the tag: p + R·offset, offset (3,) m in
    the body frame."""
    if rec.truth is None:
        return rec
    t, p, q = rec.truth
    moved = p + np.einsum("kij,j->ki", matrix_from_quat(q), np.asarray(tag_offset, dtype=np.float64))
    return dataclasses.replace(rec, truth=(t, moved, q))


# ------------------------------------------------------------------------------ geometry
def multilaterate(anchors, anchor_index, ranges, start=None, iterations: int = 20) -> np.ndarray:
    """Least-squares position (3,) m from ranges (M,) m to anchors[anchor_index] (Gauss–Newton
    on Σ (‖a − p‖ − r)², started at the anchors' centroid raised by 1 m, or ``start``)."""
    a = np.asarray(anchors, dtype=np.float64)[np.asarray(anchor_index)]
    r = np.asarray(ranges, dtype=np.float64)
    p = np.asarray(start, dtype=np.float64) if start is not None else a.mean(0) + [0.0, 0.0, 1.0]
    for _ in range(iterations):
        d = p - a
        n = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        J = d / n[:, None]
        step, *_ = np.linalg.lstsq(J, r - n, rcond=None)
        p = p + step
        if np.linalg.norm(step) < 1e-9:
            break
    return p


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
#: anchor's constant offset (2 σ_uwb of a line-of-sight range)
LOS_LABEL_TOLERANCE = 0.1


def los_labels(anchors, range_anchor, ranges, true_position):
    """Line-of-sight labels of real ranges from the ground truth, and the anchors' constant
    offsets they are judged by: e_k = z_k − ‖p_a − p_true(t_k)‖ (2-2); the constant offset c_a of
    anchor a (its antenna delay and line-of-sight excess) is the median of its e_k, and range k is
    labelled line of sight where |e_k − c_a| ≤ LOS_LABEL_TOLERANCE. anchors (A, 3) m,
    range_anchor (Nr,), ranges (Nr,) m, true_position (Nr, 3) m → (labels (Nr,) bool, c (A,) m;
    nan for an anchor without ranges)."""
    from offboard.frameworks import range_errors

    anchors = np.asarray(anchors, dtype=np.float64)
    e = range_errors(anchors, range_anchor, np.asarray(ranges), true_position)
    c = np.array([np.median(e[range_anchor == a]) if np.any(range_anchor == a) else np.nan
                  for a in range(anchors.shape[0])])
    return np.abs(e - c[range_anchor]) <= LOS_LABEL_TOLERANCE, c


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
            "range": rec.range[mr], "est_time": est_t, "est_position": np.zeros((n, 3)),
            "est_velocity": np.zeros((n, 3)), "est_quaternion": np.tile([1.0, 0, 0, 0], (n, 1)),
            "est_eta": np.zeros(n)}


def _truth_at(rec: Recording, t, velocity):
    """(position, velocity, quaternion) of the ground truth at times t (linear interpolation);
    ``velocity`` (Nt, 3) m/s: the truth's velocity at its own times (central differences, once)."""
    tt, p, q = rec.truth
    pos = np.stack([np.interp(t, tt, p[:, k]) for k in range(3)], axis=1)
    vel = np.stack([np.interp(t, tt, velocity[:, k]) for k in range(3)], axis=1)
    idx = np.clip(np.searchsorted(tt, t), 0, tt.size - 1)
    return pos, vel, q[idx]


def import_recording(rec: Recording, out, *, gate=None, lap_times=None, waypoints=None,
                     airborne_above: float | None = None, truth_in_logs: bool = False,
                     config: EstimatorConfig | None = None, n_basis: int = 50,
                     gate_radius: float = GATE_RADIUS, start_position=None, hardware: dict | None = None) -> dict:
    """Write ``rec`` as a recorded flight in ``out`` (see the module doc); returns a summary
    {laps, waypoints, boundaries, initial_position}. Laps by ``gate`` (3,) m (passes within
    ``gate_radius`` m) or ``lap_times`` (K,) s (boundaries). ``config``: the vehicle's noise model
    (EstimatorConfig; default the thesis's), used for the onboard estimate and written into the
    hello's tuning (``protocol.tuning.VEHICLE_TUNING_KEYS``) for the commands that read it.
    ``start_position`` (3,) m: where the vehicle stood when the estimate starts (a take-off pad),
    instead of the multilateration of the first ranges — which the ranges' own offsets bias, and
    with it the barometer's zero (the first readings minus the start height). ``hardware``: keys of
    ``protocol.tuning.HARDWARE_KEYS`` the vehicle's profile gives (e.g. ``offset_deviation_std``),
    written into the hello's tuning with the noise model."""
    config = config or EstimatorConfig()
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
    # a track to split and average: the ground truth, else multilateration in 0.2 s windows
    if rec.truth is not None:
        track_t, track_p = rec.truth[0], rec.truth[1]
    else:
        track_t = np.arange(t_start + 0.1, t_end, 0.1)
        track_p = np.array([multilaterate(rec.anchors, rec.range_anchor[m], rec.range[m])
                            for m in (np.abs(rec.range_time - tc) <= 0.1 for tc in track_t)])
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
          else multilaterate(rec.anchors, rec.range_anchor[first], rec.range[first]))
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
    return {**summary, "waypoints": wp, "boundaries": bounds, "initial_position": p0}


def _write(rec, out, bounds, wp, n_basis, config, est, est_t, est_p, est_v, est_q, est_eta, truth_in_logs,
           hardware) -> dict:
    """The files of an import (see import_recording), into the directory ``out``."""
    writer = LapLogWriter(out)
    per_anchor = np.bincount(rec.range_anchor[(rec.range_time > bounds[0]) & (rec.range_time <= bounds[1])],
                             minlength=rec.anchors.shape[0])
    writer.hello({"framework": "base", "anchors": rec.anchors, "waypoints": wp, "parametrization": "piecewise_linear",
                  "n_basis": int(n_basis),
                  "tuning": {"n_prior_samples": max(1, int(np.median(per_anchor))),
                             **({"baro_offset_prior_std": ABSOLUTE_HEIGHT_OFFSET_STD} if rec.height_absolute else {}),
                             **hardware,
                             **{key: getattr(config, key) for key in VEHICLE_TUNING_KEYS}}})
    truth_t, truth_p, truth_v, truth_q = [], [], [], []
    velocity = np.gradient(rec.truth[1], rec.truth[0], axis=0) if rec.truth is not None else None
    in_laps = (rec.range_time > bounds[0]) & (rec.range_time <= bounds[-1])
    los = (los_labels(rec.anchors, rec.range_anchor[in_laps], rec.range[in_laps],
                      _truth_at(rec, rec.range_time[in_laps], velocity)[0])[0]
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

"""A recorded flight's samples: the ``Recording``, read from the CSV layout of docs/importing.md.

``read_csv_flight`` reads and checks the files (``CSV_COLUMNS``, their headers, values within
``COLUMN_BOUNDS``, time order) into a ``Recording``; every reader of a recording also drops its
stale log samples (``without_repeats``) and moves the ground truth from the body to the tag
(``with_tag_offset``). ``uwb_ibe.importing`` turns a Recording into lap logs. A flight's ranges
are two-way ranges (``uwb.csv``) or TDOA range differences (``tdoa.csv``), never both.

Every problem raises ``RecordingError`` with one line naming the file and what is wrong.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwb_ibe.protocol.ranging import TWR, within_baseline
from uwb_ibe.protocol.rotation import matrix_from_quat

__all__ = ["Recording", "RecordingError", "read_csv_flight", "with_tag_offset", "check_anchor_ids", "anchor_indices",
           "CSV_COLUMNS", "COLUMN_BOUNDS", "drop_repeats", "without_repeats"]

logger = logging.getLogger(__name__)

#: the CSV layout: file → its columns, in order, with the unit in each name
CSV_COLUMNS = {
    "imu.csv": ("time_s", "ax_mps2", "ay_mps2", "az_mps2", "gx_radps", "gy_radps", "gz_radps"),
    "uwb.csv": ("time_s", "anchor_id", "range_m"),
    "tdoa.csv": ("time_s", "anchor_a", "anchor_b", "diff_m"),
    "baro.csv": ("time_s", "altitude_m"),
    "height.csv": ("time_s", "height_m"),
    "flowdeck.csv": ("time_s", "flow_x", "flow_y", "zrange_m"),
    "groundtruth.csv": ("time_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"),
    "anchors.csv": ("id", "x_m", "y_m", "z_m"),
}


#: physical bounds of the CSV columns: name → (low, high, unit); a range must be above its low
#: bound (a distance), the others within both (a range difference too); ids are whole numbers
COLUMN_BOUNDS = {
    "range_m": (0.0, 1000.0, "m"), "diff_m": (-1000.0, 1000.0, "m"), "altitude_m": (-1e4, 1e4, "m"),
    "height_m": (-10.0, 100.0, "m"),
    "zrange_m": (-10.0, 100.0, "m"), "x_m": (-1e4, 1e4, "m"), "y_m": (-1e4, 1e4, "m"), "z_m": (-1e4, 1e4, "m"),
    **{f"a{c}_mps2": (-2000.0, 2000.0, "m/s²") for c in "xyz"}, **{f"g{c}_radps": (-100.0, 100.0, "rad/s") for c in "xyz"},
}
ID_COLUMNS = ("anchor_id", "anchor_a", "anchor_b", "id")


def _check_bounds(path: Path, cols: tuple, data: np.ndarray) -> None:
    """RecordingError naming the first line (of the file) whose value lies outside its column's
    COLUMN_BOUNDS, or whose id is not a whole number from 0 to 2³¹ − 1, or whose range
    difference is one of an anchor with itself (anchor_a = anchor_b)."""
    if "anchor_a" in cols and "anchor_b" in cols:
        same = np.flatnonzero(data[:, cols.index("anchor_a")] == data[:, cols.index("anchor_b")])
        if same.size:
            row = int(same[0])
            raise RecordingError(f"{path}: line {row + 2}: anchor_a equals anchor_b ({data[row, cols.index('anchor_a')]:g}): "
                                 "a difference of an anchor with itself")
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
    truth: None or (time (Nt,) s, tag position (Nt, 3) m, quaternion (Nt, 4) body → world);
    range_reference (Nr,): for a TDOA range difference the index of the anchor A whose distance
    it subtracts (``range`` = ‖p − p_B‖ − ‖p − p_A‖, m), ``uwb_ibe.protocol.ranging.TWR`` (−1) for
    a two-way range (None: every range two-way)."""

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
    range_reference: np.ndarray | None = None

    def __post_init__(self):
        if self.range_reference is None:
            self.range_reference = np.full(np.shape(self.range_anchor), TWR, dtype=np.int64)

    @property
    def tdoa(self) -> bool:
        """Whether the recording's ranges are TDOA range differences."""
        return bool(np.any(self.range_reference >= 0))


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
            raise RecordingError(f"{path}: missing (a CSV flight needs imu.csv, and uwb.csv or tdoa.csv)")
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

    The ranges: ``uwb.csv`` (two-way ranges) or ``tdoa.csv`` (TDOA range differences, ``diff_m``
    = ‖p − p_b‖ − ‖p − p_a‖: ``range_anchor`` b, ``range_reference`` a), exactly one of the two.
    The height channel: ``height.csv`` or ``flowdeck.csv`` (its ``zrange_m``), an absolute height
    above the floor, where the flight has one, else ``baro.csv``, else none. Stale log samples are
    dropped (``without_repeats``). ``groundtruth.csv`` may have positions only (``time_s,x_m,y_m,
    z_m``), and a quaternion column that is the identity throughout is taken as no attitude."""
    d = Path(directory)
    if not d.is_dir():
        raise RecordingError(f"{d}: not a directory")
    imu = _read_table(d / "imu.csv")
    ranges_file = _ranges_file(d)
    uwb = _read_table(ranges_file)
    baro = _read_table(d / "baro.csv", required=False)
    height = _read_table(d / "height.csv", required=False)
    flow = _read_table(d / "flowdeck.csv", required=False)
    apath = Path(anchors_csv) if anchors_csv is not None else d / "anchors.csv"
    anchors = _read_table(apath, layout="anchors.csv")
    truth = _read_table(d / "groundtruth.csv", required=False,
                        alternatives={"full": CSV_COLUMNS["groundtruth.csv"], "position": POSITION_ONLY_TRUTH})
    if uwb.shape[0] == 0:
        raise RecordingError(f"{ranges_file}: no ranges")
    if imu.shape[0] < 2:
        raise RecordingError(f"{d / 'imu.csv'}: fewer than 2 IMU samples")
    ids = check_anchor_ids(anchors[:, 0], apath)
    if ranges_file.name == "tdoa.csv":      # time, A, B, difference
        ref = anchor_indices(uwb[:, 1], ids, str(ranges_file), str(apath))
        anchor = anchor_indices(uwb[:, 2], ids, str(ranges_file), str(apath))
    else:                                   # time, B, range
        ref, anchor = None, anchor_indices(uwb[:, 1], ids, str(ranges_file), str(apath))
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
    rec = Recording(imu[:, 0], imu[:, 1:4], imu[:, 4:7], z[:, 0], z[:, 1], uwb[:, 0], anchor, uwb[:, -1],
                    anchors[:, 1:4], ids, tr, height_absolute=absolute, truth_attitude=attitude, range_reference=ref)
    return with_tag_offset(without_repeats(rec), tag_offset)


def _ranges_file(d: Path) -> Path:
    """The flight's ranges: ``uwb.csv`` (two-way ranges) or ``tdoa.csv`` (range differences),
    exactly one of them; RecordingError if both or neither."""
    have = [d / n for n in ("uwb.csv", "tdoa.csv") if (d / n).exists()]
    if len(have) != 1:
        raise RecordingError(f"{d}: " + ("has both uwb.csv and tdoa.csv (a flight's ranges are two-way or TDOA, "
                                         "not both: keep one)" if have else
                                         "missing uwb.csv or tdoa.csv (a CSV flight needs its ranges)"))
    return have[0]


def anchor_indices(ids, anchor_ids, where: str, anchors_file: str) -> np.ndarray:
    """(N,) int64 indices into ``anchor_ids`` (A,) of the logged anchor ``ids`` (N,);
    RecordingError naming ``where`` for an id not in ``anchors_file``."""
    ids = np.asarray(ids).astype(np.int64)
    anchor_ids = np.asarray(anchor_ids, dtype=np.int64)
    order = np.argsort(anchor_ids, kind="stable")
    pos = np.clip(np.searchsorted(anchor_ids[order], ids), 0, max(anchor_ids.size - 1, 0))
    found = anchor_ids[order][pos] == ids if anchor_ids.size else np.zeros(ids.shape, dtype=bool)
    if not found.all():
        unknown = sorted(set(ids[~found].tolist()))
        raise RecordingError(f"{where}: anchor id {unknown[0]} is not in {anchors_file}"
                             + (f" (nor {len(unknown) - 1} more)" if len(unknown) > 1 else ""))
    return order[pos].astype(np.int64)


def without_repeats(rec: Recording) -> Recording:
    """``rec`` without its stale log samples (``drop_repeats``: IMU samples, ranges per anchor,
    heights; a TDOA difference per anchor pair), without an absolute height's readings ≤ 0 (a
    rangefinder's "no return"), and without the TDOA differences longer than their anchors'
    baseline (``uwb_ibe.protocol.ranging.within_baseline``: no position explains one)."""
    imu = drop_repeats(np.hstack([rec.accel, rec.gyro]))
    rng = drop_repeats(rec.range, key=rec.range_anchor * (rec.anchors.shape[0] + 1) + rec.range_reference)
    rng &= within_baseline(rec.anchors, rec.range_anchor, rec.range_reference, rec.range)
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
                               range=rec.range[rng], range_reference=rec.range_reference[rng])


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

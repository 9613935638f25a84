"""The Crazyflie micro-SD event log: decoder, encoder, and its flight as a ``Recording``.

The format, as the Crazyflie firmware's uSD-card deck writes it in event-based mode (documented by
Bitcraze's ``tools/usdlog``), little-endian throughout:

* byte 0: the magic 0xBC; uint16 version (1 or 2); uint16 the number of event types;
* per event type: uint16 id, its name (NUL-terminated), uint16 the number of variables, and per
  variable ``name(c)`` NUL-terminated, ``c`` a Python ``struct`` format character (f, i, B, …);
* records until the last 4 bytes: uint16 event id, the timestamp (version 1: uint32 ms; version 2:
  uint64 µs), then the event's variables packed in order;
* the last 4 bytes: the CRC-32 of everything before them.

``decode_usdlog(data)`` → {event name: {variable: (N,) array, "timestamp": (N,) s}};
``encode_usdlog`` writes the same format (for test fixtures and converters). ``recording_from_events``
reads the estimator's event triggers: ``estAcceleration`` (acc.x/y/z, g), ``estGyroscope``
(gyro.x/y/z, deg/s) — or a fixed-rate log block with both —, the ranges — ``estDistance`` (id,
distance m: two-way ranges) or ``estTDOA`` (idA, idB, distanceDiff m = ‖p − p_B‖ − ‖p − p_A‖: TDOA
range differences, ``range_anchor`` B and ``range_reference`` A), one of the two (a log with both
is refused: the vehicle ranges in one mode) —, the height channel — the flow deck's
``range.zrange`` (mm, absolute) or ``estBarometer`` (baro.asl, m), neither needed — and, as ground
truth, ``estPose`` (x, y, z m, qx, qy, qz, qw).
"""
from __future__ import annotations

import logging
import struct
import zlib
from pathlib import Path

import numpy as np

from uwb_ibe.protocol.rotation import STANDARD_GRAVITY
from uwb_ibe.recording import Recording, RecordingError

#: |‖q‖ − 1| of a logged pose quaternion beyond which it is not a rotation (float32 logs: ~1e-7)
QUATERNION_TOLERANCE = 1e-2

__all__ = ["MAGIC", "QUATERNION_TOLERANCE", "decode_usdlog", "encode_usdlog", "recording_from_events", "read_crazyflie_logs"]

MAGIC = 0xBC

logger = logging.getLogger(__name__)


def _name(data: bytes, i: int, where: str) -> tuple[str, int]:
    end = data.find(b"\x00", i)
    if end < 0:
        raise RecordingError(f"{where}: truncated header (a name has no terminating NUL)")
    try:
        return data[i:end].decode("utf-8"), end + 1
    except UnicodeDecodeError:
        raise RecordingError(f"{where}: corrupt header (a name is not UTF-8)") from None


def decode_usdlog(data: bytes, where: str = "<bytes>", salvage: bool = False) -> dict:
    """The events of one log file's bytes (see the module doc); RecordingError naming ``where``
    for a wrong magic or version, a truncated file, a CRC mismatch or an unknown event id.

    salvage: a file whose CRC does not match (a log cut off when the battery went flat) keeps
    its whole records up to the first that is cut or unknown, and the bytes from there are
    dropped and reported (a ``logger`` warning: the records kept, the bytes dropped). A header
    that is cut is still refused."""
    if len(data) < 9 or data[0] != MAGIC:
        raise RecordingError(f"{where}: not a Crazyflie event log (first byte {data[:1].hex() or 'missing'}, expected bc)")
    cut = zlib.crc32(data[:-4]) != struct.unpack("<I", data[-4:])[0]
    if cut and not salvage:
        raise RecordingError(f"{where}: CRC-32 does not match: the file is truncated or corrupt "
                             "(--salvage keeps its whole records before the cut)")
    version, n_types = struct.unpack("<HH", data[1:5])
    if version not in (1, 2):
        raise RecordingError(f"{where}: unsupported event-log version {version} (1 and 2 are known)")
    head = struct.Struct("<HI" if version == 1 else "<HQ")
    scale = 1e-3 if version == 1 else 1e-6   # timestamps: ms / µs → s
    types, i = {}, 5
    for _ in range(n_types):
        if i + 2 > len(data) - (0 if cut else 4):
            raise RecordingError(f"{where}: truncated header")
        (eid,) = struct.unpack("<H", data[i:i + 2])
        name, i = _name(data, i + 2, where)
        (nv,) = struct.unpack("<H", data[i:i + 2])
        i += 2
        variables, fmt = [], "<"
        for _ in range(nv):
            spec, i = _name(data, i, where)
            if len(spec) < 4 or spec[-3] != "(" or spec[-1] != ")":
                raise RecordingError(f"{where}: variable {spec!r} of {name} is not name(type)")
            variables.append(spec[:-3])
            fmt += spec[-2]
        try:
            types[eid] = (name, variables, struct.Struct(fmt))
        except struct.error:
            raise RecordingError(f"{where}: event {name} has an unknown variable type in {fmt[1:]!r}") from None
    out = {name: {v: [] for v in variables + ["timestamp"]} for name, variables, _ in types.values()}
    end = len(data) if cut else len(data) - 4
    records = 0
    while i < end:
        problem = None
        if i + head.size > end:
            problem = f"truncated record at byte {i}"
        else:
            eid, stamp = head.unpack_from(data, i)
            if eid not in types:
                problem = f"unknown event id {eid} at byte {i}"
            elif i + head.size + types[eid][2].size > end:
                problem = f"truncated record of {types[eid][0]} at byte {i}"
        if problem is not None:
            if cut:   # salvage: the records before the cut are whole
                break
            raise RecordingError(f"{where}: {problem}")
        name, variables, body = types[eid]
        for v, x in zip(variables, body.unpack_from(data, i + head.size)):
            out[name][v].append(x)
        out[name]["timestamp"].append(stamp * scale)
        i += head.size + body.size
        records += 1
    if cut:
        logger.warning("%s: CRC-32 does not match; salvaged %d whole records, dropped the last %d bytes",
                       where, records, len(data) - i)
    return {n: {k: np.asarray(v, dtype=np.float64) for k, v in ev.items()} for n, ev in out.items() if ev["timestamp"]}


def encode_usdlog(types: dict, records, version: int = 2) -> bytes:
    """Bytes of an event log. types: {event name: (id, [(variable, struct char), ...])};
    records: iterable of (event name, time s, values tuple) in file order."""
    parts = [struct.pack("<BHH", MAGIC, version, len(types))]
    structs = {}
    for name, (eid, variables) in types.items():
        parts.append(struct.pack("<H", eid) + name.encode() + b"\x00" + struct.pack("<H", len(variables)))
        parts += [f"{v}({c})".encode() + b"\x00" for v, c in variables]
        structs[name] = (eid, struct.Struct("<" + "".join(c for _, c in variables)))
    head = struct.Struct("<HI" if version == 1 else "<HQ")
    scale = 1e3 if version == 1 else 1e6
    for name, t, values in records:
        eid, body = structs[name]
        parts.append(head.pack(eid, int(round(t * scale))) + body.pack(*values))
    data = b"".join(parts)
    return data + struct.pack("<I", zlib.crc32(data))


def _column(ev: dict, suffix: str, event: str, where: str) -> np.ndarray:
    """The variable of ``ev`` whose name ends in ``suffix`` (e.g. "x" matches "acc.x")."""
    for name, values in ev.items():
        if name == suffix or name.endswith("." + suffix):
            return values
    raise RecordingError(f"{where}: event {event} has no variable *{suffix} (it has {', '.join(k for k in ev if k != 'timestamp')})")


def _event_with(events: dict, suffixes) -> str | None:
    """The name of the first event type that has a variable ending in each of ``suffixes``."""
    for name, ev in events.items():
        if all(any(k == sfx or k.endswith("." + sfx) for k in ev) for sfx in suffixes):
            return name
    return None


def recording_from_events(events: dict, anchors: np.ndarray, anchor_ids: np.ndarray, where: str) -> Recording:
    """A Recording from decoded events (see the module doc); anchors (A, 3) m with their ids (A,).

    The IMU: the ``estAcceleration`` and ``estGyroscope`` events, else one log block with acc.x/y/z
    and gyro.x/y/z (a fixed-rate log: the IMU at the log's rate). The height channel: a variable
    ``range.zrange`` (mm, the flow deck's time-of-flight height above the floor: an absolute height)
    where the log has one, else ``estBarometer``'s asl, else none."""
    if "estDistance" not in events and "estTDOA" not in events:
        raise RecordingError(f"{where}: no ranges (no estDistance or estTDOA events)")
    if "estDistance" in events and "estTDOA" in events:
        raise RecordingError(f"{where}: both estDistance and estTDOA events (two-way ranges and TDOA differences "
                             "in one flight): a flight's ranges are of one kind")
    if "estAcceleration" in events and "estGyroscope" in events:
        acc, gyr = events["estAcceleration"], events["estGyroscope"]
        acc_name, gyr_name = "estAcceleration", "estGyroscope"
    else:
        block = _event_with(events, ("acc.x", "acc.y", "acc.z", "gyro.x", "gyro.y", "gyro.z"))
        if block is None:
            raise RecordingError(f"{where}: no IMU (no estAcceleration and estGyroscope events, and no log block "
                                 "with acc.x/y/z and gyro.x/y/z)")
        acc = gyr = events[block]
        acc_name = gyr_name = block
    t_imu = acc["timestamp"]
    accel = STANDARD_GRAVITY * np.stack([_column(acc, "acc." + c if acc is gyr else c, acc_name, where) for c in "xyz"], axis=1)
    g = np.stack([_column(gyr, "gyro." + c if acc is gyr else c, gyr_name, where) for c in "xyz"], axis=1)
    gyro = np.deg2rad(np.stack([np.interp(t_imu, gyr["timestamp"], g[:, k]) for k in range(3)], axis=1))
    range_event, range_time, anchor, reference, ranges = _ranges(events, anchor_ids, where)
    zrange = _event_with(events, ("zrange",))
    if zrange is not None:
        z_time, z, absolute = events[zrange]["timestamp"], _column(events[zrange], "zrange", zrange, where) / 1000.0, True
    elif "estBarometer" in events:
        baro = events["estBarometer"]
        z_time, z, absolute = baro["timestamp"], _column(baro, "asl", "estBarometer", where), False
    else:
        z_time, z, absolute = np.zeros(0), np.zeros(0), False
    truth = None
    if "estPose" in events:
        pose = events["estPose"]
        q = np.stack([_column(pose, c, "estPose", where) for c in ("qw", "qx", "qy", "qz")], axis=1)
        p = np.stack([_column(pose, c, "estPose", where) for c in "xyz"], axis=1)
        norm = np.linalg.norm(q, axis=1)
        bad = ~(np.isfinite(norm) & (np.abs(norm - 1.0) < QUATERNION_TOLERANCE))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise RecordingError(f"{where}: estPose sample {k} (t {pose['timestamp'][k]:.3f} s): the quaternion "
                                 f"{np.round(q[k], 4).tolist()} is not a rotation (norm {norm[k]:.3g}, not 1)")
        truth = (pose["timestamp"], p, q / norm[:, None])
    for event, column, values in ((acc_name, "ax_mps2", accel), (gyr_name, "gx_radps", gyro),
                                  (range_event, "range_m" if reference is None else "diff_m", ranges),
                                  (zrange or "estBarometer", "altitude_m", z),
                                  ("estPose", "x_m", truth[1] if truth is not None else np.zeros((0, 3)))):
        _check_values(where, event, column, np.asarray(values, dtype=np.float64))
    return Recording(t_imu, accel, gyro, np.asarray(z_time, dtype=np.float64), np.asarray(z, dtype=np.float64),
                     range_time, anchor, ranges, np.asarray(anchors, dtype=np.float64), np.asarray(anchor_ids), truth,
                     height_absolute=absolute, range_reference=reference)


def _ranges(events: dict, anchor_ids, where: str):
    """The log's ranges: (event name, time (Nr,) s, range_anchor (Nr,) index B, range_reference
    (Nr,) index A or None for two-way ranges, range (Nr,) m) from ``estDistance`` (id, distance)
    or ``estTDOA`` (idA, idB, distanceDiff = ‖p − p_B‖ − ‖p − p_A‖); RecordingError for an id not
    in the anchors file, or a difference whose two anchors are the same."""
    from uwb_ibe.recording import anchor_indices

    if "estDistance" in events:
        ev = events["estDistance"]
        anchor = anchor_indices(_column(ev, "id", "estDistance", where), anchor_ids, where, "the anchors file")
        return "estDistance", ev["timestamp"], anchor, None, _column(ev, "distance", "estDistance", where)
    ev = events["estTDOA"]
    id_a, id_b = (_column(ev, c, "estTDOA", where) for c in ("idA", "idB"))
    same = np.flatnonzero(id_a == id_b)
    if same.size:
        k = int(same[0])
        raise RecordingError(f"{where}: estTDOA sample {k} (t {ev['timestamp'][k]:.3f} s): idA equals idB "
                             f"({id_a[k]:g}): a difference of an anchor with itself")
    reference = anchor_indices(id_a, anchor_ids, where, "the anchors file")
    anchor = anchor_indices(id_b, anchor_ids, where, "the anchors file")
    return "estTDOA", ev["timestamp"], anchor, reference, _column(ev, "distanceDiff", "estTDOA", where)


def _check_values(where: str, event: str, column: str, values: np.ndarray) -> None:
    """RecordingError naming the first sample of ``event`` whose value is not finite or lies
    outside the bounds of the CSV layout's ``column`` (``uwb_ibe.recording.COLUMN_BOUNDS``, as
    an imported CSV's: a NaN or 1e30 acceleration, a range of 0 or −1 m)."""
    from uwb_ibe.recording import COLUMN_BOUNDS

    if values.size == 0:
        return
    low, high, unit = COLUMN_BOUNDS[column]
    v = values.reshape(len(values), -1)
    ok = np.isfinite(v) & (v >= low) & (v <= high)
    if column == "range_m":
        ok &= v > 0.0
    if not ok.all():
        k = int(np.flatnonzero(~ok.all(axis=1))[0])
        raise RecordingError(f"{where}: {event} sample {k}: {v[k].tolist()} is not finite or lies outside "
                             f"[{low:g}, {high:g}] {unit}")


def read_crazyflie_logs(paths, anchors_csv, tag_offset=(0.0, 0.0, 0.0), salvage: bool = False) -> Recording:
    """A Recording from one or more event-log files (their events merged in time order) and an
    anchors CSV (id,x_m,y_m,z_m); ``tag_offset`` moves the ground truth to the tag; ``salvage``:
    logs cut off keep their whole records (``decode_usdlog``)."""
    from uwb_ibe.recording import _read_table, check_anchor_ids, with_tag_offset, without_repeats

    merged: dict = {}
    for path in paths:
        try:
            data = open(path, "rb").read()
        except OSError as exc:
            raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
        for name, ev in decode_usdlog(data, str(path), salvage=salvage).items():
            dst = merged.setdefault(name, {k: [] for k in ev})
            if set(dst) != set(ev):
                raise RecordingError(f"{path}: event {name} has other variables than in the files before")
            for k, v in ev.items():
                dst[k].append(v)
    events = {}
    for name, ev in merged.items():
        cols = {k: np.concatenate(v) for k, v in ev.items()}
        order = np.argsort(cols["timestamp"], kind="stable")
        events[name] = {k: v[order] for k, v in cols.items()}
    table = _read_table(Path(anchors_csv), layout="anchors.csv")
    rec = recording_from_events(events, table[:, 1:4], check_anchor_ids(table[:, 0], anchors_csv), str(paths[0]))
    return with_tag_offset(without_repeats(rec), tag_offset)

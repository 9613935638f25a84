"""Message types, the envelope and their validation (protocol/README.md is the specification).

Every message is one msgpack map (``uwb_ibe.protocol.codec``)::

    {"version": 1, "type": <str>, "vehicle": <str>, "seq": <int>, "re": <int, optional>, "body": <map>}

``validate(message)`` checks the envelope and the body against the schema of its type and
returns the message; anything that does not fit raises ``ProtocolError(code, reason)`` whose
reason names the offending field. The schemas below are the single source of the field tables in
protocol/README.md (a contract test compares the two).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uwb_ibe.protocol.frameworks import FRAMEWORK_NAMES
from uwb_ibe.protocol.ranging import RANGING_MODES
from uwb_ibe.protocol.limits import (MAX_ANCHORS, MAX_BARO_OFFSET_M, MAX_BARO_SAMPLES, MAX_ESTIMATES, MAX_IMU_SAMPLES,
                             MAX_ITERATION, MAX_LAP_DURATION_S, MAX_MAP_ENTRIES, MAX_N_BASIS, MAX_RANGE_BIAS_M,
                             MAX_RANGES, MAX_STRING, MAX_VARIANCE_M2, MAX_VEHICLE_ID, MAX_WAYPOINTS,
                             MIN_ANCHORS)

#: the bias parametrizations a θ may use: the kinds of uwb_ibe.protocol.bias.KINDS (named here, so that
#: reading and checking messages does not load uwb_ibe.protocol.bias and its numba kernel)
PARAMETRIZATIONS = ("piecewise_linear", "fourier")

__all__ = [
    "PROTOCOL_VERSION", "MESSAGE_TYPES", "ERROR_CODES", "FRAMEWORKS", "ProtocolError", "Field",
    "SCHEMAS", "make_message", "validate", "validate_body", "schema_table", "lap_span",
]

PROTOCOL_VERSION = 1

#: every framework name a hello may carry (the registry, uwb_ibe.protocol.frameworks); a server answers
#: ``unsupported`` for those it does not run
FRAMEWORKS = FRAMEWORK_NAMES

#: error codes and their meaning (the ``code`` of an ``error`` body)
ERROR_CODES = {
    "bad_encoding": "the frame is not one valid msgpack message of the allowed types",
    "bad_envelope": "the envelope lacks a field or has one of the wrong type",
    "version_mismatch": "the envelope's version is not the receiver's PROTOCOL_VERSION",
    "unknown_type": "the message type is not one of the protocol's",
    "unexpected_type": "a message type the receiver does not accept in its role (e.g. a welcome sent to the server)",
    "bad_field": "a body field is missing, of the wrong type or shape, or out of range",
    "too_large": "the frame exceeds the receiver's size limit",
    "no_session": "an iteration_log without the token of a session of its vehicle id (say hello first)",
    "unsupported": "the framework or parametrization asked for is not served",
    "busy": "the server already holds its maximum number of sessions, all of which have learned (a new session is refused)",
    "internal": "the receiver failed while handling a valid message",
    "forbidden": "under CURVE, a vehicle id bound to another key, or a key bound to another vehicle id",
}


class ProtocolError(ValueError):
    """A message that does not fit the protocol. ``code`` is one of ERROR_CODES."""

    def __init__(self, code: str, reason: str):
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason


@dataclass(frozen=True)
class Field:
    """One body field. kind: str | int | float | bool | map | array.

    For arrays: ``dtype`` is "float", "int" or "bool"; ``shape`` a tuple of ints, None (any) or
    symbolic names shared within one body (e.g. ("A", 3) and ("A", "Nb")); ``finite`` requires
    every element finite. ``min`` and ``max`` bound numbers (int/float) or the first dimension of
    arrays (uwb_ibe.protocol.limits); ``bound`` bounds every element of an array, |x| ≤ bound.
    """

    kind: str
    unit: str = "-"
    doc: str = ""
    required: bool = True
    dtype: str | None = None
    shape: tuple | None = None
    finite: bool = False
    min: float | None = None
    choices: tuple | None = None
    max: float | None = None
    bound: float | None = None


def _a(dtype, shape, unit, doc, required=True, finite=False, min=None, max=None, bound=None):
    return Field("array", unit, doc, required, dtype, shape, finite, min, max=max, bound=bound)


def _baro_offset(doc: str, required: bool = True) -> Field:
    return Field("float", "m", doc, required, min=-MAX_BARO_OFFSET_M, max=MAX_BARO_OFFSET_M)


#: rows allowed along each symbolic dimension (uwb_ibe.protocol.limits)
_MAX_ROWS = {"A": MAX_ANCHORS, "W": MAX_WAYPOINTS, "Nb": MAX_N_BASIS, "Ni": MAX_IMU_SAMPLES, "Nr": MAX_RANGES,
             "Ne": MAX_ESTIMATES, "Nz": MAX_BARO_SAMPLES}


_LOG_FIELDS = {
    "session": Field("str", "-", "the welcome's session token (required by the server; lap files omit it)",
                     required=False),
    "iteration": Field("int", "-", "lap index j, from 1", min=1, max=MAX_ITERATION),
    "baro_offset": _baro_offset("barometer offset the vehicle subtracted during this lap"),
    "imu_time": _a("float", ("Ni",), "s", "IMU sample times"),
    "accel": _a("float", ("Ni", 3), "m/s^2", "specific force, body frame"),
    "gyro": _a("float", ("Ni", 3), "rad/s", "body rates"),
    "baro_time": _a("float", ("Nz",), "s", "barometer sample times"),
    "baro_altitude": _a("float", ("Nz",), "m", "barometer altitude, uncorrected"),
    "range_time": _a("float", ("Nr",), "s", "UWB range times"),
    "range_anchor": _a("int", ("Nr",), "-", "anchor index (0-based, < A) of each range"),
    "range": _a("float", ("Nr",), "m", "measured ranges; for a TDOA row the range difference ‖p − p_B‖ − ‖p − p_A‖ "
                "(B its range_anchor, A its range_reference)"),
    "range_reference": _a("int", ("Nr",), "-", "TDOA: the anchor A (0-based, < A) whose distance each range "
                          "difference subtracts; −1 for a two-way range (absent: every range two-way)",
                          required=False),
    "est_time": _a("float", ("Ne",), "s", "onboard estimator step times"),
    "est_position": _a("float", ("Ne", 3), "m", "onboard position estimate, world frame"),
    "est_velocity": _a("float", ("Ne", 3), "m/s", "onboard velocity estimate, world frame"),
    "est_quaternion": _a("float", ("Ne", 4), "-", "onboard attitude (w, x, y, z), body to world"),
    "est_eta": _a("float", ("Ne",), "m", "path variable the controller used"),
    "true_position": _a("float", ("Ne", 3), "m", "ground truth at est_time (simulation, motion capture)", required=False),
    "true_velocity": _a("float", ("Ne", 3), "m/s", "ground truth at est_time", required=False),
    "true_quaternion": _a("float", ("Ne", 4), "-", "ground truth at est_time", required=False),
    "range_los": _a("bool", ("Nr",), "-", "line-of-sight truth of each range (simulation; an import's labels from its ground truth)", required=False),
}

_THETA_FIELDS = {
    "parametrization": Field("str", "-", "bias parametrization", choices=PARAMETRIZATIONS),
    "n_basis": Field("int", "-", "N_b, parameters per anchor and profile", min=1, max=MAX_N_BASIS),
    "theta_mean": _a("float", ("A", "Nb"), "m", "θ_b̄ per anchor (5-16)", finite=True, bound=MAX_RANGE_BIAS_M),
    "theta_var": _a("float", ("A", "Nb"), "m^2", "θ_σ² per anchor", finite=True, bound=MAX_VARIANCE_M2),
}

#: body schema per message type
SCHEMAS: dict[str, dict[str, Field]] = {
    "hello": {
        "framework": Field("str", "-", "framework the server runs for this vehicle", choices=FRAMEWORKS),
        "setup": Field("str", "-", "scenario name (informational)", required=False),
        "ranging": Field("str", "-", "twr: the laps carry two-way ranges; tdoa: range differences (section 5.3); "
                         "absent: twr", required=False, choices=RANGING_MODES),
        "anchors": _a("float", ("A", 3), "m", "anchor positions, world frame", finite=True,
                      min=MIN_ANCHORS),
        "waypoints": _a("float", ("W", 3), "m", "closed reference path waypoints", finite=True, min=4),
        "parametrization": Field("str", "-", "bias parametrization", choices=PARAMETRIZATIONS),
        "n_basis": Field("int", "-", "N_b per anchor", min=1, max=MAX_N_BASIS),
        "tuning": Field("map", "-", "framework tuning: key → number (the tuning table below)", required=False),
        "resume": Field("str", "-", "the session token of an earlier welcome, to resume that session (absent: a new "
                        "session)", required=False),
    },
    "welcome": {
        "session": Field("str", "-", "session token: sent in every iteration_log and as a re-hello's resume"),
        "framework": Field("str", "-", "framework served", choices=FRAMEWORKS),
        "iteration": Field("int", "-", "last lap index the session has processed (0: new)", min=0,
                           max=MAX_ITERATION),
        "baro_offset": _baro_offset("barometer offset to apply"),
        "parametrization": Field("str", "-", "bias parametrization", required=False, choices=PARAMETRIZATIONS),
        "n_basis": Field("int", "-", "N_b", required=False, min=1, max=MAX_N_BASIS),
        "theta_mean": _a("float", ("A", "Nb"), "m", "resumed θ_b̄, if any", required=False, finite=True,
                         bound=MAX_RANGE_BIAS_M),
        "theta_var": _a("float", ("A", "Nb"), "m^2", "resumed θ_σ², if any", required=False, finite=True,
                        bound=MAX_VARIANCE_M2),
        "variance_floor": Field("float", "m^2", "lower bound of the variance σ²(η) the vehicle evaluates (0 if absent)",
                                required=False, min=0, max=MAX_VARIANCE_M2),
    },
    "iteration_log": _LOG_FIELDS,
    "bias_update": {
        "iteration": Field("int", "-", "lap index j whose log produced this θ(j)", min=1, max=MAX_ITERATION),
        "status": Field("str", "-", "updated: new θ; kept: the previous θ is kept (see reason)", choices=("updated", "kept")),
        "reason": Field("str", "-", "why θ was kept (status kept)", required=False),
        **_THETA_FIELDS,
        "baro_offset": _baro_offset("estimated barometer offset o_bar to apply"),
        "baro_offset_std": Field("float", "m", "std of that estimate: the vehicle applies the offset only when it "
                                 "is better supported than its own (absent: always)", required=False, min=0),
        "variance_floor": Field("float", "m^2", "lower bound of the variance σ²(η) the vehicle evaluates (0 if absent)",
                                required=False, min=0, max=MAX_VARIANCE_M2),
        "diagnostics": Field("map", "-", "per-stage diagnostics (numbers, strings)", required=False),
        "timings": Field("map", "s", "wall time of each offboard stage", required=False),
    },
    "heartbeat": {
        "time": Field("float", "s", "sender's clock (informational)", required=False),
    },
    "error": {
        "code": Field("str", "-", "one of ERROR_CODES", choices=tuple(ERROR_CODES)),
        "reason": Field("str", "-", "human-readable reason naming what is wrong"),
    },
}

MESSAGE_TYPES = tuple(SCHEMAS)

_ENVELOPE = {"version": int, "type": str, "vehicle": str, "seq": int, "body": dict}


def _type_text(f: Field) -> str:
    if f.kind == "array":
        dims = ", ".join(str(d) for d in f.shape) if f.shape else "any"
        return (f"array {f.dtype} ({dims})" + (", finite" if f.finite else "")
                + (f", \\|x\\| ≤ {f.bound:g}" if f.bound is not None else ""))
    text = {"float": "number", "int": "integer", "str": "string", "bool": "boolean", "map": "map"}[f.kind]
    if f.choices:
        text += ": " + " \\| ".join(f.choices)
    return text


def schema_table(mtype: str) -> str:
    """The markdown field table of a message type's body, as protocol/README.md shows it."""
    rows = ["| field | type | unit | required | meaning |", "|---|---|---|---|---|"]
    for name, f in SCHEMAS[mtype].items():
        limit = ""
        if f.kind != "array" and (f.min is not None or f.max is not None):
            limit = " (" + ", ".join(([f"≥ {f.min:g}"] if f.min is not None else [])
                                     + ([f"≤ {f.max:g}"] if f.max is not None else [])) + ")"
        elif f.min is not None:
            limit = f" (≥ {f.min:g} rows)"
        rows.append(f"| `{name}` | {_type_text(f)}{limit} | {f.unit} | {'yes' if f.required else 'no'} | {f.doc} |")
    return "\n".join(rows)


def make_message(mtype: str, vehicle: str, seq: int, body: dict, re: int | None = None) -> dict:
    """An envelope around ``body`` (not validated; call ``validate`` to check it)."""
    msg = {"version": PROTOCOL_VERSION, "type": mtype, "vehicle": vehicle, "seq": int(seq), "body": body}
    if re is not None:
        msg["re"] = int(re)
    return msg


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def validate(msg) -> dict:
    """Check ``msg`` against the envelope and its type's schema; returns it unchanged.

    Raises ProtocolError with code bad_envelope, version_mismatch, unknown_type or bad_field.
    """
    if not isinstance(msg, dict):
        raise ProtocolError("bad_envelope", f"a message is a map, got {type(msg).__name__}")
    for key, typ in _ENVELOPE.items():
        if key not in msg:
            raise ProtocolError("bad_envelope", f"missing envelope field '{key}'")
        value = msg[key]
        if typ is int and not _is_int(value):
            raise ProtocolError("bad_envelope", f"envelope field '{key}' must be an integer, got {type(value).__name__}")
        if typ is not int and not isinstance(value, typ):
            raise ProtocolError("bad_envelope", f"envelope field '{key}' must be a {typ.__name__}, got {type(value).__name__}")
    if "re" in msg and not _is_int(msg["re"]):
        raise ProtocolError("bad_envelope", "envelope field 're' must be an integer")
    extra = set(msg) - set(_ENVELOPE) - {"re"}
    if extra:
        raise ProtocolError("bad_envelope", f"unknown envelope field(s) {sorted(map(repr, extra))}")
    if msg["version"] != PROTOCOL_VERSION:
        raise ProtocolError("version_mismatch", f"protocol version {msg['version']} is not supported (this side speaks {PROTOCOL_VERSION})")
    if msg["type"] not in SCHEMAS:
        raise ProtocolError("unknown_type", f"unknown message type {msg['type']!r} (known: {', '.join(MESSAGE_TYPES)})")
    if not msg["vehicle"] or len(msg["vehicle"]) > MAX_VEHICLE_ID:
        raise ProtocolError("bad_envelope", f"envelope field 'vehicle' must be a non-empty string of at most "
                                            f"{MAX_VEHICLE_ID} characters")
    _validate_body(msg["type"], msg["body"])
    return msg


def validate_body(mtype: str, body: dict) -> None:
    """Check a body against its type's schema (``validate`` without the envelope): a sender's
    check of what it is about to send. ProtocolError bad_field naming the field."""
    _validate_body(mtype, body)


def _validate_body(mtype: str, body: dict) -> None:
    schema = SCHEMAS[mtype]
    extra = set(body) - set(schema)
    if extra:
        raise ProtocolError("bad_field", f"{mtype}: unknown field(s) {sorted(map(repr, extra))}")
    dims: dict[str, int] = {}
    for name, f in schema.items():
        where = f"{mtype}.{name}"
        if name not in body:
            if f.required:
                raise ProtocolError("bad_field", f"{where} is missing")
            continue
        v = body[name]
        if f.kind == "str":
            if not isinstance(v, str):
                raise ProtocolError("bad_field", f"{where} must be a string, got {type(v).__name__}")
            if len(v) > MAX_STRING:
                raise ProtocolError("bad_field", f"{where} must have at most {MAX_STRING} characters, got {len(v)}")
            if f.choices is not None and v not in f.choices:
                raise ProtocolError("bad_field", f"{where} must be one of {', '.join(f.choices)}, got {v!r}")
        elif f.kind == "int":
            if not _is_int(v):
                raise ProtocolError("bad_field", f"{where} must be an integer, got {type(v).__name__}")
            if f.min is not None and v < f.min:
                raise ProtocolError("bad_field", f"{where} must be >= {f.min:g}, got {v}")
            if f.max is not None and v > f.max:
                raise ProtocolError("bad_field", f"{where} must be <= {f.max:g}, got {v}")
        elif f.kind == "float":
            if not (isinstance(v, float) or _is_int(v)):
                raise ProtocolError("bad_field", f"{where} must be a number, got {type(v).__name__}")
            if not math.isfinite(v):
                raise ProtocolError("bad_field", f"{where} must be finite, got {v}")
            if f.min is not None and v < f.min:
                raise ProtocolError("bad_field", f"{where} must be >= {f.min:g}, got {v}")
            if f.max is not None and v > f.max:
                raise ProtocolError("bad_field", f"{where} must be <= {f.max:g}, got {v}")
        elif f.kind == "bool":
            if not isinstance(v, bool):
                raise ProtocolError("bad_field", f"{where} must be a boolean, got {type(v).__name__}")
        elif f.kind == "map":
            if not isinstance(v, dict):
                raise ProtocolError("bad_field", f"{where} must be a map, got {type(v).__name__}")
            if len(v) > MAX_MAP_ENTRIES:
                raise ProtocolError("bad_field", f"{where} must have at most {MAX_MAP_ENTRIES} entries, got {len(v)}")
            for k, item in v.items():
                if not isinstance(k, str) or len(k) > MAX_STRING or (isinstance(item, str) and len(item) > MAX_STRING):
                    raise ProtocolError("bad_field", f"{where}: keys are strings and strings have at most "
                                                     f"{MAX_STRING} characters")
                if not (isinstance(item, (str, bool, float, int)) or item is None):
                    raise ProtocolError("bad_field", f"{where}.{k} must be a number, string or boolean")
        elif f.kind == "array":
            _check_array(where, v, f, dims)
    if mtype == "iteration_log":
        _check_lap_span(body)


_TIME_FIELDS = ("imu_time", "baro_time", "range_time", "est_time")


def lap_span(body: dict) -> float:
    """s, from the first to the last finite time stamp over every time field of an iteration_log
    body (0 without any)."""
    times = [t[np.isfinite(t)] if t.dtype.kind == "f" else t for t in (body[name] for name in _TIME_FIELDS)]
    times = [t for t in times if t.size]
    if not times:
        return 0.0
    return float(max(t.max() for t in times) - min(t.min() for t in times))


def _check_lap_span(body: dict) -> None:
    """MAX_LAP_DURATION_S between the first and the last finite time stamp of an iteration_log."""
    span = lap_span(body)
    if span > MAX_LAP_DURATION_S:
        raise ProtocolError("bad_field", f"iteration_log spans {span:.6g} s from its first to its "
                                         f"last time stamp, more than the limit of {MAX_LAP_DURATION_S:g} s")


_DTYPE_KINDS = {"float": "f", "int": "iu", "bool": "b"}


def _check_array(where, v, f: Field, dims: dict) -> None:
    if not isinstance(v, np.ndarray):
        raise ProtocolError("bad_field", f"{where} must be an array, got {type(v).__name__}")
    if v.dtype.kind not in _DTYPE_KINDS[f.dtype]:
        raise ProtocolError("bad_field", f"{where} must be an array of {f.dtype}, got {v.dtype}")
    if f.shape is not None:
        if v.ndim != len(f.shape):
            raise ProtocolError("bad_field", f"{where} must have {len(f.shape)} dimension(s) {f.shape}, got shape {v.shape}")
        for axis, (want, got) in enumerate(zip(f.shape, v.shape)):
            if isinstance(want, int) and want != got:
                raise ProtocolError("bad_field", f"{where} must have shape {f.shape}, got {v.shape}")
            if isinstance(want, str):
                if got > _MAX_ROWS.get(want, got):
                    raise ProtocolError("bad_field", f"{where} has {got} along {want!r}, more than the limit of "
                                                     f"{_MAX_ROWS[want]}")
                if want in dims and dims[want] != got:
                    raise ProtocolError("bad_field", f"{where} has {got} along {want!r}, other fields have {dims[want]}")
                dims.setdefault(want, got)
    if f.min is not None and v.shape[0] < f.min:
        raise ProtocolError("bad_field", f"{where} needs at least {f.min:g} rows, got {v.shape[0]}")
    if f.finite and v.dtype.kind == "f" and not np.all(np.isfinite(v)):
        raise ProtocolError("bad_field", f"{where} must be finite everywhere")
    if f.bound is not None and v.size and not float(np.max(np.abs(v))) <= f.bound:
        raise ProtocolError("bad_field", f"{where} must lie within ±{f.bound:g} {f.unit} everywhere, "
                                         f"got {float(np.max(np.abs(v))):.6g}")

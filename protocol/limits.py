"""The protocol's bounds: every count, size and duration a message may carry (protocol/README.md,
section 4 "Limits"; the table there is generated from this module).

A receiver checks them while validating (``uwb_ibe.protocol.messages.validate``), before it allocates
anything that grows with them, and answers ``bad_field`` naming the field and the bound. They
are generous for a quadcopter flying laps of a path in a room — a 120 s lap at 2 kHz IMU and
1 kHz ranges fits — and small enough that no message can make the server allocate more than a
few hundred megabytes or solve for minutes.
"""
from __future__ import annotations

__all__ = ["LIMITS", "MIN_ANCHORS", "MAX_ANCHORS", "MAX_WAYPOINTS", "MAX_N_BASIS", "MAX_LAP_DURATION_S",
           "MAX_IMU_SAMPLES", "MAX_RANGES", "MAX_ESTIMATES", "MAX_BARO_SAMPLES", "MAX_ITERATION",
           "MAX_ITERATION_JUMP", "MAX_MAP_KNOTS", "MAX_STRING", "MAX_MAP_ENTRIES", "MAX_VEHICLE_ID", "MAX_DEPTH",
           "MAX_OBJECTS",
           "MAX_RANGE_BIAS_M", "MAX_VARIANCE_M2", "MAX_BARO_OFFSET_M", "limits_table"]

MIN_ANCHORS = 4                 # anchors in a hello (fewer cannot fix a position)
MAX_ANCHORS = 16                # anchors in a hello
MAX_WAYPOINTS = 1000            # waypoints of the reference path
MAX_N_BASIS = 256               # N_b, basis functions per anchor and profile
MAX_LAP_DURATION_S = 120.0      # s, from the first to the last time stamp of an iteration_log
MAX_IMU_SAMPLES = 2 ** 18       # rows of imu_time/accel/gyro (2 kHz for 120 s)
MAX_RANGES = 2 ** 17            # rows of range_time/range_anchor/range (1 kHz for 120 s)
MAX_ESTIMATES = 2 ** 17         # rows of est_* and true_* (1 kHz for 120 s)
MAX_BARO_SAMPLES = 2 ** 15      # rows of baro_time/baro_altitude (250 Hz for 120 s)
MAX_ITERATION = 10 ** 6         # a lap index
MAX_ITERATION_JUMP = 1000       # laps a session's next iteration_log may skip ahead of its last one
MAX_MAP_KNOTS = 600             # lap duration / knot_spacing: the MAP's B-spline knots on one lap
MAX_STRING = 1024               # characters of a string field (reasons, names)
MAX_MAP_ENTRIES = 256           # entries of a map field (tuning, diagnostics, timings)
MAX_VEHICLE_ID = 128            # characters of an envelope's vehicle id
MAX_DEPTH = 32                  # nesting of maps and arrays in one frame
MAX_OBJECTS = 2 ** 16           # msgpack objects in one frame (an array's binary data counts as one)
MAX_RANGE_BIAS_M = 5.0          # m, |θ_b̄| element of a reply: a range bias beyond it is not a bias
MAX_VARIANCE_M2 = 25.0          # m², |θ_σ²| element and variance_floor of a reply
MAX_BARO_OFFSET_M = 1.0e4       # m, |baro_offset|: a barometer's altitude range

#: name → (value, unit, what it bounds) for the README's table
LIMITS = {
    "MIN_ANCHORS": (MIN_ANCHORS, "-", "fewest anchors in a `hello` (`anchors` rows)"),
    "MAX_ANCHORS": (MAX_ANCHORS, "-", "most anchors in a `hello`; θ has as many rows"),
    "MAX_WAYPOINTS": (MAX_WAYPOINTS, "-", "`waypoints` rows"),
    "MAX_N_BASIS": (MAX_N_BASIS, "-", "`n_basis`, N_b per anchor and profile"),
    "MAX_LAP_DURATION_S": (MAX_LAP_DURATION_S, "s", "an `iteration_log`'s span, first to last finite time stamp "
                           "over all its time arrays"),
    "MAX_IMU_SAMPLES": (MAX_IMU_SAMPLES, "-", "`imu_time`, `accel`, `gyro` rows (Ni)"),
    "MAX_RANGES": (MAX_RANGES, "-", "`range_time`, `range_anchor`, `range`, `range_reference`, `range_los` rows (Nr)"),
    "MAX_ESTIMATES": (MAX_ESTIMATES, "-", "`est_*` and `true_*` rows (Ne)"),
    "MAX_BARO_SAMPLES": (MAX_BARO_SAMPLES, "-", "`baro_time`, `baro_altitude` rows (Nz)"),
    "MAX_ITERATION": (MAX_ITERATION, "-", "a lap index (`iteration`)"),
    "MAX_ITERATION_JUMP": (MAX_ITERATION_JUMP, "-", "how far an `iteration_log` may skip ahead of the last lap its "
                           "session processed (the server answers `bad_field`)"),
    "MAX_MAP_KNOTS": (MAX_MAP_KNOTS, "-", "lap span / `knot_spacing` for the frameworks with a MAP (the server "
                      "answers `bad_field` before solving)"),
    "MAX_STRING": (MAX_STRING, "-", "characters of a string body field"),
    "MAX_MAP_ENTRIES": (MAX_MAP_ENTRIES, "-", "entries of a map body field (`tuning`, `diagnostics`, `timings`)"),
    "MAX_VEHICLE_ID": (MAX_VEHICLE_ID, "-", "characters of the envelope's `vehicle` (non-empty)"),
    "MAX_DEPTH": (MAX_DEPTH, "-", "nesting of maps and arrays in a frame, checked by the decoder before it builds "
                  "anything (`bad_encoding`)"),
    "MAX_OBJECTS": (MAX_OBJECTS, "-", "msgpack objects in a frame (a typed array is one, whatever its length), "
                    "checked by the decoder before it builds anything (`bad_encoding`)"),
    "MAX_RANGE_BIAS_M": (MAX_RANGE_BIAS_M, "m", "\\|element\\| of `theta_mean` (a `welcome`'s, a `bias_update`'s)"),
    "MAX_VARIANCE_M2": (MAX_VARIANCE_M2, "m^2", "\\|element\\| of `theta_var`, and `variance_floor`"),
    "MAX_BARO_OFFSET_M": (MAX_BARO_OFFSET_M, "m", "\\|`baro_offset`\\| of any message"),
}


def limits_table() -> str:
    """The markdown table of LIMITS, as protocol/README.md shows it."""
    rows = ["| limit | value | unit | bounds |", "|---|---|---|---|"]
    for name, (value, unit, doc) in LIMITS.items():
        rows.append(f"| `{name}` | {value:g} | {unit} | {doc} |" if isinstance(value, float) else f"| `{name}` | {value} | {unit} | {doc} |")
    return "\n".join(rows)

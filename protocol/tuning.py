"""Typed tuning of the offboard frameworks: the keys a ``hello`` may set in ``tuning``.

One dataclass per family of frameworks, each key with its type, unit, default, bounds and a doc
line (dataclass field metadata). The registry (``protocol.frameworks``) names each offboard
framework's class; ``parse_tuning`` is the one place a ``hello.tuning`` map is validated, and
protocol/README.md's tuning table is generated from these classes (``tuning_table``).

* ``RlsTuning`` — the RLS filters of every offboard framework (5-10)–(5-18), 5-1-1;
* ``MapTuning`` — adds the vehicle's sensor noise and the spline MAP's settings (6-7)–(6-9);
* ``ClassifierTuning`` — adds the reliable-range classifier (6-2)–(6-6);
* ``RibeThesisTuning`` — chapter 6 as written (``ribe-thesis``): the classifier's keys, with no
  attitude prior and no held-out check by default (the thesis has neither);
* ``RibeTuning`` — adds this project's additions to chapter 6 (temporal vote, MAP refinement,
  Huber loss, learned offsets in the classifier and the MAP, ...), each with a value that turns it off;
* ``IbeTuning`` — adds chapter 5's per-anchor bias trajectories.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from protocol.limits import MAX_VARIANCE_M2

__all__ = ["TuningError", "RlsTuning", "MapTuning", "ClassifierTuning", "RibeThesisTuning", "RibeTuning",
           "IbeTuning", "parse_tuning", "VEHICLE_FILTER_KEYS", "HARDWARE_KEYS", "ABSOLUTE_HEIGHT_OFFSET_STD",
           "tuning_keys", "keys_taken", "tuning_table"]


class TuningError(ValueError):
    """A tuning map that does not fit its class; the message names the key."""


def _key(default, unit: str, doc: str, *, low=None, high=None, low_open=False, zero_ok=False):
    """A tuning key: default, unit, doc line, bounds low ≤ value ≤ high (low < value if low_open;
    0 allowed besides if zero_ok: "0: off" keys whose other values need a floor)."""
    return field(default=default, metadata={"unit": unit, "doc": doc, "low": low, "high": high, "low_open": low_open,
                                            "zero_ok": zero_ok})


def _default(cls, name: str, default):
    """The key ``name`` of ``cls`` (its unit, doc and bounds) with another default: a framework
    whose method lacks what the key adds (e.g. ``ribe-thesis``: no attitude prior)."""
    (f,) = [f for f in fields(cls) if f.name == name]
    return field(default=default, metadata=dict(f.metadata))


@dataclass(frozen=True)
class RlsTuning:
    """The RLS filters of the mean and variance profiles (5-10)–(5-18); defaults of 5-1-1."""

    forgetting: float = _key(0.9, "-", "λ̄, forgetting factor of both RLS filters (5-14)", low=0.0, high=1.0,
                             low_open=True)
    prior_variance: float = _key(0.15 ** 2, "m^2", "θ̄_σ², prior of the variance profile", low=0.0,
                                 high=MAX_VARIANCE_M2)
    n_prior_samples: int = _key(0, "-", "N_sub: ranges per anchor per lap, weight of the prior Π₀⁻¹ = UUᵀ "
                                "(0: counted on the session's first lap)", low=0, high=50_000)
    variance_floor: float = _key(1e-4, "m^2", "lower bound of the variance σ²(η) the vehicle evaluates", low=0.0,
                                 high=MAX_VARIANCE_M2)
    holdout_share: float = _key(0.2, "-", "share of a lap's ranges (in 1 s blocks) held out to check that the new θ "
                                "predicts them better than the last one (0: no check)", low=0.0, high=0.5)


@dataclass(frozen=True)
class MapTuning(RlsTuning):
    """The vehicle's sensor noise and the continuous-time spline MAP (6-7)–(6-9)."""

    accel_std: float = _key(3.4, "m/s^2", "accelerometer noise per IMU sample (appendix C)", low=1e-4, high=100.0)
    gyro_std: float = _key(0.14, "rad/s", "gyroscope noise per IMU sample (appendix C)", low=1e-5, high=10.0)
    uwb_std: float = _key(0.05, "m", "σ_uwb of a line-of-sight range", low=1e-4, high=10.0)
    baro_std: float = _key(0.44, "m", "barometer noise", low=1e-4, high=100.0)
    knot_spacing: float = _key(0.5, "s", "spacing of the MAP's B-spline knots", low=0.05, high=10.0)
    imu_period: float = _key(0.02, "s", "IMU averaging window of the MAP (0: the estimator period)", low=1e-3,
                              high=1.0, zero_ok=True)
    attitude_prior_std: float = _key(0.01, "rad", "weak prior of the MAP's attitude on the onboard estimate",
                                     low=0.0, high=10.0)


@dataclass(frozen=True)
class ClassifierTuning(MapTuning):
    """The reliable-range classifier (6-2)–(6-6): what ``ribe`` and ``ribe-thesis`` share."""

    n_reliable: int = _key(0, "-", "N_rel, ranges kept per subsequence (0: A − 2, 5 of 7 as in 6-1-1)", low=0, high=16)
    max_range_gap: float = _key(1.0, "s", "a longer gap between ranges makes the lap unusable", low=0.0, low_open=True,
                                 high=120.0)


@dataclass(frozen=True)
class RibeThesisTuning(ClassifierTuning):
    """Chapter 6 as written (``ribe-thesis``): the plain classifier, the least-squares MAP (6-9)
    with free antenna offsets started at zero every lap, no attitude prior, no held-out check."""

    holdout_share: float = _default(RlsTuning, "holdout_share", 0.0)
    attitude_prior_std: float = _default(MapTuning, "attitude_prior_std", 0.0)


@dataclass(frozen=True)
class RibeTuning(ClassifierTuning):
    """The additions of ``ribe`` to chapter 6; each key's "off" value is the thesis's method
    (``ribe-thesis`` is ``ribe`` with all of them off)."""

    refine_threshold: float = _key(3.0, "σ_uwb", "drop reliable ranges the MAP contradicts by more than this (0: off)",
                                   low=0.0, high=1000.0)
    vote_window: int = _key(9, "-", "subsequences in the classifier's temporal vote (≤ 1: off)", low=0, high=100)
    vote_threshold: float = _key(0.3, "-", "an anchor excluded in at least this share of them is unreliable there",
                                 low=0.0, high=1.0)
    reclassify_first_lap: int = _key(1, "-", "on the session's first lap, classify again with the MAP's offsets "
                                     "and solve again (0: once, as the thesis)", low=0, high=1)
    offset_prior_std: float = _key(0.02, "m", "prior of the MAP's antenna offsets on the session's learned ones "
                                   "(0: free every lap, as the thesis)", low=0.0, high=10.0)
    min_offset_ranges: int = _key(10, "-", "an anchor's MAP offset is learned only from a lap with this many of its "
                                  "ranges reliable, else its last learned one is kept (first lap: the median of the "
                                  "identified anchors' MAP offsets) (0: every lap's MAP offset)", low=0, high=10_000)
    classifier_offsets: int = _key(1, "-", "classify the ranges less the antenna offsets learned so far "
                                   "(0: the raw ranges, as the thesis)", low=0, high=1)
    motion_compensation: int = _key(1, "-", "the classifier's position moves with the onboard velocity within a "
                                    "subsequence (0: fixed, as the thesis)", low=0, high=1)
    huber_scale: float = _key(2.0, "σ_uwb", "Huber loss of the MAP's reliable ranges beyond this residual "
                              "(0: least squares, as the thesis)", low=0.0, high=1000.0)
    max_map_departure: float = _key(1.0, "m", "a lap whose MAP trajectory departs further from the onboard estimate "
                                    "(95th percentile) is kept", low=0.0, low_open=True, high=1000.0)
    max_translation_std: float = _key(0.1, "m", "a lap whose MAP leaves a common shift of the trajectory less certain "
                                      "than this is kept (ill-conditioned)", low=0.0, low_open=True,
                                      high=1000.0)
    offset_deviation_std: float = _key(0.0, "m", "σ_d: the antenna offsets as a common delay (free) plus per-anchor "
                                       "deviations of this scale (0: free per anchor, as the thesis)", low=0.0,
                                       high=10.0)
    offset_shift_std: float = _key(0.005, "m", "with offset_deviation_std: σ_s, the part of the offsets' deviations "
                                   "that a shift δ of the lap would make (u_a·δ, u_a each anchor's direction to the "
                                   "lap), held to this: the ranges of a small loop cannot tell that part from a "
                                   "shift (0: off)", low=0.0, high=10.0)
    offset_outlier_threshold: float = _key(3.0, "σ_d", "with offset_deviation_std: an anchor whose MAP offset lies "
                                           "further than this from the median anchor's is seen through an obstacle; "
                                           "its reliable ranges off the common offset by more than 2 σ_uwb are "
                                           "dropped and the MAP solved again (0: off)", low=0.0, high=1000.0)
    strict_refine_threshold: float = _key(1.0, "σ_uwb", "with offset_deviation_std: the refinement drops the "
                                          "classifier's reliable ranges the MAP contradicts by more than this instead "
                                          "of refine_threshold, in up to 3 passes (0: off)", low=0.0, high=1000.0)
    baro_offset_prior_std: float = _key(0.0, "m", "prior std of the height sensor's offset about 0: an absolute "
                                        "height sensor (a time-of-flight height above the floor) (0: free, as the "
                                        "thesis's barometer)", low=0.0, high=100.0)


@dataclass(frozen=True)
class IbeTuning(MapTuning):
    """Chapter 5: a bias trajectory b_a(t) per anchor in the MAP."""

    bias_control_points: int = _key(6, "-", "N_c, control points of each anchor's bias trajectory (5-1)", low=4,
                                   high=64)
    bias_prior_std: float = _key(0.0, "m", "zero-mean prior of those control points (0: none, as the thesis)", low=0.0,
                                  high=100.0)


def tuning_keys(cls) -> tuple:
    """The key names of a tuning class, in declaration order."""
    return tuple(f.name for f in fields(cls))


def keys_taken(cls, mapping: dict | None) -> dict:
    """The entries of a tuning map that ``cls`` takes (None: a framework without server tuning
    takes them all); for carrying a vehicle's description to another framework."""
    mapping = dict(mapping or {})
    return mapping if cls is None else {k: v for k, v in mapping.items() if k in tuning_keys(cls)}


def _unit(metadata) -> str:
    return "" if metadata["unit"] == "-" else f" {metadata['unit']}"


def _coerce(cls_name: str, f, value):
    where = f"tuning.{f.name}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TuningError(f"{where} must be a number ({f.type}), got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise TuningError(f"{where} must be finite, got {value!r}")
    if f.type == "int":
        if value != int(value):
            raise TuningError(f"{where} must be a whole number, got {value!r}")
        value = int(value)
    else:
        value = float(value)
    m = f.metadata
    low, high = m["low"], m["high"]
    if m["zero_ok"] and value == 0:
        return value
    if low is not None and (value <= low if m["low_open"] else value < low):
        raise TuningError(f"{where} must be {'0 or ' if m['zero_ok'] else ''}{'>' if m['low_open'] else '>='} "
                          f"{low:g}{_unit(m)}, got {value!r}")
    if high is not None and value > high:
        raise TuningError(f"{where} must be <= {high:g}{_unit(m)}, got {value!r}")
    return value


#: keys of a ``hello.tuning`` that describe the vehicle's own filter (its gyroscope-bias state,
#: onboard/estimator.py): no server framework takes them, every one accepts and ignores them (a
#: recording's hello carries them so that a replay flies the filter that flew)
VEHICLE_FILTER_KEYS = ("gyro_bias_std", "gyro_bias_walk")

#: keys of a ``hello.tuning`` that describe the hardware — the anchors' antenna offsets
#: (``offset_deviation_std``) and an absolute height sensor (``baro_offset_prior_std``) — rather
#: than a method: the frameworks that use them take them (``RibeTuning``), every other one accepts
#: and ignores them, so that one vehicle profile serves every framework
HARDWARE_KEYS = ("offset_deviation_std", "baro_offset_prior_std")

#: m, the ``baro_offset_prior_std`` of an absolute height sensor: its mounting height on the body,
#: known to a couple of centimetres
ABSOLUTE_HEIGHT_OFFSET_STD = 0.02


def parse_tuning(cls, mapping: dict | None):
    """A ``cls`` instance from a ``hello.tuning`` map (absent keys take their defaults; the
    vehicle's VEHICLE_FILTER_KEYS, and the HARDWARE_KEYS ``cls`` does not take, are ignored).

    Raises TuningError naming the key for an unknown key, a value of the wrong type (a boolean or
    a string for a number, a fraction for a whole number), a non-finite value or one out of bounds.
    """
    mapping = mapping or {}
    if not isinstance(mapping, dict):
        raise TuningError(f"tuning must be a map, got {type(mapping).__name__}")
    known = {f.name: f for f in fields(cls)}
    mapping = {k: v for k, v in mapping.items()
               if k not in VEHICLE_FILTER_KEYS and not (k in HARDWARE_KEYS and k not in known)}
    unknown = [str(k) for k in mapping if k not in known]
    if unknown:
        raise TuningError(f"tuning key(s) {', '.join(sorted(unknown))} are not taken by this framework "
                          f"(it takes: {', '.join(known)})")
    return cls(**{k: _coerce(cls.__name__, known[k], v) for k, v in mapping.items()})


def _bounds(f) -> str:
    m = f.metadata
    parts = []
    if m["low"] is not None:
        parts.append(f"{'0 or ' if m['zero_ok'] else ''}{'>' if m['low_open'] else '≥'} {m['low']:g}")
    if m["high"] is not None:
        parts.append(f"≤ {m['high']:g}")
    return ", ".join(parts) or "-"


def tuning_table(framework_tuning: dict) -> str:
    """The markdown table of every tuning key, given {framework name: tuning class}: key, type,
    unit, default, bounds, the frameworks that take it, meaning."""
    takers: dict[str, list] = {}
    order: dict[str, object] = {}
    defaults: dict[str, dict] = {}
    for name, cls in framework_tuning.items():
        for f in fields(cls):
            takers.setdefault(f.name, []).append(name)
            order.setdefault(f.name, f)
            defaults.setdefault(f.name, {})[name] = f.default
    rows = ["| key | type | unit | default | bounds | frameworks | meaning |", "|---|---|---|---|---|---|---|"]
    for key, f in order.items():
        kind = "integer" if f.type == "int" else "number"
        # a key whose default differs between frameworks (ribe-thesis: no attitude prior): the most
        # common default, then each framework that has another
        values = list(defaults[key].values())
        common = max(values, key=values.count)
        other = "".join(f"; {fw}: {d:g}" for fw, d in defaults[key].items() if d != common)
        rows.append(f"| `{key}` | {kind} | {f.metadata['unit']} | {common:g}{other} | {_bounds(f)} | "
                    f"{', '.join(takers[key])} | {f.metadata['doc']} |")
    return "\n".join(rows)

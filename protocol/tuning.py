"""Typed tuning of the offboard frameworks: the keys a ``hello`` may set in ``tuning``.

One dataclass per family of frameworks, each key declared once with its type, unit, default,
bounds and a doc line (``uwb_ibe.protocol.spec.setting``: every instance is checked against it, however
it is built). The registry (``uwb_ibe.protocol.frameworks``) names each offboard framework's class;
``parse_tuning`` reads a ``hello.tuning`` map into one, and protocol/README.md's tuning table is
generated from these classes (``tuning_table``).

* ``RlsTuning`` — the RLS filters of every offboard framework (5-10)–(5-18), 5-1-1;
* ``MapTuning`` — adds the vehicle's sensor noise and the spline MAP's settings (6-7)–(6-9);
* ``ClassifierTuning`` — adds the reliable-range classifier (6-2)–(6-6);
* ``RibeTuning`` — adds this project's additions to chapter 6 (temporal vote, MAP refinement,
  Huber loss, learned offsets in the classifier and the MAP, ...); each addition's keys declare
  the value that turns it off (``off``), which is the thesis's method;
* ``RibeThesisTuning`` — chapter 6 as written (``ribe-thesis``): ``RibeTuning`` with every key's
  ``off`` value, derived from it; the keys ``RibeTuning`` adds to ``ClassifierTuning`` are fixed
  there (a hello cannot set them);
* ``IbeTuning`` — adds chapter 5's per-anchor bias trajectories.

The vehicle's sensor noise (``accel_std``, ``gyro_std``, ``uwb_std``, ``baro_std``) and its
gyro-bias state (``VEHICLE_FILTER_KEYS``) are declared here once (``vehicle_setting``) and are
also the onboard estimator's settings of the same names (``uwb_ibe.onboard.estimator.EstimatorConfig``):
one name and one set of bounds per quantity, wherever it is given.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import NamedTuple

from uwb_ibe.protocol.limits import MAX_VARIANCE_M2
from uwb_ibe.protocol.spec import SettingError, bounds_text, check, check_value, setting

__all__ = ["TuningError", "RlsTuning", "MapTuning", "ClassifierTuning", "RibeThesisTuning", "RibeTuning",
           "IbeTuning", "parse_tuning", "VEHICLE_FILTER_KEYS", "SENSOR_NOISE_KEYS", "VEHICLE_TUNING_KEYS",
           "HARDWARE_KEYS", "ABSOLUTE_HEIGHT_OFFSET_STD", "vehicle_setting", "Addition", "RIBE_ADDITIONS",
           "HARDWARE_ADDITIONS",
           "addition_off", "off_values", "tuning_keys", "keys_taken", "tuning_table"]


class TuningError(ValueError):
    """A tuning map that does not fit its class; the message names the key."""


_key = setting


class Addition(NamedTuple):
    """One addition of ``ribe`` to chapter 6: its name and what it does (one line, the results
    page's); its keys name it (``addition``) beside their ``off`` value."""

    label: str
    text: str


VOTE = Addition("vote", "temporal vote: a range stays reliable only if its anchor was excluded in < 30 % of the 9 "
                "nearest subsequences")
REFINEMENT = Addition("refinement", "reliable ranges the MAP contradicts by > 3 σ_uwb dropped, the MAP solved again")
RECLASSIFICATION = Addition("reclassification", "first lap: classified again with its MAP's offsets and barometer "
                            "offset, solved again")
CLASSIFIER_OFFSETS = Addition("classifier offsets", "the classifier tests the ranges less the antenna offsets "
                              "learned so far")
MOTION_COMPENSATION = Addition("motion compensation", "the classifier's position moves with the onboard velocity "
                               "within a subsequence")
OFFSET_PRIOR = Addition("offset prior", "the MAP's antenna offsets held (std 2 cm) near the learned ones, started "
                        "from them")
IDENTIFIED_OFFSETS = Addition("identified offsets", "an anchor's offset learned only from a lap with ≥ 10 of its "
                              "ranges reliable")
HUBER = Addition("Huber loss", "the MAP's reliable ranges under a Huber loss (2 σ_uwb) after a least-squares start")
ATTITUDE_PRIOR = Addition("attitude prior", "the MAP's attitude held (0.01 rad) near the onboard estimate")
HOLDOUT = Addition("held-out check", "a θ that predicts 20 % held-out ranges worse than the current one is not "
                   "pushed")
MAP_CHECKS = Addition("MAP checks", "a lap whose MAP departs > 1 m from the onboard estimate or leaves a shift "
                      "> 0.1 m std is kept")

SHIFT_GAUGE = Addition("shift gauge", "anchors of one kind: the part of the offsets' deviations that a shift of "
                      "the lap would make held to 5 mm")
OUTLIER_ANCHORS = Addition("outlier anchors", "anchors of one kind: an anchor whose offset leaves the common delay "
                           "by > 3 σ_d loses the ranges that delay does not explain")
DELAY_SEARCH = Addition("delay search", "anchors of one kind, first lap: classified less the common delay "
                        "(±0.6 m) under which most ranges are consistent")
STRICT_REFINEMENT = Addition("strict refinement", "anchors of one kind: the refinement at 1 σ_uwb, in up to 3 "
                             "passes")

#: the additions of ``ribe`` to chapter 6, in the order the results page lists them
RIBE_ADDITIONS = (VOTE, REFINEMENT, RECLASSIFICATION, CLASSIFIER_OFFSETS, MOTION_COMPENSATION, OFFSET_PRIOR,
                  IDENTIFIED_OFFSETS, HUBER, ATTITUDE_PRIOR, HOLDOUT, MAP_CHECKS)
#: the additions that act only where the anchors are of one kind (``offset_deviation_std`` > 0,
#: a hardware key): the results page measures them where the hardware has that
HARDWARE_ADDITIONS = (DELAY_SEARCH, SHIFT_GAUGE, OUTLIER_ANCHORS, STRICT_REFINEMENT)

#: the vehicle's own settings a hello's tuning carries: its sensor noise (the offboard MAP's and
#: classifier's too) and its gyro-bias state (onboard only), each declared once
_VEHICLE = {
    "accel_std": dict(default=3.4, unit="m/s^2", doc="accelerometer noise per IMU sample (appendix C)", low=1e-4,
                      high=100.0),
    "gyro_std": dict(default=0.14, unit="rad/s", doc="gyroscope noise per IMU sample (appendix C)", low=1e-5,
                     high=10.0),
    "uwb_std": dict(default=0.05, unit="m", doc="σ_uwb of a line-of-sight range", low=1e-4, high=10.0),
    "baro_std": dict(default=0.44, unit="m", doc="barometer noise", low=1e-4, high=100.0),
    "gyro_bias_std": dict(default=0.0, unit="rad/s", doc="prior std of the onboard estimator's gyroscope-bias state "
                          "on each axis (0 with gyro_bias_walk 0: no such state)", low=0.0),
    "gyro_bias_walk": dict(default=0.0, unit="rad/s/√s", doc="random walk of that bias", low=0.0),
}

#: the vehicle's sensor noise: keys of the offboard MAP (MapTuning) and of the onboard estimator
SENSOR_NOISE_KEYS = ("accel_std", "gyro_std", "uwb_std", "baro_std")

#: keys of a ``hello.tuning`` that describe the vehicle's own filter (its gyroscope-bias state,
#: onboard/estimator.py): no server framework takes them, every one accepts and ignores them (a
#: recording's hello carries them so that a replay flies the filter that flew)
VEHICLE_FILTER_KEYS = ("gyro_bias_std", "gyro_bias_walk")

#: the keys of a ``hello.tuning`` that are the onboard estimator's settings of the same names
VEHICLE_TUNING_KEYS = SENSOR_NOISE_KEYS + VEHICLE_FILTER_KEYS


def vehicle_setting(name: str):
    """The declaration (a ``uwb_ibe.protocol.spec.setting`` field) of the vehicle's setting ``name``
    (VEHICLE_TUNING_KEYS), for each class that has it."""
    return setting(**_VEHICLE[name])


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
                                "predicts them better than the last one (0: no check)", low=0.0, high=0.5,
                                off=0.0, addition=HOLDOUT)

    def __post_init__(self):
        check(self)


@dataclass(frozen=True)
class MapTuning(RlsTuning):
    """The vehicle's sensor noise and the continuous-time spline MAP (6-7)–(6-9)."""

    accel_std: float = vehicle_setting("accel_std")
    gyro_std: float = vehicle_setting("gyro_std")
    uwb_std: float = vehicle_setting("uwb_std")
    baro_std: float = vehicle_setting("baro_std")
    knot_spacing: float = _key(0.5, "s", "spacing of the MAP's B-spline knots", low=0.05, high=10.0)
    imu_period: float = _key(0.02, "s", "IMU averaging window of the MAP (0: the estimator period)", low=1e-3,
                              high=1.0, zero_ok=True)
    attitude_prior_std: float = _key(0.01, "rad", "weak prior of the MAP's attitude on the onboard estimate",
                                     low=0.0, high=10.0, off=0.0, addition=ATTITUDE_PRIOR)


@dataclass(frozen=True)
class ClassifierTuning(MapTuning):
    """The reliable-range classifier (6-2)–(6-6): what ``ribe`` and ``ribe-thesis`` share."""

    n_reliable: int = _key(0, "-", "N_rel, ranges kept per subsequence (0: A − 2, 5 of 7 as in 6-1-1)", low=0, high=16)
    max_range_gap: float = _key(1.0, "s", "a longer gap between ranges makes the lap unusable", low=0.0, low_open=True,
                                 high=120.0)


@dataclass(frozen=True)
class RibeTuning(ClassifierTuning):
    """The additions of ``ribe`` to chapter 6; each addition's keys declare the value that turns
    it off (``off``: the thesis's method; ``ribe-thesis`` is ``ribe`` with all of them off), and
    the hardware's keys (HARDWARE_KEYS) theirs (the thesis's free offsets and barometer)."""

    refine_threshold: float = _key(3.0, "σ_uwb", "drop reliable ranges the MAP contradicts by more than this (0: off)",
                                   low=0.0, high=1000.0, off=0.0, addition=REFINEMENT)
    vote_window: int = _key(9, "-", "subsequences in the classifier's temporal vote (≤ 1: off)", low=0, high=100,
                            off=0, addition=VOTE)
    vote_threshold: float = _key(0.3, "-", "an anchor excluded in at least this share of them is unreliable there",
                                 low=0.0, high=1.0)
    reclassify_first_lap: int = _key(1, "-", "on the session's first lap, classify again with the MAP's offsets "
                                     "and solve again (0: once, as the thesis)", low=0, high=1, off=0,
                                     addition=RECLASSIFICATION)
    offset_prior_std: float = _key(0.02, "m", "prior of the MAP's antenna offsets on the session's learned ones "
                                   "(0: free every lap, as the thesis)", low=0.0, high=10.0, off=0.0,
                                   addition=OFFSET_PRIOR)
    min_offset_ranges: int = _key(10, "-", "an anchor's MAP offset is learned only from a lap with this many of its "
                                  "ranges reliable, else its last learned one is kept (first lap: the median of the "
                                  "identified anchors' MAP offsets) (0: every lap's MAP offset)", low=0, high=10_000,
                                  off=0, addition=IDENTIFIED_OFFSETS)
    classifier_offsets: int = _key(1, "-", "classify the ranges less the antenna offsets learned so far "
                                   "(0: the raw ranges, as the thesis)", low=0, high=1, off=0,
                                   addition=CLASSIFIER_OFFSETS)
    motion_compensation: int = _key(1, "-", "the classifier's position moves with the onboard velocity within a "
                                    "subsequence (0: fixed, as the thesis)", low=0, high=1, off=0,
                                    addition=MOTION_COMPENSATION)
    huber_scale: float = _key(2.0, "σ_uwb", "Huber loss of the MAP's reliable ranges beyond this residual "
                              "(0: least squares, as the thesis)", low=0.0, high=1000.0, off=0.0, addition=HUBER)
    max_map_departure: float = _key(1.0, "m", "a lap whose MAP trajectory departs further from the onboard estimate "
                                    "(95th percentile) is kept (0: no check, as the thesis)", low=0.0, high=1000.0,
                                    off=0.0, addition=MAP_CHECKS)
    max_translation_std: float = _key(0.1, "m", "a lap whose MAP leaves a common shift of the trajectory less certain "
                                      "than this is kept (ill-conditioned) (0: no check, as the thesis)", low=0.0,
                                      high=1000.0, off=0.0, addition=MAP_CHECKS)
    offset_deviation_std: float = _key(0.0, "m", "σ_d: the antenna offsets as a common delay (free) plus per-anchor "
                                       "deviations of this scale (0: free per anchor, as the thesis)", low=0.0,
                                       high=10.0, off=0.0)
    offset_shift_std: float = _key(0.005, "m", "with offset_deviation_std: σ_s, the part of the offsets' deviations "
                                   "that a shift δ of the lap would make (u_a·δ, u_a each anchor's direction to the "
                                   "lap), held to this: the ranges of a small loop cannot tell that part from a "
                                   "shift (0: off)", low=0.0, high=10.0, off=0.0,
                                   addition=SHIFT_GAUGE)
    offset_outlier_threshold: float = _key(3.0, "σ_d", "with offset_deviation_std: an anchor whose MAP offset lies "
                                           "further than this from the median anchor's is seen through an obstacle; "
                                           "its reliable ranges off the common offset by more than 2 σ_uwb are "
                                           "dropped and the MAP solved again (0: off)", low=0.0, high=1000.0,
                                           off=0.0, addition=OUTLIER_ANCHORS)
    strict_refine_threshold: float = _key(1.0, "σ_uwb", "with offset_deviation_std: the refinement drops the "
                                          "classifier's reliable ranges the MAP contradicts by more than this instead "
                                          "of refine_threshold, in up to 3 passes (0: off)", low=0.0, high=1000.0,
                                          off=0.0, addition=STRICT_REFINEMENT)
    delay_search: float = _key(0.6, "m", "with offset_deviation_std, on the session's first lap: the classifier "
                               "tests the ranges less the common delay within ±this (5 cm steps) under which most "
                               "are consistent (0: the raw ranges)", low=0.0, high=5.0, off=0.0,
                               addition=DELAY_SEARCH)
    baro_offset_prior_std: float = _key(0.0, "m", "prior std of the height sensor's offset about 0: an absolute "
                                        "height sensor (a time-of-flight height above the floor) (0: free, as the "
                                        "thesis's barometer)", low=0.0, high=100.0, off=0.0)


def _with_additions_off(name: str, doc: str, cls, taken_from):
    """The tuning class ``name``: ``cls`` with each key that declares an ``off`` value defaulting
    to it, and the keys ``cls`` adds to ``taken_from`` fixed (``fixed``: not taken from a hello)."""
    taken = {f.name for f in fields(taken_from)}
    namespace = {"__doc__": doc, "__module__": __name__, "__qualname__": name, "__annotations__": {}}
    for f in fields(cls):
        if "off" in f.metadata or f.name not in taken:
            namespace["__annotations__"][f.name] = f.type
            namespace[f.name] = field(default=f.metadata.get("off", f.default),
                                      metadata={**f.metadata, "fixed": f.name not in taken})
    return dataclass(frozen=True)(type(name, (cls,), namespace))


RibeThesisTuning = _with_additions_off(
    "RibeThesisTuning", """Chapter 6 as written (``ribe-thesis``): the plain classifier, the least-squares MAP (6-9)
    with free antenna offsets started at zero every lap, no attitude prior, no held-out check —
    ``RibeTuning`` with every addition off; a hello sets only ``ClassifierTuning``'s keys.""",
    RibeTuning, ClassifierTuning)


@dataclass(frozen=True)
class IbeTuning(MapTuning):
    """Chapter 5: a bias trajectory b_a(t) per anchor in the MAP."""

    bias_control_points: int = _key(6, "-", "N_c, control points of each anchor's bias trajectory (5-1)", low=4,
                                   high=64)
    bias_prior_std: float = _key(0.0, "m", "zero-mean prior of those control points (0: none, as the thesis)", low=0.0,
                                  high=100.0)


def addition_off(addition: Addition, cls=RibeTuning) -> tuple:
    """((key, off value), ...) of the keys of ``cls`` that make ``addition``: the tuning that turns it off."""
    return tuple((f.name, f.metadata["off"]) for f in fields(cls) if f.metadata.get("addition") == addition)


def off_values(cls=RibeTuning) -> dict:
    """{key: off value} of every key of ``cls`` that declares one (each addition's and the
    hardware's): the tuning that makes ``ribe`` the thesis's method."""
    return {f.name: f.metadata["off"] for f in fields(cls) if "off" in f.metadata}


def _taken(cls) -> tuple:
    """The fields of a tuning class that a hello may set (all but the ``fixed`` ones)."""
    return tuple(f for f in fields(cls) if not f.metadata.get("fixed"))


def tuning_keys(cls) -> tuple:
    """The key names a hello may set for a tuning class, in declaration order."""
    return tuple(f.name for f in _taken(cls))


def keys_taken(cls, mapping: dict | None) -> dict:
    """The entries of a tuning map that ``cls`` takes (None: a framework without server tuning
    takes them all); for carrying a vehicle's description to another framework."""
    mapping = dict(mapping or {})
    return mapping if cls is None else {k: v for k, v in mapping.items() if k in tuning_keys(cls)}


#: keys of a ``hello.tuning`` that describe the hardware — the anchors' antenna offsets
#: (``offset_deviation_std``) and an absolute height sensor (``baro_offset_prior_std``) — rather
#: than a method: the frameworks that use them take them (``RibeTuning``), every other one accepts
#: and ignores them, so that one vehicle profile serves every framework
HARDWARE_KEYS = ("offset_deviation_std", "baro_offset_prior_std")

#: m, the ``baro_offset_prior_std`` of an absolute height sensor: its mounting height on the body,
#: known to a couple of centimetres
ABSOLUTE_HEIGHT_OFFSET_STD = 0.02


@dataclass(frozen=True)
class _VehicleFilter:
    """The vehicle's own filter keys (VEHICLE_FILTER_KEYS), for checking them where they are ignored."""

    gyro_bias_std: float = vehicle_setting("gyro_bias_std")
    gyro_bias_walk: float = vehicle_setting("gyro_bias_walk")


def _ignored_keys() -> dict:
    """{key: declaration} of the keys every framework accepts, taking them or not."""
    return {f.name: f for f in (*fields(_VehicleFilter), *fields(RibeTuning)) if f.name in (*VEHICLE_FILTER_KEYS,
                                                                                            *HARDWARE_KEYS)}


def parse_tuning(cls, mapping: dict | None):
    """A ``cls`` instance from a ``hello.tuning`` map (absent keys take their defaults; the
    vehicle's VEHICLE_FILTER_KEYS, and the HARDWARE_KEYS ``cls`` does not take, are checked
    against their declarations and ignored).

    Raises TuningError naming the key for an unknown key, a value of the wrong type (a boolean or
    a string for a number, a fraction for a whole number), a non-finite value or one out of bounds
    (the keys' declarations, ``uwb_ibe.protocol.spec.check``).
    """
    mapping = mapping or {}
    if not isinstance(mapping, dict):
        raise TuningError(f"tuning must be a map, got {type(mapping).__name__}")
    known = tuning_keys(cls)
    ignored = {k: f for k, f in _ignored_keys().items() if k not in known}
    try:
        for k in ignored.keys() & mapping.keys():
            check_value(ignored[k], mapping[k])
    except SettingError as exc:
        raise TuningError(f"tuning.{exc}") from None
    mapping = {k: v for k, v in mapping.items() if k not in ignored}
    unknown = [str(k) for k in mapping if k not in known]
    if unknown:
        raise TuningError(f"tuning key(s) {', '.join(sorted(unknown))} are not taken by this framework "
                          f"(it takes: {', '.join(known)})")
    try:
        return cls(**mapping)
    except SettingError as exc:
        raise TuningError(f"tuning.{exc}") from None


def tuning_table(framework_tuning: dict) -> str:
    """The markdown table of every tuning key, given {framework name: tuning class}: key, type,
    unit, default, bounds, the frameworks that take it, meaning."""
    takers: dict[str, list] = {}
    order: dict[str, object] = {}
    defaults: dict[str, dict] = {}
    for name, cls in framework_tuning.items():
        for f in _taken(cls):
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
        rows.append(f"| `{key}` | {kind} | {f.metadata['unit']} | {common:g}{other} | {bounds_text(f)} | "
                    f"{', '.join(takers[key])} | {f.metadata['doc']} |")
    return "\n".join(rows)

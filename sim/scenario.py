"""Scenario files: anchors, reference path, obstacles, bias mode, sensor and vehicle settings.

A scenario is a TOML file (format in ``sim/README.md``). The shipped ones
live in ``sim/scenarios/<name>.toml`` and are loaded by name (``load_scenario("A")``); any other
file is loaded by path. Parsing validates every field and raises :class:`ScenarioError` with a
one-line message naming the file and the offending field; unknown keys are errors too, so a
typo never silently falls back to a default. The ``Scenario`` it returns, with its
``Obstacles`` and ``ObstacleChange``, is defined in ``uwb_ibe.sim.scenario_model``.

Units are SI throughout: metres, seconds, hertz, radians. Arrays are float64 and read-only.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10 with the tomli backport
    import tomli as tomllib  # type: ignore[no-redef]

from uwb_ibe.protocol.limits import MAX_ANCHORS as LIMIT_MAX_ANCHORS
from uwb_ibe.protocol.limits import MAX_LAP_DURATION_S as LIMIT_MAX_LAP_DURATION_S
from uwb_ibe.protocol.limits import MAX_WAYPOINTS as LIMIT_MAX_WAYPOINTS
from uwb_ibe.protocol.limits import MAX_RANGE_BIAS_M
from uwb_ibe.protocol.spec import SettingError, check_value, settings_of
from uwb_ibe.protocol.tuning import SENSOR_NOISE_KEYS, MapTuning
from uwb_ibe.sim.scenario_model import BIAS_MODES, ObstacleChange, Obstacles, Scenario
from uwb_ibe.sim.settings import ImuErrorConfig, SensorConfig, UwbErrorConfig, VehicleConfig

__all__ = [
    "MIN_ANCHORS",
    "MIN_WAYPOINTS",
    "MAX_ANCHORS",
    "MAX_WAYPOINTS",
    "MAX_COORDINATE_M",
    "ScenarioError",
    "SensorConfig",
    "UwbErrorConfig",
    "ImuErrorConfig",
    "VehicleConfig",
    "REALISTIC_KEYS",
    "Obstacles",
    "Scenario",
    "load_scenario",
    "parse_scenario",
    "shipped_scenarios",
    "scenarios_dir",
]

MIN_ANCHORS = 4
MIN_WAYPOINTS = 4
#: Bounds a scenario must keep so that the flight it describes can be flown and sent (sim/README.md,
#: "Scenario bounds"): the protocol's anchor and waypoint counts and lap duration
#: (uwb_ibe.protocol.limits); every coordinate within the arena, which the vehicle runner leaves as
#: diverged at 100 m from the origin; sensor rates the simulator steps (the IMU a whole multiple
#: of the 200 Hz control rate, at most one range and one barometer sample per control step:
#: ``uwb_ibe.sim.settings``); noise the vehicle's estimator can assume (its floor: uwb_ibe.protocol.tuning).
MAX_ANCHORS = LIMIT_MAX_ANCHORS
MAX_WAYPOINTS = LIMIT_MAX_WAYPOINTS
MAX_COORDINATE_M = 50.0
MIN_LAP_DURATION_S = 2.0
MAX_LAP_DURATION_S = LIMIT_MAX_LAP_DURATION_S


class ScenarioError(ValueError):
    """A scenario file that cannot be read or does not validate; the message is one line."""


_CHANGE_KEYS = ("after_lap", "obstacle", "move_by")

#: every realistic-model key per scenario table (its declaration: name, unit, doc), for the
#: documentation check
REALISTIC_KEYS = {"sensors.uwb": settings_of(UwbErrorConfig), "sensors.imu": settings_of(ImuErrorConfig)}


# ----------------------------------------------------------------------------------------------
# Validation helpers. Every error goes through _Ctx.fail so that messages share one format.


def _render(value: Any) -> str:
    """TOML-like rendering: booleans as true/false, lists element-wise, tables as "a table"."""
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_render(v) for v in value) + "]"
    return repr(value)


def _show(value: Any) -> str:
    """A short one-line rendering of a TOML value for error messages."""
    text = " ".join(_render(value).split())
    return text if len(text) <= 80 else text[:77] + "..."


class _Ctx:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, message: str) -> NoReturn:
        text = " ".join(f"scenario '{self.source}': {message}".split())
        raise ScenarioError(text)

    # -- structure ---------------------------------------------------------------------------
    def table(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            self.fail(f"{where} must be a table, got {_show(value)}")
        return value

    def keys(self, table: dict, allowed: tuple[str, ...], prefix: str) -> None:
        for key in table:
            if key not in allowed:
                self.fail(f"unknown key '{prefix}{key}' (allowed here: {', '.join(allowed)})")

    def get(self, table: dict, key: str, prefix: str, default: Any = None, *, required: bool = False) -> Any:
        if key in table:
            return table[key]
        if required:
            self.fail(f"missing field '{prefix}{key}'")
        return default

    # -- values ------------------------------------------------------------------------------
    def number(self, value: Any, where: str, *, positive: bool = False, nonnegative: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(f"{where} must be a number, got {_show(value)}")
        try:
            x = float(value)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            self.fail(f"{where} must be a finite number, got {_show(value)}")
        if positive and not x > 0.0:
            self.fail(f"{where} must be > 0, got {_show(value)}")
        if nonnegative and not x >= 0.0:
            self.fail(f"{where} must be >= 0, got {_show(value)}")
        return x

    def vec3(self, value: Any, where: str) -> list[float]:
        if (
            not isinstance(value, list)
            or len(value) != 3
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
        ):
            self.fail(f"{where} must be a list of 3 numbers, got {_show(value)}")
        return [self.number(v, f"{where}[{k}]") for k, v in enumerate(value)]

    def bias(self, value: Any, where: str) -> float:
        """A range bias or offset, m: a number within ±MAX_RANGE_BIAS_M (the protocol's bound on
        a bias: beyond it a range is no longer one)."""
        x = self.number(value, where)
        if abs(x) > MAX_RANGE_BIAS_M:
            self.fail(f"{where} = {_show(value)} m is beyond ±{MAX_RANGE_BIAS_M:g} m, the protocol's bound on a range bias")
        return x

    def coordinates(self, value: Any, where: str) -> list[float]:
        """A point of the arena: 3 numbers, each within ±MAX_COORDINATE_M."""
        v = self.vec3(value, where)
        if max(abs(x) for x in v) > MAX_COORDINATE_M:
            self.fail(f"{where} = {_show(value)} is outside the arena: every coordinate must be within "
                      f"±{MAX_COORDINATE_M:g} m of the origin (the vehicle counts 100 m out as lost)")
        return v

    def string(self, value: Any, where: str, *, nonempty: bool = False) -> str:
        if not isinstance(value, str):
            self.fail(f"{where} must be a string, got {_show(value)}")
        if nonempty and not value.strip():
            self.fail(f"{where} must not be empty")
        return value

    def boolean(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            self.fail(f"{where} must be true or false, got {_show(value)}")
        return value

    def array_of_tables(self, value: Any, where: str) -> list[dict]:
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(f"{where} must be an array of tables ([[{where}]] sections), got {_show(value)}")
        return value


_TOP_KEYS = ("name", "description", "path", "anchors", "obstacles", "bias", "sensors", "vehicle", "changes")
_PATH_KEYS = ("waypoints", "reference_speed")
_ANCHOR_KEYS = ("position", "antenna_offset")
_OBSTACLE_KEYS = ("name", "min", "max", "bias_per_m", "noise_per_m", "random_per_m", "random_skew", "random_tail")
_BIAS_KEYS = ("mode", "noise")
_SENSOR_TABLES = ("uwb", "imu")


def _parse_path(ctx: _Ctx, doc: dict) -> tuple[np.ndarray, float]:
    path = ctx.table(ctx.get(doc, "path", "", required=True), "path")
    ctx.keys(path, _PATH_KEYS, "path.")
    raw = ctx.get(path, "waypoints", "path.", required=True)
    if not isinstance(raw, list):
        ctx.fail(f"path.waypoints must be a list of points [x, y, z], got {_show(raw)}")
    if len(raw) < MIN_WAYPOINTS:
        ctx.fail(f"path.waypoints needs at least {MIN_WAYPOINTS} points, got {len(raw)}")
    if len(raw) > MAX_WAYPOINTS:
        ctx.fail(f"path.waypoints has {len(raw)} points, more than the protocol's {MAX_WAYPOINTS}")
    waypoints = np.array([ctx.coordinates(p, f"path.waypoints[{i}]") for i, p in enumerate(raw)], dtype=np.float64)
    # The path is closed: a zero-length segment (repeated point, or the first point repeated at
    # the end) has no direction and breaks the spline's arc-length parametrisation.
    n = len(waypoints)
    for i in range(n):
        j = (i + 1) % n
        if np.linalg.norm(waypoints[j] - waypoints[i]) < 1e-9:
            hint = " (the path is closed: do not repeat the first point at the end)" if j == 0 else ""
            ctx.fail(f"path.waypoints[{i}] and path.waypoints[{j}] are the same point{hint}")
    speed = ctx.number(ctx.get(path, "reference_speed", "path.", 1.5), "path.reference_speed", positive=True)
    # the closed polyline's length: the spline through the waypoints is about as long
    length = float(np.linalg.norm(np.roll(waypoints, -1, axis=0) - waypoints, axis=1).sum())
    lap = length / speed
    if not MIN_LAP_DURATION_S <= lap <= MAX_LAP_DURATION_S:
        ctx.fail(f"a lap of the path (about {length:.4g} m at path.reference_speed {speed:g} m/s) would take "
                 f"{lap:.3g} s; it must take {MIN_LAP_DURATION_S:g} to {MAX_LAP_DURATION_S:g} s (a lap's log is "
                 "sent whole, and the protocol bounds its span)")
    return waypoints, speed


def _parse_anchors(ctx: _Ctx, doc: dict) -> tuple[np.ndarray, np.ndarray]:
    anchors = ctx.array_of_tables(ctx.get(doc, "anchors", "", required=True), "anchors")
    if len(anchors) < MIN_ANCHORS:
        ctx.fail(f"needs at least {MIN_ANCHORS} anchors, got {len(anchors)}")
    if len(anchors) > MAX_ANCHORS:
        ctx.fail(f"has {len(anchors)} anchors, more than the protocol's {MAX_ANCHORS}")
    positions, offsets = [], []
    for i, a in enumerate(anchors):
        prefix = f"anchors[{i}]."
        ctx.keys(a, _ANCHOR_KEYS, prefix)
        positions.append(ctx.coordinates(ctx.get(a, "position", prefix, required=True), prefix + "position"))
        offsets.append(ctx.bias(ctx.get(a, "antenna_offset", prefix, 0.0), prefix + "antenna_offset"))
    return np.array(positions, dtype=np.float64), np.array(offsets, dtype=np.float64)


def _parse_obstacles(ctx: _Ctx, doc: dict) -> Obstacles:
    boxes = ctx.array_of_tables(ctx.get(doc, "obstacles", "", []), "obstacles")
    names, lower, upper, bias, noise, random, skew, tail = [], [], [], [], [], [], [], []
    for i, o in enumerate(boxes):
        prefix = f"obstacles[{i}]."
        ctx.keys(o, _OBSTACLE_KEYS, prefix)
        names.append(ctx.string(ctx.get(o, "name", prefix, f"obstacle {i}"), prefix + "name"))
        lo = ctx.vec3(ctx.get(o, "min", prefix, required=True), prefix + "min")
        hi = ctx.vec3(ctx.get(o, "max", prefix, required=True), prefix + "max")
        for k, axis in enumerate("xyz"):
            if not lo[k] < hi[k]:
                ctx.fail(f"{prefix}min must be < {prefix}max on every axis, got {axis}: {lo[k]:g} >= {hi[k]:g}")
        lower.append(lo)
        upper.append(hi)
        bias.append(ctx.number(ctx.get(o, "bias_per_m", prefix, required=True), prefix + "bias_per_m",
                               nonnegative=True))
        noise.append(ctx.number(ctx.get(o, "noise_per_m", prefix, required=True), prefix + "noise_per_m",
                                nonnegative=True))
        random.append(ctx.number(ctx.get(o, "random_per_m", prefix, 0.0), prefix + "random_per_m", nonnegative=True))
        skew.append(ctx.number(ctx.get(o, "random_skew", prefix, 0.0), prefix + "random_skew"))
        tail.append(ctx.number(ctx.get(o, "random_tail", prefix, 0.0), prefix + "random_tail", nonnegative=True))
        if not tail[-1] < 0.5:
            ctx.fail(f"{prefix}random_tail must be < 0.5 (the error's variance is finite below it), got {tail[-1]:g}")
    return Obstacles(
        names=tuple(names),
        lower=np.array(lower, dtype=np.float64).reshape(-1, 3),
        upper=np.array(upper, dtype=np.float64).reshape(-1, 3),
        bias_per_m=np.array(bias, dtype=np.float64),
        noise_per_m=np.array(noise, dtype=np.float64),
        random_per_m=np.array(random, dtype=np.float64),
        random_skew=np.array(skew, dtype=np.float64),
        random_tail=np.array(tail, dtype=np.float64),
    )


def _parse_bias(ctx: _Ctx, doc: dict) -> tuple[str, bool]:
    bias = ctx.table(ctx.get(doc, "bias", "", {}), "bias")
    ctx.keys(bias, _BIAS_KEYS, "bias.")
    mode = ctx.string(ctx.get(bias, "mode", "bias.", "field"), "bias.mode")
    if mode not in BIAS_MODES:
        ctx.fail(f"bias.mode must be one of {', '.join(repr(m) for m in BIAS_MODES)}, got {_show(mode)}")
    noise = ctx.boolean(ctx.get(bias, "noise", "bias.", True), "bias.noise")
    return mode, noise


def _read_settings(ctx: _Ctx, table: dict, cls, prefix: str, extra: tuple = ()) -> dict:
    """The values of ``cls``'s settings given in ``table`` (absent keys take the class's
    defaults), the structured ones (``shape`` "vec3", "range") read here; ``extra``: further keys
    the table may hold (nested tables), left to the caller. The class checks the scalar ones."""
    specs = settings_of(cls)
    ctx.keys(table, tuple(f.name for f in specs) + extra, prefix)
    out = {}
    for f in specs:
        if f.name not in table:
            continue
        where, value, shape = prefix + f.name, table[f.name], f.metadata.get("shape")
        if shape == "vec3":
            v = ctx.vec3(value, where)
            if math.hypot(*v) < 1e-9:
                ctx.fail(f"{where} must not be the zero vector")
            out[f.name] = tuple(x / math.hypot(*v) for x in v)
        elif shape == "range":
            if not isinstance(value, list) or len(value) != 2:
                ctx.fail(f"{where} must be a list of 2 numbers [lo, hi] ({f.metadata['unit']}), got {_show(value)}")
            lo, hi = (ctx.bias(x, f"{where}[{i}]") for i, x in enumerate(value))
            if lo > hi:
                ctx.fail(f"{where} must have lo <= hi, got [{lo:g}, {hi:g}]")
            out[f.name] = (lo, hi)
        else:
            out[f.name] = value
    return out


def _build(ctx: _Ctx, cls, prefix: str, values: dict):
    """``cls(**values)``, a refused setting failing the scenario with its key under ``prefix``."""
    try:
        return cls(**values)
    except SettingError as exc:
        ctx.fail(f"{prefix}{exc}")


#: the scenario's noise that its vehicle's estimator assumes (uwb_ibe.flight.estimator_config_for),
#: paired with the estimator's setting: a scenario file must give one the estimator can assume
_ASSUMED_NOISE = dict(zip(("accel_noise", "gyro_noise", "uwb_noise", "baro_noise"), SENSOR_NOISE_KEYS))


def _parse_sensors(ctx: _Ctx, doc: dict) -> SensorConfig:
    sensors = ctx.table(ctx.get(doc, "sensors", "", {}), "sensors")
    values = _read_settings(ctx, sensors, SensorConfig, "sensors.", _SENSOR_TABLES)
    uwb = _build(ctx, UwbErrorConfig, "sensors.uwb.",
                 _read_settings(ctx, ctx.table(sensors.get("uwb", {}), "sensors.uwb"), UwbErrorConfig, "sensors.uwb."))
    imu = _build(ctx, ImuErrorConfig, "sensors.imu.",
                 _read_settings(ctx, ctx.table(sensors.get("imu", {}), "sensors.imu"), ImuErrorConfig, "sensors.imu."))
    rate = _build(ctx, SensorConfig, "sensors.", values).imu_rate
    for kind in ("accel", "gyro"):
        density = getattr(imu, f"{kind}_noise_density")
        if density is not None:
            if f"{kind}_noise" in sensors:
                ctx.fail(f"give either sensors.{kind}_noise (per sample) or sensors.imu.{kind}_noise_density, not both")
            values[f"{kind}_noise"] = density * math.sqrt(rate)
    config = _build(ctx, SensorConfig, "sensors.", {**values, "uwb": uwb, "imu": imu})
    assumed = {f.name: f for f in settings_of(MapTuning)}
    for key, setting_name in _ASSUMED_NOISE.items():
        try:
            check_value(assumed[setting_name], getattr(config, key))
        except SettingError as exc:
            ctx.fail(f"sensors.{key} is the noise the vehicle's estimator assumes ({setting_name}), which {exc.problem}")
    return config


def _parse_changes(ctx: _Ctx, doc: dict, obstacles: Obstacles) -> tuple:
    changes = ctx.array_of_tables(ctx.get(doc, "changes", "", []), "changes")
    out = []
    for i, c in enumerate(changes):
        prefix = f"changes[{i}]."
        ctx.keys(c, _CHANGE_KEYS, prefix)
        lap = ctx.get(c, "after_lap", prefix, required=True)
        if isinstance(lap, bool) or not isinstance(lap, int) or lap < 1:
            ctx.fail(f"{prefix}after_lap must be a whole number of laps >= 1, got {_show(lap)}")
        name = ctx.string(ctx.get(c, "obstacle", prefix, required=True), prefix + "obstacle")
        if name not in obstacles.names:
            ctx.fail(f"{prefix}obstacle {name!r} is not an obstacle of this scenario "
                     f"(obstacles: {', '.join(obstacles.names) or 'none'})")
        move = np.array(ctx.vec3(ctx.get(c, "move_by", prefix, required=True), prefix + "move_by"))
        out.append(ObstacleChange(int(lap), obstacles.names.index(name), move))
    return tuple(out)


def _parse_vehicle(ctx: _Ctx, doc: dict) -> VehicleConfig:
    vehicle = ctx.table(ctx.get(doc, "vehicle", "", {}), "vehicle")
    values = _read_settings(ctx, vehicle, VehicleConfig, "vehicle.", ("start_offset",))
    offset = np.array(ctx.coordinates(ctx.get(vehicle, "start_offset", "vehicle.", [0.0, 0.0, 0.0]),
                                      "vehicle.start_offset"))
    return _build(ctx, VehicleConfig, "vehicle.", {**values, "start_offset": offset})


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML text.

    Args:
        text: the TOML document.
        source: name used in error messages and stored as ``Scenario.source``.

    Returns:
        The validated :class:`Scenario`.

    Raises:
        ScenarioError: not valid TOML, a missing, mistyped, out-of-range or unknown field; the
            message is one line naming ``source`` and the field.
    """
    ctx = _Ctx(str(source))
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        problem = str(exc)
    else:
        problem = None
    if problem is not None:
        ctx.fail(f"not valid TOML: {problem}")
    ctx.keys(doc, _TOP_KEYS, "")
    name = ctx.string(ctx.get(doc, "name", "", required=True), "name", nonempty=True)
    description = ctx.string(ctx.get(doc, "description", "", ""), "description")
    waypoints, speed = _parse_path(ctx, doc)
    anchor_positions, antenna_offsets = _parse_anchors(ctx, doc)
    obstacles = _parse_obstacles(ctx, doc)
    bias_mode, bias_noise = _parse_bias(ctx, doc)
    sensors = _parse_sensors(ctx, doc)
    vehicle = _parse_vehicle(ctx, doc)
    changes = _parse_changes(ctx, doc, obstacles)
    if np.any(obstacles.random_per_m) and bias_mode != "field":
        ctx.fail(f"obstacles' random_per_m needs bias.mode = \"field\" (the {bias_mode} profile has no "
                 "obstructed length to scale it)")
    if changes and bias_mode != "field":
        ctx.fail(f"changes need bias.mode = \"field\" (the {bias_mode} profile is fixed along the path)")
    return Scenario(
        name=name,
        description=description,
        source=str(source),
        waypoints=waypoints,
        reference_speed=speed,
        anchor_positions=anchor_positions,
        antenna_offsets=antenna_offsets,
        obstacles=obstacles,
        bias_mode=bias_mode,
        bias_noise=bias_noise,
        sensors=sensors,
        vehicle=vehicle,
        changes=changes,
    )


def scenarios_dir() -> Path:
    """The folder of the shipped scenario files, ``sim/scenarios``."""
    return Path(__file__).resolve().parent / "scenarios"


def shipped_scenarios() -> list[str]:
    """Sorted names of the shipped scenarios (``sim/scenarios/<name>.toml``); may be empty."""
    folder = scenarios_dir()
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.toml") if p.is_file())


def _shipped_hint() -> str:
    names = shipped_scenarios()
    return f"shipped scenarios: {', '.join(names)}" if names else "no scenarios are shipped"


def load_scenario(name_or_path: str | os.PathLike) -> Scenario:
    """Load a shipped scenario by name, or a scenario file by path.

    A string that is the name of a shipped scenario (``"A"``, ``"B"``, see
    :func:`shipped_scenarios`) loads ``sim/scenarios/<name>.toml``; anything else is a file path.

    Args:
        name_or_path: a shipped name or a path to a TOML file.

    Returns:
        The validated :class:`Scenario`; its ``source`` is the file's path.

    Raises:
        ScenarioError: unknown name or missing file (the message lists the shipped names), an
            unreadable file, or any validation error of :func:`parse_scenario`.
    """
    text_arg = os.fspath(name_or_path)
    if isinstance(text_arg, bytes):
        text_arg = os.fsdecode(text_arg)
    shipped = shipped_scenarios()
    if isinstance(name_or_path, str) and name_or_path in shipped:
        path = scenarios_dir() / f"{name_or_path}.toml"
        source = str(path)
    else:
        path = Path(text_arg)
        source = text_arg
    if not path.is_file():
        looks_like_name = isinstance(name_or_path, str) and not path.suffix and os.sep not in text_arg \
            and "/" not in text_arg
        what = "unknown scenario name and no such file" if looks_like_name else (
            "is a directory, not a file" if path.is_dir() else "no such file")
        raise ScenarioError(" ".join(f"scenario '{source}': {what} ({_shipped_hint()})".split()))
    try:
        text = path.read_bytes().decode("utf-8-sig")  # a byte-order mark (Windows editors) is not content
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"scenario '{source}': not valid TOML: file is not UTF-8 ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise ScenarioError(" ".join(f"scenario '{source}': cannot read file: {exc.strerror or exc}".split())) from None
    return parse_scenario(text, source)

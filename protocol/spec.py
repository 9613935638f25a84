"""Declarative settings: one spec per configuration class, one verdict on every route.

Every configuration of the project is a frozen standard-library dataclass whose settings are
declared with ``setting`` — default, unit, doc line and bounds in the field's metadata, the type
from its annotation (``float``, ``int``, ``bool``, ``float | None``) — and whose
``__post_init__`` calls ``check``:

* each offboard framework's tuning (``uwb_ibe.protocol.tuning``), which a ``hello`` sets;
* the onboard estimator's noise model (``uwb_ibe.onboard.estimator.EstimatorConfig``), which shares the
  sensor-noise declarations of ``uwb_ibe.protocol.tuning`` (one name and one set of bounds per quantity);
* a scenario's sensor, realistic-error and vehicle tables (``uwb_ibe.sim.scenario``).

Whatever builds an instance — ``uwb_ibe.protocol.tuning.parse_tuning`` (a server's hello, a replay's
``--set`` or ``--tuning FILE``), an import's ``--set``, a scenario file, ``dataclasses.replace``
or a direct call — goes through ``check``, so a value is refused or taken the same way
everywhere, with a ``SettingError`` that names the key; each route puts its own prefix in front
(``tuning.``, ``sensors.``).

Why the standard library's dataclasses rather than pydantic or attrs: the rules a setting needs
are few (a number and not a boolean, finite, whole for an integer, an open or closed bound, "0 or
at least x" for a key whose 0 means off) and fit in ``check``; every configuration already is a
dataclass that the code and the tests build with ``dataclasses.replace`` and read with
``dataclasses.fields``; and the vehicle's process and the server's start import them. pydantic
2.14 adds about 0.12 s of import and 5 ms per model class to that start (``offboard serve`` must
listen within 1.5 s, benchmarks/startup.py) and messages that need rewriting into the wire's
one-line form; attrs adds little time, but a second way of declaring classes beside the
dataclasses the rest of the project uses. Neither would decide anything ``check`` does not.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import field, fields

__all__ = ["SettingError", "setting", "check", "check_value", "is_setting", "settings_of", "bounds_text", "show"]


class SettingError(ValueError):
    """A setting's value that its declaration refuses: ``key`` (the field's name) and ``problem``
    ("must be >= 0.0001 m, got 1e-05"); ``str`` is "key problem"."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"{key} {problem}")
        self.key = key
        self.problem = problem


def setting(default, unit: str, doc: str, *, low=None, high=None, low_open: bool = False, high_open: bool = False,
            zero_ok: bool = False, **extra):
    """A dataclass field declaring a setting: its default, unit ("-" for none), one doc line and
    bounds low ≤ value ≤ high (low < value if low_open, value < high if high_open; 0 allowed
    besides if zero_ok: "0: off" keys whose other values need a floor). ``extra`` goes into the
    metadata too (e.g. ``uwb_ibe.protocol.tuning``'s ``off``)."""
    return field(default=default, metadata={"setting": True, "unit": unit, "doc": doc, "low": low, "high": high,
                                            "low_open": low_open, "high_open": high_open, "zero_ok": zero_ok,
                                            **extra})


def is_setting(f) -> bool:
    """Whether the dataclass field ``f`` was declared with ``setting``."""
    return bool(f.metadata.get("setting"))


def settings_of(cls) -> tuple:
    """The fields of the dataclass ``cls`` (or instance) declared with ``setting``, in order."""
    return tuple(f for f in fields(cls) if is_setting(f))


def show(value) -> str:
    """A value as an error message shows it (booleans as true / false, as TOML and JSON write them)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


def _unit(metadata) -> str:
    return "" if metadata["unit"] in ("-", "1") else f" {metadata['unit']}"


def check_value(f, value):
    """``value`` checked and coerced against the declaration of field ``f``: an ``int`` setting
    takes a whole number (returned as int), a ``float`` one any finite number (as float), a
    ``bool`` one only a boolean; ``float | None`` also takes None. SettingError otherwise."""
    kind = str(f.type).replace(" ", "")
    if kind == "bool":
        if not isinstance(value, bool):
            raise SettingError(f.name, f"must be true or false, got {show(value)}")
        return value
    if value is None and kind in ("float|None", "None|float"):
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SettingError(f.name, f"must be a number{' (int)' if kind == 'int' else ''}, got {show(value)}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an int too large for a float
        finite = False
    if not finite:
        raise SettingError(f.name, f"must be a finite number, got {show(value)}")
    if kind == "int":
        if value != int(value):
            raise SettingError(f.name, f"must be a whole number, got {show(value)}")
        value = int(value)
    else:
        value = float(value)
    m = f.metadata
    if m["zero_ok"] and value == 0:
        return value
    low, high = m["low"], m["high"]
    if low is not None and (value <= low if m["low_open"] else value < low):
        raise SettingError(f.name, f"must be {'0 or ' if m['zero_ok'] else ''}{'>' if m['low_open'] else '>='} "
                                   f"{low:g}{_unit(m)}, got {show(value)}")
    if high is not None and (value >= high if m["high_open"] else value > high):
        raise SettingError(f.name, f"must be {'<' if m['high_open'] else '<='} {high:g}{_unit(m)}, got {show(value)}")
    return value


def check(obj) -> None:
    """Check and coerce every scalar ``setting`` field of the frozen dataclass instance ``obj``
    (its ``__post_init__`` calls this); SettingError naming the first field refused. A setting
    declared with a ``shape`` (``"vec3"``, ``"range"``) is left to its reader."""
    for f in settings_of(obj):
        if f.metadata.get("shape") is not None:
            continue  # a structured value (a vector, a range): its reader checks it
        value = getattr(obj, f.name)
        checked = check_value(f, value)
        if checked is not value:
            object.__setattr__(obj, f.name, checked)


def bounds_text(f) -> str:
    """The bounds of a setting as the generated tables show them ("0 or > 0.001, ≤ 1"; "-": none)."""
    m = f.metadata
    parts = []
    if m["low"] is not None:
        parts.append(f"{'0 or ' if m['zero_ok'] else ''}{'>' if m['low_open'] else '≥'} {m['low']:g}")
    if m["high"] is not None:
        parts.append(f"{'<' if m['high_open'] else '≤'} {m['high']:g}")
    return ", ".join(parts) or "-"

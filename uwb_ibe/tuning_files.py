"""Tuning keys from a file and from KEY=VALUE settings, as the commands' ``--tuning FILE`` and
``--set KEY=VALUE`` give them.

A tuning file is TOML of ``KEY = VALUE`` lines: a vehicle profile (``profiles/``) or the file
``uwb-ibe tune`` writes (``uwb_ibe.tune.write_tuning_file``). A setting's value is a number: an
int where it reads as one, else a float. Which keys a command takes is for the command (and
``uwb_ibe.protocol.tuning``) to check; ``import_tuning`` checks those of an import.
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["read_tuning_file", "parse_settings", "tuning_overrides", "import_tuning"]


def read_tuning_file(path) -> dict:
    """The KEY = VALUE pairs of the TOML file ``path`` (UTF-8, a byte-order mark allowed).

    ValueError ("PATH: not a TOML file of KEY = VALUE lines: why") where it cannot be read,
    decoded or parsed.
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: not a TOML file of KEY = VALUE lines: {exc}") from None


def parse_settings(settings) -> dict:
    """{KEY: number} of the ``KEY=VALUE`` strings ``settings`` (a later KEY wins).

    ValueError ("expected KEY=VALUE, got ...", "KEY must be a number, got ...") at the first
    string that is not one.
    """
    out = {}
    for item in settings:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"expected KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = int(value) if value.strip().lstrip("-").isdigit() else float(value)
        except ValueError:
            raise ValueError(f"{key.strip()} must be a number, got {value!r}") from None
    return out


def tuning_overrides(tuning_file, settings) -> dict:
    """The pairs of ``tuning_file`` (a path, or None for none) with ``settings`` (``KEY=VALUE``
    strings) over them; ValueError as ``read_tuning_file`` and ``parse_settings`` raise it."""
    out = read_tuning_file(tuning_file) if tuning_file is not None else {}
    out.update(parse_settings(settings))
    return out


def import_tuning(overrides: dict) -> tuple:
    """(EstimatorConfig, hardware) of an import's tuning keys ``overrides``.

    The estimator's keys (``uwb_ibe.protocol.tuning.VEHICLE_TUNING_KEYS``) go over the default
    ``EstimatorConfig``; the hardware's (``offset_deviation_std``) are returned as a dict, checked
    as ``RibeTuning`` takes them. Each value is checked against its one declaration, as a server's
    hello is. ValueError (a ``TuningError`` among them) for a key that is neither, naming the
    allowed ones, or a value out of its bounds.
    """
    from uwb_ibe.onboard.estimator import EstimatorConfig, config_with_tuning
    from uwb_ibe.protocol.tuning import HARDWARE_KEYS, VEHICLE_TUNING_KEYS, RibeTuning, parse_tuning

    allowed = (*VEHICLE_TUNING_KEYS, "offset_deviation_std")
    for key in overrides:
        if key not in allowed:
            raise ValueError(f"unknown key {key!r} (allowed: {', '.join(allowed)})")
    hardware = {k: v for k, v in overrides.items() if k in HARDWARE_KEYS}
    config = config_with_tuning(EstimatorConfig(), overrides)
    parse_tuning(RibeTuning, hardware)
    return config, hardware

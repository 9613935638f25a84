"""What the commands share: the option types that check a value when the command line is read,
the scenario and tuning arguments, and the framework help texts (from ``uwb_ibe.protocol.frameworks``)."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from uwb_ibe.protocol.frameworks import FRAMEWORKS, OFFBOARD, framework_names

__all__ = ["FRAMEWORKS_OFFBOARD", "FiniteFloatRange", "Endpoint", "SEED", "SchedulerAddress", "SCHEDULER_HELP",
           "OutputDir", "OutputFile", "frameworks_help", "load_scenario", "tuning_options", "tuning_overrides",
           "vector"]

FRAMEWORKS_OFFBOARD = framework_names(OFFBOARD)


class FiniteFloatRange(click.FloatRange):
    """click.FloatRange that also refuses nan and ±inf (a NaN passes every ``min`` comparison)."""

    def convert(self, value, param, ctx):
        import math

        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return super().convert(number, param, ctx)


class Endpoint(click.ParamType):
    """A ZeroMQ endpoint: tcp://HOST:PORT (PORT 1–65535; ``*`` too where ``bind``), ipc://PATH or
    inproc://NAME — checked when the command line is read, so that a malformed endpoint is a usage
    error rather than a ZMQError, and a port above 65535 is refused rather than wrapped."""

    name = "endpoint"

    def __init__(self, bind: bool = False):
        self.bind = bind

    def convert(self, value, param, ctx):
        import re

        m = re.fullmatch(r"tcp://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):(\*|\d{1,5})", value)
        if m:
            port = m.group(2)
            if port == "*" and not self.bind:
                self.fail(f"{value!r}: a vehicle connects to a port, not '*'", param, ctx)
            if port != "*" and not 1 <= int(port) <= 65535:
                self.fail(f"{value!r}: port {port} is not in 1–65535", param, ctx)
            return value
        if re.fullmatch(r"(ipc|inproc)://\S+", value):
            return value
        self.fail(f"{value!r} is not a ZeroMQ endpoint (tcp://HOST:PORT, e.g. tcp://127.0.0.1:5555)", param, ctx)


SEED = click.IntRange(min=0, max=2 ** 32 - 1)


class VehicleId(click.ParamType):
    """A vehicle id the protocol's envelope takes (non-empty, at most MAX_VEHICLE_ID characters),
    checked when the command line is read — not by the server at every lap."""

    name = "id"

    def convert(self, value, param, ctx):
        from uwb_ibe.protocol.limits import MAX_VEHICLE_ID

        if not value or len(value) > MAX_VEHICLE_ID:
            self.fail(f"must be 1 to {MAX_VEHICLE_ID} characters, got {len(value)}", param, ctx)
        return value


class SchedulerAddress(click.ParamType):
    """A Dask scheduler's address, tcp://HOST:PORT or tls://HOST:PORT, checked when read."""

    name = "address"

    def convert(self, value, param, ctx):
        import re

        m = re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):(\d{1,5})", value)
        if not m or not 1 <= int(m.group(3)) <= 65535:
            self.fail(f"{value!r} is not a Dask scheduler address (tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786)",
                      param, ctx)
        return value


SCHEDULER_HELP = ("Run on the Dask cluster of the scheduler at tcp://HOST:PORT ('dask scheduler', then "
                  "'dask worker tcp://HOST:PORT' on each machine, this package installed there) "
                  "[default: a local cluster of --workers processes].")


class OutputDir(click.Path):
    """A directory the command writes into, checked when the command line is read — not found
    unwritable after the whole flight. ``no_laps``: also
    refuse a directory that already holds a recorded flight's lap files (their stale laps would
    mix with the new ones)."""

    name = "directory"

    def __init__(self, no_laps: bool = False, new: bool = False):
        super().__init__(file_okay=False, path_type=Path)
        self.no_laps = no_laps
        self.new = new  # a new directory written whole at the end: check where it will go, make nothing

    def convert(self, value, param, ctx):
        import os
        import tempfile

        path = super().convert(value, param, ctx)
        if self.new:
            if path.exists() and (not path.is_dir() or any(path.iterdir())):
                self.fail(f"{str(path)!r} exists and is not an empty directory", param, ctx)
            OutputDir().convert(str(path.parent), param, ctx)
            return path
        # nothing is made here (a command refused later leaves nothing behind): the directory, or
        # the nearest of its parents that exists, must be a directory this process may write to
        existing = path
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            self.fail(f"cannot write to {str(path)!r}: {str(existing)!r} is not a directory", param, ctx)
        if not os.access(existing, os.W_OK | os.X_OK):
            self.fail(f"cannot write to {str(path)!r}: {str(existing)!r} is not writable", param, ctx)
        try:   # what the permission bits do not say (a root process, /proc, a read-only mount)
            os.rmdir(tempfile.mkdtemp(prefix=".uwb-ibe-write-check-", dir=existing))
        except OSError as exc:
            self.fail(f"cannot write to {str(path)!r}: a directory cannot be made in {str(existing)!r} "
                      f"({exc.strerror or exc})", param, ctx)
        if self.no_laps:
            old = sorted(path.glob("lap_*.msgpack"))
            if old:
                self.fail(f"{str(path)!r} already holds a recorded flight ({len(old)} lap files): choose an empty "
                          "directory or remove them", param, ctx)
        return path


class OutputFile(click.Path):
    """A file the command writes, its directory checked when the command line is read."""

    name = "file"

    def __init__(self):
        super().__init__(dir_okay=False, path_type=Path)

    def convert(self, value, param, ctx):
        path = super().convert(value, param, ctx)
        OutputDir().convert(str(path.parent), param, ctx)
        return path



def frameworks_help(names) -> str:
    """One clause per framework, from the registry (uwb_ibe.protocol.frameworks)."""
    return "; ".join(f"{n}: {FRAMEWORKS[n].description}" for n in names)


def load_scenario(setup: str):
    """The scenario SETUP names (a shipped name or a TOML file); its error as a one-line message."""
    from uwb_ibe.sim.scenario import ScenarioError, load_scenario as load

    try:
        return load(setup)
    except ScenarioError as exc:
        raise click.ClickException(str(exc)) from None


def tuning_options(set_help: str):
    """The --set KEY=VALUE and --tuning FILE options of a command (read by tuning_overrides)."""
    def apply(f):
        f = click.option("--tuning", "tuning_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                         default=None, help="A TOML file of KEY = VALUE lines, as --set (--set wins).")(f)
        return click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help=set_help)(f)
    return apply


def tuning_overrides(tuning_file, settings) -> dict:
    """The KEY = VALUE pairs of --tuning FILE with those of --set over them
    (``uwb_ibe.tuning_files``): an unreadable file is an error, a bad --set a bad parameter."""
    from uwb_ibe.tuning_files import parse_settings, read_tuning_file

    try:
        out = read_tuning_file(tuning_file) if tuning_file is not None else {}
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    try:
        out.update(parse_settings(settings))
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--set") from None
    return out


def vector(text: str | None, what: str, n: int = 3):
    """The N comma-separated numbers of an option's TEXT as an array (None: None)."""
    if text is None:
        return None
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(np.isfinite(values)):
        raise click.BadParameter(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return np.array(values)

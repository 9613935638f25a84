"""The ``uwb-ibe`` command line (click); docs/architecture.md shows where each command sits.

The CLI is where the simulator (``sim``) and the vehicle's flight stack (``onboard``) are wired
together; neither imports the other.
"""
from __future__ import annotations

import logging
import sys

import numpy as np
from pathlib import Path

import click

from uwb_ibe.metrics import metrics_document, write_json_atomic

from protocol.frameworks import FRAMEWORK_NAMES, FRAMEWORKS, OFFBOARD, framework_names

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
    inproc://NAME — checked when the command line is read (``--server garbage`` used to end in a
    ZMQError traceback, ``--bind tcp://127.0.0.1:93827`` to bind port 28291)."""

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
    unwritable after the whole flight (issue "hardening" item 13). ``no_laps``: also
    refuse a directory that already holds a recorded flight's lap files (their stale laps would
    mix with the new ones)."""

    name = "directory"

    def __init__(self, no_laps: bool = False, new: bool = False):
        super().__init__(file_okay=False, path_type=Path)
        self.no_laps = no_laps
        self.new = new  # a new directory written whole at the end: check where it will go, make nothing

    def convert(self, value, param, ctx):
        import os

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


def _frameworks_help(names) -> str:
    """One clause per framework, from the registry (protocol.frameworks)."""
    return "; ".join(f"{n}: {FRAMEWORKS[n].description}" for n in names)


def _load_scenario(setup: str):
    from sim.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(setup)
    except ScenarioError as exc:
        raise click.ClickException(str(exc)) from None


def _lap_line(row: dict) -> str:
    return (f"lap {row['iteration']:3d}  {row['duration_s']:6.2f} s  ranges {row['n_range']:5d}  "
            f"MAE p {row['mae_p']:.3f} m  v {row['mae_v']:.3f} m/s  "
            f"ξ {row['mae_xi']:.3f} m  ξ̇ {row['mae_xi_dot']:.3f} m/s")


def _tuning_options(set_help: str):
    """The --set KEY=VALUE and --tuning FILE options of a command (read by _tuning_overrides)."""
    def apply(f):
        f = click.option("--tuning", "tuning_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                         default=None, help="A TOML file of KEY = VALUE lines, as --set (--set wins).")(f)
        return click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help=set_help)(f)
    return apply


def _fly_to_dir(setup: str, framework: str, iterations: int, seed: int, out: Path | None, quiet: bool = False,
                server: str | None = None, mode: str = "lockstep", timeout: float = 30.0, vehicle_id: str | None = None,
                save_logs: Path | None = None, curve_keys: Path | None = None):
    from uwb_ibe.flight import FlightDiverged, fly, hello_body

    scenario = _load_scenario(setup)
    total = iterations
    link = None
    if FRAMEWORKS[framework].needs_server:
        if server is None:
            raise click.ClickException(f"framework {framework} learns offboard: give --server URL "
                                       "(start a server with `uwb-ibe offboard serve`)")
        from onboard.link import LinkClient
        from protocol.transport import CurveKeyError, client_curve

        try:
            curve = client_curve(curve_keys) if curve_keys is not None else None
        except CurveKeyError as exc:
            raise click.ClickException(str(exc)) from None
        vid = vehicle_id or f"{scenario.name}-{framework}-seed{seed}"
        link = LinkClient(server, vid, hello_body(scenario, framework), timeout_s=timeout, mode=mode, curve=curve)

    def progress(row):
        if quiet:
            return
        extra = f"  θ after {row['offboard_latency_s']:.2f} s" if "offboard_latency_s" in row else ""
        extra += "  (degraded: no θ)" if row.get("degraded") else ""
        if "mae_xi" in row:
            click.echo(f"[{framework} seed {seed}] {row['iteration']}/{total}  " + _lap_line(row)[8:] + extra, err=True)
        else:  # realtime: the MAE is computed after the flight
            click.echo(f"[{framework} seed {seed}] {row['iteration']}/{total}  {row['duration_s']:6.2f} s  "
                       f"θ from lap {row.get('theta_from_lap', 0)}  worst step "
                       f"{1e3 * row.get('worst_step_interval_s', 0):.1f} ms" + extra, err=True)

    try:
        result = fly(scenario, framework, iterations, seed, on_lap=progress, link=link, save_logs=save_logs)
    except FlightDiverged as exc:
        raise click.ClickException(f"flight diverged: {exc}") from None
    finally:
        if link is not None:
            link.close()
    doc = metrics_document(framework, scenario.name, seed, result)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "metrics.json", doc)
    return doc


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="uwb-ibe")
@click.option("-v", "--verbose", count=True, help="More log messages on stderr (-v: debug).")
@click.option("-q", "--quiet", "quiet_logs", is_flag=True, help="Only warnings and errors on stderr.")
def main(verbose, quiet_logs):
    """uwb-ibe: iterative bias estimation for a UWB-localized quadcopter.

    A simulated quadcopter flies a closed path lap after lap under its onboard estimator and
    path-following controller; ranges to UWB anchors are biased where obstacles block the line of
    sight. See the README for the frameworks and the quick start.
    """
    level = logging.WARNING if quiet_logs else (logging.DEBUG if verbose else logging.INFO)
    _configure_logging(level)


def _configure_logging(level: int) -> None:
    """Log records of our packages to stderr, one line each (message only at info, with the level
    name above it); third-party libraries log at warning and above."""

    class _Format(logging.Formatter):
        def format(self, record):
            text = record.getMessage()
            return text if record.levelno == logging.INFO else f"{record.levelname.lower()}: {text}"

    class _Stderr(logging.StreamHandler):
        def emit(self, record):  # whatever sys.stderr is now (click's test runner swaps it)
            self.stream = sys.stderr
            super().emit(record)

    handler = _Stderr()
    handler.setFormatter(_Format())
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_uwb_ibe", False):
            root.removeHandler(old)
    handler._uwb_ibe = True
    root.addHandler(handler)
    root.setLevel(logging.WARNING)
    for name in ("protocol", "onboard", "offboard", "sim", "uwb_ibe"):
        logging.getLogger(name).setLevel(level)


@main.group()
def onboard():
    """The vehicle process: simulator, online estimator, controller."""


@onboard.command("fly")
@click.option("--setup", default="A", show_default=True,
              help="Scenario: a shipped name (A, B) or the path of a scenario TOML file.")
@click.option("--framework", type=click.Choice(FRAMEWORK_NAMES), default="base", show_default=True,
              help=_frameworks_help(FRAMEWORK_NAMES) + ". Those that learn offboard ("
                   + ", ".join(FRAMEWORKS_OFFBOARD) + ") need --server.")
@click.option("--iterations", type=click.IntRange(min=1), default=10, show_default=True,
              help="Number of laps (iterations) to fly.")
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="Seed of the simulation's random generator: the same seed gives the same flight.")
@click.option("--server", type=Endpoint(), default=None, metavar="URL",
              help="Offboard server endpoint, e.g. tcp://127.0.0.1:5555 (frameworks that learn offboard).")
@click.option("--mode", type=click.Choice(["lockstep", "realtime"]), default="lockstep", show_default=True,
              help="lockstep: wait at each lap's end for θ (reproducible); realtime: pace the simulation "
                   "to the wall clock and apply θ when it arrives.")
@click.option("--timeout", type=FiniteFloatRange(min=0.1), default=30.0, show_default=True,
              help="Seconds a lap's end waits for θ in lockstep mode (and for the server's welcome); "
                   "after it the vehicle flies on with the last θ.")
@click.option("--vehicle-id", default=None,
              help="Vehicle id on the server (each flight gets its own session) [default: SETUP-FRAMEWORK-seedSEED].")
@click.option("--out", type=OutputDir(), default=Path("out"), show_default=True,
              help="Directory for metrics.json (created if missing).")
@click.option("--save-logs", type=OutputDir(no_laps=True), default=None,
              help="Also write each lap's iteration_log (and the hello) into this directory, in the "
                   "on-disk format that `uwb-ibe offboard replay` reads.")
@click.option("--curve-keys", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Talk to the server over ZeroMQ CURVE with the vehicle key pair and the server public key "
                   "from `uwb-ibe keys generate DIR`.")
@click.option("--quiet", is_flag=True, help="No per-lap progress lines on stderr.")
def onboard_fly(setup, framework, iterations, seed, server, mode, timeout, vehicle_id, out, save_logs, curve_keys, quiet):
    """Fly ITERATIONS laps of a scenario and write OUT/metrics.json.

    Progress: one line per lap on stderr (duration s, MAE of position m, velocity m/s, tracking
    error ξ m and its rate ξ̇ m/s against the simulator's truth).
    """
    doc = _fly_to_dir(setup, framework, iterations, seed, out, quiet, server, mode, timeout, vehicle_id, save_logs,
                      curve_keys)
    click.echo(f"wrote {out / 'metrics.json'}  ({len(doc['iterations'])} laps, "
               f"{doc['sim_time_s']:.1f} s simulated in {doc['wall_time_s']:.1f} s)")


@onboard.command("replay")
@click.argument("directory", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--framework", type=click.Choice([n for n in FRAMEWORK_NAMES if FRAMEWORKS[n].ground_truth != "bias"]),
              default="ribe", show_default=True,
              help="What the vehicle would have flown with (oracle needs the simulator's truth; truth and mc "
                   "need ground truth in the logs).")
@click.option("--server", type=Endpoint(), default=None, metavar="URL",
              help="A server (`uwb-ibe offboard serve`) for the frameworks that learn offboard [default: an "
                   "in-process session].")
@click.option("--timeout", type=FiniteFloatRange(min=0.1), default=30.0, show_default=True,
              help="Seconds to wait for each lap's θ from --server.")
@click.option("--vehicle-id", default=None,
              help="Vehicle id on the server (each replay gets its own session) [default: replay-FRAMEWORK].")
@click.option("--out", type=OutputDir(), default=Path("replay-out"), show_default=True,
              help="Directory for metrics.json.")
@_tuning_options("Replace a tuning key of the recording's hello: the vehicle's noise model (accel_std, gyro_std, "
                  "uwb_std, baro_std, n_prior_samples; gyro_bias_std, gyro_bias_walk: its gyro-bias state) or the "
                  "framework's (protocol/README.md lists them).")
@click.option("--quiet", is_flag=True, help="No per-lap progress lines on stderr.")
def onboard_replay(directory, framework, server, timeout, vehicle_id, out, settings, tuning_file, quiet):
    """Re-fly a recorded flight's laps with learning: what it would have given.

    DIRECTORY holds a recorded flight in the on-disk format (hello.msgpack, lap_NNNN.msgpack;
    `onboard fly --save-logs`, or a real vehicle's logs). The vehicle runner re-estimates each lap
    from its recorded sensors with θ(j − 1), open loop, and sends the lap to the offboard pipeline
    for θ(j). With ground truth in the logs, metrics.json gets each lap's MAE and median of the
    position error and MAE of the velocity error.
    """
    from onboard.runner import FlightDiverged
    from onboard.sources import read_recorded_flight
    from protocol.tuning import TuningError
    from uwb_ibe.onboard_replay import check_tuning, replay_flight, replay_hello

    vid = vehicle_id or f"replay-{framework}"
    link = None
    tuning = _tuning_overrides(tuning_file, settings)
    try:
        check_tuning(framework, tuning)
    except TuningError as exc:
        raise click.ClickException(str(exc)) from None
    try:
        if server is not None and FRAMEWORKS[framework].needs_server:
            from onboard.link import LinkClient

            hello, _ = read_recorded_flight(directory)
            hello = {**hello, "tuning": {**(hello.get("tuning") or {}), **tuning}}
            link = LinkClient(server, vid, replay_hello(hello, framework), timeout_s=timeout)

        def progress(row):
            if not quiet:
                err = (f"  MAE p {row['mae_p']:.3f} m  median {row['median_p']:.3f} m" if "mae_p" in row else "")
                click.echo(f"[replay {framework}] lap {row['iteration']:3d}  {row['duration_s']:6.2f} s  "
                           f"ranges {row['n_range']:5d}{err}" + ("  (degraded: no θ)" if row.get("degraded") else ""),
                           err=True)

        doc = replay_flight(directory, framework, link=link, vehicle_id=vid, on_lap=progress, tuning=tuning)
    except (ValueError, KeyError) as exc:
        raise click.ClickException(str(exc)) from None
    except FlightDiverged as exc:
        raise click.ClickException(f"the replayed estimate diverged: {exc}") from None
    finally:
        if link is not None:
            link.close()
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "metrics.json", doc)
    click.echo(f"wrote {out / 'metrics.json'}  ({len(doc['iterations'])} laps replayed in {doc['wall_time_s']:.1f} s)")


def _tuning_overrides(tuning_file, settings) -> dict:
    """KEY = VALUE pairs from a TOML file and --set options (numbers; --set wins)."""
    out = {}
    if tuning_file is not None:
        try:
            import tomllib
        except ModuleNotFoundError:  # pragma: no cover - Python 3.10
            import tomli as tomllib
        try:
            out.update(tomllib.loads(tuning_file.read_text(encoding="utf-8-sig")))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise click.ClickException(f"{tuning_file}: not a TOML file of KEY = VALUE lines: {exc}") from None
    for item in settings:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint="--set")
        try:
            out[key.strip()] = int(value) if value.strip().lstrip("-").isdigit() else float(value)
        except ValueError:
            raise click.BadParameter(f"{key.strip()} must be a number, got {value!r}", param_hint="--set") from None
    return out


@main.group()
def offboard():
    """The server process: learns the bias profiles from the vehicles' lap logs."""


@offboard.command("serve")
@click.option("--bind", type=Endpoint(bind=True), default="tcp://127.0.0.1:5555", show_default=True,
              help="ZeroMQ endpoint to bind (ROUTER). Loopback by default; tcp://127.0.0.1:* picks a free port.")
@click.option("--max-message", type=click.IntRange(min=1024, max=1 << 30), default=16 * 1024 * 1024, show_default=True,
              help="Largest accepted frame, bytes; larger ones are answered with error too_large.")
@click.option("--state-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Keep the sessions in DIR/sessions.sqlite3, written after every update that learned "
                   "something (one transaction, before the reply) and resumed on restart. One server per "
                   "directory; a locked, unwritable or corrupt one stops the server at start with a message.")
@click.option("--curve-keys", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Encrypt and authenticate with ZeroMQ CURVE: the server key pair and the accepted "
                   "vehicle public keys (DIR/authorized/*.key) from `uwb-ibe keys generate DIR`.")
@click.option("--max-sessions", type=click.IntRange(min=1), default=256, show_default=True,
              help="Most sessions held at once; when full, a new one replaces the longest-idle session "
                   "that never learned a lap, else the hello is answered with error busy.")
@click.option("--session-expiry", type=FiniteFloatRange(min=1.0), default=24 * 3600.0, show_default=True,
              help="Seconds a session may stay idle before the server forgets it (and its stored state).")
@click.option("--workers", type=click.IntRange(min=0, max=256), default=None,
              help="Worker processes solving laps, so that no lap blocks the server (0: solve in the socket "
                   "loop) [default: the cores].")
@click.option("--quiet", is_flag=True, help="Do not log each session event on stderr.")
def offboard_serve(bind, max_message, state_dir, curve_keys, max_sessions, session_expiry, workers, quiet):
    """Serve vehicles until interrupted (Ctrl-C or SIGTERM).

    Prints `listening on ENDPOINT` on stderr once bound, then one line per session event.
    """
    import signal
    import threading

    import zmq

    from offboard.server import OffboardServer
    from offboard.state import StateError
    from protocol.transport import CurveKeyError, is_loopback_endpoint, server_curve

    auth = curve = None
    try:
        if curve_keys is not None:
            auth, curve = server_curve(curve_keys)
        if quiet:  # session events are info; warnings and errors still show
            logging.getLogger("offboard.server").setLevel(logging.WARNING)
        from offboard.workers import default_workers

        server = OffboardServer(bind, max_message=max_message, state_dir=state_dir, curve=curve, max_sessions=max_sessions,
                                session_expiry_s=session_expiry,
                                workers=default_workers() if workers is None else workers)
    except CurveKeyError as exc:
        raise click.ClickException(str(exc)) from None
    except zmq.ZMQError as exc:
        raise click.ClickException(f"cannot bind {bind}: {exc}") from None
    except StateError as exc:
        raise click.ClickException(str(exc)) from None
    if not is_loopback_endpoint(server.endpoint) and curve is None:
        click.echo(f"warning: {server.endpoint} is not a loopback address and the link is not encrypted: "
                   "any machine that reaches it can talk to this server (use --curve-keys)", err=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    click.echo(f"listening on {server.endpoint}", err=True)
    try:
        server.serve(stop)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if auth is not None:
            auth.stop()
        click.echo(f"stopped ({server.counters['frames']} frames, {server.counters['updates']} updates, "
                   f"{server.counters['errors']} errors)", err=True)


@main.group()
def keys():
    """ZeroMQ CURVE keys for the link."""


@keys.command("generate")
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
def keys_generate(directory):
    """Write a server key pair and a vehicle key pair into DIRECTORY (one directory serves both
    sides: `offboard serve --curve-keys DIR` and `onboard fly --curve-keys DIR`). The server accepts
    the vehicle public keys in DIRECTORY/authorized/; secret files are mode 0600, the directories
    0700. A DIRECTORY that already holds keys is refused (its pairs would be replaced)."""
    from protocol.transport import CurveKeyError, generate_keys

    try:
        files = generate_keys(directory)
    except CurveKeyError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {files['server']} (server), {files['vehicle']} (vehicle), "
               f"{files['authorized']}/vehicle.key (accepted by the server)")


@offboard.command("replay")
@click.argument("laps", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--framework", type=click.Choice(FRAMEWORKS_OFFBOARD), default="ribe", show_default=True,
              help="Pipeline to run: " + _frameworks_help(FRAMEWORKS_OFFBOARD)
                   + ". Those with ground truth (" + ", ".join(n for n in FRAMEWORKS_OFFBOARD if FRAMEWORKS[n].ground_truth)
                   + ") need it in the logs.")
@click.option("--hello", "hello_file", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="The hello.msgpack with the geometry [default: hello.msgpack beside the first lap file].")
@click.option("--anchors", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Instead of --hello: a CSV of anchor positions x,y,z (m), one per row, in the logs' anchor order.")
@click.option("--waypoints", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="With --anchors: a CSV of the closed path's waypoints x,y,z (m).")
@click.option("--n-basis", type=click.IntRange(min=2), default=50, show_default=True,
              help="N_b of the piece-wise linear profiles (with --anchors).")
@click.option("--out", type=OutputDir(), default=Path("replay-out"), show_default=True,
              help="Directory for theta_j.npz, range_errors_j.npz, trajectory_j.npz and diagnostics.json.")
@_tuning_options("A tuning key of the framework (protocol/README.md lists them), over the hello's; with "
                  "--anchors/--waypoints the only way to describe the vehicle (e.g. n_prior_samples, accel_std).")
def offboard_replay(laps, framework, hello_file, anchors, waypoints, n_basis, out, settings, tuning_file):
    """Run the server's pipeline over recorded lap logs (LAPS: lap_NNNN.msgpack files, in order).

    The lap-log format is one UWB-IBE/1 iteration_log message per file (protocol/README.md);
    `uwb-ibe onboard fly --save-logs DIR` writes it. Nothing here assumes the simulator: any
    rates, 4 to 16 anchors, ranges in any order, no ground truth.
    """
    from offboard.replay import hello_from_files, replay
    from protocol.logfiles import read_message
    from protocol.messages import ProtocolError

    try:
        if anchors is not None or waypoints is not None:
            if anchors is None or waypoints is None:
                raise click.ClickException("--anchors and --waypoints go together")
            hello = hello_from_files(anchors, waypoints, framework, n_basis)
        else:
            hello_path = hello_file or laps[0].parent / "hello.msgpack"
            if not hello_path.exists():
                raise click.ClickException(f"no {hello_path}: give --hello FILE or --anchors/--waypoints CSV files")
            hello = read_message(hello_path, "hello")["body"]
        overrides = _tuning_overrides(tuning_file, settings)
        if overrides:
            from protocol.frameworks import get_framework
            from protocol.tuning import TuningError, keys_taken, parse_tuning

            cls = get_framework(framework).tuning
            try:
                parse_tuning(cls, overrides)
            except TuningError as exc:
                raise click.ClickException(f"{exc} (framework {framework})") from None
            hello = {**hello, "tuning": {**keys_taken(cls, hello.get("tuning")), **overrides}}

        def progress(s):
            d = s["diagnostics"]
            extra = (f"  reliable precision {d['reliable_precision']:.3f}" if "reliable_precision" in d else "")
            extra += (f"  MAP error median {d['map_position_error_median']:.3f} m" if "map_position_error_median" in d else "")
            click.echo(f"lap {s['iteration']:3d} {s['status']:8s} {s['timings'].get('total', 0.0):6.3f} s"
                       + (f"  ({s['reason']})" if s["reason"] else "") + extra, err=True)

        summaries = replay(hello, laps, out, framework=framework, progress=progress)
    except (ValueError, ProtocolError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {out}: {len(summaries)} laps "
               f"({sum(s['status'] == 'updated' for s in summaries)} updated)")


@main.command()
@click.option("--out", type=OutputDir(), default=Path("demo-out"), show_default=True,
              help="Directory for the runs' metrics.json files and the plot.")
@click.option("--iterations", type=click.IntRange(min=1), default=10, show_default=True, help="Laps per run.")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Simulation seed.")
@click.option("--framework", type=click.Choice(FRAMEWORKS_OFFBOARD), default="ribe",
              show_default=True, help="The learning framework the vehicle flies with the server: "
                                      + _frameworks_help(FRAMEWORKS_OFFBOARD) + ".")
def demo(out, iterations, seed, framework):
    """Start a server and a vehicle as two processes on loopback and fly setup A.

    The vehicle flies FRAMEWORK against the server (`uwb-ibe offboard serve`); a third process
    flies the base case for comparison. Prints a per-lap table and writes
    OUT/<framework>/metrics.json, OUT/base/metrics.json and OUT/laps.png.
    """
    import json
    import subprocess

    out.mkdir(parents=True, exist_ok=True)
    py = [sys.executable, "-m", "uwb_ibe"]
    server = subprocess.Popen(py + ["offboard", "serve", "--bind", "tcp://127.0.0.1:*"],
                              stderr=subprocess.PIPE, text=True)
    try:
        endpoint = None
        for line in server.stderr:
            if line.startswith("listening on "):
                endpoint = line.split("listening on ", 1)[1].strip()
                break
        if endpoint is None:
            raise click.ClickException("the server did not start")
        import threading

        def drain():  # keep the server's stderr pipe flowing, echo its session events
            for text in server.stderr:
                click.echo("server: " + text.rstrip(), err=True)

        threading.Thread(target=drain, daemon=True).start()
        click.echo(f"server: {endpoint} (pid {server.pid})")
        vehicle = subprocess.Popen(py + ["onboard", "fly", "--setup", "A", "--framework", framework,
                                         "--iterations", str(iterations), "--seed", str(seed),
                                         "--server", endpoint, "--out", str(out / framework)])
        click.echo(f"vehicle: {framework} (pid {vehicle.pid}); base case alongside")
        base = subprocess.Popen(py + ["onboard", "fly", "--setup", "A", "--framework", "base", "--quiet",
                                      "--iterations", str(iterations), "--seed", str(seed), "--out", str(out / "base")],
                                stdout=subprocess.DEVNULL)
        rc_vehicle, rc_base = vehicle.wait(), base.wait()
        if rc_vehicle or rc_base:
            raise click.ClickException(f"a run failed (vehicle exit {rc_vehicle}, base exit {rc_base})")
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
    docs = {fw: json.loads((out / fw / "metrics.json").read_text()) for fw in ("base", framework)}
    click.echo("")
    click.echo(f"setup A, seed {seed}: MAE ξ (m) and ξ̇ (m/s) per lap")
    click.echo(f"lap   base ξ  {framework:>4s} ξ   base ξ̇  {framework:>4s} ξ̇   θ latency")
    for b, m in zip(docs["base"]["iterations"], docs[framework]["iterations"]):
        lat = f"{m['offboard_latency_s']:.3f} s" if "offboard_latency_s" in m else "-"
        click.echo(f"{b['iteration']:3d}  {b['mae_xi']:7.3f}  {m['mae_xi']:7.3f}  {b['mae_xi_dot']:7.3f}  "
                   f"{m['mae_xi_dot']:7.3f}   {lat}")
    tail = max(1, iterations // 2)
    mb = sum(r["mae_xi"] for r in docs["base"]["iterations"][-tail:]) / tail
    mm = sum(r["mae_xi"] for r in docs[framework]["iterations"][-tail:]) / tail
    click.echo(f"\nlast {tail} laps: MAE ξ {mb:.3f} m (base) → {mm:.3f} m ({framework}), "
               f"{100 * (1 - mm / mb):.0f} % lower")
    from uwb_ibe.plots import plot_laps

    plot_laps({"base": [docs["base"]], framework: [docs[framework]]}, out / "laps.png",
              title=f"setup A, seed {seed}")
    click.echo(f"metrics: {out}/base/metrics.json, {out}/{framework}/metrics.json; plot: {out}/laps.png")


@main.command()
@click.option("--setup", default="A", show_default=True, help="Scenario name or TOML file.")
@click.option("--frameworks", default="base,mc", show_default=True,
              help=f"Comma-separated frameworks ({', '.join(FRAMEWORK_NAMES)}).")
@click.option("--seeds", type=click.IntRange(min=1), default=3, show_default=True, help="Seeds 0..K-1 per framework.")
@click.option("--iterations", type=click.IntRange(min=1), default=15, show_default=True, help="Laps per run.")
@click.option("--window", default=None, metavar="FIRST:LAST",
              help="Laps (from 1, inclusive) averaged in the summary [default: the last third of the laps].")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Parallel runs on the local cluster [default: CPU cores].")
@click.option("--scheduler", type=SchedulerAddress(), default=None, help=SCHEDULER_HELP)
@click.option("--out", type=OutputDir(), default=Path("compare-out"), show_default=True,
              help="Directory for OUT/<framework>/seed<k>/metrics.json, summary.md, summary.csv and laps.png.")
def compare(setup, frameworks, seeds, iterations, window, workers, scheduler, out):
    """Run every framework × seed, write each run's metrics, a summary table and plots.

    Frameworks that learn offboard get their own loopback server per run. The plot shows MAE p,
    v, ξ, ξ̇ over laps with base-case and mc mean ± 1 std bands and the other frameworks' runs
    overlaid (Fig. 6-3).
    """
    from uwb_ibe.compare import run_many, summarise, write_summary
    from uwb_ibe.plots import plot_compare

    names = [f.strip() for f in frameworks.split(",") if f.strip()]
    if not names:
        raise click.BadParameter(f"{frameworks!r} names no framework (e.g. base,mc)", param_hint="--frameworks")
    unknown = [f for f in names if f not in FRAMEWORKS]
    if unknown:
        raise click.ClickException(f"unknown framework(s) {', '.join(unknown)} (known: {', '.join(FRAMEWORK_NAMES)})")
    scenario = _load_scenario(setup)
    if window is None:
        lo, hi = max(1, iterations - iterations // 3), iterations
    else:
        try:
            lo, hi = (int(x) for x in window.split(":"))
        except ValueError:
            raise click.ClickException(f"--window must be FIRST:LAST, got {window!r}") from None
        if not 1 <= lo <= hi <= iterations:
            raise click.ClickException(f"--window {window}: need 1 <= FIRST <= LAST <= {iterations}")

    def progress(k, n, fw, seed, doc):
        last = doc["iterations"][-1]
        click.echo(f"[{k}/{n}] {fw} seed {seed}: last lap MAE ξ {last['mae_xi']:.3f} m "
                   f"({doc['sim_time_s']:.0f} s simulated in {doc['wall_time_s']:.0f} s)", err=True)

    click.echo(f"{len(names) * seeds} runs of {iterations} laps on setup {scenario.name}...", err=True)
    from uwb_ibe.campaign import CampaignError

    try:
        docs = run_many(setup, names, range(seeds), iterations, out=out, workers=workers, progress=progress,
                        scheduler=scheduler)
    except CampaignError as exc:
        raise click.ClickException(str(exc)) from None
    rows = summarise(docs, (lo, hi))
    click.echo(write_summary(rows, out))
    plot_compare(docs, out / "laps.png", title=f"setup {scenario.name}, {seeds} seed(s)")
    written = [f"{out}/summary.md", f"{out}/summary.csv", f"{out}/laps.png"]
    learned = {}
    for fw in names:
        f = out / fw / "seed0" / "theta.npz"
        if f.exists():
            from protocol.bias import BiasProfiles, make_parametrization

            z = np.load(f)
            param = make_parametrization(str(z["kind"]), int(z["n_basis"]), float(z["path_length"]))
            learned[fw] = BiasProfiles(param, z["theta_mean"], z["theta_var"], float(z["variance_floor"]))
    if learned:
        from protocol.path import ReferencePath
        from sim.bias_field import true_range_error_profile
        from uwb_ibe.plots import plot_profiles

        truth = true_range_error_profile(scenario, ReferencePath(scenario.waypoints))
        plot_profiles(truth, learned, out / "profiles.png",
                      title=f"setup {scenario.name}: learned bias profiles after {iterations} laps (seed 0)")
        written.append(f"{out}/profiles.png")
    click.echo("wrote " + ", ".join(written))


@main.command()
@click.option("--out", type=OutputDir(), default=Path("docs"), show_default=True,
              help="Directory for results.md, figures/ and runs/ (runs already there are reused).")
@click.option("--seeds", type=click.IntRange(min=1), default=3, show_default=True, help="Seeds per experiment.")
@click.option("--scale", type=FiniteFloatRange(min=0.001), default=1.0, show_default=True,
              help="Multiplies every experiment's lap count (0.02: a quick smoke run).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Parallel runs on the local cluster [default: CPU cores].")
@click.option("--scheduler", type=SchedulerAddress(), default=None, help=SCHEDULER_HELP)
@click.option("--page-only", is_flag=True, help="Fly nothing: write the page from the runs already in OUT/runs.")
def results(out, seeds, scale, workers, scheduler, page_only):
    """Reproduce the thesis's experiments and write OUT/results.md with its figures.

    Fig. 4-2 (SBE match/mismatch/real, N_b 11 and 3, A and B), Fig. 5-2 (IBE N_c 6 and 8, A and
    B), Fig. 6-2/6-3 (RIBE with base and mc, A and B), F-3 (variance only), F-4 (constant bias),
    plus the oracle and robust baselines; each claim is computed from the runs, which run on
    Dask (a local cluster, or --scheduler's) and are written as they arrive; an interrupted run
    resumes from the runs it finished.
    """
    from uwb_ibe.results import load_runs, run_experiments, write_results

    def progress(k, n, label, seed, doc):
        laps = doc["iterations"]
        last = f", last MAE ξ {laps[-1]['mae_xi']:.3f} m" if laps else ""
        lost = f", lost the vehicle: {doc['diverged']}" if "diverged" in doc else ""
        click.echo(f"[{k}/{n}] {label} seed {seed}: {len(laps)} laps{last}{lost} ({doc['wall_time_s']:.0f} s)", err=True)

    from uwb_ibe.campaign import CampaignError

    try:
        docs = load_runs(out) if page_only else run_experiments(out, seeds, scale, workers, progress, scheduler)
    except CampaignError as exc:
        raise click.ClickException(str(exc)) from None
    if not docs:
        raise click.ClickException(f"no runs in {out / 'runs'}: run without --page-only first")
    if page_only:  # the page says how many seeds it is from: those of the runs, not the option's default
        seeds = max(len(runs) for runs in docs.values())
    command = f"uwb-ibe results --out {out} --seeds {seeds}" + (f" --scale {scale:g}" if scale != 1.0 else "")
    page = write_results(docs, out, seeds, command)
    click.echo(f"wrote {page}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


@main.command()
@click.option("--setup", default="A-real", show_default=True,
              help="Scenario name or TOML file (a realistic one: A-real, B-real, or your own arena's).")
@click.option("--laps", type=click.IntRange(min=2), default=20, show_default=True,
              help="Laps of each flight (the statistics settle with ~2000 ranges per anchor).")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Simulation seed.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the report (every statistic, per anchor) to this JSON file.")
@click.option("--logs", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Instead of flying: the statistics of a recorded flight with ground truth (hello.msgpack "
                   "and lap_NNNN.msgpack with true_position, the on-disk format), e.g. your own arena's, to "
                   "put beside a scenario's.")
def calibrate(setup, laps, seed, json_out, logs):
    """Compare a scenario's simulated errors with a real arena's.

    Flies `base` on the scenario, computes the error statistics of a real two-way-ranging flight
    through obstacles from the saved logs (per-anchor offsets, LOS and NLOS error distributions,
    spatial repeatability, range rate, barometer, accelerometer), flies the behaviour rows
    (`robust` against `base`; `base` with the true constant offsets and variances), and prints
    each beside the real flight's value and the band a realistic scenario must fall in
    (sim/README.md, "Calibration"). Exits 1 if a row is outside its band.
    """
    from uwb_ibe.calibrate import calibrate as run_calibration, format_table, recorded_report

    if logs is not None:
        from onboard.sources import read_recorded_flight

        try:
            hello, laps_logged = read_recorded_flight(logs)
            report = recorded_report(laps_logged, np.asarray(hello["anchors"], dtype=np.float64), str(logs))
        except (ValueError, KeyError) as exc:
            raise click.ClickException(str(exc) if str(logs) in str(exc) else f"{logs}: {exc}") from None
    else:
        scenario = _load_scenario(setup)
        report = run_calibration(scenario, laps, seed, progress=lambda text: click.echo(text, err=True))
    click.echo(format_table(report))
    if json_out is not None:
        doc = {"setup": report["setup"], "laps": laps, "seed": seed, "mae_p": report["mae_p"], "notes": report["notes"],
               "stats": report["stats"], "rows": {k: {"values": v, "holds": h} for k, (v, h) in report["checks"].items()}}
        write_json_atomic(json_out, doc)
    if not all(h for _, h in report["checks"].values()):
        sys.exit(1)


@main.group()
def analyse():
    """Analyses of a set-up (no flight learns anything)."""


@analyse.command("observability")
@click.option("--setup", default="A", show_default=True, help="Scenario name or TOML file.")
@click.option("--framework", "frameworks", default="ibe,ribe", show_default=True, metavar="NAMES",
              help="Comma-separated lap MAPs to analyse: ibe (a bias trajectory per anchor), ribe or ribe-thesis "
                   "(one offset per anchor, the line-of-sight ranges), sbe, sbe-3 or sbe-const (the SBE's augmented "
                   "state over one lap in batch form: a Fourier profile of η per anchor).")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Simulation seed of the analysed lap.")
@click.option("--lap", type=click.IntRange(min=1), default=2, show_default=True,
              help="Which lap of a base flight is analysed (lap 1 starts off the path).")
@click.option("--candidates", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="A file of candidate layouts, one per line: 'add X Y Z' (an extra anchor) or 'move K X Y Z'; "
                   "each is ranked by the worst-determined shift of the trajectory it leaves.")
@click.option("--validate-seeds", type=click.IntRange(min=0), default=0, show_default=True,
              help="Also check the predicted spread of θ after one lap against the spread over this many seeds "
                   "(0: no check; 8 takes ~1 min per framework).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("observability-out"),
              show_default=True, help="Directory for observability.md, observability.json and the plots.")
def analyse_observability(setup, frameworks, seed, lap, candidates, validate_seeds, out):
    """Local observability of a lap's MAP on a set-up (appendix E's question).

    Flies one lap of `base`, sets the framework's lap MAP up on it and, at the truth, computes the
    Fisher information: its weakest directions and what they move, the Cramér–Rao std of a common
    shift of the trajectory, per anchor along the path the predicted std of its range bias and of
    the range errors the RLS learns from, how much of the true range errors the bias model cannot
    represent, and where the MAP's optimum lies (solved from the truth). Writes a table, a JSON
    file and one plot per framework.
    """
    from uwb_ibe.observability import (FRAMEWORKS as ANALYSED, analyse as analyse_lap, lap_model, rank_candidates,
                                       read_candidates, validate_theta_spread, write_report)
    from uwb_ibe.flight import fly

    names = [f.strip() for f in frameworks.split(",") if f.strip()]
    bad = [f for f in names if f not in ANALYSED]
    if bad or not names:
        raise click.BadParameter(f"{', '.join(bad) or 'nothing'}: the lap MAPs analysed are {', '.join(ANALYSED)}",
                                 param_hint="--framework")
    layouts = None
    if candidates is not None:
        try:
            layouts = read_candidates(candidates)
        except ValueError as exc:
            raise click.ClickException(str(exc)) from None
    scenario = _load_scenario(setup)
    click.echo(f"flying lap {lap} of base on {scenario.name} (seed {seed})", err=True)
    lap_log = fly(scenario, "base", lap, seed, keep_logs=True).logs[lap - 1]
    results, ranked, validation = {}, None, {}
    for fw in names:
        click.echo(f"{fw}: Fisher information at the truth, and the MAP's optimum", err=True)
        r = analyse_lap(lap_model(scenario, fw, log=lap_log))
        results[(scenario.name, fw)] = r
        click.echo(f"  {fw}: shift std x {r['shift_std'][0]:.3f} y {r['shift_std'][1]:.3f} z {r['shift_std'][2]:.3f} m; "
                   f"optimum {r['optimum']['position_error_median']:.3f} m from the truth (median), the onboard "
                   f"estimate {r['onboard_position_error_median']:.3f} m")
        if validate_seeds and fw.startswith("sbe"):
            click.echo(f"{fw}: no θ spread check (it runs the server's lap update; an SBE learns onboard)", err=True)
        elif validate_seeds:
            click.echo(f"{fw}: θ after one lap over {validate_seeds} seeds", err=True)
            try:
                validation[(scenario.name, fw)] = validate_theta_spread(scenario, fw, validate_seeds, lap)
            except ValueError as exc:
                raise click.ClickException(str(exc)) from None
    if layouts:
        click.echo(f"ranking {len(layouts)} candidate layouts ({names[0]})", err=True)
        try:
            ranked = rank_candidates(scenario, names[0], layouts, log=lap_log)
        except ValueError as exc:
            raise click.ClickException(str(exc)) from None
    command = (f"uwb-ibe analyse observability --setup {setup} --framework {','.join(names)} --seed {seed} --lap {lap}"
               + (f" --candidates {candidates.name}" if candidates else "")
               + (f" --validate-seeds {validate_seeds}" if validate_seeds else "") + f" --out {out}")
    files = write_report(results, out, ranked, validation or None, command)
    click.echo("wrote " + ", ".join(str(f) for f in files))


@main.command()
@click.argument("directory", type=click.Path(path_type=Path))
@click.option("--laps", type=click.IntRange(min=1), default=2, show_default=True,
              help="Fit on the first N laps; the laps after them check the result (at least one needed).")
@click.option("--fit", "fit_keys", default="accel_std,gyro_std,uwb_std,baro_std", show_default=True, metavar="KEYS",
              help="The comma-separated noise settings to fit (the others stay as they start).")
@click.option("--max-evals", type=click.IntRange(min=1), default=200, show_default=True,
              help="Most likelihood evaluations (each a run of the estimator over the fitted laps).")
@click.option("--out", type=OutputFile(), default=Path("tuning.toml"), show_default=True,
              help="The tuning file to write (TOML KEY = VALUE lines, as --tuning FILE takes).")
@_tuning_options("Start from this noise setting instead of the recording's own (accel_std, gyro_std, uwb_std, "
                  "baro_std); the report's 'before'.")
@click.option("--quiet", is_flag=True, help="No progress lines on stderr.")
def tune(directory, laps, fit_keys, max_evals, out, settings, tuning_file, quiet):
    """Learn the onboard estimator's (and the MAP's) noise settings from a recorded flight.

    DIRECTORY holds a recorded flight in the on-disk format (hello.msgpack, lap_NNNN.msgpack). The
    base estimator is re-run over the first --laps laps for candidate accel_std, gyro_std, uwb_std
    and baro_std, and the settings that maximise the Gaussian log-likelihood of its range and
    barometer innovations are kept (Nelder-Mead over their logarithms). The report shows, on the
    later laps, the innovation log-likelihood per range and per barometer reading and (with ground
    truth) the base replay's median position error, before and after; --out gets the tuning file
    that `onboard replay --tuning` and `offboard replay --tuning` take (docs/importing.md).
    """
    from protocol.tuning import MapTuning, TuningError, parse_tuning
    from uwb_ibe.tune import TUNED_KEYS, TuneError, format_report, tune_flight, write_tuning_file

    keys = tuple(k.strip() for k in fit_keys.split(",") if k.strip())
    unknown = [k for k in keys if k not in TUNED_KEYS]
    if unknown or not keys:
        raise click.BadParameter(f"{', '.join(unknown) or 'nothing'}: tune fits {', '.join(TUNED_KEYS)}",
                                 param_hint="--fit")
    start = _tuning_overrides(tuning_file, settings)
    other = sorted(set(start) - set(TUNED_KEYS))
    if other:
        raise click.ClickException(f"tuning.{other[0]} is not a noise setting tune starts from "
                                   f"(allowed: {', '.join(TUNED_KEYS)})")
    try:
        parse_tuning(MapTuning, start)
    except TuningError as exc:
        raise click.ClickException(str(exc)) from None
    if not directory.is_dir():
        raise click.ClickException(f"{directory}: not a directory (a recorded flight: hello.msgpack, lap_NNNN.msgpack)")
    try:
        result = tune_flight(directory, laps=laps, keys=keys, start=start, max_evals=max_evals,
                             progress=None if quiet else (lambda text: click.echo(text, err=True)))
    except (ValueError, KeyError) as exc:
        raise click.ClickException(" ".join(str(exc).split())) from None
    click.echo(format_report(result))
    if out.parent != Path(""):
        out.parent.mkdir(parents=True, exist_ok=True)
    write_tuning_file(out, result)
    click.echo(f"wrote {out}")


def _vector(text: str | None, what: str, n: int = 3):
    if text is None:
        return None
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(np.isfinite(values)):
        raise click.BadParameter(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return np.array(values)


@main.group("import")
def import_group():
    """Import a recorded flight into the on-disk lap-log format (protocol/README.md §8)."""


def _import_options(f):
    """The options every importer takes (docs/importing.md)."""
    options = [
        click.option("--out", type=OutputDir(new=True), required=True,
                     help="New directory for hello.msgpack, lap_NNNN.msgpack and groundtruth.npz (written whole or not at all)."),
        click.option("--tag-offset", default=None, metavar="X,Y,Z", help="The UWB tag in the body frame, m (for the ground truth)."),
        click.option("--gate", default=None, metavar="X,Y,Z", help="Split laps where the vehicle passes this point (m) "
                     "in the direction of most passes."),
        click.option("--gate-radius", type=FiniteFloatRange(min=0.01), default=1.0, show_default=True,
                     help="A pass of the gate comes within this distance, m."),
        click.option("--lap-times", default=None, metavar="T0,T1,...", help="Instead of --gate: the lap boundaries, s."),
        click.option("--waypoints", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                     help="The path's waypoints, CSV rows x,y,z (m) [default: the flight's average loop]."),
        click.option("--airborne-above", type=FiniteFloatRange(), default=None, metavar="Z",
                     help="Use only the time the vehicle is above Z m (ground truth, else the barometer above its start)."),
        click.option("--start-position", default=None, metavar="X,Y,Z",
                     help="Where the vehicle stood at the start, m [default: multilateration of the first ranges]."),
        click.option("--truth-in-logs", is_flag=True, help="Also put the ground truth into the lap logs (true_*), and "
                     "line-of-sight labels of the ranges from it (range_los: the classifier's precision and recall)."),
        click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
                     help="The vehicle's noise model: accel_std (m/s² per sample), gyro_std (rad/s), uwb_std (m), "
                          "baro_std (m) [default: the thesis's 3.4, 0.14, 0.05, 0.44]; gyro_bias_std (rad/s) and "
                          "gyro_bias_walk (rad/s/√s) of the estimator's gyro-bias state [default: 0, no such state]; "
                          "the hardware's offset_deviation_std (m: the anchors' offsets a common delay plus "
                          "deviations of this scale) [default: 0, free offsets]. All go into the recording's hello, "
                          "which the replays read."),
        click.option("--tuning", "tuning_file", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                     help="A vehicle profile (profiles/): a TOML file of KEY = VALUE lines, as --set (--set wins)."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def _do_import(read, out, tag_offset, gate, gate_radius, lap_times, waypoints, airborne_above, start_position,
               truth_in_logs, settings, tuning_file):
    """Read a Recording with ``read(tag_offset)`` and import it (uwb_ibe.importing)."""
    from onboard.estimator import CONFIG_TUNING_KEYS, EstimatorConfig, config_with_tuning
    from protocol.tuning import HARDWARE_KEYS, RibeTuning, TuningError, parse_tuning
    from uwb_ibe.importing import RecordingError, import_recording

    overrides = _tuning_overrides(tuning_file, settings)
    allowed = (*CONFIG_TUNING_KEYS, "offset_deviation_std")
    for key in overrides:
        if key not in allowed:
            raise click.BadParameter(f"unknown key {key!r} (allowed: {', '.join(allowed)})",
                                     param_hint="--set/--tuning")
    hardware = {k: v for k, v in overrides.items() if k in HARDWARE_KEYS}
    try:
        config = config_with_tuning(EstimatorConfig(), {k: v for k, v in overrides.items() if k not in HARDWARE_KEYS})
        parse_tuning(RibeTuning, hardware)
    except (ValueError, TuningError) as exc:
        raise click.BadParameter(str(exc), param_hint="--set/--tuning") from None
    if (gate is None) == (lap_times is None):
        raise click.UsageError("give exactly one of --gate X,Y,Z and --lap-times T0,T1,...")
    times = None
    if lap_times is not None:
        try:
            times = [float(t) for t in lap_times.split(",")]
        except ValueError:
            raise click.BadParameter(f"--lap-times must be comma-separated seconds, got {lap_times!r}") from None
    try:
        wp = None
        if waypoints is not None:
            wp = np.loadtxt(waypoints, delimiter=",", ndmin=2, comments="#")
            if wp.shape[1] != 3:
                raise RecordingError(f"{waypoints}: waypoints must have 3 columns x,y,z")
        rec = read(_vector(tag_offset, "--tag-offset") if tag_offset else (0.0, 0.0, 0.0))
        summary = import_recording(rec, out, gate=_vector(gate, "--gate"), lap_times=times, waypoints=wp,
                                   airborne_above=airborne_above, truth_in_logs=truth_in_logs, config=config,
                                   hardware=hardware,
                                   gate_radius=gate_radius, start_position=_vector(start_position, "--start-position"))
    except (RecordingError, ValueError, OSError) as exc:
        raise click.ClickException(" ".join(str(exc).split())) from None
    click.echo(f"wrote {out}: {summary['laps']} laps, {rec.anchors.shape[0]} anchors"
               + (", ground truth in groundtruth.npz" if rec.truth is not None else ""))


@import_group.command("csv")
@click.argument("directory", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--anchors", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Anchors CSV (id,x_m,y_m,z_m) [default: DIRECTORY/anchors.csv].")
@_import_options
def import_csv(directory, anchors, **options):
    """Import a flight recorded as CSV files (imu.csv, uwb.csv, baro.csv, optional groundtruth.csv
    and anchors.csv; the layout and units in docs/importing.md).

    The onboard estimate is computed by the vehicle runner over the recorded sensors (no ground
    truth used); the ground truth goes to OUT/groundtruth.npz, which `onboard replay` reads.
    """
    from uwb_ibe.importing import read_csv_flight

    _do_import(lambda offset: read_csv_flight(directory, anchors, offset), **options)


@import_group.command("crazyflie")
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--anchors", type=click.Path(exists=True, dir_okay=False, path_type=Path), required=True,
              help="Anchors CSV (id,x_m,y_m,z_m), the ids the estDistance events use.")
@_import_options
def import_crazyflie(logs, anchors, **options):
    """Import Crazyflie micro-SD event logs (LOGS: one or more files, merged in time order).

    Reads the estimator's event triggers: estAcceleration (g), estGyroscope (deg/s), estBarometer
    (baro.asl, m), estDistance (anchor id, distance m) and, as ground truth, estPose (x, y, z, qx,
    qy, qz, qw). The format is decoded here (docs/importing.md); nothing of Bitcraze's is needed.
    """
    from uwb_ibe.crazyflie import read_crazyflie_logs

    _do_import(lambda offset: read_crazyflie_logs(list(logs), anchors, offset), **options)

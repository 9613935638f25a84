"""The library API: fly, replay, import, serve, compare and analyse from Python.

``import uwb_ibe`` gives these names (docs/api.md shows each in use); the CLI commands call the
same functions. Every entry point runs BLAS single-threaded (``single_threaded_blas``): the
estimators' matrices are at most ~100 × 100, campaigns run one process per core, and a
multi-threaded BLAS call that waits for a busy core costs milliseconds of a 5 ms period.

* ``load_scenario(setup)`` — a shipped set-up by name (A, B, A-real, ...) or a scenario TOML file;
* ``fly(scenario, framework, laps, seed)`` — a simulated flight, with an in-process server for
  the frameworks that learn offboard, or the server at ``server``;
* ``replay(directory, framework)`` — a recorded flight (``onboard fly --save-logs`` or an import)
  flown again by the onboard estimator and controller, learning in-process or on ``server``;
* ``replay_offboard(directory, framework)`` — the server's pipeline over a recording's laps as
  they were flown (θ, range errors, MAP trajectories and diagnostics per lap, on disk);
* ``import_csv`` / ``import_crazyflie`` — a real flight's logs into that recorded format;
* ``local_server()`` — a loopback offboard server in this process, for ``fly``'s ``server``;
* ``compare_frameworks(setup, frameworks, seeds, laps)`` — every framework × seed on a Dask cluster;
* ``analyse_observability(scenario, framework)`` — what one lap's data determine (Fisher
  information, the MAP's optimum);
* ``plot_profiles(scenario, learned, out)`` — learned profiles against the simulator's truth.

The extension points are ``typing.Protocol``\\ s: ``SensorSource`` (what the vehicle runner
reads, ``uwb_ibe.onboard.sources``), ``LapPipeline`` (what the server runs on a lap,
``uwb_ibe.offboard.frameworks``).
"""
from __future__ import annotations

import functools
import os
from pathlib import Path

__all__ = ["load_scenario", "fly", "replay", "replay_offboard", "import_csv", "import_crazyflie", "local_server",
           "compare_frameworks", "analyse_observability", "plot_profiles", "single_threaded_blas"]

_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas() -> None:
    """BLAS and OpenMP at one thread in this process (threadpoolctl) and in the processes it
    starts (the environment variables they read at start-up), unless the user set
    OPENBLAS_NUM_THREADS / OMP_NUM_THREADS / MKL_NUM_THREADS: then their value holds."""
    from threadpoolctl import threadpool_limits

    for var in _THREAD_VARIABLES:
        os.environ.setdefault(var, "1")
    threadpool_limits(limits=int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas")
    threadpool_limits(limits=int(os.environ["OMP_NUM_THREADS"]), user_api="openmp")


def _entry_point(function):
    @functools.wraps(function)
    def wrapped(*args, **kwargs):
        single_threaded_blas()
        return function(*args, **kwargs)
    return wrapped


@_entry_point
def load_scenario(setup):
    """A ``uwb_ibe.sim.scenario_model.Scenario``: a shipped set-up's name (``sim/scenarios/NAME.toml``) or the
    path of a scenario TOML file. ScenarioError names what is wrong in a file."""
    from uwb_ibe.sim.scenario import load_scenario as load

    return load(str(setup))


@_entry_point
def fly(scenario, framework: str = "base", laps: int = 10, seed: int = 0, *, server: str | None = None,
        mode: str = "lockstep", timeout_s: float = 30.0, save_logs=None, on_lap=None, keep_logs: bool = False):
    """Fly ``laps`` laps of ``scenario`` (a Scenario or a set-up name) with ``framework`` in the
    simulator, seed ``seed``; returns a ``uwb_ibe.flight.FlightResult`` (``iterations``: one
    metrics row per lap — MAE p m, MAE v m/s, MAE ξ m, MAE ξ̇ m/s, ...).

    A framework that learns offboard talks to the server at ``server`` (a ZeroMQ endpoint, in
    ``mode`` lockstep or realtime, each lap's end waiting up to ``timeout_s`` s for θ) or, with no
    server given, to a loopback server started in this process for the flight. save_logs: a
    directory for the lap logs (``replay`` and ``offboard replay`` read it); on_lap(row): each
    lap's metrics row as it ends; keep_logs: the lap logs in ``FlightResult.logs``.
    ``uwb_ibe.onboard.runner.FlightDiverged`` when the vehicle is lost."""
    from contextlib import ExitStack

    from uwb_ibe.protocol.frameworks import get_framework
    from uwb_ibe.compare import local_server as start_local
    from uwb_ibe.flight import fly as fly_scenario, vehicle_link

    if isinstance(scenario, (str, Path)):
        scenario = load_scenario(scenario)
    with ExitStack() as stack:
        link = None
        if get_framework(framework).needs_server:
            endpoint = server if server is not None else stack.enter_context(start_local())
            link = vehicle_link(scenario, framework, seed, endpoint, mode=mode, timeout_s=timeout_s)
            stack.callback(link.close)
        return fly_scenario(scenario, framework, laps, seed, link=link, on_lap=on_lap, keep_logs=keep_logs,
                            save_logs=save_logs)


@_entry_point
def replay(directory, framework: str = "base", *, server: str | None = None, tuning: dict | None = None,
           on_lap=None, timeout_s: float = 30.0) -> dict:
    """Fly the recorded flight in ``directory`` again with ``framework`` (the onboard estimator
    and controller on the recorded sensors); returns its metrics document (``iterations``: a
    row per lap, with MAE p where the recording has ground truth). A framework that learns
    offboard gets an in-process session, or the server at ``server``. tuning: keys over the
    recording's hello tuning (e.g. ``{"accel_std": 0.5}``; TuningError for a key or value the
    framework does not take). ValueError for a recording that cannot be replayed so."""
    from uwb_ibe.onboard_replay import replay_with_server

    return replay_with_server(directory, framework, server=server, timeout_s=timeout_s, tuning=tuning,
                              on_lap=on_lap)


@_entry_point
def replay_offboard(directory, framework: str | None = None, out="replay-out", *, tuning: dict | None = None,
                    progress=None) -> list:
    """Run one server session of ``framework`` (default: the recorded one) over the lap logs in
    ``directory`` (hello.msgpack and lap_NNNN.msgpack), no socket: per lap theta_j.npz,
    range_errors_j.npz, trajectory_j.npz and diagnostics.json in ``out``; returns the per-lap
    summaries (``iteration``, ``status``, ``diagnostics``, ``timings`` s). tuning: keys over
    the hello's (TuningError for one the framework does not take)."""
    from uwb_ibe.offboard.replay import hello_with_tuning, replay as run_pipeline
    from uwb_ibe.onboard.sources import read_recorded_flight
    from uwb_ibe.protocol.logfiles import lap_files

    hello, _ = read_recorded_flight(directory)
    if tuning:
        hello = hello_with_tuning(hello, framework or hello["framework"], tuning)
    return run_pipeline(hello, lap_files(directory), out, framework=framework, progress=progress)


def _import(recording, out, gate, lap_times, waypoints, airborne_above, truth_in_logs) -> dict:
    from uwb_ibe.importing import import_recording

    return import_recording(recording, out, gate=gate, lap_times=lap_times, waypoints=waypoints,
                            airborne_above=airborne_above, truth_in_logs=truth_in_logs)


@_entry_point
def import_csv(directory, out, *, anchors=None, gate=None, lap_times=None, waypoints=None,
               airborne_above: float | None = None, tag_offset=(0.0, 0.0, 0.0), truth_in_logs: bool = False) -> dict:
    """Import the CSV flight in ``directory`` (docs/importing.md gives the layout) into ``out``
    as lap logs that ``replay`` reads; returns the import's summary (laps, their times).

    anchors: the anchors' CSV if not ``directory``/anchors.csv; laps are cut where the truth
    passes ``gate`` (x, y, z m), at ``lap_times`` (s), or not at all; waypoints (N, 3) m: the
    path, else the average loop; airborne_above (m): only the airborne part; tag_offset (m, body
    frame): the tag from the truth's body origin; truth_in_logs: the truth in every lap log.
    RecordingError names what is wrong in the files."""
    from uwb_ibe.recording import read_csv_flight

    return _import(read_csv_flight(directory, anchors, tag_offset), out, gate, lap_times, waypoints, airborne_above,
                   truth_in_logs)


@_entry_point
def import_crazyflie(logs, anchors, out, *, gate=None, lap_times=None, waypoints=None,
                     airborne_above: float | None = None, tag_offset=(0.0, 0.0, 0.0), truth_in_logs: bool = False) -> dict:
    """As ``import_csv`` for a Crazyflie's uSD logs (``logs``: their paths, in order) and the
    anchors' CSV ``anchors``."""
    from uwb_ibe.crazyflie import read_crazyflie_logs

    return _import(read_crazyflie_logs([str(p) for p in logs], anchors, tag_offset), out, gate, lap_times, waypoints,
                   airborne_above, truth_in_logs)


def local_server():
    """A context manager: a loopback ``uwb_ibe.offboard.server.OffboardServer`` in a thread of this
    process; yields its endpoint (for ``fly``'s or ``replay``'s ``server``)."""
    from uwb_ibe.compare import local_server as start_local

    single_threaded_blas()
    return start_local()


@_entry_point
def compare_frameworks(setup: str, frameworks=("base", "mc"), seeds: int = 3, laps: int = 15, *, out=None,
            workers: int | None = None, scheduler: str | None = None, progress=None) -> dict:
    """Fly every framework × seed 0..seeds−1 of ``setup`` for ``laps`` laps on Dask (a local
    cluster of ``workers`` processes, or the scheduler at ``scheduler``); returns
    {(framework, seed): metrics document}, each also written to OUT/<framework>/seed<k>/ when
    ``out`` is given. ``uwb_ibe.compare.summarise`` turns it into the summary table's rows."""
    from uwb_ibe.compare import run_many

    return run_many(setup, list(frameworks), range(int(seeds)), laps, out=out, workers=workers, progress=progress,
                    scheduler=scheduler)


@_entry_point
def analyse_observability(scenario, framework: str = "ribe", seed: int = 0, lap: int = 2) -> dict:
    """What lap ``lap`` of a base flight of ``scenario`` (seed ``seed``) determines for
    ``framework``'s lap MAP (``uwb_ibe.observability.analyse``): the Cramér–Rao std of a common
    shift of the lap (``shift_std``, (3,) m), the weakest directions and the MAP's optimum."""
    from uwb_ibe.flight import fly as fly_scenario
    from uwb_ibe.observability import analyse, lap_model

    if isinstance(scenario, (str, Path)):
        scenario = load_scenario(scenario)
    log = fly_scenario(scenario, "base", lap, seed, keep_logs=True).logs[lap - 1]
    return analyse(lap_model(scenario, framework, log=log))


def plot_profiles(scenario, learned: dict, out, title: str = "") -> None:
    """Every anchor's learned mean ± std profile (``learned``: label → uwb_ibe.protocol.bias.BiasProfiles,
    e.g. ``{"mc": fly(...).bias}``) against the simulator's true range error along the path of
    ``scenario`` (a Scenario or a set-up name), Fig. 2-2 style, into the image file ``out``."""
    from uwb_ibe.protocol.path import ReferencePath
    from uwb_ibe.sim.bias_field import true_range_error_profile
    from uwb_ibe.plots import plot_profiles as plot

    if isinstance(scenario, (str, Path)):
        scenario = load_scenario(scenario)
    plot(true_range_error_profile(scenario, ReferencePath(scenario.waypoints)), learned, out, title=title)

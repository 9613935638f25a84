"""``uwb-ibe onboard``: the vehicle process — fly a scenario, replay a recorded flight."""
from __future__ import annotations

from pathlib import Path

import click

from uwb_ibe.protocol.frameworks import FRAMEWORK_NAMES, FRAMEWORKS, tdoa_refusal
from uwb_ibe.cli.options import (FRAMEWORKS_OFFBOARD, SEED, Endpoint, FiniteFloatRange, OutputDir, VehicleId,
                                 frameworks_help, load_scenario, tuning_options, tuning_overrides)

__all__ = ["onboard", "onboard_fly", "onboard_replay"]


@click.group()
def onboard():
    """The vehicle process: simulator, online estimator, controller."""


@onboard.command("fly")
@click.option("--setup", default="A", show_default=True,
              help="Scenario: a shipped name (A, B) or the path of a scenario TOML file.")
@click.option("--framework", type=click.Choice(FRAMEWORK_NAMES), default="base", show_default=True,
              help=frameworks_help(FRAMEWORK_NAMES) + ". Those that learn offboard ("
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
@click.option("--vehicle-id", type=VehicleId(), default=None,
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
    from uwb_ibe.protocol.transport import CurveKeyError
    from uwb_ibe.flight import FlightDiverged, fly_to_dir

    scenario = load_scenario(setup)
    if scenario.sensors.tdoa and (refusal := tdoa_refusal(framework)):
        raise click.ClickException(f"scenario {scenario.name} measures TDOA range differences: {refusal}")
    if FRAMEWORKS[framework].needs_server and server is None:
        raise click.ClickException(f"framework {framework} learns offboard: give --server URL "
                                   "(start a server with `uwb-ibe offboard serve`)")

    def progress(row):
        if quiet:
            return
        extra = f"  θ after {row['offboard_latency_s']:.2f} s" if "offboard_latency_s" in row else ""
        extra += "  (degraded: no θ)" if row.get("degraded") else ""
        if "mae_xi" in row:
            click.echo(f"[{framework} seed {seed}] {row['iteration']}/{iterations}  " + _lap_line(row)[8:] + extra,
                       err=True)
        else:  # realtime: the MAE is computed after the flight
            click.echo(f"[{framework} seed {seed}] {row['iteration']}/{iterations}  {row['duration_s']:6.2f} s  "
                       f"θ from lap {row.get('theta_from_lap', 0)}  worst step "
                       f"{1e3 * row.get('worst_step_interval_s', 0):.1f} ms" + extra, err=True)

    try:
        doc = fly_to_dir(scenario, framework, iterations, seed, out, server=server, mode=mode, timeout_s=timeout,
                         vehicle_id=vehicle_id, save_logs=save_logs, curve_keys=curve_keys, on_lap=progress)
    except CurveKeyError as exc:
        raise click.ClickException(str(exc)) from None
    except FlightDiverged as exc:
        raise click.ClickException(f"flight diverged: {exc} (the laps before it are in {out / 'metrics.json'})") from None
    click.echo(f"wrote {out / 'metrics.json'}  ({len(doc['iterations'])} laps, "
               f"{doc['sim_time_s']:.1f} s simulated in {doc['wall_time_s']:.1f} s)")


def _lap_line(row: dict) -> str:
    return (f"lap {row['iteration']:3d}  {row['duration_s']:6.2f} s  ranges {row['n_range']:5d}  "
            f"MAE p {row['mae_p']:.3f} m  v {row['mae_v']:.3f} m/s  "
            f"ξ {row['mae_xi']:.3f} m  ξ̇ {row['mae_xi_dot']:.3f} m/s")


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
@click.option("--vehicle-id", type=VehicleId(), default=None,
              help="Vehicle id on the server (each replay gets its own session) [default: replay-FRAMEWORK].")
@click.option("--out", type=OutputDir(), default=Path("replay-out"), show_default=True,
              help="Directory for metrics.json.")
@tuning_options("Replace a tuning key of the recording's hello: the vehicle's noise model (accel_std, gyro_std, "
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
    from uwb_ibe.onboard.runner import FlightDiverged
    from uwb_ibe.metrics import write_json_atomic
    from uwb_ibe.onboard_replay import REPLAY_SCHEMA, replay_with_server

    tuning = tuning_overrides(tuning_file, settings)

    def progress(row):
        if not quiet:
            err = (f"  MAE p {row['mae_p']:.3f} m  median {row['median_p']:.3f} m" if "mae_p" in row else "")
            click.echo(f"[replay {framework}] lap {row['iteration']:3d}  {row['duration_s']:6.2f} s  "
                       f"ranges {row['n_range']:5d}{err}" + ("  (degraded: no θ)" if row.get("degraded") else ""),
                       err=True)

    try:
        doc = replay_with_server(directory, framework, server=server, timeout_s=timeout, vehicle_id=vehicle_id,
                                 tuning=tuning, on_lap=progress)
    except (ValueError, KeyError) as exc:  # TuningError among them
        raise click.ClickException(str(exc)) from None
    except FlightDiverged as exc:
        # the laps replayed before it are kept, with the reason
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "metrics.json", {"schema": REPLAY_SCHEMA, "framework": framework,
                                                 "recording": str(directory),
                                                 "iterations": list(exc.iterations), "diverged": str(exc)})
        raise click.ClickException(f"the replayed estimate diverged: {exc} ({len(exc.iterations)} laps before it "
                                   f"in {out / 'metrics.json'})") from None
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "metrics.json", doc)
    click.echo(f"wrote {out / 'metrics.json'}  ({len(doc['iterations'])} laps replayed in {doc['wall_time_s']:.1f} s)")

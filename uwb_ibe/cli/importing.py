"""``uwb-ibe import``: a recorded flight (CSV files, Crazyflie logs) into the on-disk lap-log format
(``uwb_ibe.recording``, ``uwb_ibe.crazyflie``, ``uwb_ibe.importing``)."""
from __future__ import annotations

from pathlib import Path

import click

from uwb_ibe.cli.options import FiniteFloatRange, OutputDir, tuning_overrides, vector

__all__ = ["import_group", "import_csv", "import_crazyflie"]


@click.group("import")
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
        click.option("--raw-accel", is_flag=True, help="Keep the accelerometer as logged [default: its z axis "
                     "scaled to read g where the vehicle stands still and upright (before take-off, after landing), "
                     "as a Crazyflie's firmware scales it; none where it never does]."),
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
               raw_accel, truth_in_logs, settings, tuning_file):
    """Read a Recording with ``read(tag_offset)`` and import it (uwb_ibe.importing)."""
    from uwb_ibe.importing import import_recording, read_waypoints
    from uwb_ibe.onboard.runner import FlightDiverged
    from uwb_ibe.recording import RecordingError
    from uwb_ibe.tuning_files import import_tuning

    try:
        config, hardware = import_tuning(tuning_overrides(tuning_file, settings))
    except ValueError as exc:  # TuningError among them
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
        wp = read_waypoints(waypoints) if waypoints is not None else None
        rec = read(vector(tag_offset, "--tag-offset") if tag_offset else (0.0, 0.0, 0.0))
        summary = import_recording(rec, out, gate=vector(gate, "--gate"), lap_times=times, waypoints=wp,
                                   airborne_above=airborne_above, truth_in_logs=truth_in_logs, config=config,
                                   hardware=hardware, raw_accel=raw_accel,
                                   gate_radius=gate_radius, start_position=vector(start_position, "--start-position"))
    except (RecordingError, ValueError, OSError) as exc:
        raise click.ClickException(" ".join(str(exc).split())) from None
    except FlightDiverged as exc:   # the recording's sensors cannot carry the onboard estimate
        raise click.ClickException(f"the onboard estimate re-run over the recording diverged ({exc}): its sensors "
                                   "cannot localise the vehicle there (a gap in a sensor, too few anchors in "
                                   "range, a wrong anchors file or --start-position); nothing was written") from None
    click.echo(f"wrote {out}: {summary['laps']} laps, {rec.anchors.shape[0]} anchors"
               + (", ground truth in groundtruth.npz" if rec.truth is not None else "")
               + (f", accelerometer z scaled by {summary['accel_scale']:.4f} (its reading at rest, "
                  f"{summary['accel_rest_samples']} samples)" if summary["accel_rest_samples"] else ""))


@import_group.command("csv")
@click.argument("directory", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--anchors", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Anchors CSV (id,x_m,y_m,z_m) [default: DIRECTORY/anchors.csv].")
@_import_options
def import_csv(directory, anchors, **options):
    """Import a flight recorded as CSV files (imu.csv, uwb.csv or tdoa.csv, baro.csv, optional
    groundtruth.csv and anchors.csv; the layout and units in docs/importing.md).

    The onboard estimate is computed by the vehicle runner over the recorded sensors (no ground
    truth used); the ground truth goes to OUT/groundtruth.npz, which `onboard replay` reads.
    """
    from uwb_ibe.recording import read_csv_flight

    _do_import(lambda offset: read_csv_flight(directory, anchors, offset), **options)


@import_group.command("crazyflie")
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--anchors", type=click.Path(exists=True, dir_okay=False, path_type=Path), required=True,
              help="Anchors CSV (id,x_m,y_m,z_m), the ids the estDistance or estTDOA events use.")
@click.option("--salvage", is_flag=True,
              help="A log whose CRC does not match (cut off by a flat battery): keep its whole records "
                   "before the cut and say how many bytes were dropped, instead of refusing it.")
@_import_options
def import_crazyflie(logs, anchors, salvage, **options):
    """Import Crazyflie micro-SD event logs (LOGS: one or more files, merged in time order).

    Reads the estimator's event triggers: estAcceleration (g), estGyroscope (deg/s), estBarometer
    (baro.asl, m; optional), the ranges — estDistance (anchor id, distance m: two-way) or estTDOA
    (idA, idB, distanceDiff m: TDOA differences) — and, as ground truth, estPose (x, y, z, qx,
    qy, qz, qw). The format is decoded here (docs/importing.md); nothing of Bitcraze's is needed.
    """
    from uwb_ibe.crazyflie import read_crazyflie_logs

    _do_import(lambda offset: read_crazyflie_logs(list(logs), anchors, offset, salvage=salvage), **options)

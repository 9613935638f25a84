"""``uwb-ibe calibrate``: a scenario's simulated errors beside a real arena's (``uwb_ibe.calibrate``)."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from uwb_ibe.cli.options import SEED, load_scenario

__all__ = ["calibrate"]


@click.command()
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
    from uwb_ibe.calibrate import (all_rows_hold, calibrate as run_calibration, calibration_refusal, format_table,
                                   recorded_flight_report, report_document)
    from uwb_ibe.metrics import write_json_atomic

    if logs is not None:
        try:
            report = recorded_flight_report(logs)
        except (ValueError, KeyError) as exc:
            raise click.ClickException(str(exc) if str(logs) in str(exc) else f"{logs}: {exc}") from None
    else:
        scenario = load_scenario(setup)
        if refusal := calibration_refusal(scenario):
            raise click.ClickException(refusal)
        report = run_calibration(scenario, laps, seed, progress=lambda text: click.echo(text, err=True))
    click.echo(format_table(report))
    if json_out is not None:
        write_json_atomic(json_out, report_document(report, laps, seed))
    if not all_rows_hold(report):
        sys.exit(1)

"""``uwb-ibe tune``: the estimator's noise settings learned from a recorded flight (``uwb_ibe.tune``)."""
from __future__ import annotations

from pathlib import Path

import click

from uwb_ibe.cli.options import OutputFile, tuning_options, tuning_overrides

__all__ = ["tune"]


@click.command()
@click.argument("directory", type=click.Path(path_type=Path))
@click.option("--laps", type=click.IntRange(min=1), default=2, show_default=True,
              help="Fit on the first N laps; the laps after them check the result (at least one needed).")
@click.option("--fit", "fit_keys", default="accel_std,gyro_std,uwb_std,baro_std", show_default=True, metavar="KEYS",
              help="The comma-separated noise settings to fit (the others stay as they start).")
@click.option("--max-evals", type=click.IntRange(min=1), default=200, show_default=True,
              help="Most likelihood evaluations (each a run of the estimator over the fitted laps).")
@click.option("--out", type=OutputFile(), default=Path("tuning.toml"), show_default=True,
              help="The tuning file to write (TOML KEY = VALUE lines, as --tuning FILE takes).")
@tuning_options("Start from this noise setting instead of the recording's own (accel_std, gyro_std, uwb_std, "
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
    from uwb_ibe.protocol.tuning import TuningError
    from uwb_ibe.tune import TUNED_KEYS, TuneError, check_start, format_report, tune_flight, write_tuning_file

    keys = tuple(k.strip() for k in fit_keys.split(",") if k.strip())
    unknown = [k for k in keys if k not in TUNED_KEYS]
    if unknown or not keys:
        raise click.BadParameter(f"{', '.join(unknown) or 'nothing'}: tune fits {', '.join(TUNED_KEYS)}",
                                 param_hint="--fit")
    try:
        start = check_start(tuning_overrides(tuning_file, settings))
    except (TuneError, TuningError) as exc:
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

"""``uwb-ibe demo``: a server and a vehicle as two processes on loopback (``uwb_ibe.demo``)."""
from __future__ import annotations

from pathlib import Path

import click

from uwb_ibe.cli.options import FRAMEWORKS_OFFBOARD, SEED, OutputDir, frameworks_help

__all__ = ["demo"]


@click.command()
@click.option("--out", type=OutputDir(), default=Path("demo-out"), show_default=True,
              help="Directory for the runs' metrics.json files and the plot.")
@click.option("--iterations", type=click.IntRange(min=1), default=10, show_default=True, help="Laps per run.")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Simulation seed.")
@click.option("--framework", type=click.Choice(FRAMEWORKS_OFFBOARD), default="ribe",
              show_default=True, help="The learning framework the vehicle flies with the server: "
                                      + frameworks_help(FRAMEWORKS_OFFBOARD) + ".")
def demo(out, iterations, seed, framework):
    """Start a server and a vehicle as two processes on loopback and fly setup A.

    The vehicle flies FRAMEWORK against the server (`uwb-ibe offboard serve`); a third process
    flies the base case for comparison. Prints a per-lap table and writes
    OUT/<framework>/metrics.json, OUT/base/metrics.json and OUT/laps.png.
    """
    from uwb_ibe.demo import DemoError, demo_table, run_demo
    from uwb_ibe.plots import plot_laps

    try:
        docs = run_demo(out, iterations, seed, framework, say=lambda text, err: click.echo(text, err=err))
    except DemoError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(demo_table(docs, framework, seed, iterations))
    plot_laps({"base": [docs["base"]], framework: [docs[framework]]}, out / "laps.png",
              title=f"setup A, seed {seed}")
    click.echo(f"metrics: {out}/base/metrics.json, {out}/{framework}/metrics.json; plot: {out}/laps.png")

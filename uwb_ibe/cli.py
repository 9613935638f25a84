"""The ``uwb-ibe`` command line (click). DESIGN.md section 3.

The CLI is where the simulator (``sim``) and the vehicle's flight stack (``onboard``) are wired
together; neither imports the other.
"""
from __future__ import annotations

import sys
from pathlib import Path

import click

from uwb_ibe.metrics import metrics_document, write_json_atomic

FRAMEWORKS_LOCAL = ("truth", "base", "oracle")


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


def _fly_to_dir(setup: str, framework: str, iterations: int, seed: int, out: Path | None, quiet: bool = False):
    from uwb_ibe.flight import FlightDiverged, fly

    scenario = _load_scenario(setup)
    total = iterations

    def progress(row):
        if not quiet:
            click.echo(f"[{framework} seed {seed}] {row['iteration']}/{total}  " + _lap_line(row)[8:], err=True)

    try:
        result = fly(scenario, framework, iterations, seed, on_lap=progress)
    except FlightDiverged as exc:
        raise click.ClickException(f"flight diverged: {exc}") from None
    doc = metrics_document(framework, scenario.name, seed, result)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "metrics.json", doc)
    return doc


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="uwb-ibe")
def main():
    """uwb-ibe: iterative bias estimation for a UWB-localized quadcopter.

    A simulated quadcopter flies a closed path lap after lap under its onboard estimator and
    path-following controller; ranges to UWB anchors are biased where obstacles block the line of
    sight. See the README for the frameworks and the quick start.
    """


@main.group()
def onboard():
    """The vehicle process: simulator, online estimator, controller."""


@onboard.command("fly")
@click.option("--setup", default="A", show_default=True,
              help="Scenario: a shipped name (A, B) or the path of a scenario TOML file.")
@click.option("--framework", type=click.Choice(FRAMEWORKS_LOCAL), default="base", show_default=True,
              help="truth: controller fed the true state; base: no bias estimation; oracle: the "
                   "estimator uses the true along-path bias profile (N_b = 50).")
@click.option("--iterations", type=click.IntRange(min=1), default=10, show_default=True,
              help="Number of laps (iterations) to fly.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the simulation's random generator: the same seed gives the same flight.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("out"), show_default=True,
              help="Directory for metrics.json (created if missing).")
@click.option("--quiet", is_flag=True, help="No per-lap progress lines on stderr.")
def onboard_fly(setup, framework, iterations, seed, out, quiet):
    """Fly ITERATIONS laps of a scenario and write OUT/metrics.json.

    Progress: one line per lap on stderr (duration s, MAE of position m, velocity m/s, tracking
    error ξ m and its rate ξ̇ m/s against the simulator's truth).
    """
    doc = _fly_to_dir(setup, framework, iterations, seed, out, quiet)
    click.echo(f"wrote {out / 'metrics.json'}  ({len(doc['iterations'])} laps, "
               f"{doc['sim_time_s']:.1f} s simulated in {doc['wall_time_s']:.1f} s)")


@main.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("demo-out"), show_default=True,
              help="Directory for the runs' metrics.json files.")
@click.option("--iterations", type=click.IntRange(min=1), default=5, show_default=True, help="Laps per run.")
@click.option("--seed", type=int, default=0, show_default=True, help="Simulation seed.")
def demo(out, iterations, seed):
    """Fly setup A with truth, base and oracle and print a per-lap comparison table.

    Writes OUT/<framework>/metrics.json for each run.
    """
    docs = {}
    for fw in FRAMEWORKS_LOCAL:
        docs[fw] = _fly_to_dir("A", fw, iterations, seed, out / fw)
    click.echo("")
    click.echo("MAE ξ (m) per lap, setup A, seed %d" % seed)
    click.echo("lap  " + "  ".join(f"{fw:>8s}" for fw in FRAMEWORKS_LOCAL))
    for k in range(iterations):
        click.echo(f"{k + 1:3d}  " + "  ".join(f"{docs[fw]['iterations'][k]['mae_xi']:8.3f}" for fw in FRAMEWORKS_LOCAL))
    click.echo(f"\nmetrics in {out}/<framework>/metrics.json")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""``uwb-ibe compare`` (frameworks × seeds: ``uwb_ibe.compare``) and ``uwb-ibe results`` (the
thesis's experiments: ``uwb_ibe.experiments``, the page: ``uwb_ibe.results``)."""
from __future__ import annotations

from pathlib import Path

import click

from uwb_ibe.protocol.frameworks import FRAMEWORK_NAMES, FRAMEWORKS
from uwb_ibe.cli.options import SCHEDULER_HELP, FiniteFloatRange, OutputDir, SchedulerAddress, load_scenario

__all__ = ["compare", "results"]


@click.command()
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
    from uwb_ibe.campaign import CampaignError
    from uwb_ibe.compare import run_many, summarise, write_plots, write_summary

    names = [f.strip() for f in frameworks.split(",") if f.strip()]
    if not names:
        raise click.BadParameter(f"{frameworks!r} names no framework (e.g. base,mc)", param_hint="--frameworks")
    unknown = [f for f in names if f not in FRAMEWORKS]
    if unknown:
        raise click.ClickException(f"unknown framework(s) {', '.join(unknown)} (known: {', '.join(FRAMEWORK_NAMES)})")
    scenario = load_scenario(setup)
    lo, hi = _window(window, iterations)

    def progress(k, n, fw, seed, doc):
        last = doc["iterations"][-1]
        click.echo(f"[{k}/{n}] {fw} seed {seed}: last lap MAE ξ {last['mae_xi']:.3f} m "
                   f"({doc['sim_time_s']:.0f} s simulated in {doc['wall_time_s']:.0f} s)", err=True)

    click.echo(f"{len(names) * seeds} runs of {iterations} laps on setup {scenario.name}...", err=True)
    try:
        docs = run_many(setup, names, range(seeds), iterations, out=out, workers=workers, progress=progress,
                        scheduler=scheduler)
    except CampaignError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(write_summary(summarise(docs, (lo, hi)), out))
    plots = write_plots(docs, scenario, names, seeds, iterations, out)
    click.echo("wrote " + ", ".join(f"{out}/{name}" for name in ("summary.md", "summary.csv", *plots)))


def _window(window: str | None, iterations: int) -> tuple:
    """(FIRST, LAST) of --window FIRST:LAST [default: the last third of the laps]."""
    if window is None:
        return max(1, iterations - iterations // 3), iterations
    try:
        lo, hi = (int(x) for x in window.split(":"))
    except ValueError:
        raise click.ClickException(f"--window must be FIRST:LAST, got {window!r}") from None
    if not 1 <= lo <= hi <= iterations:
        raise click.ClickException(f"--window {window}: need 1 <= FIRST <= LAST <= {iterations}")
    return lo, hi


@click.command()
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
    from uwb_ibe.experiments import load_runs, run_experiments
    from uwb_ibe.results import write_results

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

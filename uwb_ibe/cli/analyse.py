"""``uwb-ibe analyse``: analyses of a set-up — the local observability of the lap MAPs
(``uwb_ibe.analyse``)."""
from __future__ import annotations

from pathlib import Path

import click

from uwb_ibe.cli.options import SEED, load_scenario

__all__ = ["analyse", "analyse_observability"]


@click.group()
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
    from uwb_ibe.analyse import AnalysisError, observability_report
    from uwb_ibe.observability import FRAMEWORKS as ANALYSED, read_candidates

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
    scenario = load_scenario(setup)
    command = (f"uwb-ibe analyse observability --setup {setup} --framework {','.join(names)} --seed {seed} --lap {lap}"
               + (f" --candidates {candidates.name}" if candidates else "")
               + (f" --validate-seeds {validate_seeds}" if validate_seeds else "") + f" --out {out}")
    try:
        files = observability_report(scenario, names, seed, lap, layouts, validate_seeds, out, command,
                                     say=lambda text, err: click.echo(text, err=err))
    except AnalysisError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo("wrote " + ", ".join(str(f) for f in files))

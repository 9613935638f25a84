"""The thesis's experiments, reproduced: the results page's experiment list and its runs.

Every experiment is a set of compare runs (framework × seeds, optionally a scenario variant and
server tuning). ``run_experiments`` flies them as a campaign and stores each run's metrics.json,
reused on a rerun with the same experiment key; ``load_runs`` reads the stored runs back, and
``uwb_ibe.results`` writes the page from them.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from uwb_ibe.protocol.tuning import HARDWARE_ADDITIONS, RIBE_ADDITIONS as TUNING_ADDITIONS, addition_off

__all__ = ["Experiment", "experiments", "run_experiments", "load_runs"]


@dataclass(frozen=True)
class Experiment:
    """One run configuration: a label, setup, framework, laps, scenario variant (field →
    value replacements of the Scenario) and server tuning overrides."""

    label: str
    setup: str
    framework: str
    laps: int
    variant: tuple = ()
    tuning: tuple = ()


def experiments(scale: float = 1.0) -> list[Experiment]:
    """The experiment list; ``scale`` multiplies the lap counts (a quick check uses ~0.02)."""
    def n(laps):
        return max(2, int(round(laps * scale)))

    match = (("bias_mode", "match"), ("bias_noise", False))
    mismatch = (("bias_mode", "mismatch"), ("bias_noise", False))
    E = Experiment
    out = [
        # Fig. 4-2: SBE in three simulations on A, the real one on B; N_b 11 and 3
        E("sbe match A", "A", "sbe", n(150), match), E("sbe mismatch A", "A", "sbe", n(150), mismatch),
        E("base match A", "A", "base", n(150), match), E("base mismatch A", "A", "base", n(150), mismatch),
        E("sbe real A", "A", "sbe", n(60)), E("sbe-3 real A", "A", "sbe-3", n(60)),
        E("sbe real B", "B", "sbe", n(60)), E("sbe-3 real B", "B", "sbe-3", n(60)),
        # Fig. 5-2: IBE with N_c 6 and 8 on A and B
        E("ibe Nc=6 A", "A", "ibe", n(30), (), (("bias_control_points", 6),)),
        E("ibe Nc=8 A", "A", "ibe", n(30), (), (("bias_control_points", 8),)),
        E("ibe Nc=6 B", "B", "ibe", n(30), (), (("bias_control_points", 6),)),
        E("ibe Nc=8 B", "B", "ibe", n(30), (), (("bias_control_points", 8),)),
    ]
    # Fig. 6-2/6-3 with the comparison experiments, F-3, F-4, and the baselines, on A and B
    for s in ("A", "B"):
        for fw in ("base", "mc", "ribe-thesis", "ribe", "oracle", "robust", "truth"):
            out.append(E(f"{fw} {s}", s, fw, n(60 if s == "A" and fw in ("base", "ribe", "ribe-thesis") else 30)))
    for fw in ("ribe-var", "ribe-const", "sbe-const", "sbe-const-md"):
        out.append(E(f"{fw} A", "A", fw, n(30)))
    # every SBE family flies its own P̃0 and Σbias (SBE_FAMILY_TUNING), as the thesis tuned each
    out = [E(e.label, e.setup, e.framework, e.laps, e.variant, tuple(SBE_FAMILY_TUNING[e.label].items()))
           if e.label in SBE_FAMILY_TUNING else e for e in out]
    # the realistic arena (sim/README.md "Realistic errors"): measured, not tuned
    for s in REALISTIC_SETUPS:
        for fw in REALISTIC_FRAMEWORKS:
            out.append(E(f"{fw} {s}", s, fw, n(30)))
    # a small loop in a large anchor box (C-real), ribe with and without what the vehicle's
    # profile says of the hardware (the offsets' common delay, the absolute height)
    for fw in SMALL_LOOP_FRAMEWORKS:
        out.append(E(f"{fw} {SMALL_LOOP_SETUP}", SMALL_LOOP_SETUP, fw, n(30)))
    out.append(E(f"{FREE_OFFSETS} {SMALL_LOOP_SETUP}", SMALL_LOOP_SETUP, "ribe", n(30), (), FREE_OFFSETS_TUNING))
    # TDOA range differences (sim/README.md, "TDOA"): the frameworks that fly them
    for s in TDOA_SETUPS:
        for fw in TDOA_FRAMEWORKS:
            out.append(E(f"{fw} {s}", s, fw, n(30)))
    # what each addition of ribe buys: ribe with that one addition off (its thesis value)
    for s, additions in ABLATIONS.items():
        for name, off in additions:
            out.append(E(f"ribe without {name} {s}", s, "ribe", n(30), (), off))
    return out


#: √P̃0 and √Σbias (m, m per √step) of each SBE family on the page: the thesis tuned them per
#: simulation (4-1-1); chosen by ``python -m benchmarks.sbe_tuning`` (a grid flown on a seed the
#: page does not use, the lowest mean MAE p over the run; docs/benchmarks.md has its table)
SBE_FAMILY_TUNING = {
    "sbe match A": {"initial_bias_std": 0.2, "bias_process_std": 1e-4},
    "sbe mismatch A": {"initial_bias_std": 0.001, "bias_process_std": 1e-5},
    "sbe real A": {"initial_bias_std": 0.001, "bias_process_std": 1e-6},
    "sbe-3 real A": {"initial_bias_std": 0.001, "bias_process_std": 1e-6},
    "sbe real B": {"initial_bias_std": 0.001, "bias_process_std": 1e-6},
    "sbe-3 real B": {"initial_bias_std": 0.001, "bias_process_std": 0.0},
    "sbe-const A": {"initial_bias_std": 0.001, "bias_process_std": 1e-6},
    "sbe-const-md A": {"initial_bias_std": 0.0003, "bias_process_std": 0.0},
}

#: the small-loop section: its setup, frameworks, and ribe without the hardware's offset model
SMALL_LOOP_SETUP = "C-real"
SMALL_LOOP_FRAMEWORKS = ("base", "robust", "mc", "ribe-thesis", "ribe")
FREE_OFFSETS = "ribe, free offsets"
FREE_OFFSETS_TUNING = (("offset_deviation_std", 0.0), ("baro_offset_prior_std", 0.0))

#: the TDOA section's setups and frameworks
TDOA_SETUPS = ("A-tdoa", "B-tdoa")
TDOA_FRAMEWORKS = ("base", "mc", "ribe", "ribe-const", "robust")
#: the realistic section's setups and frameworks
REALISTIC_SETUPS = ("A-real", "B-real")
REALISTIC_FRAMEWORKS = ("base", "robust", "mc", "ribe-thesis", "ribe", "ibe", "oracle")

#: the additions of ``ribe`` to chapter 6, each as the tuning that turns it off (the thesis's
#: method), from their declarations (uwb_ibe.protocol.tuning.RIBE_ADDITIONS, each key's ``off``)
RIBE_ADDITIONS = tuple((a.label, addition_off(a)) for a in TUNING_ADDITIONS)
#: the additions that act only with anchors of one kind (uwb_ibe.protocol.tuning.HARDWARE_ADDITIONS), the same way
HARDWARE_ABLATION = tuple((a.label, addition_off(a)) for a in HARDWARE_ADDITIONS)
#: one line per addition: what it does (the page's table)
RIBE_ADDITION_TEXT = {a.label: a.text for a in TUNING_ADDITIONS + HARDWARE_ADDITIONS}
#: the setups whose ablation rows the page flies, and the additions each of them turns off
ABLATIONS = {"A": RIBE_ADDITIONS, "A-real": RIBE_ADDITIONS, "C-real": HARDWARE_ABLATION}
ABLATION_SETUPS = tuple(ABLATIONS)


def experiment_key(exp: Experiment) -> dict:
    """Everything that defines a run of ``exp`` (stored in its metrics.json as ``experiment``):
    a run on disk is reused only if its key is the same."""
    return {"label": exp.label, "setup": exp.setup, "framework": exp.framework, "laps": exp.laps,
            "variant": [list(v) for v in exp.variant], "tuning": [list(t) for t in exp.tuning]}


def _run(job):
    """One experiment × seed on a campaign worker → its metrics document (written by the caller)."""
    exp, seed, _ = job
    from uwb_ibe.compare import fly_run

    doc, _ = fly_run(exp.setup, exp.framework, seed, exp.laps, timeout_s=120.0, variant=exp.variant,
                     tuning=exp.tuning, label=exp.label)
    doc["experiment"] = experiment_key(exp)
    return doc


def _run_dir(out: Path, exp: Experiment, seed: int) -> Path:
    return out / "runs" / exp.label.replace(" ", "_").replace("=", "") / f"seed{seed}"


def _read_json(path: Path):
    """The JSON document in ``path``, or None if it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_runs(out: Path) -> dict:
    """{label: [metrics documents]} of the runs already in OUT/runs (to write the page from
    them without flying anything)."""
    docs = {}
    for exp in experiments():
        d = _run_dir(out, exp, 0).parent
        runs = [json.loads(f.read_text()) for f in sorted(d.glob("seed*/metrics.json"))]
        if runs:
            docs[exp.label] = sorted(runs, key=lambda doc: doc["seed"])
    return docs


def run_experiments(out: Path, seeds: int, scale: float = 1.0, workers: int | None = None, progress=None,
                    scheduler: str | None = None) -> dict:
    """Run every experiment × seed and return {label: [metrics documents]}: a campaign on Dask
    (``uwb_ibe.campaign``: a LocalCluster of ``workers`` processes, or the scheduler at
    ``scheduler``), each run's metrics.json written here as it arrives. A run whose metrics.json
    exists with the same experiment key (label, setup, framework, laps, variant, tuning) is
    reused, so an interrupted rerun resumes; one with another key (e.g. from a run at another
    ``scale``) is flown again and replaced."""
    from uwb_ibe.campaign import cluster_client, run_jobs
    from uwb_ibe.metrics import write_json_atomic

    jobs, docs = [], {}
    for exp in experiments(scale):
        for seed in range(seeds):
            d = _run_dir(out, exp, seed)
            f = d / "metrics.json"
            doc = _read_json(f)
            if doc is not None and doc.get("experiment") == experiment_key(exp) and doc.get("seed") == seed:
                docs.setdefault(exp.label, []).append(doc)
            else:
                jobs.append((exp, seed, str(d)))
    # the longest runs first, so the pool does not end on one long job
    jobs.sort(key=lambda j: -j[0].laps * (3 if j[0].framework.startswith(("ibe", "ribe")) else 1))
    done = [0]

    def arrived(job, doc):
        exp, seed, out_dir = job
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(out_dir) / "metrics.json", doc)
        docs.setdefault(exp.label, []).append(doc)
        done[0] += 1
        if progress:
            progress(done[0], len(jobs), exp.label, seed, doc)

    if jobs:
        with cluster_client(scheduler, min(workers or os.cpu_count() or 1, len(jobs))) as client:
            run_jobs(client, _run, jobs, arrived)
    for label in docs:
        docs[label].sort(key=lambda d: d["seed"])
    return docs

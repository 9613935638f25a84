"""Run frameworks × seeds and summarise them (``uwb-ibe compare``, the benchmarks).

The runs are a campaign on Dask (``uwb_ibe.campaign``: one worker process per core by default,
or a cluster's); a framework that learns offboard gets its own server (an ``OffboardServer`` on
a free loopback port, in a thread of the worker process that flies it), so runs never share a
session and the results do not depend on the scheduling.
"""
from __future__ import annotations

import csv
import os
import threading
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np

from uwb_ibe.protocol.frameworks import FRAMEWORKS
from uwb_ibe.metrics import metrics_document, write_json_atomic

__all__ = ["local_server", "fly_run", "write_run", "run_one", "run_many", "summarise", "write_summary",
           "learned_profiles", "write_plots", "METRIC_KEYS"]

METRIC_KEYS = ("mae_p", "mae_v", "mae_xi", "mae_xi_dot")


@contextmanager
def local_server():
    """A loopback ``OffboardServer`` in a thread of this process for one run; yields its endpoint."""
    from uwb_ibe.offboard.server import OffboardServer

    server = OffboardServer("tcp://127.0.0.1:*")
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        yield server.endpoint
    finally:
        stop.set()
        thread.join(5)
        server.close()


def fly_run(setup: str, framework: str, seed: int, iterations: int, timeout_s: float = 60.0,
             variant: tuple = (), tuning: tuple = (), label: str | None = None) -> tuple:
    """Fly one run: (its metrics document, the learned θ as arrays for theta.npz or None).
    variant: (field, value) replacements of the Scenario; tuning: (key, value) overrides of the
    framework's tuning — the server's (``hello.tuning``) for a framework that learns offboard, the
    SBE's P̃0 and Σbias (``flight.sbe_options``) for an SBE; label: stored in the document. A flight that lost the vehicle (FlightDiverged)
    gives the laps before it and ``diverged``: where it was lost. A pure function of its
    arguments (writes nothing): the unit of work of a campaign (``uwb_ibe.campaign``)."""
    import dataclasses

    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.api import single_threaded_blas
    from uwb_ibe.flight import FlightDiverged, FlightResult, fly, hello_body

    single_threaded_blas()  # a campaign's unit of work: on a remote Dask worker as well
    scenario = load_scenario(setup)
    if variant:
        scenario = dataclasses.replace(scenario, **dict(variant))
    with ExitStack() as stack:
        link = None
        if FRAMEWORKS[framework].needs_server:
            from uwb_ibe.onboard.link import LinkClient

            endpoint = stack.enter_context(local_server())
            hello = hello_body(scenario, framework)
            hello["tuning"].update(dict(tuning))
            link = LinkClient(endpoint, f"{label or setup + '-' + framework}-{seed}", hello, timeout_s=timeout_s)
            stack.callback(link.close)
        onboard_tuning = None if FRAMEWORKS[framework].needs_server else dict(tuning)
        try:
            result = fly(scenario, framework, iterations, seed, link=link, sbe_tuning=onboard_tuning)
        except FlightDiverged as exc:  # a lost vehicle is a result: its laps so far, and where
            result, lost = FlightResult(iterations=exc.iterations), str(exc)
        else:
            lost = None
    doc = metrics_document(framework, scenario.name, seed, result)
    if lost is not None:
        doc["diverged"] = lost
    if label is not None:
        doc["label"] = label
    theta = None
    if result.bias is not None:
        b = result.bias
        theta = {"theta_mean": b.theta_mean, "theta_var": b.theta_var, "kind": b.parametrization.kind,
                 "n_basis": b.parametrization.n_basis, "path_length": b.parametrization.path_length,
                 "variance_floor": b.variance_floor}
    return doc, theta


def write_run(out, doc: dict, theta: dict | None = None) -> None:
    """OUT/metrics.json (atomically) and, with a θ, OUT/theta.npz."""
    Path(out).mkdir(parents=True, exist_ok=True)
    if theta is not None:
        np.savez(Path(out) / "theta.npz", **theta)
    write_json_atomic(Path(out) / "metrics.json", doc)


def run_one(setup: str, framework: str, seed: int, iterations: int, out: str | None = None,
            timeout_s: float = 60.0, variant: tuple = (), tuning: tuple = (), label: str | None = None) -> dict:
    """``fly_run`` here, in this process, and return its metrics document (also written to
    OUT/metrics.json, with the learned θ in OUT/theta.npz)."""
    doc, theta = fly_run(setup, framework, seed, iterations, timeout_s, variant, tuning, label)
    if out is not None:
        write_run(out, doc, theta)
    return doc


def _fly_job(job):
    """A compare job (setup, framework, seed, laps) on a campaign worker."""
    setup, framework, seed, iterations = job
    return fly_run(setup, framework, seed, iterations)


def run_many(setup: str, frameworks, seeds, iterations: int, out=None, workers: int | None = None,
             progress=None, scheduler: str | None = None) -> dict:
    """All (framework, seed) runs on Dask (``uwb_ibe.campaign``: a LocalCluster of ``workers``
    processes, or the scheduler at ``scheduler``); returns {(framework, seed): metrics document}.
    With ``out``, each run's OUT/<framework>/seed<k>/metrics.json is written as it arrives."""
    from uwb_ibe.campaign import cluster_client, run_jobs

    jobs = [(setup, fw, int(seed), iterations) for fw in frameworks for seed in seeds]
    docs = {}

    def arrived(job, result):
        _, fw, seed, _ = job
        doc, theta = result
        if out is not None:
            write_run(Path(out) / fw / f"seed{seed}", doc, theta)
        docs[(fw, seed)] = doc
        if progress is not None:
            progress(len(docs), len(jobs), fw, seed, doc)

    with cluster_client(scheduler, min(workers or os.cpu_count() or 1, len(jobs))) as client:
        run_jobs(client, _fly_job, jobs, arrived)
    return docs


def summarise(docs: dict, window: tuple[int, int]) -> list[dict]:
    """Per framework: the mean over seeds of each metric averaged over laps window[0]..window[1]
    (inclusive, counted from 1), its std over seeds, and the worst lap's MAE ξ of all laps."""
    lo, hi = window
    rows = []
    for fw in dict.fromkeys(fw for fw, _ in docs):
        runs = [d for (f, _), d in sorted(docs.items()) if f == fw]
        row = {"framework": fw, "seeds": len(runs), "laps": f"{lo}-{hi}"}
        for key in METRIC_KEYS:
            per_seed = [np.mean([r[key] for r in d["iterations"][lo - 1:hi]]) for d in runs]
            row[key] = float(np.mean(per_seed))
            row[key + "_std"] = float(np.std(per_seed))
        row["worst_lap_xi"] = float(max(r["mae_xi"] for d in runs for r in d["iterations"]))
        rows.append(row)
    base = next((r for r in rows if r["framework"] == "base"), None)
    for r in rows:
        for key in ("mae_xi", "mae_xi_dot", "mae_p"):
            # percent below base (positive: better than base)
            r[key + "_vs_base"] = (100.0 * (1.0 - r[key] / base[key])) if base and base[key] > 0 else float("nan")
    return rows


def write_summary(rows: list[dict], out: Path) -> str:
    """Write OUT/summary.csv and OUT/summary.md; returns the markdown table."""
    out.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0])
    with open(out / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    lines = ["| framework | seeds | laps | MAE p (m) | MAE v (m/s) | MAE ξ (m) | MAE ξ̇ (m/s) | ξ below base | ξ̇ below base | worst lap ξ (m) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['framework']} | {r['seeds']} | {r['laps']} | {r['mae_p']:.3f} ± {r['mae_p_std']:.3f} | "
                     f"{r['mae_v']:.3f} | {r['mae_xi']:.3f} ± {r['mae_xi_std']:.3f} | "
                     f"{r['mae_xi_dot']:.3f} ± {r['mae_xi_dot_std']:.3f} | {r['mae_xi_vs_base']:.0f} % | "
                     f"{r['mae_xi_dot_vs_base']:.0f} % | {r['worst_lap_xi']:.3f} |")
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


def learned_profiles(out, frameworks) -> dict:
    """{framework: BiasProfiles} of the θ each of ``frameworks`` learned on seed 0, read from
    OUT/<framework>/seed0/theta.npz (``write_run``); a framework without that file is left out."""
    from uwb_ibe.protocol.bias import BiasProfiles, make_parametrization

    learned = {}
    for fw in frameworks:
        f = Path(out) / fw / "seed0" / "theta.npz"
        if f.exists():
            z = np.load(f)
            param = make_parametrization(str(z["kind"]), int(z["n_basis"]), float(z["path_length"]))
            learned[fw] = BiasProfiles(param, z["theta_mean"], z["theta_var"], float(z["variance_floor"]))
    return learned


def write_plots(docs: dict, scenario, frameworks, seeds: int, iterations: int, out) -> list:
    """The plots of a compare run: OUT/laps.png (``uwb_ibe.plots.plot_compare`` of ``docs``,
    {(framework, seed): metrics document}, over ``seeds`` seeds) and, where any of ``frameworks``
    learned a θ on seed 0 (``learned_profiles``), OUT/profiles.png: those profiles against the
    true range-error profile of ``scenario`` after ``iterations`` laps. Returns the names of the
    files written, in that order."""
    from uwb_ibe.plots import plot_compare

    out = Path(out)
    plot_compare(docs, out / "laps.png", title=f"setup {scenario.name}, {seeds} seed(s)")
    written = ["laps.png"]
    learned = learned_profiles(out, frameworks)
    if learned:
        from uwb_ibe.protocol.path import ReferencePath
        from uwb_ibe.sim.bias_field import true_range_error_profile
        from uwb_ibe.plots import plot_profiles

        truth = true_range_error_profile(scenario, ReferencePath(scenario.waypoints))
        plot_profiles(truth, learned, out / "profiles.png",
                      title=f"setup {scenario.name}: learned bias profiles after {iterations} laps (seed 0)")
        written.append("profiles.png")
    return written

"""The results page: ``uwb-ibe results`` regenerates docs/results.md from the runs of
``uwb_ibe.experiments``.

Per thesis figure the page gives the thesis's finding in one line, ours with numbers, and whether
it holds, with the figures as PNGs beside it; then its sections on the realistic arena, the small
loop, what each addition of ribe buys and the real flights. The qualitative claims are computed
from the runs with the criteria stated on the page, not assumed.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from uwb_ibe.experiments import (ABLATIONS, FREE_OFFSETS, REALISTIC_FRAMEWORKS, REALISTIC_SETUPS, RIBE_ADDITION_TEXT,
                                 SBE_FAMILY_TUNING, SMALL_LOOP_FRAMEWORKS, SMALL_LOOP_SETUP)

__all__ = ["write_results", "real_flights_section"]


# ------------------------------------------------------------------------------- the page
def _m(docs, label, key, lo=None, hi=None):
    """Mean over seeds of the mean of ``key`` over laps lo..hi (1-based, inclusive; default: the
    last third)."""
    runs = docs[label]
    n = min(len(d["iterations"]) for d in runs)
    if lo is None:
        lo, hi = max(1, n - n // 3), n
    return float(np.mean([np.mean([r[key] for r in d["iterations"][lo - 1:hi]]) for d in runs]))


def _curve(docs, label, key):
    runs = docs[label]
    n = min(len(d["iterations"]) for d in runs)
    return np.mean([[r[key] for r in d["iterations"][:n]] for d in runs], axis=0)


def _diverges(curve) -> bool:
    """Diverges: the mean of the last 20 % of laps exceeds 1.2 × the best 10-lap moving average."""
    w = max(1, min(10, len(curve) // 5))
    ma = np.convolve(curve, np.ones(w) / w, mode="valid")
    tail = curve[-max(1, len(curve) // 5):].mean()
    return bool(tail > 1.2 * ma.min())


def _gain(docs, label, base, key="mae_xi"):
    return 100.0 * (1.0 - _m(docs, label, key) / _m(docs, base, key))


def _kept(docs, label):
    """The runs of ``label`` that flew every lap (a lost vehicle's run has ``diverged``)."""
    return [d for d in docs.get(label, []) if "diverged" not in d]


def _realistic_section(docs: dict, figure) -> list[str]:
    """The realistic arena: the frameworks on A-real and B-real, numbers as they fall."""
    if not all(f"base {s}" in docs for s in REALISTIC_SETUPS):
        return []
    lines = ["## The realistic arena (A-real, B-real)", "",
             "The same frameworks on the rooms and paths of A and B with a real arena's errors "
             "(sim/README.md, \"Realistic errors\"; `uwb-ibe calibrate` checks them against a real flight). "
             "Nothing is tuned to these setups. A framework that lost the vehicle in a run (the estimate or the "
             "vehicle left the arena) is counted in the last column; its other columns are over the runs that "
             "flew every lap (— where none did).", "",
             "| setup | framework | runs flown | MAE p (m) | MAE ξ (m) | MAE ξ̇ (m/s) | ξ below base | ξ̇ below base | worst lap ξ (m) | lost the vehicle |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in REALISTIC_SETUPS:
        base_runs = {"base": _kept(docs, f"base {s}")}
        base = {k: _m(base_runs, "base", k) for k in ("mae_xi", "mae_xi_dot")}
        for fw in REALISTIC_FRAMEWORKS:
            lab = f"{fw} {s}"
            if lab not in docs:
                continue
            runs, kept = docs[lab], _kept(docs, lab)
            lost = [d for d in runs if "diverged" in d]
            lost_text = "; ".join(f"seed {d['seed']}: {d['diverged'].split(',')[0]}" for d in lost) or "no"
            if kept:
                sub = {lab: kept}
                m = {k: _m(sub, lab, k) for k in ("mae_p", "mae_xi", "mae_xi_dot")}
                worst = max(r["mae_xi"] for d in kept for r in d["iterations"])
                lines.append(f"| {s} | {fw} | {len(kept)}/{len(runs)} | {m['mae_p']:.3f} | {m['mae_xi']:.3f} | "
                             f"{m['mae_xi_dot']:.3f} | {100 * (1 - m['mae_xi'] / base['mae_xi']):.0f} % | "
                             f"{100 * (1 - m['mae_xi_dot'] / base['mae_xi_dot']):.0f} % | {worst:.3f} | {lost_text} |")
            else:
                lines.append(f"| {s} | {fw} | 0/{len(runs)} | — | — | — | — | — | — | {lost_text} |")
    flown = {lab: _kept(docs, lab) for s in REALISTIC_SETUPS for fw in REALISTIC_FRAMEWORKS
             if (lab := f"{fw} {s}") in docs and _kept(docs, lab)}
    for s in REALISTIC_SETUPS:
        labels = [f"{fw} {s}" for fw in ("ribe-thesis", "ribe", "ibe", "robust", "oracle", "base", "mc")
                  if f"{fw} {s}" in flown]
        lines.append(f"![realistic {s}]({figure(f'realistic_{s}', labels, docs=flown, title=f'realistic arena, {s}')})")
    lines += ["", "The paper measured RIBE 26 % below base in a real arena; the numbers above are this "
              "simulator's, with the reason for each difference in the notes below.", ""]
    return lines


def _small_loop_section(docs: dict, figure) -> list[str]:
    """C-real: a small loop in a large anchor box, ribe with and without the hardware's offset model."""
    s = SMALL_LOOP_SETUP
    labels = [f"{fw} {s}" for fw in SMALL_LOOP_FRAMEWORKS] + [f"{FREE_OFFSETS} {s}"]
    if not all(lab in docs for lab in labels):
        return []
    base = _m({"b": _kept(docs, f"base {s}")}, "b", "mae_xi")
    lines = [f"## A small loop in a large anchor box ({s})", "",
             "The geometry of the real flights below: a 1 m circle in the middle of an 8-anchor box "
             "(sim/scenarios/C-real.toml), anchors of one kind (offsets a common −0.28 m delay with a few cm of "
             "spread), four anchors obstructed on much of the lap, an absolute height sensor. Each anchor's "
             "direction hardly changes over a lap, so free per-anchor offsets take a common shift of the lap. "
             f"`{FREE_OFFSETS}` is ribe without what the vehicle's hello says of the hardware "
             "(`offset_deviation_std` and `baro_offset_prior_std` 0: the offsets free per anchor, the height offset "
             "free), as ribe was before it had them.", "",
             "| framework | runs flown | MAE p (m) | MAE ξ (m) | ξ below base | worst lap ξ (m) |", "|---|---|---|---|---|---|"]
    for lab in labels:
        runs, kept = docs[lab], _kept(docs, lab)
        if not kept:
            lines.append(f"| {lab.rsplit(' ', 1)[0]} | 0/{len(runs)} | — | — | — | — |")
            continue
        m = {k: _m({lab: kept}, lab, k) for k in ("mae_p", "mae_xi")}
        worst = max(r["mae_xi"] for d in kept for r in d["iterations"])
        lines.append(f"| {lab.rsplit(' ', 1)[0]} | {len(kept)}/{len(runs)} | {m['mae_p']:.3f} | {m['mae_xi']:.3f} | "
                     f"{100 * (1 - m['mae_xi'] / base):.0f} % | {worst:.3f} |")
    flown = {lab: _kept(docs, lab) for lab in labels if _kept(docs, lab)}
    lines += ["", f"![small loop]({figure('small_loop_C-real', list(flown), docs=flown, title='small loop, C-real')})", ""]
    return lines


def _ablation_section(docs: dict) -> list[str]:
    """What each addition of ribe buys: ribe with that one addition off against ribe, over the
    ablation runs' last third of laps (the same laps of the ribe and base runs)."""
    rows = []
    for s, additions in ABLATIONS.items():
        labels = [f"ribe without {name} {s}" for name, _ in additions]
        if not all(lab in docs for lab in labels + [f"ribe {s}", f"base {s}"]):
            continue
        if any(lab in docs and not _kept(docs, lab) for lab in labels + [f"ribe {s}", f"base {s}", f"ribe-thesis {s}"]):
            continue  # every run of a row lost the vehicle: no mean to compare on this setup
        n = min(len(d["iterations"]) for lab in labels for d in _kept(docs, lab))   # lost runs are shorter
        lo = max(1, n - n // 3)

        def m(lab, key="mae_xi"):
            return _m({lab: _kept(docs, lab)}, lab, key, lo, n)

        def per_seed(lab):
            """The change against ribe seed by seed (the same seed flies the same noise), in %."""
            ref = {d["seed"]: _m({"r": [d]}, "r", "mae_xi", lo, n) for d in _kept(docs, f"ribe {s}")}
            return "/".join(f"{100 * (_m({'r': [d]}, 'r', 'mae_xi', lo, n) / ref[d['seed']] - 1):+.0f}"
                            for d in _kept(docs, lab) if d["seed"] in ref)

        ribe = m(f"ribe {s}")
        rows.append((s, None, ribe, m(f"base {s}"), lo, n, ""))
        for name, _ in additions:
            lab = f"ribe without {name} {s}"
            lost = len(docs[lab]) - len(_kept(docs, lab))
            rows.append((s, name, m(lab), ribe, lost, len(docs[lab]), per_seed(lab)))
        if f"ribe-thesis {s}" in docs:
            lab = f"ribe-thesis {s}"
            rows.append((s, "all (ribe-thesis)", m(lab), ribe, len(docs[lab]) - len(_kept(docs, lab)), len(docs[lab]),
                         per_seed(lab)))
    if not rows:
        return []
    lines = ["## What ribe adds to chapter 6", "",
             "`ribe` is `ribe-thesis` with the additions below (`uwb_ibe.protocol.tuning.RibeTuning`; each is a tuning "
             "key whose off value is the thesis's method). Each row flies `ribe` with that one addition off: "
             "MAE ξ over the rows' laps, and how much higher it is than with every addition on (positive: the "
             "addition helps), over the seeds and seed by seed. 'all' is `ribe-thesis` (over the same laps of its "
             "longer runs). The additions that act only with anchors of one kind (`offset_deviation_std`, a "
             "hardware key) are turned off on C-real, whose vehicle profile has it.", "",
             "| setup | without | what it does | MAE ξ (m) | ξ above ribe | per seed (%) | runs that lost the vehicle |",
             "|---|---|---|---|---|---|---|"]
    for s, name, value, ref, a, b, seeds in rows:
        if name is None:
            lines.append(f"| {s} | (nothing: ribe, laps {a}–{b}) | | {value:.3f} | base {ref:.3f} m | | |")
            continue
        what = RIBE_ADDITION_TEXT.get(name, "every addition off")
        lines.append(f"| {s} | {name} | {what} | {value:.3f} | {100 * (value / ref - 1):+.0f} % | {seeds} | {a} of {b} |")
    return lines + [""]


#: the real-flight benchmark's summary the page reads (``python -m benchmarks.real_flights FLIGHTS
#: --runs R``, then copied as OUT/real_flights.json)
REAL_FLIGHTS_SUMMARY = "real_flights.json"

#: where the real flights the page reports come from (their public source; the data is not here)
REAL_FLIGHTS_SOURCE = ("three Crazyflie flights of the repository `msorocky/AER1513_Project` (commit d848bfa, "
                       "files `data/circle_xy.mat`, `data/circle_xy_fast.mat`, `data/sine_xyz.mat`; a University of "
                       "Toronto AER1513 course project): a circle of r ≈ 1 m, the same circle faster and the circle with "
                       "a vertical sine, ~10 laps each, UWB two-way ranging to 8 Loco anchors, the flow deck, Vicon "
                       "positions; converted to the CSV layout of docs/importing.md")


#: the real TDOA benchmark's summary the page reads (``python -m benchmarks.real_tdoa FLIGHTS --runs
#: R``, then copied as OUT/real_tdoa.json)
REAL_TDOA_SUMMARY = "real_tdoa.json"

#: where the real TDOA flights come from (their public source and citation; the data is not here)
REAL_TDOA_SOURCE = ("four flights of the UTIL dataset's pre-release recordings (GitHub `utiasDSL/util-uwb-dataset`, "
                    "commit 39efa07, `2_data/sd-card-data/0426/0426-traj{1,5,7,13}`; W. Zhao, A. Goudar, X. Qiao, "
                    "A. P. Schoellig, \"UTIL: An Ultra-wideband Time-difference-of-arrival Indoor Localization "
                    "Dataset\", IJRR 43(10), 2024): a Crazyflie flying four circles (r 1.5 m, z 1.5 m) in TDoA2 (traj1, "
                    "traj7) or TDoA3 (traj5, traj13) with 8 anchors, without obstacles (traj1), behind a wooden shelf "
                    "(traj5), a shelf and boxes (traj7), and with metal added (traj13); motion-capture truth")


def tdoa_section(docs: dict, summary_path: Path) -> list[str]:
    """The "TDOA" section: the simulated TDOA set-ups (``experiments.TDOA_SETUPS``) and the real TDOA
    flights of the benchmark's summary (``benchmarks.real_tdoa``), empty where there is neither."""
    from uwb_ibe.experiments import TDOA_FRAMEWORKS, TDOA_SETUPS

    lines = []
    sims = [s for s in TDOA_SETUPS if f"base {s}" in docs]
    if sims:
        lines += ["## TDOA", "",
                  "Range differences z = ‖p − p_B‖ − ‖p − p_A‖ + b_B(η) − b_A(η) + ν (Loco Positioning TDoA2: consecutive "
                  "anchor pairs in a fixed schedule; TDoA3: random pairs; sim/README.md). The vehicle's update takes the "
                  "difference's mean b̄_B − b̄_A and variance σ²_B + σ²_A at every sigma point; the server learns every "
                  "anchor's profiles jointly from the differences, in the gauge where they sum to zero (a profile common "
                  "to all anchors cancels in every difference). RIBE's classifier on differences leaves out, per 0.1 s "
                  "window whose differences disagree, the anchors whose removal makes the rest agree best; then the MAP "
                  "with the Huber loss and the refinement (offboard/README.md).", "",
                  "| framework | " + " | ".join(f"MAE ξ {s} (m) | below base {s}" for s in sims) + " |",
                  "|---|" + "---|---|" * len(sims)]
        for fw in TDOA_FRAMEWORKS:
            cells = []
            for s in sims:
                lab = f"{fw} {s}"
                cells += ([f"{_m(docs, lab, 'mae_xi'):.3f}", f"{_gain(docs, lab, f'base {s}'):.0f} %"] if lab in docs
                          else ["-", "-"])
            lines.append(f"| {fw} | " + " | ".join(cells) + " |")
        lines.append("")
    if Path(summary_path).exists():
        summary = json.loads(Path(summary_path).read_text())
        if not lines:
            lines += ["## TDOA", ""]
        lines += ["### Real TDOA flights", "",
                  f"From {REAL_TDOA_SOURCE}. Generated by `{summary['command']}` (on {summary.get('machine', '?')}); "
                  "one vehicle profile for every framework (`profiles/crazyflie-loco-tdoa.toml`, no height sensor), laps "
                  "cut where the circles start. MAE p per lap against the motion capture, its mean on laps ≥ 3 (θ from "
                  "the laps before), its change against base, and ribe's reduction as a share of mc's (mc: the θ learned "
                  "from the true errors).", "",
                  "| flight | framework | MAE p per lap (m) | laps ≥ 3 (m) | vs base | share of mc |",
                  "|---|---|---|---|---|---|"]
        for rep in summary["flights"]:
            for fw, row in rep["frameworks"].items():
                if "error" in row:
                    lines.append(f"| {rep['flight']} | {fw} | failed: {row['error']} | | | |")
                    continue
                share = f"{100 * row['share_of_mc']:.0f} %" if "share_of_mc" in row else "-"
                lines.append(f"| {rep['flight']} | {fw} | {', '.join(f'{x:.3f}' for x in row['mae_p_laps'])} | "
                             f"{row.get('mae_p', float('nan')):.3f} | {100 * row.get('vs_base', float('nan')):+.0f} % | "
                             f"{share} |")
        lines.append("")
    return lines


def real_flights_section(summary_path: Path) -> list[str]:
    """The "Real flights" section from the real-flight benchmark's summary (``uwb_ibe.real_flights``),
    empty where there is none."""
    if not Path(summary_path).exists():
        return []
    summary = json.loads(Path(summary_path).read_text())
    f = lambda x, fmt=".3f": "-" if x is None else format(x, fmt)  # noqa: E731
    pct = lambda x: "-" if x is None else f"{100 * x:+.0f} %"  # noqa: E731
    shift = lambda v: "-" if v is None else ", ".join(f"{x:+.3f}" for x in v)  # noqa: E731
    lines = ["## Real flights", "",
             f"Real flights replayed with every framework (`uwb-ibe onboard replay`: the recorded sensors "
             f"re-estimated with θ(j − 1), open loop), from {REAL_FLIGHTS_SOURCE}. Generated by "
             f"`{summary['command']}` (on {summary.get('machine', '?')}); one vehicle profile for every framework "
             "(`profiles/crazyflie-loco-flowdeck.toml`). MAE p on laps ≥ 3 against the Vicon positions, its change "
             "against base, the worst 3-lap window after lap 2 against base's same laps, the MAP's median position "
             "error on laps ≥ 3, the learned antenna offsets against the truth's constant offsets (each anchor's "
             "median true range error): the error of their common part, the rms of the per-anchor deviations and the "
             "size of the shift δ of the lap that best explains them (their error fitted as c + u_a·δ, u_a each "
             "anchor's direction to the flight's centre: offsets that took a shift of the lap); `ribe-free` is ribe "
             "without the profile's hardware keys (free offsets per anchor, a free height offset), as ribe was "
             "before it had them; "
             "the classifier's precision and recall against labels from the truth (a range within 0.1 m of its "
             "anchor's constant offset). `const-truth` is the vehicle given the truth's constant θ (each anchor's "
             "mean true range error and its variance) from lap 2 on: what a constant bias per anchor gives at best. "
             "Then: the median of the laps' mean MAP error (a shift of the whole lap) and the "
             "median MAP error less it; the learned offsets against the truth's delays (each anchor's median error "
             "over the ranges within 0.1 m of the flight's common offset: the antenna delay, NLOS excess left out), "
             "their common part's error and the per-anchor rms. The last two: the θ the vehicle flew with at the end "
             "as a whole (offset and NLOS profile together), read at every range's anchor and true path variable "
             "(`real_flights.theta_level`): its mean over all ranges less the truth's mean range error, and the rms "
             "over the anchors of its mean per anchor less the truth's mean error per anchor.",
             ""]
    for rep in summary["flights"]:
        lines += [f"**{rep['flight']}**: the truth's constant offsets (m) "
                  + ", ".join(f"{c:+.3f}" for c in rep["truth_constant_offsets"])
                  + f" (mean range error {rep['truth_mean_error']:+.3f} m); the share of each anchor's ranges in "
                  "line of sight " + ", ".join(f"{x:.2f}" for x in rep.get("los_share", []))
                  + ("; the truth's delays (m) " + ", ".join(f"{c:+.3f}" for c in rep["truth_delays"])
                     if "truth_delays" in rep else "")
                  + ("; with the truth, the shift of the lap its line-of-sight ranges prefer under the deviation prior "
                     + "; ".join(f"σ_d {sd} m: ({shift(d)}) m" for sd, d in rep["truth_shift"].items())
                     + f", and the ranges' time offset against the truth {1000 * rep['truth_time_offset_s']:+.0f} ms"
                     if "truth_shift" in rep else ""), "",
                  "| framework | MAE p laps ≥ 3 (m) | vs base | worst 3-lap window / base | MAP error (m) | "
                  "common offset error (m) | deviations rms (m) | as a shift of the lap (m) | precision | recall | "
                  "MAP shift x, y, z (m) | MAP error less the shift (m) | common delay error (m) | delay deviations rms (m) | "
                  "θ level error (m) | θ level rms (m) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for fw, row in rep["frameworks"].items():
            if "error" in row:
                lines.append(f"| {fw} | failed: {row['error']} | | | | | | | | | | | | | | |")
                continue
            lines.append(f"| {fw} | {f(row.get('mae_p'))} | {pct(row.get('vs_base'))} | "
                         f"{f(row.get('worst_window_vs_base'), '.2f')} | {f(row.get('map_error_median'))} | "
                         f"{f(row.get('common_offset_error'), '+.3f')} | {f(row.get('deviation_rms'))} | "
                         f"{f(row.get('offset_shift'))} | {f(row.get('precision'), '.2f')} | {f(row.get('recall'), '.2f')} | "
                         f"{shift(row.get('map_shift'))} | {f(row.get('map_error_unshifted'))} | "
                         f"{f(row.get('common_delay_error'), '+.3f')} | {f(row.get('delay_deviation_rms'))} | "
                         f"{f(row.get('level_common_error'), '+.3f')} | {f(row.get('level_rms'))} |")
        lines.append("")
    return lines


def write_results(docs: dict, out: Path, seeds: int, command: str) -> Path:
    """Figures in OUT/figures and the page OUT/results.md; returns the page's path."""
    from uwb_ibe.plots import plot_compare

    fig = out / "figures"
    fig.mkdir(parents=True, exist_ok=True)

    def figure(name, labels, bands=None, title="", docs=docs):
        sel = {(lab, d["seed"]): d for lab in labels if lab in docs for d in docs[lab]}
        if bands is None:
            bands = tuple(lab for lab in labels if lab.split()[0] in ("base", "mc"))
        plot_compare(sel, fig / f"{name}.png", title=title, bands=bands)
        return f"figures/{name}.png"

    lines = ["# Results", "",
             f"Generated by `{command}` from {seeds} seeds per experiment (fixed seeds 0..{seeds - 1}).",
             "Each number is the mean over seeds of the mean over the last third of the laps unless a "
             "window is named. ‘ξ below base’ is the relative reduction of MAE ξ against the base case "
             "of the same setup. Claims are computed from the runs by the criterion given.", ""]
    claims = []

    def claim(text, holds, numbers, reason=""):
        claims.append((text, holds, numbers, reason))

    # Fig. 4-2
    if {"sbe match A", "sbe mismatch A"} <= docs.keys():
        cm, cx = _curve(docs, "sbe match A", "mae_p"), _curve(docs, "sbe mismatch A", "mae_p")
        k = max(1, len(cm) // 15)
        lines += ["## Fig. 4-2 — SBE (chapter 4)", "",
                  "Thesis: in `match` the SBE's position error falls and stays stable over 150 laps; in "
                  "`mismatch` it improves for ~40 laps, then diverges; in the real simulation it diverges "
                  "on A (N_b 11 and 3) and on B with N_b 11, and only N_b 3 on B holds. The thesis tuned Σbias "
                  "and P̃0 per simulation; here each family flies the pair `python -m benchmarks.sbe_tuning` chose "
                  "on another seed (docs/benchmarks.md).", "",
                  "| run | √P̃0, √Σbias (m) | MAE p first laps (m) | MAE p last laps (m) | MAE ξ last (m) | diverges |",
                  "|---|---|---|---|---|---|"]
        for lab in ("sbe match A", "base match A", "sbe mismatch A", "base mismatch A", "sbe real A",
                    "sbe-3 real A", "sbe real B", "sbe-3 real B"):
            if lab in docs:
                c = _curve(docs, lab, "mae_p")
                tun = SBE_FAMILY_TUNING.get(lab)
                tun = f"{tun['initial_bias_std']:g}, {tun['bias_process_std']:g}" if tun else "-"
                lines.append(f"| {lab} | {tun} | {c[:k].mean():.3f} | {c[-k:].mean():.3f} | {_m(docs, lab, 'mae_xi'):.3f} | "
                             f"{'yes' if _diverges(c) else 'no'} |")
        lines += ["", f"![SBE]({figure('fig4-2_sbe', ['sbe match A', 'sbe mismatch A', 'base match A'], bands=('base match A',), title='SBE, setup A, match and mismatch')})", ""]
        claim("SBE in `match` converges over the run on A (no divergence, last laps below the first)",
              (not _diverges(cm)) and cm[-k:].mean() < cm[:k].mean(),
              f"MAE p {cm[:k].mean():.3f} → {cm[-k:].mean():.3f} m over {len(cm)} laps")
        claim("SBE in `mismatch` diverges on A (criterion: last 20 % of laps > 1.2 × best 10-lap average)",
              _diverges(cx), f"MAE p best {np.convolve(cx, np.ones(10) / 10, 'valid').min() if len(cx) >= 10 else cx.min():.3f}, "
                             f"last {cx[-max(1, len(cx) // 5):].mean():.3f} m")
        real = ("sbe real A", "sbe-3 real A", "sbe real B")
        if all(lab in docs for lab in real + ("sbe-3 real B",)):
            claim("SBE in the real simulation diverges on A (N_b 11 and 3) and on B with N_b 11",
                  all(_diverges(_curve(docs, lab, "mae_p")) for lab in real),
                  ", ".join(f"{lab.replace(' real', '')}: {'diverges' if _diverges(_curve(docs, lab, 'mae_p')) else 'holds'}"
                            for lab in real))
            c3 = _curve(docs, "sbe-3 real B", "mae_p")
            claim("SBE with N_b = 3 on B holds in the real simulation (no divergence)", not _diverges(c3),
                  f"MAE p {c3[:k].mean():.3f} → {c3[-k:].mean():.3f} m over {len(c3)} laps")
    # Fig. 5-2
    if all(f"ibe Nc={c} {s}" in docs for c in (6, 8) for s in "AB"):
        lines += ["## Fig. 5-2 — IBE (chapter 5)", "",
                  "Thesis: on A no significant improvement of the position error with N_c 6 or 8; on B "
                  "a clear improvement.", "",
                  "| run | MAE p (m) | base MAE p (m) | p below base | MAE ξ (m) | ξ below base |", "|---|---|---|---|---|---|"]
        gains = {}
        for s in "AB":
            for c in (6, 8):
                lab = f"ibe Nc={c} {s}"
                gp = _gain(docs, lab, f"base {s}", "mae_p")
                gains[(s, c)] = gp
                lines.append(f"| {lab} | {_m(docs, lab, 'mae_p'):.3f} | {_m(docs, f'base {s}', 'mae_p'):.3f} | {gp:.0f} % | "
                             f"{_m(docs, lab, 'mae_xi'):.3f} | {_gain(docs, lab, f'base {s}'):.0f} % |")
        lines += ["", f"![IBE A]({figure('fig5-2_ibe_A', ['ibe Nc=6 A', 'ibe Nc=8 A', 'base A', 'mc A'], title='IBE, setup A')})",
                  f"![IBE B]({figure('fig5-2_ibe_B', ['ibe Nc=6 B', 'ibe Nc=8 B', 'base B', 'mc B'], title='IBE, setup B')})", ""]
        claim("IBE improves the position error on B more than on A (both N_c)",
              all(gains[("B", c)] > gains[("A", c)] for c in (6, 8)),
              ", ".join(f"N_c {c}: A {gains[('A', c)]:.0f} %, B {gains[('B', c)]:.0f} %" for c in (6, 8)))
    # Fig. 6-2 / 6-3
    if all(f"{fw} {s}" in docs for fw in ("base", "mc", "ribe") for s in "AB"):
        lines += ["## Fig. 6-2 and 6-3 — RIBE (chapter 6, the IFAC paper)", "",
                  "Thesis: RIBE lowers the position error on A and B without diverging; in the experiments "
                  "MAE ξ 26 % below the base case (best case, mc: 56 %), ξ̇ at the mc level.", "",
                  "| setup | framework | MAE p (m) | MAE ξ (m) | MAE ξ̇ (m/s) | ξ below base | ξ̇ below base |", "|---|---|---|---|---|---|---|"]
        for s in "AB":
            for fw in ("truth", "base", "mc", "ribe-thesis", "ribe", "oracle", "robust"):
                lab = f"{fw} {s}"
                if lab in docs:
                    lines.append(f"| {s} | {fw} | {_m(docs, lab, 'mae_p'):.3f} | {_m(docs, lab, 'mae_xi'):.3f} | "
                                 f"{_m(docs, lab, 'mae_xi_dot'):.3f} | {_gain(docs, lab, f'base {s}'):.0f} % | "
                                 f"{_gain(docs, lab, f'base {s}', 'mae_xi_dot'):.0f} % |")
        lines += ["", "`ribe-thesis` is chapter 6 as written; `ribe` adds this project's additions (next section). "
                  "The paper's 26 % is compared to `ribe-thesis`.", "",
                  f"![RIBE A]({figure('fig6-3_ribe_A', ['ribe-thesis A', 'ribe A', 'robust A', 'oracle A', 'base A', 'mc A'], title='RIBE, setup A')})",
                  f"![RIBE B]({figure('fig6-2_ribe_B', ['ribe-thesis B', 'ribe B', 'robust B', 'oracle B', 'base B', 'mc B'], title='RIBE, setup B')})", ""]
        for fw, name in (("ribe-thesis", "RIBE as written (ribe-thesis)"), ("ribe", "ribe (with the additions)")):
            if not all(f"{fw} {s}" in docs for s in "AB"):
                continue
            ga, gb = _gain(docs, f"{fw} A", "base A"), _gain(docs, f"{fw} B", "base B")
            claim(f"{name} improves on both setups (MAE ξ below base on A and B)", ga > 0 and gb > 0,
                  f"A {ga:.0f} %, B {gb:.0f} %")
            if fw == "ribe-thesis":
                claim(f"{name} reaches the paper's 26 % on A", ga >= 26,
                      f"{ga:.0f} % (ribe {_gain(docs, 'ribe A', 'base A'):.0f} %, mc {_gain(docs, 'mc A', 'base A'):.0f} %)")
            xr, xm = _m(docs, f"{fw} A", "mae_xi_dot"), _m(docs, "mc A", "mae_xi_dot")
            claim(f"{name}: ξ̇ at the mc level on A (within 10 %)", abs(xr / xm - 1) <= 0.1, f"{xr:.3f} vs {xm:.3f} m/s")
            if len(docs[f"{fw} A"][0]["iterations"]) >= 50:
                early = _m(docs, f"{fw} A", "mae_xi", 10, 15)
                late = _m(docs, f"{fw} A", "mae_xi", 40, 50)
                claim(f"{name} does not diverge on A (laps 40–50 within 10 % of laps 10–15)", late <= 1.1 * early,
                      f"MAE ξ {early:.3f} → {late:.3f} m")
    # F-3, F-4
    if {"ribe-var A", "ribe A", "base A"} <= docs.keys():
        lines += ["## F-3 — variance only", "",
                  "Thesis: with only the variance profile in the online estimator, the flight is smoother "
                  "(ξ̇ improves) while the mean bias is left uncorrected.", "",
                  f"ribe-var on A: MAE ξ {_m(docs, 'ribe-var A', 'mae_xi'):.3f} m ({_gain(docs, 'ribe-var A', 'base A'):.0f} % below base), "
                  f"MAE ξ̇ {_m(docs, 'ribe-var A', 'mae_xi_dot'):.3f} m/s ({_gain(docs, 'ribe-var A', 'base A', 'mae_xi_dot'):.0f} % below base); "
                  f"full RIBE {_gain(docs, 'ribe A', 'base A'):.0f} % / {_gain(docs, 'ribe A', 'base A', 'mae_xi_dot'):.0f} %.", "",
                  f"![F-3]({figure('figF-3_variance_only', ['ribe-var A', 'ribe A', 'base A', 'mc A'], title='variance only, setup A')})", ""]
        claim("Variance only improves ξ̇ against base on A", _gain(docs, "ribe-var A", "base A", "mae_xi_dot") > 0,
              f"{_gain(docs, 'ribe-var A', 'base A', 'mae_xi_dot'):.0f} % below base")
    const = [lab for lab in ("sbe-const A", "sbe-const-md A", "ribe-const A") if lab in docs]
    if const and "ribe A" in docs:
        lines += ["## F-4 — constant bias", "",
                  "Thesis: constant-bias estimation (SBE N_b 1 with and without Mahalanobis gating, RIBE with "
                  "the mean error per anchor) improves less than RIBE. Here `ribe-const` also carries each anchor's "
                  "variance (the thesis's applies the mean only).", "",
                  "| framework | MAE ξ (m) | MAE ξ̇ (m/s) | ξ below base |", "|---|---|---|---|"]
        for lab in const + ["ribe A", "robust A"]:
            if lab in docs:
                lines.append(f"| {lab} | {_m(docs, lab, 'mae_xi'):.3f} | {_m(docs, lab, 'mae_xi_dot'):.3f} | "
                             f"{_gain(docs, lab, 'base A'):.0f} % |")
        lines += ["", f"![F-4]({figure('figF-4_constant_bias', const + ['ribe A', 'base A', 'mc A'], title='constant bias, setup A')})", ""]
        gr = _gain(docs, "ribe A", "base A")
        claim("Constant-bias variants improve less than RIBE on A", all(_gain(docs, lab, "base A") < gr for lab in const),
              ", ".join(f"{lab.rsplit(' ', 1)[0]} {_gain(docs, lab, 'base A'):.0f} %" for lab in const) + f"; ribe {gr:.0f} %")
    if "robust A" in docs and "ribe A" in docs:
        claim("RIBE beats the robust M-estimation baseline on A (MAE ξ)",
              _m(docs, "ribe A", "mae_xi") < _m(docs, "robust A", "mae_xi"),
              f"ribe {_m(docs, 'ribe A', 'mae_xi'):.3f} m, robust {_m(docs, 'robust A', 'mae_xi'):.3f} m")
    lines += _ablation_section(docs)
    lines += _realistic_section(docs, figure)
    lines += _small_loop_section(docs, figure)
    lines += real_flights_section(out / REAL_FLIGHTS_SUMMARY)
    lines += tdoa_section(docs, out / REAL_TDOA_SUMMARY)
    lines += ["## Claims", "", "| claim | holds | numbers |", "|---|---|---|"]
    for text, holds, numbers, _ in claims:
        lines.append(f"| {text} | {'**holds**' if holds else '**does not hold**'} | {numbers} |")
    lines.append("")
    notes = out / "results_notes.md"
    if notes.exists():  # hand-written reasons for the findings, kept across regenerations
        lines += ["## Notes on the findings", "", notes.read_text().strip(), ""]
    page = out / "results.md"
    page.write_text("\n".join(lines) + "\n")
    (out / "claims.json").write_text(json.dumps([{"claim": c, "holds": bool(h), "numbers": n} for c, h, n, _ in claims], indent=1))
    return page

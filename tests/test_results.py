"""The results page's claim criteria, on synthetic runs with known answers (no flights)."""
import json

import numpy as np
import pytest

from uwb_ibe.experiments import experiments
from uwb_ibe.results import _diverges, write_results


def _doc(label, curve_p, curve_xi=None, seed=0):
    curve_xi = curve_p if curve_xi is None else curve_xi
    return {"label": label, "seed": seed, "framework": label.split()[0],
            "iterations": [{"iteration": k + 1, "mae_p": float(p), "mae_v": 0.1, "mae_xi": float(x), "mae_xi_dot": float(x)}
                           for k, (p, x) in enumerate(zip(curve_p, curve_xi))]}


def test_divergence_criterion():
    laps = np.arange(150)
    assert not _diverges(0.1 + 0.05 * np.exp(-laps / 10))          # converges
    assert _diverges(np.r_[np.linspace(0.12, 0.08, 40), np.linspace(0.08, 0.3, 110)])  # improves, then diverges
    assert not _diverges(np.full(150, 0.2) + 0.01 * np.sin(laps))   # flat with wiggles


@pytest.mark.slow
def test_claims_follow_the_numbers(tmp_path):
    laps = np.arange(60)
    flat = lambda v: np.full(60, v)
    docs = {
        "sbe match A": [_doc("sbe match A", 0.1 + 0.05 * np.exp(-laps / 10))],
        "sbe mismatch A": [_doc("sbe mismatch A", np.r_[np.linspace(0.12, 0.08, 20), np.linspace(0.08, 0.3, 40)])],
        "base A": [_doc("base A", flat(0.2))], "mc A": [_doc("mc A", flat(0.06))],
        "ribe A": [_doc("ribe A", flat(0.07))], "base B": [_doc("base B", flat(0.2))],
        "mc B": [_doc("mc B", flat(0.06))], "ribe B": [_doc("ribe B", flat(0.25))],   # ribe worse than base on B
        "ribe-thesis A": [_doc("ribe-thesis A", flat(0.16))],                         # 20 % below base on A
        "ribe-thesis B": [_doc("ribe-thesis B", flat(0.18))],
        "ribe-const A": [_doc("ribe-const A", flat(0.18))], "sbe-const A": [_doc("sbe-const A", flat(0.05))],
    }
    page = write_results(docs, tmp_path, 1, "test")
    claims = {c["claim"]: c["holds"] for c in json.loads((tmp_path / "claims.json").read_text())}
    assert claims["SBE in `match` converges over the run on A (no divergence, last laps below the first)"] is True
    assert claims["SBE in `mismatch` diverges on A (criterion: last 20 % of laps > 1.2 × best 10-lap average)"] is True
    assert claims["ribe (with the additions) improves on both setups (MAE ξ below base on A and B)"] is False
    assert claims["RIBE as written (ribe-thesis) improves on both setups (MAE ξ below base on A and B)"] is True
    assert claims["RIBE as written (ribe-thesis) reaches the paper's 26 % on A"] is False  # 20 %, though ribe's 65 %
    assert claims["Constant-bias variants improve less than RIBE on A"] is False  # sbe-const beats ribe here
    text = page.read_text()
    assert "## Fig. 4-2" in text and "## Fig. 6-2 and 6-3" in text and "## Claims" in text
    assert (tmp_path / "figures" / "fig6-3_ribe_A.png").stat().st_size > 10_000


def test_ablation_table_follows_the_numbers(tmp_path):
    """Each addition's row: ribe without it against ribe over the ablation runs' last third of laps
    (30-lap rows against a 60-lap ribe run: laps 20–30 of both, as `_m` counts a last third), lost runs counted, not averaged."""
    from uwb_ibe.experiments import ABLATION_SETUPS, RIBE_ADDITIONS

    ribe = np.r_[np.full(30, 0.10), np.full(30, 0.05)]   # laps 20–30: 0.10 (not the 60-lap run's last third)
    docs = {"ribe A": [_doc("ribe A", ribe)], "base A": [_doc("base A", np.full(60, 0.2))]}
    for k, (name, _) in enumerate(RIBE_ADDITIONS):
        lab = f"ribe without {name} A"
        docs[lab] = [_doc(lab, np.full(30, 0.10 * (1 + 0.1 * k)), seed=0), _doc(lab, np.full(6, 0.9), seed=1)]
        docs[lab][1]["diverged"] = "lost"   # lost at lap 6: it neither averages in nor shortens the window
    text = write_results(docs, tmp_path, 2, "test").read_text()
    assert "## What ribe adds to chapter 6" in text and ABLATION_SETUPS[0] == "A"
    rows = [line for line in text.splitlines() if line.startswith("| A | ")]
    assert rows[0].startswith("| A | (nothing: ribe, laps 20–30) |") and "| 0.100 |" in rows[0]
    for k, (name, _) in enumerate(RIBE_ADDITIONS):
        (row,) = [r for r in rows if r.startswith(f"| A | {name} |")]
        assert f"| {0.10 * (1 + 0.1 * k):.3f} | {10 * k:+.0f} % | {10 * k:+.0f} | 1 of 2 |" in row, row


def test_every_thesis_figure_has_experiments():
    labels = {e.label for e in experiments()}
    for needed in ("sbe match A", "sbe mismatch A", "sbe real A", "sbe-3 real A", "sbe real B", "sbe-3 real B",
                   "ibe Nc=6 A", "ibe Nc=8 B", "ribe A", "ribe B", "ribe-thesis A", "ribe-thesis B", "mc A", "base B", "ribe-var A", "ribe-const A",
                   "sbe-const A", "sbe-const-md A", "robust A", "oracle B"):
        assert needed in labels
    assert all(e.laps >= 30 for e in experiments())


@pytest.mark.slow
def test_results_resume_reuses_only_runs_with_the_same_key(tmp_path, monkeypatch):
    """run_experiments flies what is missing, reuses a finished run with the same experiment key
    (label, setup, framework, laps, variant, tuning) and flies again one with another key (a
    --scale 0.02 smoke run never feeds a full run) or an unreadable file; then --page-only writes
    the page from the runs on disk without flying."""
    from click.testing import CliRunner

    import uwb_ibe.experiments as experiments_module
    from uwb_ibe.cli import main
    from uwb_ibe.experiments import Experiment, run_experiments

    laps = {"n": 1}
    monkeypatch.setattr(experiments_module, "experiments",
                        lambda scale=1.0: [Experiment("base A", "A", "base", laps["n"]),
                                           Experiment("truth A", "A", "truth", 1)])
    flown = []

    def progress(k, n, label, seed, doc):
        flown.append((label, seed, len(doc["iterations"])))

    docs = run_experiments(tmp_path, 1, workers=1, progress=progress)
    assert sorted(flown) == [("base A", 0, 1), ("truth A", 0, 1)]
    first = json.loads((tmp_path / "runs" / "base_A" / "seed0" / "metrics.json").read_text())
    assert first["experiment"]["laps"] == 1 and first["label"] == "base A"
    flown.clear()
    again = run_experiments(tmp_path, 1, workers=1, progress=progress)
    assert flown == [] and again["base A"][0] == docs["base A"][0]
    laps["n"] = 2                                   # another lap count: that run is flown again
    (tmp_path / "runs" / "truth_A" / "seed0" / "metrics.json").write_text("{not json")
    run_experiments(tmp_path, 1, workers=1, progress=progress)
    assert sorted(flown) == [("base A", 0, 2), ("truth A", 0, 1)]
    # --page-only: nothing flown, the page written from what is on disk
    monkeypatch.setattr(experiments_module, "run_experiments", lambda *a, **k: pytest.fail("--page-only flew runs"))
    res = CliRunner().invoke(main, ["results", "--out", str(tmp_path), "--seeds", "1", "--page-only"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "results.md").exists() and "wrote" in res.output


def _a_real_unflyable_after(lap: int, bias_per_m: float = 0.5):
    """A-real's (obstacles, changes) with one more box, an enclosure 1 m beyond every anchor with
    ``bias_per_m`` and no noise, parked 1 km away and moved over the arena once ``lap`` laps are
    flown: from then on every range reads 50 % long (for bias_per_m 0.5), which no position
    agrees with — a flight no estimator survives (base and robust both lose it in the next lap)."""
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.sim.scenario_model import ObstacleChange, Obstacles

    sc = load_scenario("A-real")
    o = sc.obstacles
    lo, hi = sc.anchor_positions.min(0) - 1.0, sc.anchor_positions.max(0) + 1.0
    park = np.array([1000.0, 0.0, 0.0])
    obstacles = Obstacles(names=o.names + ("enclosure",), lower=np.vstack([o.lower, lo + park]),
                          upper=np.vstack([o.upper, hi + park]), bias_per_m=np.r_[o.bias_per_m, bias_per_m],
                          noise_per_m=np.r_[o.noise_per_m, 0.0], random_per_m=np.r_[o.random_per_m, 0.0],
                          random_skew=np.r_[o.random_skew, 0.0], random_tail=np.r_[o.random_tail, 0.0])
    return (("obstacles", obstacles), ("changes", sc.changes + (ObstacleChange(lap, len(o.names), -park),)))


@pytest.mark.slow
def test_a_run_that_loses_the_vehicle_is_recorded_and_shown_as_lost():
    """robust on A-real, seed 2, with every range 50 % long from lap 4 on (an enclosure moved
    over the arena after lap 3: a flight no estimator survives) loses the vehicle in lap 4:
    run_one keeps the 3 laps before it and where; the realistic section counts it as lost and
    averages the others."""
    from uwb_ibe.compare import run_one
    from uwb_ibe.results import _realistic_section

    doc = run_one("A-real", "robust", 2, 6, variant=_a_real_unflyable_after(3))
    assert doc["diverged"].startswith("lap 4 ") and len(doc["iterations"]) == 3
    assert [r["iteration"] for r in doc["iterations"]] == [1, 2, 3] and all(r["mae_p"] < 1.0 for r in doc["iterations"])
    base = run_one("A-real", "base", 0, 3)
    docs = {"base A-real": [base], "base B-real": [base], "robust A-real": [doc]}
    lines = _realistic_section(docs, lambda name, labels, docs=None, title="": f"{name}.png")
    row = next(ln for ln in lines if ln.startswith("| A-real | robust"))
    assert "| 0/1 | — |" in row and "seed 2: lap 4 at t" in row
    row = next(ln for ln in lines if ln.startswith("| A-real | base"))
    assert "| 1/1 |" in row and "| 0 % | 0 % |" in row


def test_every_sbe_family_flies_its_own_tuning():
    """SBE_FAMILY_TUNING covers exactly the SBE experiments of the page, and each of them carries
    its family's P̃0 and Σbias as its tuning (what ``fly_run`` hands the SBE)."""
    from uwb_ibe.onboard.sbe import SBE_FRAMEWORKS
    from uwb_ibe.experiments import SBE_FAMILY_TUNING

    sbe = [e for e in experiments() if e.framework in SBE_FRAMEWORKS]
    assert {e.label for e in sbe} == set(SBE_FAMILY_TUNING)
    for e in sbe:
        assert dict(e.tuning) == SBE_FAMILY_TUNING[e.label]

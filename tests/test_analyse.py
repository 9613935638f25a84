"""``uwb-ibe analyse observability`` on the simulator's set-ups: the report, the candidate
ranking, and the predicted spread of θ against the spread over seeds."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.cli import main
from uwb_ibe.flight import fly
from uwb_ibe.observability import analyse, lap_model, rank_candidates, read_candidates, validate_theta_spread


@pytest.mark.slow
def test_cli_writes_tables_plots_and_a_ranking(tmp_path):
    cand = tmp_path / "candidates.txt"
    cand.write_text("# two ideas\nadd 0 0 2.5\nmove 1 4 4 0.3   # anchor 1 to the middle\n")
    out = tmp_path / "obs"
    r = CliRunner().invoke(main, ["analyse", "observability", "--setup", "B", "--framework", "ribe,ibe",
                                  "--candidates", str(cand), "--out", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "observability.json").read_text())
    assert {"B/ribe", "B/ibe", "candidates"} <= doc.keys()
    for key in ("B/ribe", "B/ibe"):
        assert len(doc[key]["anchors"]) == 8 and len(doc[key]["weakest"]) == 5
        assert (out / f"bias_std_{key.replace('/', '_')}.png").stat().st_size > 10_000
    # free bias trajectories leave the shift far less determined than constant offsets
    assert min(doc["B/ibe"]["shift_std"]) > 3 * max(doc["B/ribe"]["shift_std"])
    ranked = doc["candidates"]
    assert [c["worst_shift_std"] for c in ranked] == sorted(c["worst_shift_std"] for c in ranked)
    std = {c["candidate"].split(" ")[0]: c["worst_shift_std"] for c in ranked}
    assert std["add"] <= std["as"]          # an extra anchor only adds information
    text = (out / "observability.md").read_text()
    assert "## Candidate layouts" in text and "## B, ibe" in text


def test_bad_input_gets_one_clear_message(tmp_path):
    bad = tmp_path / "c.txt"
    bad.write_text("add 1 2\n")
    with pytest.raises(ValueError, match=r"c.txt:1: expected 'add X Y Z' or 'move K X Y Z'"):
        read_candidates(bad)
    r = CliRunner().invoke(main, ["analyse", "observability", "--framework", "mc", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "the lap MAPs analysed are ibe, ribe, ribe-thesis, sbe" in r.output
    r = CliRunner().invoke(main, ["analyse", "observability", "--candidates", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "expected 'add X Y Z'" in r.output


def test_move_out_of_range_is_refused():
    sc = load_scenario("A")
    log = fly(sc, "base", 2, 0, keep_logs=True).logs[1]
    with pytest.raises(ValueError, match="anchors 0..6"):
        rank_candidates(sc, "ribe", [("move", 9, np.zeros(3))], log=log)


@pytest.mark.parametrize("setup", ["A", "B"])
@pytest.mark.slow
def test_ribe_theta_spread_over_seeds_is_the_predicted_one(setup):
    """θ after one lap of RIBE, 6 seeds: per anchor, the empirical std over seeds (median over the
    knots) within a factor of 2 of the std predicted from the lap MAP's Fisher information and
    the ranges' own noise (a std from 6 draws is itself uncertain by ±30 %)."""
    v = validate_theta_spread(load_scenario(setup), "ribe", seeds=6)
    assert v["seeds"] == 6
    ratio = np.array(v["ratio"])
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_the_map_optimum_of_ibe_lies_far_outside_its_bound_on_a():
    """The measured explanation of IBE on A (docs/results.md): the shift its Fisher information
    allows is ~0.1 m, but the model mismatch (the NLOS bias is not a 6-point spline in time) moves
    the MAP's optimum several times further; RIBE's optimum lies within a few of its 1 cm bound."""
    sc = load_scenario("A")
    log = fly(sc, "base", 2, 0, keep_logs=True).logs[1]
    ibe, ribe = analyse(lap_model(sc, "ibe", log=log)), analyse(lap_model(sc, "ribe", log=log))
    assert 0.03 < ibe["worst_shift_std"] < 0.2
    assert np.linalg.norm(ibe["optimum"]["shift"]) > 3 * ibe["worst_shift_std"]
    assert ibe["optimum"]["position_error_median"] > ibe["onboard_position_error_median"]
    assert ribe["worst_shift_std"] < 0.02
    assert np.linalg.norm(ribe["optimum"]["shift"]) < 3 * ribe["worst_shift_std"]
    assert ribe["optimum"]["position_error_median"] < 0.5 * ribe["onboard_position_error_median"]


def test_sbe_lap_information_fewer_parameters_determine_more():
    """The SBE's augmented state over one lap (a Fourier profile of η per anchor, batch form): with
    N_b = 11 coefficients the common shift is far less determined than with N_b = 3, and with a
    constant bias (N_b = 1) it is determined to ~1–2 cm; the predicted bias std follows (A)."""
    sc = load_scenario("A")
    log = fly(sc, "base", 2, 0, keep_logs=True).logs[1]
    worst = {fw: analyse(lap_model(sc, fw, log=log), solve=False) for fw in ("sbe", "sbe-3", "sbe-const")}
    assert worst["sbe"]["worst_shift_std"] > 3 * worst["sbe-3"]["worst_shift_std"] > 3 * worst["sbe-const"]["worst_shift_std"]
    assert worst["sbe-const"]["worst_shift_std"] < 0.03
    med = {fw: np.median([a["bias_std_median"] for a in r["anchors"]]) for fw, r in worst.items()}
    assert med["sbe"] > med["sbe-3"] > med["sbe-const"]

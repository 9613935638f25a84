"""Real flights as test cases (uwb_ibe.real_flights, benchmarks/real_flights.py).

The measures against independent references (no real data needed): the report's MAE, its change
against base and its worst window against plain loops over synthetic runs; the fixed-θ link's
profile, evaluated along the path, against the constant it was given; the labels and the
constant offsets against a hand-made set of ranges.

Tests marked ``realdata`` replay real Crazyflie flights read from the folder that the environment
variable UWB_IBE_REALDATA names (``.ci/run`` sets it where the project's shared real data is;
elsewhere they are skipped): the three flights of ``aer1513/`` (repository msorocky/AER1513_Project,
circle, fast circle and vertical sine, ~10 laps each, Vicon ground truth), each imported and
replayed with every framework of the benchmark under profiles/crazyflie-loco-flowdeck.toml.
"""
import os
from pathlib import Path

import numpy as np
import pytest

from uwb_ibe import real_flights as rf

ROOT = Path(__file__).resolve().parent.parent
PROFILE = ROOT / "profiles" / "crazyflie-loco-flowdeck.toml"


def _doc(maes, offboard=None):
    return {"iterations": [{"iteration": j + 1, "mae_p": m, **({"offboard": offboard[j]} if offboard else {})}
                           for j, m in enumerate(maes)]}


def test_the_report_measures_what_plain_loops_measure():
    rng = np.random.default_rng(0)
    base, ribe = rng.uniform(0.1, 0.3, 10), rng.uniform(0.05, 0.2, 10)
    c = np.array([-0.3, -0.25, -0.28, -0.1])
    learned = c + np.array([0.02, -0.01, 0.03, 0.0]) + 0.05
    off = [{"antenna_offset_%d" % a: float(learned[a]) for a in range(4)} | {"map_position_error_median": 0.1 + 0.01 * j,
           "reliable_precision": 0.8, "reliable_recall": 0.6, "status": "updated"} for j in range(10)]
    rep = rf.flight_report("f", {"base": _doc(base), "ribe": _doc(ribe, off)},
                           {"constant": c, "mean_error": -0.2})
    row = rep["frameworks"]["ribe"]
    k0 = rf.FIRST_SCORED_LAP - 1
    assert row["mae_p"] == pytest.approx(np.mean(ribe[k0:]))
    assert row["vs_base"] == pytest.approx(1 - np.mean(ribe[k0:]) / np.mean(base[k0:]))
    worst = max(np.mean(ribe[k:k + 3]) / np.mean(base[k:k + 3]) for k in range(k0, 8))
    assert row["worst_window_vs_base"] == pytest.approx(worst)
    assert row["map_error_median"] == pytest.approx(np.median([0.1 + 0.01 * j for j in range(k0, 10)]))
    assert row["common_offset_error"] == pytest.approx(np.mean(learned) - np.mean(c))
    dev = (learned - learned.mean()) - (c - c.mean())
    assert row["deviation_rms"] == pytest.approx(np.sqrt(np.mean(dev ** 2)))
    assert (row["precision"], row["recall"], row["laps_updated"]) == pytest.approx((0.8, 0.6, 10))
    assert "offset_shift" not in row     # no anchor directions given
    assert rep["frameworks"]["base"]["vs_base"] == pytest.approx(0.0)


def test_the_theta_level_is_the_mean_profile_at_each_range_by_brute_force():
    from uwb_ibe.protocol.bias import make_parametrization

    rng = np.random.default_rng(3)
    length, n_basis, A = 6.0, 12, 3
    theta = rng.normal(-0.3, 0.1, (A, n_basis))
    anchor = rng.integers(0, A - 1, 500)          # the last anchor has no range
    eta = rng.uniform(0.0, length, 500)
    final = {"parametrization": "piecewise_linear", "n_basis": n_basis, "theta_mean": theta.tolist(),
             "theta_var": np.ones((A, n_basis)).tolist()}
    per_anchor, overall = rf.theta_level(final, length, anchor, eta)
    H = make_parametrization("piecewise_linear", n_basis, length).regressors(eta)   # (M, N_b)
    level = np.array([H[m] @ theta[anchor[m]] for m in range(eta.size)])
    assert overall == pytest.approx(level.mean())
    assert per_anchor[:2] == pytest.approx([level[anchor == k].mean() for k in range(2)])
    assert np.isnan(per_anchor[2])
    # a constant θ per anchor reads as that constant (the basis sums to one along the path)
    const = {**final, "theta_mean": np.repeat([[-0.2], [-0.3], [-0.4]], n_basis, axis=1).tolist()}
    assert rf.theta_level(const, length, anchor, eta)[0][:2] == pytest.approx([-0.2, -0.3])


def test_the_maps_shift_is_the_median_over_the_scored_laps_that_have_one():
    shifts = np.array([[-0.1, 0.02, 0.0], [-0.08, 0.04, 0.01], [-0.12, 0.03, -0.01], [-0.09, 0.01, 0.0]])
    off = [{"status": "kept"}] * 4 + [{"status": "updated", "map_position_error_median": 0.1,
                                       "map_position_error_unshifted_median": 0.03 + 0.01 * k,
                                       **{f"map_shift_{c}": float(shifts[k, i]) for i, c in enumerate("xyz")}}
                                      for k in range(4)]
    row = rf.flight_report("f", {"base": _doc([0.2] * 8), "ribe": _doc([0.1] * 8, off)},
                           {"constant": np.zeros(4), "mean_error": 0.0})["frameworks"]["ribe"]
    assert row["map_shift"] == pytest.approx(np.median(shifts, axis=0)) and row["map_error_unshifted"] == pytest.approx(0.045)


def test_offset_shift_recovers_a_shift_of_the_lap():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(8, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    delta = np.array([0.1, -0.05, 0.02])
    rest = 0.005 * rng.normal(size=8)
    c, got, rms = rf.offset_shift(-0.02 + u @ delta + rest, u)
    X = np.hstack([np.ones((8, 1)), u])
    sol = np.linalg.solve(X.T @ X, X.T @ (-0.02 + u @ delta + rest))   # the normal equations
    assert c == pytest.approx(sol[0]) and np.allclose(got, sol[1:]) and np.allclose(got, delta, atol=0.02)
    assert rms < 0.006


def _small_loop(rng, n=3000):
    """A circle of r 1 m at 1 m height inside an 8 m box of 8 anchors: times (n,), positions (n, 3),
    anchors (8, 3), anchor index (n,)."""
    anchors = np.array([[x, y, z] for x in (-4.0, 4.0) for y in (-4.0, 4.0) for z in (0.2, 3.2)])
    anchors += 0.3 * rng.normal(size=anchors.shape)
    t = np.linspace(0.0, 10.0, n)
    p = np.column_stack([np.cos(0.63 * t), np.sin(0.63 * t), 1.0 + 0.1 * np.sin(1.3 * t)])
    return t, p, anchors, np.arange(n) % 8


def test_the_shift_under_the_deviation_prior_is_the_minimum_of_its_cost():
    rng = np.random.default_rng(3)
    t, p, anchors, a = _small_loop(rng)
    delta0 = np.array([0.06, -0.03, 0.02])
    z = np.linalg.norm(p + delta0 - anchors[a], axis=1) - 0.3 + 0.05 * rng.normal(size=t.size)
    sd, laps = 0.03, 4

    def profiled_cost(delta):   # the offsets solved for exactly (they enter linearly) at a given shift
        resid0 = z - np.linalg.norm(p + delta - anchors[a], axis=1)
        M = np.zeros((t.size + 8, 8))
        M[np.arange(t.size), a] = 1.0 / 0.05
        M[t.size:] = np.sqrt(laps) * (np.eye(8) - 1.0 / 8) / sd
        rhs = np.concatenate([resid0 / 0.05, np.zeros(8)])
        o, *_ = np.linalg.lstsq(M, rhs, rcond=None)
        return float(np.sum((M @ o - rhs) ** 2))

    delta, offsets = rf.shift_under_deviation_prior(anchors, a, z, p, sd, laps)
    best = profiled_cost(delta)
    for axis in range(3):
        for step in (-0.005, 0.005):
            assert best <= profiled_cost(delta + step * np.eye(3)[axis]) + 1e-9
    # common offsets (no deviation) and a tight prior: the shift the ranges were made with
    tight, offsets = rf.shift_under_deviation_prior(anchors, a, z, p, 0.001, laps)
    assert np.allclose(tight, delta0, atol=0.01) and np.allclose(offsets, -0.3, atol=0.01)


def test_the_range_time_offset_finds_a_late_stamp():
    rng = np.random.default_rng(4)
    t, p, anchors, a = _small_loop(rng)
    lag = 0.04        # each range measured 40 ms before its stamp
    p_measured = np.column_stack([np.interp(t - lag, t, p[:, k]) for k in range(3)])
    z = np.linalg.norm(p_measured - anchors[a], axis=1) - 0.3 + 0.01 * rng.normal(size=t.size)
    keep = t > 0.2
    assert rf.range_time_offset(anchors, a[keep], t[keep], z[keep], t, p) == pytest.approx(-lag, abs=0.0051)


def test_the_fixed_theta_link_gives_each_anchor_its_constant_along_the_path():
    from uwb_ibe.onboard.link import profiles_from_update

    mean, var = np.array([-0.3, 0.1, 0.0]), np.array([0.01, 0.04, 0.0025])
    for param in ("piecewise_linear", "fourier"):
        link = rf.ConstantThetaLink({"parametrization": param, "n_basis": 11 if param == "fourier" else 50}, mean, var)
        body = link.end_of_lap(4, {}, 0.25)
        assert body["iteration"] == 4 and body["baro_offset"] == 0.25 and body["status"] == "updated"
        if param == "fourier":
            continue   # not a partition of unity: the link is for the recording's piece-wise linear basis
        prof = profiles_from_update(body, 12.0)
        eta = np.linspace(0.0, 12.0, 97)
        for a in range(3):
            np.testing.assert_allclose(prof.mean(a, eta), mean[a], atol=1e-12)
            np.testing.assert_allclose(prof.variance(a, eta), var[a], atol=1e-12)


def test_los_labels_and_constant_offsets_on_a_hand_made_set():
    from uwb_ibe.importing import LOS_LABEL_TOLERANCE, los_labels

    anchors = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    p = np.tile([1.0, 0.0, 0.0], (9, 1))
    a = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1])
    err = np.array([-0.3, -0.32, -0.28, 0.2, 0.1, 0.12, 0.11, 0.1, 0.11 + LOS_LABEL_TOLERANCE + 0.01])
    ranges = np.linalg.norm(anchors[a] - p, axis=1) + err
    labels, c = los_labels(anchors, a, ranges, p)
    np.testing.assert_allclose(c, [-0.29, 0.11])
    np.testing.assert_array_equal(labels, [True, True, True, False, True, True, True, True, False])


def test_auto_gate_is_the_take_off_point_at_the_flying_height():
    t = np.arange(0, 20, 0.01)
    z = np.clip(t - 1.0, 0.05, 1.0)
    p = np.stack([1.0 + 0 * t, 0.02 + 0 * t, z], axis=1)
    p[t > 3, 0] = np.cos(t[t > 3] - 3)
    p[t > 3, 1] = np.sin(t[t > 3] - 3)
    np.testing.assert_allclose(rf.auto_gate(t, p, 0.3), [1.0, 0.02, 1.0], atol=1e-9)
    with pytest.raises(ValueError, match="never above"):
        rf.auto_gate(t, p, 5.0)


# ------------------------------------------------------------------------------ the real flights
def _realdata() -> Path:
    root = os.environ.get("UWB_IBE_REALDATA")
    if not root:
        pytest.skip("UWB_IBE_REALDATA is not set (the folder of real flights; .ci/run sets it where it exists)")
    d = Path(root) / "aer1513"
    if not d.is_dir():
        pytest.skip(f"{d}: not a folder (UWB_IBE_REALDATA must hold aer1513/)")
    return d


@pytest.fixture(scope="module")
def real_flights(tmp_path_factory):
    """{flight: report} of the three aer1513 flights, imported (gate 1,0,1, radius 0.7, above
    0.3 m: where they take off and start their laps) and replayed with every framework."""
    from uwb_ibe.onboard.estimator import EstimatorConfig, config_with_tuning
    from uwb_ibe.tuning_files import tuning_overrides

    src = _realdata()
    tuning = tuning_overrides(PROFILE, ())
    work = tmp_path_factory.mktemp("real")
    options = rf.ImportOptions(gate=(1.0, 0.0, 1.0), gate_radius=0.7, airborne_above=0.3)
    reports = {}
    for flight in rf.find_flights(src):
        logs = work / flight.name
        rf.import_flight(flight, logs, options, config_with_tuning(EstimatorConfig(), tuning),
                         {"offset_deviation_std": tuning["offset_deviation_std"]})
        runs = rf.replay_all(logs, tuning, workers=2)
        reports[flight.name] = rf.flight_report(flight.name, runs, rf.truth_offsets(logs))
    assert set(reports) == {"circle_xy", "circle_xy_fast", "sine_xyz"}
    return reports


@pytest.mark.realdata
@pytest.mark.slow
def test_every_framework_replays_every_real_flight(real_flights):
    for name, rep in real_flights.items():
        for fw, row in rep["frameworks"].items():
            assert "error" not in row, (name, fw, row)
            assert row["laps"] >= 9 and np.isfinite(row["mae_p"]), (name, fw)


@pytest.mark.realdata
def test_ribe_learns_on_every_real_flight(real_flights):
    """The acceptance on the three flights, with one vehicle profile for every framework
    (profiles/crazyflie-loco-flowdeck.toml): ribe's MAE p on laps ≥ 3 is ≥ 35 % below base's,
    every 3-lap window after lap 2 better than base's, the MAP's median position error < 0.10 m.
    The learned offsets alone against the truth's constant offsets (each anchor's median true
    range error, NLOS included) are looser than the acceptance's 3 cm and 5 cm (docs/results.md,
    "Real flights", says where and why): the common part within 7 cm, the deviations within 12 cm
    rms; against the truth's delays (each anchor's median error over the ranges near the common
    offset, NLOS excess left out) they are within the 3 cm and 5 cm, and so is the learned θ as a
    whole (``theta_level``) against the truth's mean range errors.
    mc, learning from the true errors, stays ahead; ribe without the hardware's offset model is
    worse than base."""
    for name, rep in real_flights.items():
        ribe, mc = rep["frameworks"]["ribe"], rep["frameworks"]["mc"]
        assert ribe["vs_base"] >= 0.35, (name, ribe["vs_base"])
        assert ribe["worst_window_vs_base"] < 1.0, (name, ribe["worst_window_vs_base"])
        assert ribe["map_error_median"] < 0.10, (name, ribe["map_error_median"])
        assert abs(ribe["common_offset_error"]) < 0.07 and ribe["deviation_rms"] < 0.12, (name, ribe)
        # against the truth's delays (NLOS excess left out): within the acceptance's 3 cm and 5 cm
        assert abs(ribe["common_delay_error"]) < 0.03 and ribe["delay_deviation_rms"] < 0.05, (name, ribe)
        # θ as a whole (offset and NLOS profile) against the truth's mean errors: within 3 cm and
        # 5 cm; ribe without the hardware's offset model is not
        assert abs(ribe["level_common_error"]) < 0.03 and ribe["level_rms"] < 0.05, (name, ribe)
        assert rep["frameworks"]["ribe-thesis"]["level_rms"] > 0.05, name
        assert mc["vs_base"] >= 0.5 and mc["vs_base"] > ribe["vs_base"], (name, mc["vs_base"], ribe["vs_base"])
        assert rep["frameworks"]["ribe-free"]["vs_base"] < 0 < ribe["vs_base"], name


def test_the_results_page_section_shows_every_flight_and_framework(tmp_path):
    from uwb_ibe.results import real_flights_section

    assert real_flights_section(tmp_path / "none.json") == []
    rep = rf.flight_report("circle", {"base": _doc([0.2] * 6), "ribe": _doc([0.2, 0.15, 0.1, 0.1, 0.1, 0.1])},
                           {"constant": np.zeros(4), "mean_error": -0.25})
    rep["frameworks"]["mc"] = {"error": "ValueError: no truth"}
    rf.write_summary([rep], tmp_path / "s.json", {"command": "python -m benchmarks.real_flights X --runs R"})
    text = "\n".join(real_flights_section(tmp_path / "s.json"))
    assert "## Real flights" in text and "msorocky/AER1513_Project" in text and "**circle**" in text
    assert "| ribe | 0.100 | +50 % | 0.50 |" in text and "| mc | failed: ValueError: no truth" in text

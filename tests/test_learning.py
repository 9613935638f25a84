"""Learning that does not make things worse (issue: real flights): the MAP's Huber loss, its
offset prior and conditioning, the plausibility checks of a lap, the held-out check of an
update, ribe-const's variances and the counted prior weight — each against an independent
reference (finite differences, Monte Carlo, the truth of a simulated lap, the batch RLS)."""
import dataclasses

import numpy as np
import pytest

from uwb_ibe.offboard.frameworks import LapRejected, ribe_const_pipeline, ribe_pipeline
from uwb_ibe.offboard.holdout import compare_on_holdout, holdout_mask
from uwb_ibe.offboard.rls import BiasProfileFilter
from uwb_ibe.offboard.session import Session, lap_baro_offset
from uwb_ibe.offboard.map_problem import huber_cost, huber_weight
from uwb_ibe.protocol.bias import BiasProfiles, make_parametrization
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body


@pytest.fixture(scope="module")
def real_lap():
    """One lap of A-real (offsets −0.05 … −0.6 m, non-repeatable NLOS error, outliers)."""
    sc = load_scenario("A-real")
    log = fly(sc, "base", 1, seed=0, keep_logs=True).logs[0]
    # the vehicle zeroed its barometer (~190 m above sea level): the offset it would send
    return sc, {"iteration": 1, "baro_offset": lap_baro_offset(log), **log}


@pytest.fixture(scope="module")
def real_laps():
    """Three laps of A-real, seed 0, as the vehicle sends them."""
    sc = load_scenario("A-real")
    logs = fly(sc, "base", 3, seed=0, keep_logs=True).logs
    out = []
    for j, log in enumerate(logs, 1):
        out.append({"iteration": j, "baro_offset": lap_baro_offset(log), **log})
    return sc, out


def _session(sc, framework="ribe", baro_offset=None, **tuning):
    hello = hello_body(sc, framework)
    hello["tuning"].update(tuning)
    session = Session("v", hello)
    if baro_offset is not None:  # what Session.process seeds from the lap (for calling pipelines directly)
        session.baro_offset = baro_offset
    return session


def test_huber_weight_is_the_derivative_of_its_cost_over_r():
    r = np.linspace(-8.0, 8.0, 321)
    h = 1e-6
    for k in (0.0, 1.0, 2.5):
        derivative = (huber_cost(r + h, k) - huber_cost(r - h, k)) / (2 * h)
        np.testing.assert_allclose(huber_weight(r, k) * r, derivative, atol=1e-6)
    # quadratic inside k, linear outside, continuous at k
    assert huber_cost(2.0, 2.0) == pytest.approx(2.0) and huber_cost(4.0, 2.0) == pytest.approx(6.0)


def test_holdout_blocks_are_every_kth_second():
    t = np.arange(0.0, 20.0, 0.01)
    held = holdout_mask(t, 0.2)
    assert held.mean() == pytest.approx(0.2, abs=0.01)
    blocks = np.unique(np.floor(t[held]).astype(int))
    np.testing.assert_array_equal(blocks, np.arange(2, 20, 5))
    assert not holdout_mask(t, 0.0).any()


def test_holdout_check_refuses_a_worse_mean_and_rarely_a_good_one():
    """Monte Carlo: held-out errors of a known profile. A candidate equal to the current θ in
    distribution (fitted on other draws) is called worse in ≲ 5 % of trials; a candidate whose
    mean is 0.1 m off (2 σ of the errors) is called worse in every trial."""
    par = make_parametrization("piecewise_linear", 20, 10.0)
    rng = np.random.default_rng(0)
    truth = rng.normal(0.0, 0.2, (3, 20))
    zeros = np.zeros((3, 20))

    def profiles(mean):
        return BiasProfiles(par, mean, zeros + 0.01)

    false_alarms = detected = 0
    for _ in range(200):
        anchor = rng.integers(0, 3, 400)
        eta = rng.uniform(0.0, 10.0, 400)
        error = par.evaluate_at(eta, truth[anchor]) + rng.normal(0.0, 0.05, 400)
        current = profiles(truth + rng.normal(0.0, 0.01, truth.shape))
        same = profiles(truth + rng.normal(0.0, 0.01, truth.shape))
        false_alarms += compare_on_holdout(same, current, anchor, eta, error).worse
        detected += compare_on_holdout(profiles(truth + 0.1), current, anchor, eta, error).worse
    assert false_alarms <= 10 and detected == 200
    # no θ yet: errors with a 0.3 m offset are predicted better by a θ holding it
    anchor = rng.integers(0, 3, 400)
    eta = rng.uniform(0.0, 10.0, 400)
    error = 0.3 + rng.normal(0.0, 0.05, 400)
    verdict = compare_on_holdout(profiles(zeros + 0.3), None, anchor, eta, error)
    assert verdict.verdict == "better" and not verdict.worse


def test_a_lap_whose_update_predicts_worse_is_kept(real_lap):
    """A lap whose errors are shifted by 0.3 m outside the held-out blocks: the candidate θ
    fitted on them predicts the held-out blocks worse than the θ before, so the lap is kept with
    the reason and the previous θ stays."""
    sc, log = real_lap
    session = _session(sc, "mc")
    first = session.process(log)
    assert first["status"] == "updated"
    second = {**log, "iteration": 2}
    held = holdout_mask(log["range_time"], session.tuning.holdout_share)
    # the pipeline's errors come from the true position: shift the training ranges by 0.3 m
    second["range"] = log["range"] + np.where(held, 0.0, 0.3)
    reply = session.process(second)
    assert reply["status"] == "kept" and "held-out" in reply["reason"], reply.get("reason")
    assert reply["diagnostics"]["holdout_verdict"] == "worse"
    np.testing.assert_array_equal(reply["theta_mean"], first["theta_mean"])
    # the same lap unshifted is an update, and says which way it went
    again = session.process({**log, "iteration": 2})
    assert again["status"] == "updated" and again["diagnostics"]["holdout_verdict"] in ("better", "no detectable change")


def test_ribe_learns_the_offsets_of_a_real_arena_and_reports_its_conditioning(real_laps):
    """The MAP's antenna offsets of the anchors that are in line of sight somewhere on the lap
    are the simulator's constant offsets (drawn offset + antenna offset + the LOS excess mean)
    to within 10 cm on every lap and 6 cm rms after lap 3 (laps flown with base: the MAP starts
    from a poorer onboard estimate than in a RIBE flight) — the session carries them from lap to
    lap (classifier, MAP prior); each lap is well conditioned (a common shift of the trajectory
    within a few cm) and its MAP trajectory well below the onboard estimate's error."""
    from uwb_ibe.protocol.path import ReferencePath
    from uwb_ibe.sim.world import World

    sc, logs = real_laps
    world = World(sc, ReferencePath(sc.waypoints), 0)
    truth = world.range_offsets + sc.sensors.uwb.los_excess_mean
    log = logs[0]
    seen = np.array([log["range_los"][log["range_anchor"] == a].mean() > 0.3 for a in range(sc.n_anchors)])
    assert seen.sum() >= 5
    session = _session(sc)
    for j, log in enumerate(logs, 1):
        reply = session.process(log)
        assert reply["status"] == "updated", reply.get("reason")
        diag = reply["diagnostics"]
        assert max(diag[f"map_translation_std_{c}"] for c in "xyz") < 0.06
        onboard = np.median(np.linalg.norm(log["est_position"] - log["true_position"], axis=1))
        assert diag["map_position_error_median"] < 0.6 * onboard, (j, diag["map_position_error_median"], onboard)
        miss = session.antenna_offset[seen] - truth[seen]
        assert np.abs(miss).max() < 0.1 and (j < 3 or np.sqrt(np.mean(miss ** 2)) < 0.06), (j, miss)
        np.testing.assert_array_equal(session.antenna_offset, [diag[f"antenna_offset_{a}"] for a in range(sc.n_anchors)])
    resumed = Session.from_state(session.to_state())
    np.testing.assert_array_equal(resumed.antenna_offset, session.antenna_offset)


def test_huber_loss_resists_nlos_ranges_let_through(real_lap):
    """Ranges of the lap's most obstructed anchor all taken as reliable (the classifier's worst
    case): the Huber MAP's trajectory stays closer to the truth than the least-squares one."""
    from uwb_ibe.offboard.lap_map import _lap_imu, _solve_lap_map, positions_at

    sc, log = real_lap
    los = log["range_los"]
    worst = int(np.argmin([los[log["range_anchor"] == a].mean() for a in range(sc.n_anchors)]))
    selected = los | (log["range_anchor"] == worst)
    truth = positions_at(log["est_time"], log["est_time"], log["true_position"])
    err = {}
    for k in (0.0, 2.0):
        session = _session(sc, baro_offset=log["baro_offset"], huber_scale=k)
        result = _solve_lap_map(session, log, selected, _lap_imu(session, log))
        err[k] = np.median(np.linalg.norm(result.position(log["est_time"]) - truth, axis=1))
    assert err[2.0] < err[0.0], err


def test_a_map_far_from_the_onboard_estimate_is_kept_with_its_diagnostics(real_lap):
    sc, log = real_lap
    session = _session(sc, max_map_departure=0.05)
    reply = session.process(log)
    assert reply["status"] == "kept" and "departs from the onboard estimate" in reply["reason"]
    assert reply["diagnostics"]["map_departure_p95"] > 0.05 and "map_translation_std_z" in reply["diagnostics"]
    session = _session(sc, max_translation_std=0.001)
    reply = session.process(log)
    assert reply["status"] == "kept" and "ill-conditioned" in reply["reason"]


def test_ribe_const_learns_one_mean_and_one_variance_per_anchor(real_lap):
    """ribe-const feeds the variance filter each anchor's mean squared deviation: with a weak
    prior (n_prior_samples 1) θ_σ² evaluates to that value along the whole path."""
    sc, log = real_lap
    session = _session(sc, "ribe-const", baro_offset=log["baro_offset"], n_prior_samples=1, holdout_share=0.0)
    errors = ribe_const_pipeline(session, log)
    raw = ribe_pipeline(_session(sc, "ribe", baro_offset=log["baro_offset"], n_prior_samples=1), log)
    reply = session.process(log)
    assert reply["status"] == "updated"
    for a in range(sc.n_anchors):
        sel = raw.anchor == a
        e = raw.error[sel]
        # evaluated where the lap has ranges (the weak prior leaves the rest of the path free)
        mean = session.profiles.mean(a, errors.eta[sel])
        var = session.profiles.variance(a, errors.eta[sel])
        # (the median: a piece of the path where the anchor's ranges were lost is left to the prior)
        assert np.median(mean) == pytest.approx(e.mean(), abs=5e-3)
        assert np.median(var) == pytest.approx(max(np.var(e), 1e-4), rel=0.05)
    assert errors.squared_residual is not None


def test_prior_weight_is_counted_on_the_first_lap():
    """n_prior_samples 0: N_sub is the first lap's median number of ranges per anchor, and the
    filter's prior Π₀⁻¹ equals the one a session told that number explicitly would use."""
    sc = load_scenario("A")
    log = {"iteration": 1, "baro_offset": 0.0, **fly(sc, "base", 1, seed=1, keep_logs=True).logs[0]}
    counted = int(np.median(np.bincount(log["range_anchor"], minlength=sc.n_anchors)))
    auto = _session(sc, "mc", n_prior_samples=0, holdout_share=0.0)
    told = _session(sc, "mc", n_prior_samples=counted, holdout_share=0.0)
    r1, r2 = auto.process(log), told.process(log)
    assert r1["diagnostics"]["n_prior_samples"] == counted
    np.testing.assert_allclose(r1["theta_mean"], r2["theta_mean"], atol=1e-12)
    reference = BiasProfileFilter(told.parametrization, sc.n_anchors, n_prior_samples=counted)
    np.testing.assert_allclose(auto.filter.mean[0].prior_weight, reference.mean[0].prior_weight)


def test_an_offset_the_lap_does_not_determine_is_not_learned():
    """identified_offsets: an anchor with fewer reliable ranges than the limit keeps its learned
    offset, or without one takes the median of the identified anchors'; none identified: the
    learned offsets, or without them the MAP's; a limit of 0: the MAP's offsets as they are."""
    from uwb_ibe.offboard.lap_map import identified_offsets

    offsets = np.array([-0.2, -0.3, 0.9, -0.25])
    counts = np.array([40, 30, 1, 25])
    np.testing.assert_array_equal(identified_offsets(offsets, counts, 10), [-0.2, -0.3, -0.25, -0.25])
    np.testing.assert_array_equal(identified_offsets(offsets, counts, 10, learned=np.array([0, 0, -0.4, 0])),
                                  [-0.2, -0.3, -0.4, -0.25])
    np.testing.assert_array_equal(identified_offsets(offsets, counts, 0), offsets)
    np.testing.assert_array_equal(identified_offsets(offsets, np.zeros(4), 10), offsets)
    learned = np.array([-0.1, -0.2, -0.3, -0.4])   # no anchor identified: what was learned stays
    np.testing.assert_array_equal(identified_offsets(offsets, np.zeros(4), 10, learned=learned), learned)
    # offsets that are a common delay plus small deviations: an unidentified anchor takes this
    # lap's median of the identified ones, not a stale learned offset
    np.testing.assert_array_equal(identified_offsets(offsets, counts, 10, learned=np.array([0, 0, -0.4, 0]), common=True),
                                  [-0.2, -0.3, -0.25, -0.25])


@pytest.mark.slow
def test_a_stale_offset_does_not_lock_an_anchor_out_where_offsets_share_a_delay(monkeypatch):
    """C-real seed 0 (a small loop in a large anchor box, offsets a common delay of −0.28 m plus a
    few cm), an 8-lap base flight's laps given to a ribe session: the first lap identifies
    anchor 4 from too few ranges. Held at the first lap's median (−0.08 m), its offset made it
    look 0.2 m inconsistent to every later classifier: on laps 3–8, 1 % of its ranges reliable,
    though every one is line of sight. Re-seeded each lap from the identified anchors' median
    (``identified_offsets(common=True)``, on with offset_deviation_std), its offset comes to the
    common delay and the anchor back into the set (23 %)."""
    import uwb_ibe.offboard.frameworks as fw   # ribe_pipeline looks identified_offsets up here: patched here
    from uwb_ibe.offboard.lap_map import identified_offsets
    from uwb_ibe.flight import fly, hello_body

    sc = load_scenario("C-real")
    logs = fly(sc, "base", 8, 0, keep_logs=True).logs
    held = identified_offsets
    shares = {}
    for rule in ("held", "common"):
        if rule == "held":   # weak anchors keep their learned offset, whatever the offset model
            monkeypatch.setattr(fw, "identified_offsets", lambda *a, common=False, **k: held(*a, **k))
        else:
            monkeypatch.setattr(fw, "identified_offsets", held)
        session = Session("v", hello_body(sc, "ribe"))
        reliable = total = 0
        for j, log in enumerate(logs, 1):
            session.process({"iteration": j, "baro_offset": float(log.get("baro_offset", 0.0)), **log})
            if j >= 3:
                sel = log["range_anchor"] == 4
                reliable += int(session.last_errors.reliable[sel].sum())
                total += int(sel.sum())
        shares[rule] = reliable / total
    assert shares["held"] < 0.05 < 0.15 < shares["common"], shares


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 2])
def test_the_first_lap_is_classified_less_the_common_delay(seed):
    """C-real (anchors of one kind, a common delay of −0.29 m), a session's first lap: tested raw,
    the ranges whose NLOS excess cancels the delay look the most consistent, and the MAP's offsets
    take their delay. With the delay search (``delay_search``) the classifier's reliable ranges
    are more often line of sight and the learned common delay (the offsets' median) is nearer
    the scenario's."""
    from uwb_ibe.flight import fly, hello_body

    sc = load_scenario("C-real")
    truth = float(np.mean(sc.antenna_offsets))
    (log,) = fly(sc, "base", 1, seed, keep_logs=True).logs
    found = {}
    for search in (0.0, 0.6):
        hello = hello_body(sc, "ribe")
        hello["tuning"]["delay_search"] = search
        session = Session("v", hello)
        update = session.process({"iteration": 1, "baro_offset": float(log.get("baro_offset", 0.0)), **log})
        assert update["status"] == "updated", update.get("reason")
        found[search] = (abs(float(np.median(session.antenna_offset)) - truth), update["diagnostics"]["reliable_precision"])
    assert found[0.6][0] < found[0.0][0] and found[0.6][1] > found[0.0][1], found


def test_a_first_lap_does_not_lock_an_obstructed_anchor_out_with_its_one_range_offset():
    """B-real seed 2, lap 1: the partition hides anchor 3 all the way. Classified again with the
    first MAP's offsets, one of its 136 ranges stays reliable, and the MAP fits that range's +1 m
    NLOS error as the anchor's offset; learned, it would make every later range of the anchor look
    inconsistent (on the 30-lap run it stayed at +0.98 m to the last lap). With
    ``min_offset_ranges`` the session learns the median of the other anchors' offsets, within
    0.1 m of the scenario's offset (the simulator's, an independent reference), and the other
    anchors' offsets are the MAP's."""
    from uwb_ibe.protocol.path import ReferencePath
    from uwb_ibe.sim.world import World

    sc = load_scenario("B-real")
    log = fly(sc, "base", 1, seed=2, keep_logs=True).logs[0]
    log = {"iteration": 1, "baro_offset": lap_baro_offset(log), **log}
    truth = World(sc, ReferencePath(sc.waypoints), 2).range_offsets + sc.sensors.uwb.los_excess_mean
    free = ribe_pipeline(_session(sc, baro_offset=log["baro_offset"], min_offset_ranges=0), log)
    held = ribe_pipeline(_session(sc, baro_offset=log["baro_offset"]), log)
    n3 = int(np.sum(free.reliable[log["range_anchor"] == 3]))
    assert n3 < 10 and abs(free.antenna_offset[3] - truth[3]) > 0.5, (n3, free.antenna_offset[3], truth[3])
    assert held.diagnostics["offsets_held"] == 1
    others = np.arange(sc.n_anchors) != 3
    assert held.antenna_offset[3] == np.median(held.antenna_offset[others])
    assert abs(held.antenna_offset[3] - truth[3]) < 0.1
    np.testing.assert_allclose(held.antenna_offset[others], free.antenna_offset[others], atol=0.05)


def test_the_first_lap_classified_again_with_its_maps_offsets_is_more_reliable(real_lap):
    """Nothing learned yet: the classifier's first pass tests ranges that carry offsets of up to
    −0.6 m; classified again with the first MAP's offsets, the reliable set holds more truly
    line-of-sight ranges (the simulator's LOS flags as the reference). The MAP is not always
    closer to the truth for it: over the first laps of seeds 0–5, with the vehicle's gyro-bias
    state, the median MAP error went 0.096 → 0.064 m on B-real but 0.113 → 0.123 m on A-real
    (with the nine-state filter 0.109 → 0.079 m), so only the precision is asserted."""
    sc, log = real_lap
    once = ribe_pipeline(_session(sc, baro_offset=log["baro_offset"], reclassify_first_lap=0), log)
    twice = ribe_pipeline(_session(sc, baro_offset=log["baro_offset"]), log)
    assert twice.diagnostics["reclassified"] and not once.diagnostics["reclassified"]
    assert twice.diagnostics["reliable_precision"] > once.diagnostics["reliable_precision"] + 0.05, (
        once.diagnostics["reliable_precision"], twice.diagnostics["reliable_precision"])

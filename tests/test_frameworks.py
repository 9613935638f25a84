"""The offboard pipelines (uwb_ibe.offboard.frameworks, uwb_ibe.offboard.lap_map) against independent references:
exact range errors (2-2) from a known geometry, the temporal vote against a brute-force window
count, and what the vote and the MAP refinement do to RIBE's reliable set on a simulated lap."""
import dataclasses

import numpy as np
import pytest

from uwb_ibe.offboard.frameworks import LapRejected, mc_pipeline, ribe_pipeline, temporal_vote
from uwb_ibe.offboard.lap_map import range_errors
from uwb_ibe.offboard.session import Session
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body


def test_range_errors_are_measured_minus_true_distance_exactly():
    rng = np.random.default_rng(3)
    anchors = rng.uniform(-5, 5, (6, 3))
    p = rng.uniform(-2, 2, (500, 3))
    a = rng.integers(0, 6, 500)
    e_true = rng.normal(0.0, 0.3, 500)
    dist = np.array([np.sqrt(sum((anchors[a[k]][i] - p[k][i]) ** 2 for i in range(3))) for k in range(500)])
    np.testing.assert_allclose(range_errors(anchors, a, dist + e_true, p), e_true, rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def simulated_lap():
    sc = load_scenario("A")
    log = fly(sc, "base", 1, seed=6, keep_logs=True).logs[0]
    return sc, {"iteration": 1, "baro_offset": 0.0, **log}


def test_mc_pipeline_errors_are_the_simulator_errors(simulated_lap):
    """mc against the simulator's own range errors: the truth it logs is sampled at the 200 Hz
    estimator times and each range is stamped at the end of its period, so interpolating the
    logged truth at the range time gives the true position exactly; the only difference left is
    the antenna-to-tag geometry, i.e. none."""
    sc, log = simulated_lap
    session = Session("v", hello_body(sc, "mc"))
    errors = mc_pipeline(session, log)
    p = log["true_position"][np.searchsorted(log["est_time"], log["range_time"] - 1e-9)]
    ref = log["range"] - np.linalg.norm(sc.anchor_positions[log["range_anchor"]] - p, axis=1)
    np.testing.assert_allclose(errors.error, ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(errors.anchor, log["range_anchor"])
    # η (2-3)/(2-4) of each range's true position: brute force over a 1 mm grid of the path
    grid = np.arange(0.0, session.path.length, 0.001)
    pts = session.path.position(grid)
    k = np.argmin(((p[::50, None, :] - pts[None, :, :]) ** 2).sum(2), axis=1)
    d_eta = (errors.eta[::50] - grid[k] + 0.5 * session.path.length) % session.path.length - 0.5 * session.path.length
    assert np.abs(d_eta).max() < 2e-3
    # and the barometer offset from the truth (mean altitude − true height)
    z = np.interp(log["baro_time"], log["est_time"], log["true_position"][:, 2])
    assert errors.baro_offset == pytest.approx(np.mean(log["baro_altitude"] - z), abs=1e-12)
    # a lap without barometer samples keeps the session's offset
    session.baro_offset = 0.37
    no_baro = mc_pipeline(session, {**log, "baro_time": np.zeros(0), "baro_altitude": np.zeros(0)})
    assert no_baro.baro_offset == 0.37
    with pytest.raises(LapRejected, match="needs ground truth"):
        mc_pipeline(session, {k: v for k, v in log.items() if k != "true_position"})


def test_ribe_rejects_a_lap_in_which_any_anchor_is_silent(simulated_lap):
    """Every anchor, the last index included (the classifier's subsequences need all of them)."""
    sc, log = simulated_lap
    session = Session("v", hello_body(sc, "ribe"))
    for silent in (0, sc.n_anchors - 1):
        keep = log["range_anchor"] != silent
        lap = {**log, **{k: log[k][keep] for k in ("range_time", "range_anchor", "range", "range_los")}}
        with pytest.raises(LapRejected, match=rf"anchor\(s\) \[{silent}\] sent no range"):
            ribe_pipeline(session, lap)


def _vote_reference(reliable, anchor, window, threshold):
    """Brute force: per anchor in time order, the share of excluded flags among the ``window``
    nearest (centred, the ends repeated), then reliable & share < threshold."""
    out = reliable.copy()
    half = window // 2
    for a in np.unique(anchor):
        idx = np.flatnonzero(anchor == a)
        flags = ~reliable[idx]
        for j, k in enumerate(idx):
            lo, hi = j - half, j - half + window
            share = np.mean([flags[min(max(i, 0), idx.size - 1)] for i in range(lo, hi)])
            out[k] = reliable[k] and share < threshold
    return out


@pytest.mark.parametrize("window, threshold", [(9, 0.3), (5, 0.5), (4, 0.5), (3, 0.34), (2, 0.5), (1, 0.3)])
def test_temporal_vote_matches_a_brute_force_window_count(window, threshold):
    rng = np.random.default_rng(window)
    anchor = rng.integers(0, 4, 400)
    # NLOS stretches: contiguous runs of exclusion, plus isolated flips
    reliable = np.ones(400, bool)
    for start in rng.integers(0, 380, 6):
        reliable[start:start + rng.integers(5, 20)] = False
    reliable ^= rng.random(400) < 0.05
    got = temporal_vote(reliable, anchor, window, threshold)
    np.testing.assert_array_equal(got, _vote_reference(reliable, anchor, window, threshold))
    assert not np.any(got & ~reliable)  # the vote only removes
    if window <= 1:
        np.testing.assert_array_equal(got, reliable)


def _ribe(sc, log, **tuning):
    hello = hello_body(sc, "ribe")
    session = Session("v", hello)
    session.tuning = dataclasses.replace(session.tuning, **tuning)
    return ribe_pipeline(session, log)


def test_vote_and_refinement_each_narrow_the_reliable_set_towards_line_of_sight(simulated_lap):
    """As offboard/README.md documents: the temporal vote removes reliable ranges of anchors that
    are excluded around them (mostly NLOS ones), the refinement removes exactly those the first
    MAP contradicts by more than refine_threshold × σ_uwb; each only removes."""
    sc, log = simulated_lap
    los = log["range_los"]
    once = dict(reclassify_first_lap=0)  # one classification (the first-lap second pass would classify anew)
    plain = _ribe(sc, log, vote_window=1, refine_threshold=0.0, **once)
    voted = _ribe(sc, log, vote_window=9, refine_threshold=0.0, **once)
    full = _ribe(sc, log, **once)  # vote and refinement (the defaults)
    assert plain.diagnostics["vote_dropped"] == 0 and plain.diagnostics["refine_dropped"] == 0
    removed_by_vote = plain.reliable & ~voted.reliable
    assert not np.any(voted.reliable & ~plain.reliable)
    assert removed_by_vote.sum() == voted.diagnostics["vote_dropped"] > 0
    assert np.mean(los[removed_by_vote]) < np.mean(los[plain.reliable])
    assert np.mean(los[voted.reliable]) > np.mean(los[plain.reliable])
    removed_by_refine = voted.reliable & ~full.reliable
    assert not np.any(full.reliable & ~voted.reliable)
    assert removed_by_refine.sum() == full.diagnostics["refine_dropped"] > 0
    # the rule itself, from the first MAP (the refine-off run solves the same problem)
    first = voted.trajectory
    resid = (range_errors(sc.anchor_positions, log["range_anchor"], log["range"], first.position(log["range_time"]))
             - first.antenna_offset[log["range_anchor"]])
    np.testing.assert_array_equal(removed_by_refine, voted.reliable & (np.abs(resid) > 3.0 * 0.05))


def test_ibe_pipeline_recovers_a_known_bias_trajectory_from_a_noise_free_lap():
    """Chapter 5 end to end through ibe_pipeline: a synthetic lap (tests/test_spline_map's
    analytic figure-eight, IMU 1 kHz, ranges 200 Hz, barometer 50 Hz, no noise) whose ranges carry
    a smooth bias trajectory b_a(t) per anchor — a cubic B-spline with N_c = 6 control points over
    the lap, i.e. exactly representable. From the onboard-like start the MAP recovers the
    trajectory and the biases, so with noise-free data the problem is well posed and the solver
    finds its solution (a bug in the bias model or the pipeline would show here; poor IBE flights
    on noisy laps are then a matter of conditioning, not of the model)."""
    from uwb_ibe.offboard.frameworks import ibe_pipeline
    from uwb_ibe.offboard.bspline import UniformCubicBSpline
    from tests import test_spline_map as syn

    n_c = 6
    t_imu = np.arange(int(round(syn.T_LAP * 1000)) + 1) / 1000.0
    t_rng = np.arange(int(round(syn.T_LAP * 200)) + 1) / 200.0
    t_bar = np.arange(int(round(syn.T_LAP * 50)) + 1) / 50.0
    anchor = np.arange(t_rng.size) % len(syn.ANCHORS)
    bias_spline = UniformCubicBSpline(0.0, t_imu[-1], t_imu[-1] / (n_c - 3))
    control = np.random.default_rng(1).uniform(-0.1, 0.3, (len(syn.ANCHORS), n_c))
    i, w = bias_spline.basis(t_rng, 0)
    bias = np.einsum("mj,mj->m", w, control[anchor[:, None], i[:, None] + np.arange(4)])
    te, pe, qe = syn.onboard_guess()
    log = {"iteration": 1, "baro_offset": 0.0,
           "imu_time": t_imu, "accel": syn.true_specific_force(t_imu), "gyro": syn.true_body_rate(t_imu),
           "baro_time": t_bar, "baro_altitude": syn.true_position(t_bar)[:, 2] + syn.BARO_OFFSET,
           "range_time": t_rng, "range_anchor": anchor.astype(np.int32),
           "range": np.linalg.norm(syn.ANCHORS[anchor] - syn.true_position(t_rng), axis=1) + bias,
           "est_time": te, "est_position": pe, "est_velocity": np.gradient(pe, te, axis=0), "est_quaternion": qe,
           "est_eta": np.zeros(te.size), "true_position": syn.true_position(te)}
    hello = {"framework": "ibe", "anchors": syn.ANCHORS, "waypoints": syn.true_position(np.linspace(0, syn.T_LAP, 9)[:-1]),
             "parametrization": "piecewise_linear", "n_basis": 20,
             "tuning": {"bias_control_points": n_c, "accel_std": 3.4, "gyro_std": 0.14, "uwb_std": 0.05,
                        "baro_std": 0.44, "imu_period": 0.02, "attitude_prior_std": 0.0}}
    errors = ibe_pipeline(Session("v", hello), log)
    result = errors.trajectory
    assert result.converged and result.cost[-1] < 1e-3 * result.cost[0]
    pos_err = np.linalg.norm(result.position(t_rng) - syn.true_position(t_rng), axis=1)
    assert pos_err.max() < 2e-3            # observed 0.2 mm
    assert abs(result.baro_offset - syn.BARO_OFFSET) < 2e-3
    # the range errors (2-2) the RLS learns from are the injected bias trajectory
    np.testing.assert_allclose(errors.error, bias, rtol=0, atol=2e-3)
    np.testing.assert_array_equal(errors.anchor, anchor)
    assert set(errors.timings) == {"map", "errors"} and all(v > 0 for v in errors.timings.values())
    np.testing.assert_allclose(result.bias_control, control, rtol=0, atol=1e-2)
    d = errors.diagnostics
    assert d["map_position_error_median"] < 1e-3 and d["map_position_error_p95"] >= d["map_position_error_median"]
    assert d["map_iterations"] == result.iterations
    assert d["map_cost_initial"] == result.cost[0] and d["map_cost_final"] == result.cost[-1]


def test_ribe_takes_n_reliable_from_its_tuning(simulated_lap):
    """N_rel: A − 2 by default (5 of 7, 6-1-1), the tuning's value otherwise; N_rel ≥ A rejected."""
    sc, log = simulated_lap
    from math import comb

    default = _ribe(sc, log, refine_threshold=0.0)
    assert default.diagnostics["classifier_n_combinations"] == comb(sc.n_anchors, sc.n_anchors - 2)
    four = _ribe(sc, log, n_reliable=4, refine_threshold=0.0)
    assert four.diagnostics["classifier_n_combinations"] == comb(sc.n_anchors, 4)
    with pytest.raises(LapRejected, match=f"n_reliable = {sc.n_anchors} must be below"):
        _ribe(sc, log, n_reliable=sc.n_anchors)


def test_the_session_tuning_reaches_the_map(simulated_lap):
    """Each noise setting of the tuning weighs its measurements in the MAP: ten times a sensor's
    σ divides its whitened residual rms by several; the knot spacing sets the spline."""
    sc, log = simulated_lap
    # (ten times a sensor's σ loosens the MAP: its plausibility limits off here)
    plain = dict(vote_window=1, refine_threshold=0.0, max_translation_std=10.0, max_map_departure=10.0)
    base = _ribe(sc, log, **plain).trajectory
    for key, rms in (("accel_std", "accel"), ("gyro_std", "gyro"), ("uwb_std", "range"), ("baro_std", "baro")):
        value = getattr(Session("v", hello_body(sc, "ribe")).tuning, key)
        other = _ribe(sc, log, **plain, **{key: 10 * value}).trajectory
        assert other.rms[rms] < 0.4 * base.rms[rms], (key, base.rms, other.rms)
    coarse = _ribe(sc, log, **plain, knot_spacing=1.0).trajectory
    assert coarse.position_control.shape[0] < 0.6 * base.position_control.shape[0]


def test_map_imu_window_defaults_to_the_estimator_period(simulated_lap):
    from uwb_ibe.offboard.lap_map import _lap_imu

    sc, log = simulated_lap
    session = Session("v", hello_body(sc, "ribe"))
    session.tuning = dataclasses.replace(session.tuning, imu_period=0.0)
    t, acc, gyr, count = _lap_imu(session, log)
    assert np.median(count) == 5 and np.median(np.diff(t)) == pytest.approx(0.005)   # 1 kHz in 5 ms windows
    session.tuning = dataclasses.replace(session.tuning, imu_period=0.02)
    assert np.median(_lap_imu(session, log)[3]) == 20


def test_a_session_starts_from_the_vehicles_barometer_offset(simulated_lap):
    """A barometer that reads altitude above sea level (+190 m) and a vehicle that zeroed it: the
    lap's logged baro_offset seeds the session, so RIBE's MAP starts at the right height and its
    o_bar lands on the truth (mean barometer − true height) instead of 190 m away."""
    sc, log = simulated_lap
    z = np.interp(log["baro_time"], log["est_time"], log["true_position"][:, 2])
    true_offset = 190.0 + float(np.mean(log["baro_altitude"] - z))
    lap = {**log, "baro_altitude": log["baro_altitude"] + 190.0, "baro_offset": 190.0}
    session = Session("v", hello_body(sc, "ribe"))
    body = session.process(lap)
    assert body["status"] == "updated"
    assert body["baro_offset"] == pytest.approx(true_offset, abs=0.15)
    # once a lap is learned, the session's own estimate is kept (the next log's value is not used)
    session.process({**lap, "iteration": 2, "baro_offset": 0.0})
    assert session.baro_offset == pytest.approx(true_offset, abs=0.15)


def test_every_framework_accepts_and_ignores_the_vehicles_filter_keys(tmp_path):
    """A recording's hello carries the vehicle's gyro-bias keys (uwb_ibe.protocol.tuning.VEHICLE_FILTER_KEYS):
    every server framework's session takes such a hello with the same tuning as without them,
    an unknown key next to them is still refused, and a recorded ribe flight replays offboard."""
    from click.testing import CliRunner

    from uwb_ibe.protocol.frameworks import FRAMEWORKS, OFFBOARD
    from uwb_ibe.protocol.logfiles import LapLogWriter, lap_files, read_message
    from uwb_ibe.protocol.messages import ProtocolError
    from uwb_ibe.cli import main

    sc = load_scenario("A-real")
    extra = {"gyro_bias_std": 0.003, "gyro_bias_walk": 0.0002}
    for name, entry in FRAMEWORKS.items():
        if entry.runs != OFFBOARD:
            continue
        hello = hello_body(sc, name)
        with_keys = {**hello, "tuning": {**hello["tuning"], **extra}}
        assert Session("v", with_keys).tuning == Session("v", hello).tuning, name
        with pytest.raises(ProtocolError, match="not_a_key"):
            Session("v", {**hello, "tuning": {**with_keys["tuning"], "not_a_key": 1.0}})
    fly(sc, "base", 1, 0, save_logs=tmp_path / "base")
    hello = read_message(tmp_path / "base" / "hello.msgpack", "hello")["body"]
    assert set(extra) <= set(hello["tuning"])
    writer = LapLogWriter(tmp_path / "ribe")   # the same flight as a ribe recording would hold it
    writer.hello({**hello_body(sc, "ribe"), "tuning": {**hello_body(sc, "ribe")["tuning"], **extra}})
    (tmp_path / "ribe" / "lap_0001.msgpack").write_bytes((tmp_path / "base" / "lap_0001.msgpack").read_bytes())
    res = CliRunner().invoke(main, ["offboard", "replay", *map(str, lap_files(tmp_path / "ribe")),
                                    "--out", str(tmp_path / "out")])
    assert res.exit_code == 0 and "1 laps" in res.output, res.output

"""The compiled closed loop (uwb_ibe.fast_loop) against the Python periods it replaces
(SimulatorSource.next_step + VehicleRunner.step, the reference): the same flight bit for bit —
every lap log array and every metrics row — with and without θ, controlled on the estimate or on
the truth, with the SBE's compiled steps (gated or not), the two alternating block by block, and
the same divergence with the same message."""
import dataclasses

import numpy as np
import pytest

import uwb_ibe.flight as flight
from uwb_ibe.onboard.runner import FlightDiverged
from uwb_ibe.protocol.path import ReferencePath, closest_local_one
from uwb_ibe.sim.bias_field import BiasField, along_path_terms
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.sim.world import World
from uwb_ibe import fast_loop
from uwb_ibe.sim_source import SimulatorSource

SCENARIO = load_scenario("A")


def _fly(monkeypatch, compiled, framework, laps, seed=0, scenario=SCENARIO):
    monkeypatch.setattr(SimulatorSource, "compiled", compiled)
    return flight.fly(scenario, framework, laps, seed, keep_logs=True)


def _assert_same_flight(a, b):
    assert len(a.logs) == len(b.logs) and a.iterations == b.iterations
    for la, lb in zip(a.logs, b.logs):
        assert la.keys() == lb.keys()
        for key in la:
            assert la[key].dtype == lb[key].dtype and np.array_equal(la[key], lb[key]), key
    assert a.sim_time_s == b.sim_time_s


@pytest.mark.parametrize("setup, framework, laps", [("A", "base", 2), ("A", "oracle", 1), ("A", "truth", 1),
                                                   ("A", "sbe", 1), ("A", "sbe-const-md", 1), ("A-real", "base", 2),
                                                   ("B-real", "oracle", 1), ("A-real", "sbe-3", 1),
                                                   ("A-tdoa", "base", 1), ("C-tdoa", "oracle", 1)])
@pytest.mark.slow
def test_the_compiled_flight_is_the_python_flight_bit_for_bit(monkeypatch, setup, framework, laps):
    """A-real and B-real: the realistic error models (their own generators, drawn in the same
    order), the barometer zeroed in Python periods first. A-tdoa, C-tdoa: TDOA range differences
    (TDoA2; TDoA3 with the realistic errors), their reference anchors in the lap log."""
    scenario = SCENARIO if setup == "A" else load_scenario(setup)
    reference = _fly(monkeypatch, False, framework, laps, scenario=scenario)
    compiled = _fly(monkeypatch, True, framework, laps, scenario=scenario)
    assert compiled.timing["compiled"] > 0 and reference.timing.get("compiled", 0.0) == 0.0
    _assert_same_flight(reference, compiled)


@pytest.mark.parametrize("framework, mode", [("base", "match"), ("sbe", "mismatch")])
@pytest.mark.slow
def test_the_thesis_profiles_fly_compiled_bit_for_bit(monkeypatch, framework, mode):
    """The ``match``/``mismatch`` simulations (the SBE's Fig. 4-2): the fitted profile at the
    true η, tracked from range to range, in the compiled loop as in the Python periods."""
    scenario = dataclasses.replace(SCENARIO, bias_mode=mode, bias_noise=False)
    reference = _fly(monkeypatch, False, framework, 1, scenario=scenario)
    compiled = _fly(monkeypatch, True, framework, 1, scenario=scenario)
    assert compiled.timing["compiled"] > 0
    _assert_same_flight(reference, compiled)


@pytest.mark.slow
def test_the_along_path_terms_are_the_profile_and_the_interpolated_field():
    """``uwb_ibe.sim.bias_field.along_path_terms`` (compiled) against numpy: the parametrization's
    ``evaluate``, ``np.interp`` of the field's std and its LOS sample."""
    path = ReferencePath(SCENARIO.waypoints)
    rng = np.random.default_rng(13)
    for mode in ("match", "mismatch"):
        field = BiasField(dataclasses.replace(SCENARIO, bias_mode=mode), path)
        prof = field._profile
        for eta in np.concatenate([rng.uniform(-path.length, 2 * path.length, 200), prof.eta[:3]]):
            for a in range(SCENARIO.n_anchors):
                bias, std, los = along_path_terms(*field.profile_tables, a, float(eta))
                e = eta % path.length
                assert bias == pytest.approx(float(field._param.evaluate(np.array([e]), field._theta[a])[0]),
                                             rel=1e-12, abs=1e-13)
                assert std == pytest.approx(float(np.interp(e, prof.eta, prof.std[a], period=path.length)),
                                            rel=1e-12, abs=1e-13)
                assert los == bool(prof.los[a][int(e / path.length * prof.eta.size) % prof.eta.size])


@pytest.mark.slow
def test_python_and_compiled_periods_alternate_without_a_trace(monkeypatch):
    """Blocks of 1–37 compiled periods between Python periods: the state each leaves in the
    objects is the state the other starts from."""
    sizes = iter(np.random.default_rng(5).integers(1, 38, 10_000).tolist())
    advance = fast_loop.FastLoop.advance
    calls = {"compiled": 0, "refused": 0}

    def every_other(self, command, steps, lap_start, duration_s, max_steps=fast_loop.BLOCK_STEPS):
        if next(sizes) % 3 == 0:
            calls["refused"] += 1
            return None  # this period through next_step + step
        calls["compiled"] += 1
        return advance(self, command, steps, lap_start, duration_s, max_steps=next(sizes))

    reference = _fly(monkeypatch, False, "oracle", 1, seed=2)
    monkeypatch.setattr(fast_loop.FastLoop, "advance", every_other)
    mixed = _fly(monkeypatch, True, "oracle", 1, seed=2)
    assert calls["compiled"] > 30 and calls["refused"] > 30
    _assert_same_flight(reference, mixed)


@pytest.mark.parametrize("scale, reason, when", [(1.5, "50 of the last 50 ranges disagree", "t = 0.30 s"),
                                                (3.0, "m from the path", "t = 0.10 s")])
def test_a_diverging_flight_stops_at_the_same_period_with_the_same_message(monkeypatch, scale, reason, when):
    """An estimator that believes the anchors are 1.5× (3×) as far from the origin as they are
    fails the runner's innovation check (its path check) at the same period, compiled or not."""
    make = flight.make_estimator

    def misplaced(*args, **kw):
        est = make(*args, **kw)
        est.anchors = est.anchors * scale
        return est

    monkeypatch.setattr(flight, "make_estimator", misplaced)
    messages = []
    for compiled in (False, True):
        monkeypatch.setattr(SimulatorSource, "compiled", compiled)
        with pytest.raises(FlightDiverged, match=reason) as info:
            flight.fly(SCENARIO, "base", 1, 0)
        messages.append(str(info.value))
    assert messages[0] == messages[1] and when in messages[0]


def test_the_compiled_fallback_of_track_is_closest():
    """``uwb_ibe.protocol.path.closest_local_one`` (the compiled loop's fallback of ``track``) against ``closest`` with a ±0.5
    m window, on points near the path and guesses up to 0.45 m off."""
    path = ReferencePath(SCENARIO.waypoints)
    rng = np.random.default_rng(11)
    eta = rng.uniform(0.0, path.length, 300)
    pts = path.position(eta) + rng.uniform(-0.3, 0.3, (300, 3))
    guess = eta + rng.uniform(-0.45, 0.45, 300)
    half = min(int(np.ceil(0.5 / path._grid_step_eta)), path._pad)
    out = np.empty(7)
    for p, g in zip(pts, guess):
        cp = path.closest(p, eta_guess=g, window=0.5)
        closest_local_one(path._padded_points, path._padded_sq, path._grid_table, path._pad, half,
                                    path._grid_step_eta, path.length, p[0], p[1], p[2], g, out)
        assert abs(out[0] - cp.eta[0]) < 1e-12
        np.testing.assert_allclose(out[1:4], cp.offset[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(out[4:7], cp.tangent[0], rtol=0, atol=1e-12)


def test_what_the_compiled_loop_does_not_fly_is_said_and_flown_in_python(monkeypatch):
    from uwb_ibe.onboard.runner import VehicleRunner
    from uwb_ibe.sim.scenario_model import ObstacleChange

    moving = dataclasses.replace(SCENARIO, changes=(ObstacleChange(after_lap=2, obstacle=0, move_by=np.array([0.5, 0.0, 0.0])),))
    path = ReferencePath(moving.waypoints)
    world = World(moving, path, 0)
    est = flight.make_estimator("base", path, moving.anchor_positions, flight.estimator_config_for(moving), world.position)
    runner = VehicleRunner(path, est)
    assert "moving obstacles" in fast_loop.supported(world, runner)
    path = ReferencePath(SCENARIO.waypoints)
    world_a = World(SCENARIO, path, 0)
    est = flight.make_estimator("base", path, SCENARIO.anchor_positions, flight.estimator_config_for(SCENARIO),
                                world_a.position)
    assert "paths are two objects" in fast_loop.supported(World(SCENARIO, ReferencePath(SCENARIO.waypoints), 0),
                                                         VehicleRunner(path, est))
    sbe = flight.make_estimator("sbe", path, SCENARIO.anchor_positions, flight.estimator_config_for(SCENARIO),
                                world_a.position, **flight.SBE_SIM_TUNING)
    assert fast_loop.supported(world_a, VehicleRunner(path, sbe, framework="sbe")) == ""
    sbe.compiled = False  # the SBE's numpy reference steps fly as Python periods
    assert "numpy reference" in fast_loop.supported(world_a, VehicleRunner(path, sbe, framework="sbe"))
    robust = flight.make_estimator("robust", path, SCENARIO.anchor_positions, flight.estimator_config_for(SCENARIO),
                                   world_a.position)
    assert "estimator" in fast_loop.supported(world_a, VehicleRunner(path, robust, framework="robust"))
    assert fast_loop.supported(world_a, VehicleRunner(path, est)) == ""


def test_a_tdoa_flight_logs_each_difference_and_its_reference_and_the_oracle_uses_them(monkeypatch):
    """A-tdoa, one lap compiled: the lap log's range_reference is TDoA2's schedule (A = B − 1 mod 7)
    and each logged difference is the one the world measured; the oracle, given each anchor's true
    profile, flies well below base (it takes b_B − b_A)."""
    scenario = load_scenario("A-tdoa")
    base = _fly(monkeypatch, True, "base", 1, scenario=scenario)
    log = base.logs[0]
    anchor, reference = log["range_anchor"].astype(int), log["range_reference"].astype(int)
    assert len(anchor) > 1000 and base.timing["compiled"] > 0
    np.testing.assert_array_equal(reference, (anchor - 1) % 7)
    np.testing.assert_array_equal(anchor[1:], (anchor[:-1] + 1) % 7)   # nothing lost in A
    oracle = _fly(monkeypatch, True, "oracle", 1, scenario=scenario)
    assert oracle.iterations[0]["mae_p"] < 0.5 * base.iterations[0]["mae_p"]

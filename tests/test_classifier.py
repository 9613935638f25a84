"""Tests for uwb_ibe.offboard.classifier: the reliable-range classifier, thesis chapter 6, (6-2)–(6-6).

References are independent of the implementation: exact ranges from a known geometry with
known biased anchors, a per-problem ``scipy.optimize.least_squares`` solve of (6-4)/(6-5) with
the test's own partition into subsequences and its own barometer windows, line-of-sight truth
defined by the test's own NLOS regions, and the chi-square law of LS residuals.
"""
import itertools
import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import least_squares

from uwb_ibe.offboard.classifier import (Classification, classify_reliable, combination_table,
                                 subsequence_mid_times)

#: 7 anchors around a 10 m × 10 m room, at different heights (m)
ANCHORS = np.array([[5.0, 0.0, 0.3], [3.2, 3.9, 2.6], [-1.1, 4.9, 0.5], [-4.5, 2.3, 2.8],
                    [-4.6, -2.0, 0.4], [-1.0, -4.9, 2.5], [3.4, -3.7, 1.2]])
TAG = np.array([0.5, -0.3, 1.5])
SIGMA_UWB = 0.05  # m, LOS range noise (thesis appendix C)
SIGMA_BAR = 0.44  # m, barometer noise (thesis appendix C)
#: NLOS regions per anchor as intervals of the circle's phase (rad); at most 2 at a time
NLOS = {1: (0.3, 1.5), 4: (1.0, 2.2), 6: (3.3, 4.3), 2: (3.9, 4.9)}
RADIUS, SPEED = 2.0, 1.5  # m, m/s


def _pos(t):
    ph = SPEED / RADIUS * t
    return np.stack([RADIUS * np.cos(ph), RADIUS * np.sin(ph), 1.5 + 0.3 * np.sin(2 * ph)], -1)


def _vel(t):
    w = SPEED / RADIUS
    ph = w * t
    return np.stack([-SPEED * np.sin(ph), SPEED * np.cos(ph), 0.6 * w * np.cos(2 * ph)], -1)


def _lap(seed, noise=True, nlos=True, duration=2 * np.pi * RADIUS / SPEED, offset=0.7):
    """One lap: ranges at 200 Hz round robin over the 7 anchors, barometer at 50 Hz."""
    rng = np.random.default_rng(seed)
    n = int(duration * 200)
    t = np.arange(n) / 200.0
    anc = np.arange(n) % 7
    z = np.linalg.norm(ANCHORS[anc] - _pos(t), axis=1)
    los = np.ones(n, bool)
    if nlos:
        ph = np.mod(SPEED / RADIUS * t, 2 * np.pi)
        for a, (lo, hi) in NLOS.items():
            m = (anc == a) & (ph >= lo) & (ph <= hi)
            los[m] = False
            z[m] += 0.35 + 0.15 * np.sin(3 * ph[m] + a)       # bias in [0.2, 0.5] m
            z[m] += 0.05 * rng.standard_normal(m.sum())       # extra NLOS noise
    if noise:
        z = z + SIGMA_UWB * rng.standard_normal(n)
    tb = np.arange(int(duration * 50)) / 50.0 + 0.0031
    zb = _pos(tb)[:, 2] + offset + (SIGMA_BAR * rng.standard_normal(tb.size) if noise else 0.0)
    return dict(t=t, anc=anc, z=z, los=los, tb=tb, zb=zb, offset=offset)


def _classify(lap, **kw):
    return classify_reliable(lap["t"], lap["anc"], lap["z"], ANCHORS, baro_time=lap["tb"],
                             baro_altitude=lap["zb"], baro_offset=lap["offset"], **kw)


# ---------------------------------------------------------------- 1. static, known biases

def _static(rng, biases):
    z = np.linalg.norm(ANCHORS - TAG, axis=1) + 0.01 * rng.standard_normal(7)
    for a, b in biases.items():
        z[a] += b
    return np.arange(7) * 0.005, np.arange(7), z


@pytest.mark.parametrize("pair", list(itertools.combinations(range(7), 2)))
def test_static_two_biased_anchors_are_excluded(pair):
    rng = np.random.default_rng(0)
    t, anc, z = _static(rng, {pair[0]: 0.4, pair[1]: 0.3})
    c = classify_reliable(t, anc, z, ANCHORS)
    expected = np.ones(7, bool)
    expected[list(pair)] = False
    np.testing.assert_array_equal(c.reliable, expected)
    np.testing.assert_array_equal(c.subsequence, np.zeros(7))
    # the chosen LOS-only combination: 0.01 m noise against σ = 0.05 m, residual ≈ χ²(2)/25
    assert c.residual[0] < 1.0
    np.testing.assert_allclose(c.position[0], TAG, atol=0.1)   # weak vertical geometry


@pytest.mark.parametrize("biased", range(7))
def test_static_one_biased_anchor_is_excluded(biased):
    rng = np.random.default_rng(1)
    t, anc, z = _static(rng, {biased: 0.4})
    c = classify_reliable(t, anc, z, ANCHORS, baro_time=[0.012], baro_altitude=[TAG[2] + 0.1])
    assert not c.reliable[biased]
    assert c.reliable.sum() == 5
    assert c.diagnostics["n_baro"][0] == 1


# -------------------------------------------------------- 2. against scipy, every combination

def _scipy_reference(lap, n_sub, p_init, vel, n_rel=5):
    """Own partition (6-2), own barometer window, own motion model; one solve per combination."""
    order = np.argsort(lap["t"], kind="stable")
    idx = order[n_sub * 7:(n_sub + 1) * 7]
    t, z, a = lap["t"][idx], lap["z"][idx], ANCHORS[lap["anc"][idx]]
    tm = 0.5 * (t[0] + t[-1])
    inside = (lap["tb"] >= t[0]) & (lap["tb"] <= t[-1])
    tb, yb = lap["tb"][inside], lap["zb"][inside] - lap["offset"]
    out = []
    for comb in itertools.combinations(range(7), n_rel):
        k = list(comb)

        def fun(p, k=k):
            pk = p + vel * (t[k] - tm)[:, None]
            pb = p[2] + vel[2] * (tb - tm)
            return np.concatenate([(z[k] - np.linalg.norm(a[k] - pk, axis=1)) / SIGMA_UWB,
                                   (yb - pb) / SIGMA_BAR])

        x = p_init
        for _ in range(3):   # restarts: MINPACK stops on ftol in the flat vertical direction
            x = least_squares(fun, x, xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm").x
        out.append((x, float(np.sum(fun(x) ** 2))))
    return out, int(inside.sum())


@pytest.mark.parametrize("motion", [False, True])
@pytest.mark.slow
def test_every_combination_matches_scipy(motion):
    lap = _lap(3)
    keep = ~((lap["tb"] > 3.0) & (lap["tb"] < 3.2))   # a gap: subsequences without barometer
    lap["tb"], lap["zb"] = lap["tb"][keep], lap["zb"][keep]
    tm = subsequence_mid_times(lap["t"], 7)
    p_init = _pos(tm) + np.array([0.1, -0.08, 0.15])
    vel = _vel(tm) if motion else None
    c = _classify(lap, initial_position=p_init, velocity=vel, iterations=40, return_all=True)
    table = c.diagnostics["combinations"]
    assert table.shape == (21, 5)
    np.testing.assert_array_equal(table, combination_table(7, 5))
    n_baro_seen = set()
    subs = [0, 33, 50, 66, 88, 130, 200]   # 88 lies in the barometer gap; others hold NLOS ranges
    for n in subs:
        v = vel[n] if motion else np.zeros(3)
        ref, n_baro = _scipy_reference(lap, n, p_init[n], v)
        assert c.diagnostics["n_baro"][n] == n_baro
        n_baro_seen.add(n_baro)
        for i, (p_ref, r_ref) in enumerate(ref):
            np.testing.assert_allclose(c.diagnostics["position_all"][n, i], p_ref, atol=1e-6)
            np.testing.assert_allclose(c.diagnostics["residual_all"][n, i], r_ref,
                                       rtol=1e-6, atol=1e-9)
        best = int(np.argmin([r for _, r in ref]))
        assert c.diagnostics["chosen"][n] == best
        assert c.residual[n] == pytest.approx(ref[best][1], rel=1e-6)
    assert 0 in n_baro_seen and len(n_baro_seen) >= 2
    # at the default 6 iterations (start 0.2 m off) the chosen combinations have converged too
    c6 = _classify(lap, initial_position=p_init, velocity=vel)
    np.testing.assert_allclose(c6.position, c.position, atol=1e-5)
    np.testing.assert_array_equal(c6.reliable, c.reliable)


# ---------------------------------------------------------------- 3. a simulated lap

def _all_los_subsequences(c, los):
    s = c.diagnostics["n_subsequences"]
    all_los = np.ones(s, bool)
    m = c.subsequence >= 0
    np.logical_and.at(all_los, c.subsequence[m], los[m])
    return all_los


def test_simulated_lap_precision_recall_and_chi_square():
    lap = _lap(7)
    tm = subsequence_mid_times(lap["t"], 7)
    c = _classify(lap, velocity=_vel(tm), los=lap["los"], return_all=True)
    d = c.diagnostics
    s = lap["t"].size // 7
    assert d["n_subsequences"] == s and d["n_combinations"] == 21
    assert d["n_reliable"] == 5 * s == c.reliable.sum()
    assert np.all(np.bincount(c.subsequence[c.reliable], minlength=s) == 5)
    # precision/recall recomputed here from the per-range labels
    cl = c.subsequence >= 0
    tp = np.sum(c.reliable & lap["los"] & cl)
    assert d["precision"] == pytest.approx(tp / np.sum(c.reliable & cl))
    assert d["recall"] == pytest.approx(tp / np.sum(lap["los"] & cl))
    print(f"precision {d['precision']:.4f} recall {d['recall']:.4f}")
    assert d["precision"] >= 0.95
    assert 0.6 < d["recall"] <= 1.0
    # all-LOS subsequences: each combination's residual ~ χ²(n_rel − 3 + n_baro)
    all_los = _all_los_subsequences(c, lap["los"])
    assert all_los.sum() > 60
    dof = 5 - 3 + d["n_baro"][all_los]
    mean_res = d["residual_all"][all_los].mean()
    assert mean_res == pytest.approx(dof.mean(), rel=0.3)
    # the chosen (lowest) residual is the minimum over the table
    np.testing.assert_allclose(c.residual, d["residual_all"].min(axis=1))


def test_motion_compensation_noise_free():
    """Exact ranges from a moving tag: with the velocity the LS fits (residual ≈ 0, position = the
    true position at t_mid); without it the 30 ms span leaves a clear residual."""
    lap = _lap(0, noise=False, nlos=False)
    tm = subsequence_mid_times(lap["t"], 7)
    comp = _classify(lap, velocity=_vel(tm), iterations=10)
    plain = _classify(lap, iterations=10)
    np.testing.assert_allclose(comp.position, _pos(tm), atol=1e-3)
    assert comp.residual.max() < 1e-2
    assert plain.residual.mean() > 10 * comp.residual.mean()
    assert plain.residual.mean() > 0.01


# ---------------------------------------------------------------- 4. input order

def test_shuffled_input_gives_the_same_classification():
    lap = _lap(11)
    c0 = _classify(lap, los=lap["los"])
    perm = np.random.default_rng(5).permutation(lap["t"].size)
    bperm = np.random.default_rng(6).permutation(lap["tb"].size)
    c1 = classify_reliable(lap["t"][perm], lap["anc"][perm], lap["z"][perm], ANCHORS,
                           baro_time=lap["tb"][bperm], baro_altitude=lap["zb"][bperm],
                           baro_offset=lap["offset"], los=lap["los"][perm])
    np.testing.assert_array_equal(c1.reliable, c0.reliable[perm])
    np.testing.assert_array_equal(c1.subsequence, c0.subsequence[perm])
    np.testing.assert_allclose(c1.residual, c0.residual, rtol=1e-12)
    np.testing.assert_allclose(c1.position, c0.position, atol=1e-12)
    assert c1.diagnostics["precision"] == c0.diagnostics["precision"]
    # the last incomplete subsequence is unclassified and never reliable
    n = lap["t"].size
    tail = np.argsort(lap["t"])[(n // 7) * 7:]
    assert tail.size == n % 7 > 0
    assert np.all(c0.subsequence[tail] == -1) and not c0.reliable[tail].any()
    assert c0.diagnostics["n_unclassified"] == n % 7


def test_initial_guess_does_not_change_the_result():
    lap = _lap(12)
    tm = subsequence_mid_times(lap["t"], 7)
    a = _classify(lap)
    b = _classify(lap, initial_position=_pos(tm) + 0.2)
    np.testing.assert_array_equal(a.reliable, b.reliable)
    np.testing.assert_allclose(a.position, b.position, atol=1e-6)


# ---------------------------------------------------------------- 5. irregular logs and edges

def test_repeated_anchor_in_a_subsequence_counts_as_measurements():
    """Irregular order: one subsequence holds anchor 0 twice and anchor 6 not at all."""
    rng = np.random.default_rng(2)
    anc = np.array([0, 1, 2, 0, 3, 4, 5])
    z = np.linalg.norm(ANCHORS[anc] - TAG, axis=1) + 0.01 * rng.standard_normal(7)
    z[2] += 0.4
    z[5] += 0.3
    c = classify_reliable(np.arange(7) * 0.005, anc, z, ANCHORS, n_reliable=5)
    np.testing.assert_array_equal(c.reliable, [True, True, False, True, True, False, True])


def test_many_anchors():
    rng = np.random.default_rng(4)
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    anchors = np.stack([5 * np.cos(ang), 5 * np.sin(ang), 0.3 + 2.5 * (np.arange(16) % 3) / 2], -1)
    anc = np.tile(rng.permutation(16), 3)
    t = np.arange(anc.size) * 0.005
    z = np.linalg.norm(anchors[anc] - TAG, axis=1) + 0.01 * rng.standard_normal(anc.size)
    bad = np.isin(anc, [3, 9])
    z[bad] += 0.4
    c = classify_reliable(t, anc, z, anchors, n_reliable=14)
    assert c.diagnostics["n_combinations"] == 120
    np.testing.assert_array_equal(c.reliable, ~bad)


def test_fewer_ranges_than_one_subsequence():
    c = classify_reliable([0.0, 0.005, 0.01], [0, 1, 2], [5.0, 5.1, 4.9], ANCHORS,
                          los=[True, True, False])
    assert isinstance(c, Classification)
    assert not c.reliable.any()
    np.testing.assert_array_equal(c.subsequence, [-1, -1, -1])
    assert c.residual.shape == (0,) and c.position.shape == (0, 3)
    assert c.diagnostics["n_subsequences"] == 0 and c.diagnostics["n_reliable"] == 0
    assert np.isnan(c.diagnostics["precision"]) and np.isnan(c.diagnostics["recall"])
    c = classify_reliable([], [], [], ANCHORS)
    assert c.reliable.shape == (0,)


def test_four_anchors_three_reliable():
    anchors = ANCHORS[[0, 2, 3, 5]]
    rng = np.random.default_rng(8)
    anc = np.tile(np.arange(4), 5)
    z = np.linalg.norm(anchors[anc] - TAG, axis=1) + 0.01 * rng.standard_normal(anc.size)
    c = classify_reliable(np.arange(anc.size) * 0.005, anc, z, anchors, n_reliable=3,
                          baro_time=np.arange(5) * 0.02, baro_altitude=np.full(5, TAG[2]))
    assert c.diagnostics["n_combinations"] == 4
    assert c.reliable.sum() == 15 and c.residual.shape == (5,)
    np.testing.assert_allclose(c.position, np.tile(TAG, (5, 1)), atol=0.1)


@pytest.mark.parametrize("n_rel", [2, 7, 8])
def test_n_reliable_out_of_range(n_rel):
    t, anc, z = _static(np.random.default_rng(0), {})
    with pytest.raises(ValueError, match="n_reliable"):
        classify_reliable(t, anc, z, ANCHORS, n_reliable=n_rel)


@pytest.mark.parametrize("field", ["ranges", "range_time", "baro_altitude"])
def test_nan_input_is_rejected_by_name(field):
    t, anc, z = _static(np.random.default_rng(0), {})
    kw = dict(range_time=t, range_anchor=anc, ranges=z, anchors=ANCHORS,
              baro_time=np.array([0.0, 0.01]), baro_altitude=np.array([1.5, 1.5]))
    kw[field] = np.array(kw[field], dtype=float)
    kw[field][1] = np.nan
    with pytest.raises(ValueError, match=f"{field}.*NaN"):
        classify_reliable(**kw)


def test_bad_shapes_and_ids():
    t, anc, z = _static(np.random.default_rng(0), {})
    with pytest.raises(ValueError, match="range_anchor"):
        classify_reliable(t, np.array([0, 1, 2, 3, 4, 5, 7]), z, ANCHORS)
    with pytest.raises(ValueError, match="ranges"):
        classify_reliable(t, anc, z[:-1], ANCHORS)
    with pytest.raises(ValueError, match="initial_position"):
        classify_reliable(t, anc, z, ANCHORS, initial_position=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="velocity"):
        classify_reliable(t, anc, z, ANCHORS, velocity=np.zeros(3))
    with pytest.raises(ValueError, match="together"):
        classify_reliable(t, anc, z, ANCHORS, baro_time=[0.0])


def test_offboard_classifier_imports_neither_sim_nor_onboard():
    code = ("import sys, uwb_ibe.offboard.classifier; "
            "bad = [m for m in sys.modules if m.split('.')[:2] in (['uwb_ibe', 'sim'], ['uwb_ibe', 'onboard'])]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_linear_start_weighs_the_barometer_by_count_over_variance():
    """The closed-form start weighs the barometer mean by nb/σ_bar² (nb samples of variance σ² are
    one of variance σ²/nb): 4 samples at σ equal 1 at σ/2, and the start moves from the range
    solution towards the barometer as that weight grows."""
    from uwb_ibe.offboard.combination_ls import _linear_start

    rng = np.random.default_rng(5)
    tags = rng.uniform([-2, -2, 0.8], [2, 2, 2.0], (20, 3))
    a = np.broadcast_to(ANCHORS, (20,) + ANCHORS.shape).copy()
    z = np.linalg.norm(a - tags[:, None, :], axis=2) + rng.normal(0, 0.05, (20, len(ANCHORS)))
    ybar = tags[:, 2] + 0.4  # a barometer that disagrees with the ranges by 0.4 m
    four = _linear_start(a, z, np.full(20, 4.0), ybar, 0.05, 0.4)
    one = _linear_start(a, z, np.full(20, 1.0), ybar, 0.05, 0.2)
    np.testing.assert_allclose(four, one, rtol=0, atol=1e-12)
    none = _linear_start(a, z, np.zeros(20), ybar, 0.05, 0.4)
    heavy = _linear_start(a, z, np.full(20, 1e6), ybar, 0.05, 0.4)
    assert np.all(np.abs(heavy[:, 2] - ybar) < 0.01)
    dz_four, dz_none = np.abs(four[:, 2] - ybar), np.abs(none[:, 2] - ybar)
    assert np.all(dz_four < dz_none) and np.all(np.abs(four[:, 2] - none[:, 2]) > 1e-4)

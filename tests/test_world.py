"""Tests of uwb_ibe.sim.world: sensor rates, noise statistics, barometer drift, UWB ranges and their bias.

The vehicle hovers (thrust g, zero rates), so its true state is constant and every sensor error
is measured against an exact truth. Statistics are checked against the scenario's noise settings
(appendix C: Σacc = 3.4², Σgyr = 0.14², Σbar = 0.44², Σuwb = 0.05²) with fixed seeds; the NLOS
bias against an analytic segment–box length, and the match/mismatch profiles against least-squares
fits built here from the regressors (2-10) and (2-12).
"""

import dataclasses

import numpy as np
import pytest

from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.sim.bias_field import along_path_profile
from uwb_ibe.sim.quadcopter import Quadcopter
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.sim.scenario_model import Obstacles
from uwb_ibe.sim.world import World

G = 9.81
HOVER = (G, (0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def scenario_a():
    return load_scenario("A")


@pytest.fixture(scope="module")
def path(scenario_a):
    return ReferencePath(scenario_a.waypoints)


def no_obstacles(scenario, **sensors):
    return dataclasses.replace(scenario, obstacles=Obstacles(),
                               sensors=dataclasses.replace(scenario.sensors, **sensors))


def fly(world, steps, command=HOVER):
    """Step the world with constant commands; collect every stream as arrays."""
    imu_t, acc, gyr, baro, rng_rows, pos = [], [], [], [], [], []
    for _ in range(steps):
        m = world.step(*command)
        imu_t.append(m.imu_time)
        acc.append(m.accel)
        gyr.append(m.gyro)
        p = world.position
        pos.append(p)
        if m.baro is not None:
            baro.append((m.baro[0], m.baro[1], p[2], world.baro_offset))
        if m.range is not None:
            r = m.range
            true_range = np.linalg.norm(world.scenario.anchor_positions[r.anchor] - p)
            rng_rows.append((r.time, r.anchor, r.range, float(r.los), r.error, true_range))
    return dict(
        imu_time=np.concatenate(imu_t), accel=np.concatenate(acc), gyro=np.concatenate(gyr),
        baro=np.array(baro).reshape(-1, 4), range=np.array(rng_rows).reshape(-1, 6), position=np.array(pos),
    )


# ------------------------------------------------------------------ a long LOS hover with noise

HOVER_SECONDS = 64.0
BARO_OFFSET0 = 0.3


@pytest.fixture(scope="module")
def los_hover(scenario_a, path):
    """64 s hover, no obstacles, barometer without drift (so its error is offset0 + white noise)."""
    sc = no_obstacles(scenario_a, baro_drift=0.0, baro_initial_offset=BARO_OFFSET0)
    world = World(sc, path, seed=11)
    data = fly(world, int(round(HOVER_SECONDS * 200)))
    data["scenario"] = sc
    data["start"] = scenario_a.waypoints[0] + scenario_a.vehicle.start_offset
    return data


def test_hover_stays_put(los_hover):
    np.testing.assert_allclose(los_hover["position"], np.broadcast_to(los_hover["start"], los_hover["position"].shape),
                               atol=1e-9)


def test_sensor_rates_and_round_robin(los_hover):
    sc = los_hover["scenario"]
    n_steps = len(los_hover["position"])
    # IMU: 1 kHz, contiguous 1 ms timestamps from the first period on
    t = los_hover["imu_time"]
    assert t.shape == (n_steps * 5,) and los_hover["accel"].shape == (n_steps * 5, 3)
    np.testing.assert_allclose(t, 1e-3 * np.arange(1, len(t) + 1), rtol=0, atol=1e-9)
    # barometer: 50 Hz (one sample per 20 ms after the first)
    bt = los_hover["baro"][:, 0]
    assert abs(len(bt) - 50.0 * HOVER_SECONDS) <= 1
    np.testing.assert_allclose(np.diff(bt)[1:], 0.02, rtol=0, atol=1e-9)
    # UWB: 200 Hz, one anchor per measurement in round robin 0, 1, ..., A-1, 0, ...
    r = los_hover["range"]
    assert len(r) == n_steps
    np.testing.assert_allclose(np.diff(r[:, 0]), 0.005, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(r[:, 1].astype(int), np.arange(len(r)) % sc.n_anchors)


def test_imu_noise_statistics(los_hover):
    sc = los_hover["scenario"]
    acc, gyr = los_hover["accel"], los_hover["gyro"]
    n = len(acc)
    truth_acc = np.array([0.0, 0.0, G])
    sa, sg = sc.sensors.accel_noise, sc.sensors.gyro_noise
    assert (sa, sg) == (3.4, 0.14)
    assert np.all(np.abs(acc.mean(0) - truth_acc) < 4 * sa / np.sqrt(n))
    assert np.all(np.abs(gyr.mean(0)) < 4 * sg / np.sqrt(n))
    np.testing.assert_allclose(acc.std(0, ddof=1), sa, rtol=0.05)
    np.testing.assert_allclose(gyr.std(0, ddof=1), sg, rtol=0.05)
    # white: no correlation between axes, sensors, or consecutive samples
    e = np.hstack([(acc - truth_acc) / sa, gyr / sg])
    c = np.corrcoef(e.T)
    assert np.abs(c - np.eye(6)).max() < 4 / np.sqrt(n)
    lag1 = (e[1:] * e[:-1]).mean(0) / (e * e).mean(0)
    assert np.abs(lag1).max() < 4 / np.sqrt(n)


def test_barometer_offset_plus_white_noise(los_hover):
    b = los_hover["baro"]
    err = b[:, 1] - b[:, 2] - BARO_OFFSET0            # altitude − true z − offset
    n = len(err)
    s = los_hover["scenario"].sensors.baro_noise
    assert s == 0.44
    assert abs(err.mean()) < 4 * s / np.sqrt(n)
    assert err.std(ddof=1) == pytest.approx(s, rel=0.05)
    np.testing.assert_allclose(b[:, 3], BARO_OFFSET0, atol=0)   # no drift configured


def test_uwb_los_range_errors(los_hover):
    sc = los_hover["scenario"]
    r = los_hover["range"]
    anchor = r[:, 1].astype(int)
    err = r[:, 2] - r[:, 5]                            # measured − true range, computed here
    np.testing.assert_allclose(r[:, 4], err, atol=1e-9)   # the reported truth agrees
    assert np.all(r[:, 3] == 1.0)                      # all in line of sight
    s = sc.sensors.uwb_noise
    assert s == 0.05
    pooled = []
    for a in range(sc.n_anchors):
        e = err[anchor == a]
        assert abs(e.mean() - sc.antenna_offsets[a]) < 4 * s / np.sqrt(len(e))
        pooled.append(e - sc.antenna_offsets[a])
    assert np.concatenate(pooled).std(ddof=1) == pytest.approx(s, rel=0.05)


# ------------------------------------------------------------------ barometer drift

def test_barometer_offset_is_a_random_walk(scenario_a, path):
    drift, seconds = 0.5, 64.0
    sc = no_obstacles(scenario_a, baro_noise=0.0, baro_drift=drift, baro_initial_offset=BARO_OFFSET0)
    world = World(sc, path, seed=12)
    b = fly(world, int(round(seconds * 200)))["baro"]
    offset = b[:, 1] - b[:, 2]                          # no white noise: altitude − z is the offset
    np.testing.assert_allclose(offset, b[:, 3], atol=1e-12)   # and equals the world's truth
    inc = np.diff(offset)                               # increments over Δt = 20 ms
    dt = 1.0 / sc.sensors.baro_rate
    sd = drift * np.sqrt(dt)
    n = len(inc)
    assert abs(inc.mean()) < 4 * sd / np.sqrt(n)
    assert inc.std(ddof=1) == pytest.approx(sd, rel=0.05)
    assert abs(np.corrcoef(inc[1:], inc[:-1])[0, 1]) < 4 / np.sqrt(n)
    # the walk starts at the configured offset: the first reading is one increment away
    assert abs(offset[0] - BARO_OFFSET0) < 5 * sd


# ------------------------------------------------------------------ NLOS through one box

BOX_LO = np.array([3.6, -0.5, 1.0])
BOX_HI = np.array([4.0, 0.5, 3.0])
BIAS_PER_M, NOISE_PER_M = 0.6, 0.4
BLOCKED = 5                                             # anchor at (4.8, 0, 2.8)


def box_scenario(scenario_a, **kw):
    box = Obstacles(names=("box",), lower=[BOX_LO], upper=[BOX_HI], bias_per_m=[BIAS_PER_M], noise_per_m=[NOISE_PER_M])
    return dataclasses.replace(scenario_a, obstacles=box, **kw)


def analytic_crossing(scenario_a):
    """Length of the vehicle–anchor segment inside the box: it enters and leaves through the
    x-faces (checked), so the length is the x-extent's share of the segment."""
    p = scenario_a.waypoints[0] + scenario_a.vehicle.start_offset
    a = scenario_a.anchor_positions[BLOCKED]
    d = a - p
    s_in, s_out = (BOX_LO[0] - p[0]) / d[0], (BOX_HI[0] - p[0]) / d[0]
    for s in (s_in, s_out):                       # the crossing points lie on the x-faces
        q = p + s * d
        assert np.all(q[1:] > BOX_LO[1:]) and np.all(q[1:] < BOX_HI[1:])
    return (s_out - s_in) * np.linalg.norm(d)


def sampled_crossing(p, a, samples=200_001):
    s = np.linspace(0.0, 1.0, samples)[:, None]
    q = p + s * (a - p)
    inside = np.all((q >= BOX_LO) & (q <= BOX_HI), axis=1)
    return inside.mean() * np.linalg.norm(a - p)


def test_geometry_of_the_test_box(scenario_a):
    p = scenario_a.waypoints[0] + scenario_a.vehicle.start_offset
    L = analytic_crossing(scenario_a)
    assert 0.45 < L < 0.55
    for a in range(scenario_a.n_anchors):
        ls = sampled_crossing(p, scenario_a.anchor_positions[a])
        if a == BLOCKED:
            assert ls == pytest.approx(L, abs=2e-5)
        else:
            assert ls == 0.0


def test_nlos_range_bias_and_noise_through_a_box(scenario_a, path):
    sc = box_scenario(scenario_a)
    world = World(sc, path, seed=13)
    r = fly(world, 80 * 200)["range"]
    L = analytic_crossing(scenario_a)
    anchor = r[:, 1].astype(int)
    err = r[:, 2] - r[:, 5]
    for a in range(sc.n_anchors):
        sel = anchor == a
        e = err[sel]
        if a == BLOCKED:
            mean_ref = sc.antenna_offsets[a] + BIAS_PER_M * L
            std_ref = np.hypot(sc.sensors.uwb_noise, NOISE_PER_M * L)
            assert np.all(r[sel, 3] == 0.0)               # never in line of sight
        else:
            mean_ref = sc.antenna_offsets[a]
            std_ref = sc.sensors.uwb_noise
            assert np.all(r[sel, 3] == 1.0)
        assert abs(e.mean() - mean_ref) < 4 * std_ref / np.sqrt(len(e))
        assert e.std(ddof=1) == pytest.approx(std_ref, rel=0.05)


def test_noise_free_box_bias_is_exact(scenario_a, path):
    sc = box_scenario(scenario_a, bias_noise=False)
    world = World(sc, path, seed=14)
    r = fly(world, 3 * sc.n_anchors)["range"]
    L = analytic_crossing(scenario_a)
    for row in r:
        a = int(row[1])
        expected = sc.antenna_offsets[a] + (BIAS_PER_M * L if a == BLOCKED else 0.0)
        assert row[2] - row[5] == pytest.approx(expected, abs=1e-9)
        assert row[4] == pytest.approx(expected, abs=1e-9)
        assert bool(row[3]) == (a != BLOCKED)


# ------------------------------------------------------------------ seeds and the noise switch

def manoeuvre(k):
    """A deterministic non-trivial command sequence (so accel and gyro are not constant)."""
    return 9.81 + 2.0 * np.sin(0.05 * k), (0.8 * np.sin(0.03 * k), -0.5 * np.cos(0.02 * k), 0.3)


def run_commands(world, steps):
    out = []
    for k in range(steps):
        out.append(world.step(*manoeuvre(k)))
    return out


def streams(ms):
    acc = np.concatenate([m.accel for m in ms])
    gyr = np.concatenate([m.gyro for m in ms])
    baro = np.array([m.baro for m in ms if m.baro is not None])
    rng = np.array([(m.range.time, m.range.anchor, m.range.range, m.range.error) for m in ms if m.range is not None])
    return acc, gyr, baro, rng


def test_same_seed_same_streams_different_seed_different(scenario_a, path):
    a = streams(run_commands(World(scenario_a, path, seed=3), 300))
    b = streams(run_commands(World(scenario_a, path, seed=3), 300))
    c = streams(run_commands(World(scenario_a, path, seed=4), 300))
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        assert x.shape == z.shape
    assert not np.allclose(a[0], c[0])
    assert not np.allclose(a[1], c[1])
    assert not np.allclose(a[2][:, 1], c[2][:, 1])
    assert not np.allclose(a[3][:, 2], c[3][:, 2])
    np.testing.assert_array_equal(a[3][:, :2], c[3][:, :2])   # same schedule, different noise


def test_noise_off_gives_true_measurements(scenario_a, path):
    sc = dataclasses.replace(no_obstacles(scenario_a, baro_initial_offset=BARO_OFFSET0), bias_noise=False)
    world = World(sc, path, seed=5)
    veh = sc.vehicle
    twin = Quadcopter(1.0 / sc.sensors.imu_rate, veh.rate_time_constant, veh.thrust_time_constant, veh.drag,
                      sc.waypoints[0] + veh.start_offset)
    for k in range(400):
        cmd = manoeuvre(k)
        m = world.step(*cmd)
        f, w = twin.step(cmd[0], cmd[1], world.imu_per_step)
        np.testing.assert_array_equal(m.accel, np.array(f))
        np.testing.assert_array_equal(m.gyro, np.array(w))
        np.testing.assert_array_equal(world.position, twin.p)
        if m.baro is not None:
            assert m.baro[1] == pytest.approx(twin.p[2] + BARO_OFFSET0, abs=1e-12)
        r = m.range
        true_range = np.linalg.norm(sc.anchor_positions[r.anchor] - twin.p)
        assert r.range - true_range == pytest.approx(sc.antenna_offsets[r.anchor], abs=1e-12)
        assert r.los


# ------------------------------------------------------------------ match / mismatch profiles

def periodic_hat_regressors(eta, n_basis, length):
    """(2-10)/(2-11) on a closed path: knots τ_i = i L / N_b, i = 0..N_b−1, the last segment
    running from τ_{N_b−1} back to τ_0 = L."""
    eta = np.mod(eta, length)
    tau = np.arange(n_basis + 1) * (length / n_basis)   # τ_0 .. τ_{N_b} (= L, same as τ_0)
    H = np.zeros((len(eta), n_basis))
    for i in range(n_basis):
        lo, hi = tau[i], tau[i + 1]
        sel = (eta >= lo) & (eta < hi)
        w = (eta[sel] - lo) / (hi - lo)
        H[sel, i] += 1.0 - w
        H[sel, (i + 1) % n_basis] += w
    return H


def fourier_regressors(eta, n_basis, length):
    """(2-13), i = 1..N_b: odd i → cos(2π ⌊i/2⌋ η / L), even i → sin(2π ⌊i/2⌋ η / L)."""
    cols = []
    for i in range(1, n_basis + 1):
        k = i // 2
        f = np.cos if i % 2 == 1 else np.sin
        cols.append(f(2.0 * np.pi * k * np.asarray(eta) / length))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("mode,regressors,n_basis", [
    ("mismatch", periodic_hat_regressors, 100),
    ("match", fourier_regressors, 11),
])
@pytest.mark.slow
def test_profile_modes_follow_the_fitted_along_path_profile(scenario_a, path, mode, regressors, n_basis):
    sc = dataclasses.replace(scenario_a, bias_mode=mode, bias_noise=False)
    prof = along_path_profile(sc, path)
    H = regressors(prof.eta, n_basis, path.length)
    theta = np.stack([np.linalg.lstsq(H, prof.bias[a], rcond=None)[0] for a in range(sc.n_anchors)])
    assert np.abs(prof.bias).max() > 0.1          # setup A has NLOS stretches to reproduce

    world = World(sc, path, seed=6)
    # fly the vehicle along the path at 1.5 m/s (7.5 mm per control period) for one lap, placing
    # it ON the path each period; in these modes the world tracks the true η itself
    start = float(path.path_variable(world.position)[0])
    n = int(path.length / 0.0075)
    errs, etas, anchors = [], [], []
    for k in range(1, n + 1):
        eta = (start + 0.0075 * k) % path.length
        world.vehicle.set_state(p=path.position(eta)[0], v=np.zeros(3))
        m = world.step(*HOVER)
        r = m.range
        assert r is not None
        assert abs(((world.true_path_variable - eta + path.length / 2) % path.length) - path.length / 2) < 1e-5
        true_range = np.linalg.norm(sc.anchor_positions[r.anchor] - world.position)
        errs.append(r.range - true_range)
        etas.append(eta)
        anchors.append(r.anchor)
    errs, etas, anchors = np.array(errs), np.array(etas), np.array(anchors)
    expected = sc.antenna_offsets[anchors] + np.einsum("mi,mi->m", regressors(etas, n_basis, path.length),
                                                       theta[anchors])
    np.testing.assert_allclose(errs, expected, rtol=0, atol=1e-6)
    assert np.abs(errs - sc.antenna_offsets[anchors]).max() > 0.05   # the profile is not trivially 0


# ------------------------------------------------------------------ TDOA range differences

def with_mode(scenario, mode, **sensors):
    return dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, uwb_mode=mode, **sensors))


def tdoa_rows(world, steps):
    """(time, B, z, los, error, A) of each measurement over ``steps`` periods of ``manoeuvre``, and
    the true position (3,) at each."""
    rows, pos = [], []
    for k in range(steps):
        r = world.step(*manoeuvre(k)).range
        if r is not None:
            rows.append((r.time, r.anchor, r.range, float(r.los), r.error, r.reference))
            pos.append(world.position.copy())
    return np.array(rows).reshape(-1, 6), np.array(pos).reshape(-1, 3)


def test_tdoa2_pairs_are_consecutive_anchors_in_a_fixed_schedule():
    """A-tdoa (7 anchors, no losses): measurement k is (B, A) = (k + 1 mod 7, k mod 7), and the
    same for every seed."""
    sc = load_scenario("A-tdoa")
    assert sc.sensors.uwb_mode == "tdoa2" and sc.n_anchors == 7
    path = ReferencePath(sc.waypoints)
    rows, _ = tdoa_rows(World(sc, path, seed=1), 100)
    k = np.arange(len(rows))
    assert len(rows) == 100   # 200 Hz: one a period
    np.testing.assert_array_equal(rows[:, 1], (k + 1) % 7)
    np.testing.assert_array_equal(rows[:, 5], k % 7)
    other, _ = tdoa_rows(World(sc, path, seed=2), 100)
    np.testing.assert_array_equal(other[:, [1, 5]], rows[:, [1, 5]])
    assert not np.allclose(other[:, 2], rows[:, 2])


def test_tdoa3_pairs_are_uniform_over_the_ordered_pairs():
    """B-tdoa (8 anchors): 5600 measurements' (B, A) over the 56 ordered pairs B ≠ A pass a
    chi-square test of uniformity; another seed draws other pairs."""
    sc = dataclasses.replace(load_scenario("B-tdoa"), bias_noise=False)
    path = ReferencePath(sc.waypoints)
    world = World(sc, path, seed=4)
    pairs = []
    for _ in range(5600):
        r = world.step(*HOVER).range
        pairs.append((r.anchor, r.reference))
    pairs = np.array(pairs)
    assert np.all(pairs[:, 0] != pairs[:, 1]) and pairs.min() == 0 and pairs.max() == 7
    counts = np.zeros((8, 8))
    np.add.at(counts, (pairs[:, 0], pairs[:, 1]), 1)
    observed = counts[~np.eye(8, dtype=bool)]
    assert observed.shape == (56,) and observed.min() > 0
    expected = len(pairs) / 56
    chi2 = float(np.sum((observed - expected) ** 2 / expected))
    assert chi2 < 93.2   # the 0.999 quantile of chi-square with 55 degrees of freedom
    other = World(sc, path, seed=5)
    second = np.array([(r.anchor, r.reference) for r in (other.step(*HOVER).range for _ in range(200))])
    assert np.mean(np.all(second == pairs[:200], axis=1)) < 0.2


@pytest.mark.parametrize("mode", ["tdoa2", "tdoa3"])
def test_a_range_difference_is_the_difference_of_the_two_anchors_ranges(scenario_a, path, mode):
    """Noise off, setup A's trolleys: each row is ‖p − p_B‖ − ‖p − p_A‖ + e_B − e_A at the true
    position, e_X = antenna offset + the segment's length in the boxes × bias_per_m (computed here
    with the vectorised slab method), in line of sight where both segments are."""
    from uwb_ibe.sim.nlos import line_of_sight, nlos_bias_and_std

    sc = dataclasses.replace(with_mode(scenario_a, mode), bias_noise=False)
    rows, pos = tdoa_rows(World(sc, path, seed=6), 800)
    b, a = rows[:, 1].astype(int), rows[:, 5].astype(int)
    anchors, obs = sc.anchor_positions, sc.obstacles

    def error_and_los(idx):
        e, los = np.empty(len(idx)), np.empty(len(idx), dtype=bool)
        for j in range(sc.n_anchors):
            sel = idx == j
            if np.any(sel):
                e[sel] = nlos_bias_and_std(anchors[j], pos[sel], obs.lower, obs.upper, obs.bias_per_m,
                                           obs.noise_per_m)[0] + sc.antenna_offsets[j]
                los[sel] = line_of_sight(anchors[j], pos[sel], obs.lower, obs.upper)
        return e, los

    e_b, los_b = error_and_los(b)
    e_a, los_a = error_and_los(a)
    distance = np.linalg.norm(pos - anchors[b], axis=1) - np.linalg.norm(pos - anchors[a], axis=1)
    assert np.all(a >= 0) and np.all(a != b)
    np.testing.assert_allclose(rows[:, 4], e_b - e_a, atol=1e-9)
    np.testing.assert_allclose(rows[:, 2], distance + e_b - e_a, atol=1e-9)
    np.testing.assert_array_equal(rows[:, 3].astype(bool), los_b & los_a)
    assert 0 < np.mean(los_b & los_a) < 1 and np.any(np.abs(e_b - e_a) > 0.05)   # the trolleys are crossed


def test_the_white_noise_of_a_difference_is_one_normal_per_anchor(scenario_a, path):
    """No obstacles, TDoA2: the error of a difference is σ_uwb (w_B − w_A), the thesis's normals
    w taken in the documented order, B's then A's; its std is σ_uwb √2."""
    sc = with_mode(dataclasses.replace(no_obstacles(scenario_a), antenna_offsets=np.zeros(scenario_a.n_anchors)),
                   "tdoa2")
    rows, _ = tdoa_rows(World(sc, path, seed=8), 4000)
    sigma = sc.sensors.uwb_noise
    assert np.std(rows[:, 4]) == pytest.approx(sigma * np.sqrt(2), rel=0.05)
    # the order of draws: 6 n for the IMU, 2 for a due barometer, then w_B, w_A (World doc)
    world = World(sc, path, seed=8)
    stream = np.random.default_rng(8).standard_normal(200 * (6 * world.imu_per_step + 4))
    used = 0
    for k in range(40):
        m = world.step(*manoeuvre(k))
        used += 6 * world.imu_per_step + (2 if m.baro is not None else 0)
        w_b, w_a = stream[used], stream[used + 1]
        used += 2
        assert m.range.error == pytest.approx(sigma * (w_b - w_a), abs=1e-12)


def _compiled_world_rows(world, steps):
    """The measurements of ``steps`` periods of ``manoeuvre`` flown by the compiled
    ``world_period``: IMU samples (k n, 6), barometer rows (m, 2), range rows (r, 6)."""
    from uwb_ibe.sim.world import sensor_output, world_period

    arrays, uwb_rng, imu_rng = world.compiled_arrays(world.compiled_tables(), world.normals_per_period * steps)
    out = sensor_output(world.imu_per_step, world.bias_field.compiled_tables().lower.shape[0])
    imu, baro, ranges = [], [], []
    for k in range(steps):
        thrust, rate = manoeuvre(k)
        world_period(arrays, uwb_rng, imu_rng, (thrust, *rate), out)
        o, t = out.f, arrays.state.f[0]
        imu.append(np.hstack([out.accel, out.gyro]))
        if o[0]:
            baro.append((t, o[1]))
        if o[2]:
            ranges.append((t, o[3], o[4], o[5], o[6], o[7]))
    world.load_compiled_arrays(arrays)
    return np.concatenate(imu), np.array(baro).reshape(-1, 2), np.array(ranges).reshape(-1, 6)


def _python_world_rows(world, steps):
    imu, baro, ranges = [], [], []
    for k in range(steps):
        m = world.step(*manoeuvre(k))
        imu.append(np.hstack([m.accel, m.gyro]))
        if m.baro is not None:
            baro.append(m.baro)
        if m.range is not None:
            r = m.range
            ranges.append((r.time, r.anchor, r.range, float(r.los), r.error, r.reference))
    return np.concatenate(imu), np.array(baro).reshape(-1, 2), np.array(ranges).reshape(-1, 6)


@pytest.mark.parametrize("setup, mode, bias", [("A-real", "twr", "field"), ("A-tdoa", "tdoa2", "field"),
                                               ("B-tdoa", "tdoa3", "field"), ("C-tdoa", "tdoa3", "field"),
                                               ("A-real", "tdoa3", "field"), ("B-tdoa", "tdoa2", "match")])
def test_the_compiled_world_measures_what_the_python_world_does(setup, mode, bias):
    """``world_period`` against ``World.step``, 600 periods of the same commands and seed: the
    same IMU samples, barometer and range rows bit for bit (the references −1 for two-way
    ranges), and the same state after; the realistic models (C-tdoa, A-real: offsets, random
    NLOS errors, outliers, orientation bias, packet loss) drawn in the same order; the thesis's
    ``match`` profile at the true η of each anchor of a pair."""
    sc = dataclasses.replace(with_mode(load_scenario(setup), mode), bias_mode=bias)
    path = ReferencePath(sc.waypoints)
    python, compiled = World(sc, path, seed=9), World(sc, path, seed=9)
    a, b = _python_world_rows(python, 600), _compiled_world_rows(compiled, 600)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    ranges = a[2]
    assert np.all(ranges[:, 5] == -1) if mode == "twr" else np.all(ranges[:, 5] >= 0)
    if sc.sensors.uwb.drop_probability > 0:   # a lost measurement is not due
        assert 0.03 < 1 - len(ranges) / (600 * sc.sensors.uwb_rate / 200) < 0.2
    np.testing.assert_array_equal(python.position, compiled.position)
    i, j = python.state_arrays().i, compiled.state_arrays().i
    assert i[[0, 1, 3]].tolist() == j[[0, 1, 3]].tolist()   # i[2] indexes each one's own buffer
    np.testing.assert_array_equal(python.state_arrays().f, compiled.state_arrays().f)

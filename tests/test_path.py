"""Tests of uwb_ibe.protocol.path: the closed quintic reference path by arc length, closest point (2-3)/(2-4).

Every check compares against a reference computed here without the code under test's internals:
brute-force search over densely sampled positions, a fine polyline for the arc length, finite
differences for the derivatives, and the analytic circle.
"""

import numpy as np
import pytest

from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.sim.scenario import load_scenario

N_DENSE = 200_000          # brute-force samples of the path (spacing ~0.085 mm for setup A)
N_POLY = 1_000_000         # polyline vertices for the arc length


def circ_diff(a, b, period):
    """|a - b| modulo the period (shortest way round), elementwise."""
    return np.abs((np.asarray(a) - np.asarray(b) + 0.5 * period) % period - 0.5 * period)


@pytest.fixture(scope="module")
def path():
    return ReferencePath(load_scenario("A").waypoints)


@pytest.fixture(scope="module")
def dense(path):
    """(eta, points) of N_DENSE uniform samples of the path, for brute-force projection."""
    eta = np.arange(N_DENSE) * (path.length / N_DENSE)
    return eta, path.position(eta)


def brute_force_closest(path, dense, points):
    """Reference closest point of each point: the nearest of the dense samples (exhaustive search,
    chunked matrix products), refined by a second exhaustive search on a 201-point grid spanning
    the two neighbouring sample intervals. Returns (eta, distance)."""
    grid_eta, grid = dense
    g2 = (grid * grid).sum(1)
    step = path.length / N_DENSE
    eta = np.empty(len(points))
    dist = np.empty(len(points))
    for start in range(0, len(points), 32):
        q = points[start:start + 32]
        d2 = g2[None, :] - 2.0 * q @ grid.T
        best = np.argmin(d2, axis=1)
        for k, j in enumerate(best):
            loc = grid_eta[j] + np.linspace(-step, step, 201)
            dd = np.linalg.norm(path.position(loc) - q[k], axis=1)
            m = np.argmin(dd)
            eta[start + k] = loc[m] % path.length
            dist[start + k] = dd[m]
    return eta, dist


@pytest.fixture(scope="module")
def random_points(path, dense):
    """Points uniformly in balls of radius 0.5 m around random path points, with their
    brute-force closest η and distance."""
    rng = np.random.default_rng(20240601)
    m = 240
    e0 = rng.uniform(0.0, path.length, m)
    d = rng.standard_normal((m, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    radius = 0.5 * rng.uniform(0.0, 1.0, m) ** (1.0 / 3.0)
    pts = path.position(e0) + d * radius[:, None]
    ref_eta, ref_dist = brute_force_closest(path, dense, pts)
    assert ref_dist.max() <= 0.5 + 1e-12
    return pts, ref_eta, ref_dist


# ---------------------------------------------------------------------------------- closest point

def check_closest(path, cp, pts, ref_eta, ref_dist):
    assert cp.eta.shape == (len(pts),) and cp.foot.shape == (len(pts), 3)
    assert np.all((cp.eta >= 0.0) & (cp.eta < path.length))
    assert circ_diff(cp.eta, ref_eta, path.length).max() < 1e-3
    assert np.abs(cp.distance - ref_dist).max() < 1e-6
    # foot, offset, distance and tangent are consistent with each other and with position()
    np.testing.assert_allclose(cp.foot, path.position(cp.eta), atol=1e-6)
    np.testing.assert_allclose(cp.offset, pts - cp.foot, atol=1e-12)
    np.testing.assert_allclose(cp.distance, np.linalg.norm(cp.offset, axis=1), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(cp.tangent, axis=1), 1.0, atol=1e-9)
    t_exact = path.frames_exact(cp.eta)[0]
    np.testing.assert_allclose(cp.tangent, t_exact, atol=1e-5)
    # (2-3): the offset is orthogonal to the path at the closest point
    assert np.abs((cp.offset * t_exact).sum(1)).max() < 1e-5


def test_closest_global_matches_brute_force(path, random_points):
    pts, ref_eta, ref_dist = random_points
    cp = path.closest(pts)
    check_closest(path, cp, pts, ref_eta, ref_dist)
    np.testing.assert_array_equal(path.path_variable(pts), cp.eta)


def test_closest_single_point_shape(path, random_points):
    pts, ref_eta, ref_dist = random_points
    cp = path.closest(pts[0])
    assert cp.eta.shape == (1,)
    assert circ_diff(cp.eta[0], ref_eta[0], path.length) < 1e-3
    assert abs(cp.distance[0] - ref_dist[0]) < 1e-6


def test_closest_local_with_array_guess_matches_brute_force(path, random_points):
    pts, ref_eta, ref_dist = random_points
    rng = np.random.default_rng(7)
    guess = ref_eta + rng.uniform(-0.6, 0.6, len(pts))   # within the ±1 m window
    cp = path.closest(pts, eta_guess=guess, window=1.0)
    check_closest(path, cp, pts, ref_eta, ref_dist)


def test_closest_local_with_scalar_guess_matches_brute_force(path, dense):
    """A scalar guess shares one window among all points; also across the seam η = 0 = L."""
    rng = np.random.default_rng(8)
    for centre in (5.0, 0.1, path.length - 0.1):
        e0 = centre + rng.uniform(-0.5, 0.5, 40)
        pts = path.position(e0) + rng.uniform(-0.25, 0.25, (40, 3))
        ref_eta, ref_dist = brute_force_closest(path, dense, pts)
        assert circ_diff(ref_eta, centre, path.length).max() < 0.95  # the truth is in the window
        cp = path.closest(pts, eta_guess=centre, window=1.0)
        check_closest(path, cp, pts, ref_eta, ref_dist)


def test_track_matches_brute_force(path, random_points):
    pts, ref_eta, ref_dist = random_points
    rng = np.random.default_rng(9)
    # a near guess (the 200 Hz case) and a far one (exercises the fall-back search)
    for spread in (0.02, 0.45):
        guess = ref_eta + rng.uniform(-spread, spread, len(pts))
        for p, g, e_ref, d_ref in zip(pts, guess, ref_eta, ref_dist):
            eta, off, tan = path.track(p, g)
            assert 0.0 <= eta < path.length
            assert circ_diff(eta, e_ref, path.length) < 1e-3
            assert abs(np.linalg.norm(off) - d_ref) < 1e-6
            foot = path.position(eta)[0]
            np.testing.assert_allclose(p - off, foot, atol=1e-5)
            assert abs(np.linalg.norm(tan) - 1.0) < 1e-9
            assert abs(off @ path.frames_exact(eta)[0][0]) < 1e-5


# ---------------------------------------------------------------------------------- the spline

def test_spline_interpolates_waypoints(path):
    wp = path.waypoints
    cp = path.closest(wp)
    assert cp.distance.max() < 1e-9
    np.testing.assert_allclose(path.position(cp.eta), wp, rtol=0, atol=1e-9)
    # the waypoints are visited in order around the lap
    order = np.argsort(cp.eta)
    assert np.all(np.diff(np.roll(order, -int(np.argmin(order)))) == 1)


@pytest.fixture(scope="module")
def polyline(path):
    """(eta, cumulative chord length) of an N_POLY-segment polyline through position(eta)."""
    eta = np.arange(N_POLY + 1) * (path.length / N_POLY)
    pts = np.concatenate([path.position(c) for c in np.array_split(eta, 20)])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return eta, np.concatenate([[0.0], np.cumsum(seg)])


def test_length_equals_polyline_arc_length(path, polyline):
    _, cum = polyline
    assert abs(cum[-1] / path.length - 1.0) < 1e-6
    # setup A's path is "roughly 15-20 m" (sim/README.md)
    assert 15.0 < path.length < 20.0


def test_eta_is_arc_length_along_the_whole_lap(path, polyline):
    eta, cum = polyline
    # the chord length from η = 0 to every vertex equals the vertex's η
    assert np.abs(cum - eta).max() < 1e-6 * path.length


def test_unit_speed_by_finite_differences(path):
    rng = np.random.default_rng(10)
    e = rng.uniform(0.0, path.length, 3000)
    h = 1e-4
    d1 = (path.position(e + h) - path.position(e - h)) / (2.0 * h)
    np.testing.assert_allclose(np.linalg.norm(d1, axis=1), 1.0, atol=1e-7)


def test_position_is_periodic(path):
    rng = np.random.default_rng(11)
    e = rng.uniform(0.0, path.length, 500)
    p = path.position(e)
    for k in (-2, -1, 1, 3):
        np.testing.assert_allclose(path.position(e + k * path.length), p, atol=1e-9)
    # continuous (and smooth) across the seam
    eps = 1e-5
    a, b = path.position([path.length - eps, eps])
    assert abs(np.linalg.norm(a - b) - 2 * eps) < 1e-9
    np.testing.assert_allclose(path.position(path.length), path.position(0.0), atol=1e-12)
    np.testing.assert_allclose(path.wrap(e + 2 * path.length), e, atol=1e-9)
    assert path.wrap(-0.25) == pytest.approx(path.length - 0.25)


# ---------------------------------------------------------------------------------- frames

@pytest.fixture(scope="module")
def frame_samples(path):
    rng = np.random.default_rng(12)
    e = np.concatenate([rng.uniform(0.0, path.length, 2000), [0.0, 1e-7, path.length - 1e-7]])
    return e, path.frames_exact(e)


def test_frames_exact_match_finite_differences(path, frame_samples):
    e, (t, n, b, kn) = frame_samples
    h = 1e-4
    d1 = (path.position(e + h) - path.position(e - h)) / (2.0 * h)
    np.testing.assert_allclose(t, d1, atol=1e-7)
    h2 = 1e-3
    d2 = (path.position(e + h2) - 2.0 * path.position(e) + path.position(e - h2)) / h2**2
    np.testing.assert_allclose(kn, d2, atol=1e-5)
    kappa = np.linalg.norm(kn, axis=1)
    np.testing.assert_allclose(n * kappa[:, None], kn, atol=1e-12)


def test_frames_orthonormal_right_handed(frame_samples):
    _, (t, n, b, kn) = frame_samples
    F = np.stack([t, n, b], axis=2)                # columns t, n, b
    np.testing.assert_allclose(np.einsum("mji,mjk->mik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(t, n), b, atol=1e-12)
    assert np.abs((kn * t).sum(1)).max() < 1e-9   # κn ⟂ t
    assert np.all((kn * n).sum(1) > 0)             # n points along κn


def test_interpolated_frames_agree_with_exact(path, frame_samples):
    e, exact = frame_samples
    rows = np.array([path.frame_at(float(x)) for x in e])
    assert rows.shape == (len(e), 12)
    np.testing.assert_allclose(rows, np.hstack(exact), atol=1e-4)
    # frame_at wraps at the lap length
    np.testing.assert_allclose(path.frame_at(e[0] + path.length), rows[0], atol=1e-9)


# ---------------------------------------------------------------------------------- the circle

R_CIRCLE = 2.0
C_CIRCLE = np.array([1.0, -1.0, 1.2])
PHI0 = 0.3


@pytest.fixture(scope="module")
def circle():
    phi = PHI0 + 2.0 * np.pi * np.arange(24) / 24
    wp = C_CIRCLE + R_CIRCLE * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    return ReferencePath(wp)


def test_circle_length_and_curvature(circle):
    assert abs(circle.length / (2.0 * np.pi * R_CIRCLE) - 1.0) < 1e-6
    e = np.linspace(0.0, circle.length, 1000, endpoint=False)
    p = circle.position(e)
    np.testing.assert_allclose(np.linalg.norm(p - C_CIRCLE, axis=1), R_CIRCLE, atol=1e-6)
    np.testing.assert_allclose(p[:, 2], C_CIRCLE[2], atol=1e-12)
    t, n, b, kn = circle.frames_exact(e)
    np.testing.assert_allclose(np.linalg.norm(kn, axis=1), 1.0 / R_CIRCLE, rtol=1e-4)
    # n points to the centre, b along +z for the anticlockwise circle
    inward = (C_CIRCLE - p) / np.linalg.norm(C_CIRCLE - p, axis=1)[:, None]
    np.testing.assert_allclose(n, inward, atol=1e-5)
    np.testing.assert_allclose(b, np.broadcast_to([0.0, 0.0, 1.0], b.shape), atol=1e-9)
    # the lap starts at the first waypoint
    np.testing.assert_allclose(circle.position(0.0)[0], C_CIRCLE + R_CIRCLE * np.array([np.cos(PHI0), np.sin(PHI0), 0.0]),
                               atol=1e-9)


def test_circle_closest_point_analytic(circle):
    rng = np.random.default_rng(13)
    m = 300
    theta = rng.uniform(0.0, 2.0 * np.pi, m)
    d = rng.uniform(-0.5, 0.5, m)
    z = rng.uniform(-0.3, 0.3, m)
    pts = C_CIRCLE + np.stack([(R_CIRCLE + d) * np.cos(theta), (R_CIRCLE + d) * np.sin(theta), z], axis=1)
    eta_ref = ((theta - PHI0) % (2.0 * np.pi)) / (2.0 * np.pi) * circle.length
    dist_ref = np.hypot(d, z)
    for cp in (circle.closest(pts), circle.closest(pts, eta_guess=eta_ref + 0.3)):
        np.testing.assert_allclose(cp.distance, dist_ref, atol=1e-6)
        assert circ_diff(cp.eta, eta_ref, circle.length).max() < 1e-5
        foot_ref = C_CIRCLE + R_CIRCLE * np.stack([np.cos(theta), np.sin(theta), np.zeros(m)], axis=1)
        np.testing.assert_allclose(cp.foot, foot_ref, atol=1e-6)
    for p, e_ref, d_ref in zip(pts[:50], eta_ref, dist_ref):
        eta, off, _ = circle.track(p, e_ref - 0.01)
        assert circ_diff(eta, e_ref, circle.length) < 1e-5
        assert abs(np.linalg.norm(off) - d_ref) < 1e-6


# ---------------------------------------------------------------------------------- bad input

def _square():
    return np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.5], [0.0, 1.0, 1.0], [-0.5, 0.5, 1.2]])


@pytest.mark.parametrize(
    "make",
    [
        lambda w: w[:3],                                   # fewer than 4
        lambda w: w[:, :2],                                # not 3-D
        lambda w: w.ravel(),                               # not (N, 3)
        lambda w: np.where(np.arange(w.size).reshape(w.shape) == 7, np.nan, w),   # NaN
        lambda w: np.where(np.arange(w.size).reshape(w.shape) == 4, np.inf, w),   # inf
        lambda w: np.vstack([w[:3], w[2:3], w[3:]]),       # duplicate consecutive
        lambda w: np.vstack([w, w[:1]]),                   # first repeated at the end (closed)
    ],
    ids=["three", "2d", "flat", "nan", "inf", "duplicate", "closing-duplicate"],
)
def test_bad_waypoints_raise(make):
    ReferencePath(_square())  # the good one builds
    with pytest.raises(ValueError):
        ReferencePath(make(_square()))


def test_position_at_is_position_bit_for_bit(path):
    """The compiled one-point σ(η) of the runner's sanity check against ``position``: the same
    numbers, including η outside [0, L) and at the seam."""
    rng = np.random.default_rng(12)
    eta = np.concatenate([rng.uniform(-2 * path.length, 3 * path.length, 500),
                          [0.0, path.length, -1e-12, path.length - 1e-13]])
    got = np.array([path.position_at(e) for e in eta])
    assert np.array_equal(got, path.position(eta))

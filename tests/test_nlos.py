"""Tests of uwb_ibe.sim.nlos: segment lengths inside boxes, NLOS bias and line of sight."""

import warnings

import numpy as np
import pytest

from uwb_ibe.sim.nlos import line_of_sight, nlos_bias_and_std, segment_length_in_boxes

UNIT_LO = np.array([[0.0, 0.0, 0.0]])
UNIT_HI = np.array([[1.0, 1.0, 1.0]])


def brute_force_length(start, end, lower, upper, samples=20001):
    """(B,) length of one segment inside each box by sampling points along it."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    pts = start + t * (end - start)                                  # (K, 3)
    inside = np.all((pts[:, None, :] >= lower) & (pts[:, None, :] <= upper), axis=2)  # (K, B)
    return inside.mean(axis=0) * np.linalg.norm(end - start)


@pytest.fixture
def no_warnings():
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        yield


@pytest.mark.slow
def test_random_segments_match_brute_force(no_warnings):
    rng = np.random.default_rng(12345)
    M, B = 150, 6
    centre = rng.uniform(-2.0, 2.0, size=(B, 3))
    half = rng.uniform(0.2, 1.5, size=(B, 3))
    lower, upper = centre - half, centre + half
    start = rng.uniform(-4.0, 4.0, size=(M, 3))
    end = rng.uniform(-4.0, 4.0, size=(M, 3))
    # Some segments parallel to one or two axes (zero direction components).
    end[:20, 0] = start[:20, 0]
    end[20:30, 1:] = start[20:30, 1:]
    L = segment_length_in_boxes(start, end, lower, upper)
    assert L.shape == (M, B) and L.dtype == np.float64
    assert np.all(np.isfinite(L))
    hits = 0
    for m in range(M):
        expected = brute_force_length(start[m], end[m], lower, upper)
        seg = np.linalg.norm(end[m] - start[m])
        np.testing.assert_allclose(L[m], expected, rtol=0.0, atol=1e-3 * seg)
        hits += np.count_nonzero(expected > 0)
    assert hits > M // 2  # the random set really exercises intersections


def test_axis_aligned_through_unit_cube():
    for k in range(3):
        s = np.full(3, 0.5)
        e = np.full(3, 0.5)
        s[k], e[k] = -1.0, 2.0
        assert segment_length_in_boxes(s, e, UNIT_LO, UNIT_HI) == pytest.approx(np.array([[1.0]]))
        # Reversed direction gives the same length.
        assert segment_length_in_boxes(e, s, UNIT_LO, UNIT_HI) == pytest.approx(np.array([[1.0]]))


def test_diagonal_through_unit_cube():
    L = segment_length_in_boxes([-1.0, -1.0, -1.0], [2.0, 2.0, 2.0], UNIT_LO, UNIT_HI)
    assert L[0, 0] == pytest.approx(np.sqrt(3.0))
    L = segment_length_in_boxes([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], UNIT_LO, UNIT_HI)
    assert L[0, 0] == pytest.approx(np.sqrt(3.0))


def test_segment_ending_or_lying_inside_box():
    L = segment_length_in_boxes([-1.0, 0.5, 0.5], [0.25, 0.5, 0.5], UNIT_LO, UNIT_HI)
    assert L[0, 0] == pytest.approx(0.25)
    s, e = np.array([0.2, 0.3, 0.4]), np.array([0.8, 0.7, 0.6])
    L = segment_length_in_boxes(s, e, UNIT_LO, UNIT_HI)
    assert L[0, 0] == pytest.approx(np.linalg.norm(e - s))


def test_segment_missing_box_is_zero(no_warnings):
    cases = [
        ([-1.0, 2.0, 0.5], [2.0, 2.0, 0.5]),     # parallel to x, beside the box
        ([-3.0, 0.5, 0.5], [-1.0, 0.5, 0.5]),    # on the box's line but stopping short
        ([2.0, -1.0, 0.5], [3.0, 3.0, 0.5]),     # oblique, passing by
        ([-1.0, 0.9, 0.5], [0.9, -1.0, 0.5]),    # oblique, passing a corner (x + y = -0.1)
        ([0.5, 0.5, 1.5], [0.5, 0.5, 3.0]),      # along z, above the box
    ]
    for s, e in cases:
        L = segment_length_in_boxes(s, e, UNIT_LO, UNIT_HI)
        assert L.shape == (1, 1) and L[0, 0] == 0.0
        assert line_of_sight(s, e, UNIT_LO, UNIT_HI)[0]


def test_zero_length_segment_has_zero_length(no_warnings):
    for p in ([0.5, 0.5, 0.5], [3.0, 3.0, 3.0], [0.0, 0.0, 0.0]):
        L = segment_length_in_boxes(p, p, UNIT_LO, UNIT_HI)
        assert L.shape == (1, 1) and L[0, 0] == 0.0


def test_broadcasting_and_multiple_boxes():
    lower = np.array([[0.0, 0.0, 0.0], [2.0, -0.5, -0.5], [0.0, 5.0, 0.0]])
    upper = np.array([[1.0, 1.0, 1.0], [2.5, 0.5, 0.5], [1.0, 6.0, 1.0]])
    anchor = np.array([-1.0, 0.25, 0.25])
    tags = np.array([[3.0, 0.25, 0.25], [0.5, 0.25, 0.25], [0.5, 5.5, 0.5]])
    L = segment_length_in_boxes(anchor, tags, lower, upper)
    assert L.shape == (3, 3)
    np.testing.assert_allclose(L[0], [1.0, 0.5, 0.0])
    np.testing.assert_allclose(L[1], [0.5, 0.0, 0.0])
    np.testing.assert_allclose(L[2, :2], [0.0, 0.0])
    assert 0.0 < L[2, 2] < np.linalg.norm(tags[2] - anchor)
    # Same result as one segment at a time, and symmetric in start/end.
    for m in range(3):
        np.testing.assert_allclose(segment_length_in_boxes(anchor, tags[m], lower, upper)[0], L[m])
    np.testing.assert_allclose(segment_length_in_boxes(tags, anchor, lower, upper), L)


def test_no_boxes():
    empty = np.zeros((0, 3))
    L = segment_length_in_boxes(np.zeros((4, 3)), np.ones((4, 3)), empty, empty)
    assert L.shape == (4, 0)
    bias, std = nlos_bias_and_std(np.zeros((4, 3)), np.ones((4, 3)), empty, empty, np.zeros(0), np.zeros(0))
    assert bias.shape == (4,) and std.shape == (4,)
    assert np.all(bias == 0.0) and np.all(std == 0.0)
    assert line_of_sight(np.zeros((4, 3)), np.ones((4, 3)), empty, empty).tolist() == [True] * 4


def test_bias_zero_in_line_of_sight_and_linear_in_obstructed_length():
    lower = np.array([[0.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    upper = np.array([[1.0, 1.0, 1.0], [1.0, 4.0, 1.0]])
    bias_per_m = np.array([0.4, 0.7])
    noise_per_m = np.array([0.15, 0.05])
    anchor = np.array([-2.0, 0.5, 0.5])
    depth = np.linspace(-1.0, 1.0, 41)                   # tag x position; inside the box for x in [0, 1]
    tags = np.column_stack([depth, np.full_like(depth, 0.5), np.full_like(depth, 0.5)])
    bias, std = nlos_bias_and_std(anchor, tags, lower, upper, bias_per_m, noise_per_m)
    los = line_of_sight(anchor, tags, lower, upper)
    obstructed = np.clip(depth, 0.0, None)
    np.testing.assert_allclose(bias, 0.4 * obstructed, atol=1e-12)
    np.testing.assert_allclose(std, 0.15 * obstructed, atol=1e-12)
    assert bias.shape == std.shape == los.shape == (41,)
    assert np.all(bias[depth <= 0.0] == 0.0) and np.all(std[depth <= 0.0] == 0.0)
    np.testing.assert_array_equal(los, depth <= 0.0)
    # Slope: a linear fit over the obstructed part recovers bias_per_m exactly.
    slope = np.polyfit(depth[depth > 0], bias[depth > 0], 1)[0]
    assert slope == pytest.approx(0.4)


def test_bias_sums_over_boxes():
    lower = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    upper = np.array([[1.0, 1.0, 1.0], [4.0, 1.0, 1.0]])
    bias, std = nlos_bias_and_std([-1.0, 0.5, 0.5], [[5.0, 0.5, 0.5]], lower, upper, [0.4, 0.1], [0.2, 0.3])
    assert bias[0] == pytest.approx(0.4 * 1.0 + 0.1 * 2.0)
    assert std[0] == pytest.approx(0.2 * 1.0 + 0.3 * 2.0)


def test_line_of_sight_single():
    los = line_of_sight([-1.0, 0.5, 0.5], [2.0, 0.5, 0.5], UNIT_LO, UNIT_HI)
    assert los.shape == (1,) and los.dtype == bool and not los[0]
    assert line_of_sight([-1.0, 2.0, 0.5], [2.0, 2.0, 0.5], UNIT_LO, UNIT_HI)[0]
